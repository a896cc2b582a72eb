"""scripts/task2_frames.py: task 2's E_ave broken down frame by frame, from a run folder's control logs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from repo_scripts import load_script


def _script():
    return load_script("scripts/task2_frames.py")


def _log(path: Path, shear: np.ndarray, f_ref: float) -> None:
    """A control log whose F_y has mean ``shear[t]`` and a fixed spread of 1 at each step t."""
    steps = len(shear)
    forces = np.zeros((steps, 24, 3))
    forces[:, :, 1] = shear[:, None] + np.where(np.arange(24) % 2, 1.0, -1.0)[None]  # std 1 among taxels
    inputs = np.tile([0.0, 0.0, f_ref], (steps, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, forces=forces, inputs=inputs)


def test_the_frames_with_the_least_shear_carry_e2(tmp_path, capsys):
    script = _script()
    runs = tmp_path / "run" / "replica0" / "control" / "runs"
    steady = np.full(120, 100.0)
    reversing = steady.copy()
    reversing[20::10] = 2.0  # one frame in ten: the stroke reverses, mean |F_y| near 0
    _log(runs / "task2_basic_seed0.npz", steady, 200.0)
    _log(runs / "task2_correct_seed0.npz", reversing, 130.0)
    out = tmp_path / "frames.json"
    assert script.main([str(tmp_path / "run"), "--json", str(out)]) == 0
    table = json.loads(out.read_text())["0"]
    basic, correct = table["basic"][0], table["correct"][0]
    assert basic["e_ave"] == pytest.approx(0.01) and basic["e_median"] == pytest.approx(0.01)
    assert correct["e_median"] == pytest.approx(0.01) and correct["e_ave"] > 5 * basic["e_ave"]
    # 10 of the 100 frames after the warm-up reverse (E2 0.5), 90 do not (E2 0.01)
    assert correct["low_shear_share"] == pytest.approx(10 * 0.5 / (10 * 0.5 + 90 * 0.01))
    assert correct["f_ref_z"] == pytest.approx(130.0)
    assert correct["loss_ave"] == pytest.approx(basic["loss_ave"])  # Var(F_y) does not see the mean
    assert "replica 0 correct" in capsys.readouterr().out


def test_a_folder_without_control_runs_fails_with_one_line(tmp_path, capsys):
    assert _script().main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("task2_frames: error:") and "no control runs" in err and "\n" not in err

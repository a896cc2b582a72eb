"""scripts/curved_e1_parts.py: task 1's E1 split into the level, the tilt and the shape part."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from repo_scripts import load_script
from ttnpb.planning.tasks import e1_normal_force
from ttnpb.sensor.layout import TAXEL_XY_MM


def _script():
    return load_script("scripts/curved_e1_parts.py")


def _frames(level: float, tilt_x: float, bulge: float, steps: int = 30) -> np.ndarray:
    """(steps, 24, 3): F_z = 200 + level + a plane along x + a centre bulge no plane describes."""
    xy = TAXEL_XY_MM - TAXEL_XY_MM.mean(axis=0)
    radial = (xy ** 2).sum(axis=1)
    curvature = bulge * (radial.mean() - radial) / radial.std()  # zero mean, orthogonal to any plane
    forces = np.zeros((steps, 24, 3))
    forces[:, :, 2] = 200.0 + level + tilt_x * xy[:, 0] + curvature
    return forces


def _log(path: Path, forces: np.ndarray, warmup: int = 5) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, forces=forces, attrs=json.dumps({"warmup": warmup}))


def test_the_parts_add_up_to_e1_and_find_each_component():
    script = _script()
    forces = _frames(level=-20.0, tilt_x=2.0, bulge=15.0)
    parts = script.e1_parts(forces)
    e1 = np.array([e1_normal_force(f) for f in forces])
    assert np.sqrt((parts ** 2).sum(axis=1)) == pytest.approx(e1)
    xy = TAXEL_XY_MM - TAXEL_XY_MM.mean(axis=0)
    assert parts[0, 0] == pytest.approx(20.0 * np.sqrt(24))
    assert parts[0, 1] == pytest.approx(2.0 * np.linalg.norm(xy[:, 0]))
    assert parts[0, 2] == pytest.approx(15.0 * np.sqrt(24))  # the bulge has std 15 over the 24 taxels
    flat = script.e1_parts(_frames(level=0.0, tilt_x=0.0, bulge=0.0))
    assert np.allclose(flat, 0.0)


def test_a_reproduction_folder_gives_each_run_and_the_flat_reference(tmp_path, capsys):
    script = _script()
    replica = tmp_path / "run" / "replica0"
    study = replica / "curved"
    study.mkdir(parents=True)
    (study / "curved.json").write_text(json.dumps({"seed": 3, "shapes": {"cylinder": {}},
                                                   "reference": {"log": "control stage"}}))
    _log(replica / "control" / "runs" / "task1_correct_seed3.npz", _frames(5.0, 0.0, 2.0))
    _log(study / "cylinder" / "mpc_follow.npz", _frames(5.0, 1.0, 20.0))
    _log(study / "cylinder" / "mpc_flat_path.npz", _frames(40.0, 3.0, 20.0))
    out = tmp_path / "parts.json"
    assert script.main([str(tmp_path / "run"), "--json", str(out)]) == 0
    table = json.loads(out.read_text())["replica0/curved"]
    assert set(table) == {"flat", "cylinder"} and set(table["cylinder"]) == {"mpc_follow", "mpc_flat_path"}
    assert table["cylinder"]["mpc_follow"]["shape"] == pytest.approx(20.0 * np.sqrt(24))
    assert table["flat"]["mpc_follow"]["shape"] == pytest.approx(2.0 * np.sqrt(24))
    assert "| replica0/curved | cylinder | along the surface |" in capsys.readouterr().out


@pytest.mark.parametrize("case, message", [("no_study", "no curved study"),
                                           ("no_figures", "has no figures"),
                                           ("bad_log", "not a control log")])
def test_bad_input_fails_with_one_line(tmp_path, capsys, case, message):
    study = tmp_path / "seed0"
    study.mkdir()
    if case == "no_figures":
        (study / "curved.json").write_text(json.dumps({"reason": "no offscreen OpenGL"}))
    elif case == "bad_log":
        (study / "curved.json").write_text(json.dumps({"seed": 0, "shapes": {}, "reference": {}}))
        (study / "flat_mpc.npz").write_bytes(b"not an npz file")
    assert _script().main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("curved_e1_parts: error:") and message in err and "\n" not in err

"""The simulator's subcommands: help, a short run with its log and plots, clean errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ttnpb.cli import main


@pytest.mark.parametrize("command", ["sim", "compliance", "surfaces"])
def test_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert "--surface" in capsys.readouterr().out or command == "surfaces"


def test_sim_writes_log_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--surface", "foam", "--steps", "20", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "mean F^ave_z after contact" in out
    log = np.load(tmp_path / "log.npz")
    assert log["forces"].shape == (20, 24, 3) and log["true_pad_pose"].shape == (20, 6)
    assert str(log["surface"]) == "foam"
    for name in ("taxels.png", "poses.png"):
        assert (tmp_path / name).stat().st_size > 10_000


def test_custom_surface_file_is_accepted(tmp_path: Path) -> None:
    surface = tmp_path / "felt.yaml"
    surface.write_text("friction: 0.6\ntimeconst: 0.05\ncompliant_depth: 2\nthickness: 3\n")
    assert main(["sim", "--surface", str(surface), "--steps", "5", "--out", str(tmp_path), "--no-plots"]) == 0
    assert str(np.load(tmp_path / "log.npz")["surface"]) == "felt"


def test_bad_surface_is_one_clean_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--surface", "granite", "--steps", "5", "--no-plots"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "granite" in err[0] and "thin_cardboard" in err[0]


def test_compliance_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compliance", "--steps", "30"]) == 0
    out = capsys.readouterr().out
    assert "at rest" in out and out.count("pressing, path") == 3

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


def test_surfaces_extra_with_a_preset_name_is_refused(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    fake = tmp_path / "fake.yaml"
    fake.write_text("name: foam\nfriction: 0.6\ntimeconst: 0.05\ncompliant_depth: 2\n")
    assert main(["surfaces", "--steps", "5", "--extra", str(fake)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--extra: surfaces ['foam'] appear twice; each surface may appear once" in err[0]


def test_compliance_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compliance", "--steps", "30"]) == 0
    out = capsys.readouterr().out
    assert "at rest" in out and out.count("pressing, path") == 3


@pytest.fixture
def ctrl_c_at_step_4(monkeypatch):
    """run_wipe as Ctrl-C at the fourth control step would leave it (the real loop, its lift-off)."""
    from ttnpb.control import loop

    real_wipe = loop.run_wipe

    class Interrupting:
        def __init__(self, policy) -> None:
            self.policy, self.calls = policy, 0

        def reset(self, obs) -> None:
            self.policy.reset(obs)

        def __call__(self, step, obs):
            self.calls += 1
            if self.calls == 4:
                raise KeyboardInterrupt
            return self.policy(step, obs)

    monkeypatch.setattr(loop, "run_wipe", lambda robot, policy, *args, **kwargs:
                        real_wipe(robot, Interrupting(policy), *args, **kwargs))


def test_ctrl_c_in_sim_keeps_the_log_and_says_it_stopped_early(tmp_path: Path, capsys, ctrl_c_at_step_4):
    assert main(["sim", "--surface", "desk", "--steps", "10", "--out", str(tmp_path), "--no-plots"]) == 1
    assert "stopped early: interrupted (Ctrl-C) after 3 of 10 steps" in capsys.readouterr().out
    assert np.load(tmp_path / "log.npz")["forces"].shape == (3, 24, 3)  # the steps before it are kept


def test_ctrl_c_ends_the_compliance_measurement_instead_of_measuring_a_partial_wipe(capsys, ctrl_c_at_step_4):
    assert main(["compliance", "--steps", "30"]) == 130
    captured = capsys.readouterr()
    assert captured.err.strip().endswith("ttnpb: interrupted")  # after the progress bar
    assert "pose target" not in captured.out  # no table of a partial wipe


def test_a_surface_or_shape_the_simulator_cannot_represent_is_one_clean_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ribbed = tmp_path / "ribbed.yaml"
    ribbed.write_text("friction: 0.3\ntimeconst: 0.15\ncompliant_depth: 4\nthickness: 5\n"
                      "texture_amplitude: 0.5\ntexture_wavelength: 2\n")
    ripple = tmp_path / "ripple.yaml"
    ripple.write_text("type: wave\namplitude: 0.5\nwavelength: 5\n")
    for flags, expected in [(["--surface", str(ribbed)], "surface 'ribbed': texture_wavelength = 2.0 mm"),
                            (["--surface", "foam", "--shape", str(ripple)],
                             "surface 'foam': shape 'ripple' bends concavely with a radius of 2.53 mm")]:
        assert main(["sim", *flags, "--steps", "5", "--out", str(tmp_path / "run"), "--no-plots"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and expected in err[0]
        assert not (tmp_path / "run").exists()

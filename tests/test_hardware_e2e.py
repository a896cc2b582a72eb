"""End to end against the fakes, through the same code paths as the simulator: a random-walk collection
into HDF5 and a Basic-controller run through run_wipe on ``--backend mycobot``, ``ttnpb hw check``, and a
collection ended by SIGTERM."""

import argparse
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from fakes.rig import FakeRig
from fakes.xela_server import idle_source
from ttnpb.commands import hardware
from ttnpb.config import WipeConfig, from_dict, to_dict
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.data.collection import collect_dataset
from ttnpb.data.dataset import read_root_attrs, read_trials, validate
from ttnpb.robot.factory import create_robot

# sensor age and step overrun a little looser than the defaults: 2 cores shared by many test runs
WIPE = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.25, "max_step_overrun": 0.25}})


@pytest.fixture(scope="module")
def rig():
    with FakeRig(encoding="list") as rig:  # the 1.7.7 encoding here; tests/test_xela.py covers both
        yield rig


@pytest.fixture
def hw_yaml(rig, tmp_path):
    path = tmp_path / "hw.yaml"
    path.write_text(yaml.safe_dump(to_dict(rig.config())))
    return path


def test_collection_run_records_a_random_walk_trial(rig, hw_yaml, tmp_path):
    out = collect_dataset(tmp_path / "desk.h5", "desk", "large", steps=15, seed=3, wipe_config=WIPE,
                          progress=False, backend="mycobot", hardware_config=hw_yaml)
    assert validate(out) == []
    assert read_root_attrs(out)["backend"] == "mycobot"
    (trial,) = read_trials(out)
    assert len(trial) == 15 and trial.attrs["status"] == "complete"
    assert np.all(np.isnan(trial.true_pad_pose))  # hardware cannot know it
    assert np.std(trial.inputs[1:, 2]) > 5.0  # u performed the random walk
    assert trial.forces[-5:, :, 2].mean() > 50.0  # the pad pressed on the fake surface
    assert np.all(trial.position[-5:, 2] < rig.surface_height)  # x_t: FK of the measured angles, pressed in
    # the baseline removed at the start pose (no contact) is stored with the trial, in raw counts
    assert np.allclose(trial.attrs["sensor_offsets"][0], idle_source(1))


def test_basic_controller_run_settles_at_the_reference_force(rig, hw_yaml):
    robot = create_robot("mycobot", hardware_config=hw_yaml)
    with robot:
        result = run_wipe(robot, ConstantInput((0.0, 0.0, 200.0)), 20, WIPE)
    assert result.violation is None and result.steps == 20
    mean_fz = np.array([r.forces[:, 2].mean() for r in result.records])  # (20,) F^ave_z
    assert mean_fz[0] == pytest.approx(0.0, abs=1.0)  # tared above the surface
    assert np.abs(mean_fz[-5:] - 200.0).max() < 20.0  # the P-controller's target
    ys = np.array([r.pose_target[1] for r in result.records])  # (20,) [mm]
    path = [WIPE.path.xy((step + 1) * robot.control_period)[1] for step in range(20)]
    assert np.allclose(ys, path) and np.ptp(ys) > 10.0  # it wiped along the path


def _check_args(hw_yaml, *extra):
    parser = argparse.ArgumentParser()
    hardware.register(parser.add_subparsers())
    return parser.parse_args(["hw", "check", "--config", str(hw_yaml), *extra])


def test_hw_check_prints_the_live_table_rates_and_latencies(rig, hw_yaml, capsys):
    args = _check_args(hw_yaml, "--duration", "0.6", "--refresh", "10", "--start-pose")
    assert args.func(args) == 0
    assert rig.arm.sent[-1][2] == 20  # moved to the start pose at robot.move_speed, nothing after
    out = capsys.readouterr().out
    start = rig.start
    assert f"moving to the start pose x {start.x:g} y {start.y:g} z {start.z:g} mm" in out
    assert out.count("row 0 left") >= 3 and "row 3 right" in out
    assert "joints [deg] J1" in out and "pad centre from FK [mm]" in out
    assert "frames/s" in out and "joint readings/s" in out and "get_angles latency median" in out


def test_hw_check_reports_a_stale_skin(rig, hw_yaml, capsys):
    args = _check_args(hw_yaml, "--duration", "1.5", "--refresh", "10", "--axis", "y", "--no-tare")
    gap = threading.Timer(2.2, rig.skin.pause, (0.5,))  # connecting takes ~1.7 s (pymycobot waits 1.5 s)
    gap.start()
    try:
        assert args.func(args) == 1
    finally:
        gap.cancel()
    captured = capsys.readouterr()
    assert "PROBLEM: newest uSkin frame is" in captured.out
    assert "Fy [sensor unit]" in captured.out
    assert "problem(s)" in captured.err


def test_a_terminated_collection_lifts_the_pad_off_and_keeps_its_steps(rig, hw_yaml, tmp_path):
    """``kill`` (SIGTERM) or a closed terminal (SIGHUP) used to end the process at once, the arm left
    pressing at its last target; they now stop the run as Ctrl-C does."""
    wipe_yaml = tmp_path / "wipe.yaml"
    wipe_yaml.write_text(yaml.safe_dump(to_dict(WIPE)))
    out = tmp_path / "killed.h5"
    sent_before = rig.arm.commands_received
    process = subprocess.Popen([sys.executable, "-m", "ttnpb.cli", "collect", "--backend", "mycobot",
                                "--config", str(hw_yaml), "--wipe-config", str(wipe_yaml), "--surfaces",
                                "desk", "--sigmas", "large", "--steps", "500", "--out", str(out), "--yes",
                                "--no-progress", "--flush-interval", "60"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while rig.arm.commands_received < sent_before + 6:  # the start move and 5 control steps
            assert process.poll() is None, process.communicate()[1]
            assert time.monotonic() < deadline, "the collection sent no control steps"
            time.sleep(0.05)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, err
    assert "ttnpb: interrupted" in err and "--resume" in err
    lift_speed = rig.config().robot.lift_speed
    deadline = time.monotonic() + 5  # the fake parses the last bytes on its own thread
    while rig.arm.sent[-1][2] != lift_speed and time.monotonic() < deadline:
        time.sleep(0.05)
    assert rig.arm.sent[-1][2] == lift_speed  # the pad lifted off, nothing sent after
    (trial,) = read_trials(out)
    assert 5 <= len(trial) < 500 and trial.attrs["status"] == "interrupted"  # kept, not flushed before

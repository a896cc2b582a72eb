"""The digital twin under the real drivers (pymycobot over the pseudo-terminal, the XELA client over the
WebSocket): a collection that validates, a control run whose inputs match the simulator backend's, the
watchdog lifting off under each injected fault, and ``ttnpb hw twin`` driving ``ttnpb hw check`` from
another process."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yaml

from model_data import make_trials
from ttnpb.config import ConfigError, WipeConfig, from_dict, to_dict
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.data.collection import collect_dataset
from ttnpb.data.dataset import read_trials, validate
from ttnpb.experiments.control import run_control
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import train_on_trials
from ttnpb.robot.factory import create_robot
from ttnpb.robot.mycobot.config import HardwareConfig
from ttnpb.twin.faults import FaultError, Faults, ScheduledFault
from ttnpb.twin.physics import TwinPhysics
from ttnpb.twin.rig import DigitalTwin
from ttnpb.twin.xela_server import XelaServer

# sensor age and step overrun a little looser than the defaults: 2 cores shared by many test runs
WIPE = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.25, "max_step_overrun": 0.25}})
# the MPC's planning shares the 2 cores with the twin's physics and other test runs: allow a late step
SLOW_HOST = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.4, "max_step_overrun": 0.6}})
FAST = {"skin": {"tare_duration": 0.5}, "robot": {"settle_time": 0.2}}  # a shorter wait at the start pose
# control run on the twin against the simulator backend (same surface, same model, same PB): the wire
# delays each command by its transit and read ages, and the two skins draw different noise
WARMUP = 6  # steps of the approach to the surface, left out of the comparison of positions
U_TOLERANCE = 2.0  # [sensor unit] on each input (f_ref_z ranges over 50..300)
POSITION_TOLERANCE = 1.0  # [mm] on x_t (FK of the measured joint angles) across the path and in depth
# [mm] along the path (y), where the pad slides at 20 mm/s: the simulator's clock stops while the MPC
# plans, the twin's does not, so each command leaves one planning time after the tick; and the joint
# reading a step uses is up to 1 / robot.read_rate (50 ms) old. 4 mm is 200 ms of lag.
PATH_LAG_TOLERANCE = 4.0
FZ_TOLERANCE = 15.0  # [sensor unit] on the mean normal force, whose target is 200


@pytest.fixture(scope="module")
def twin():
    with DigitalTwin("desk", wipe_config=WIPE, encoding="list") as twin:
        yield twin


@pytest.fixture
def healthy(twin):
    """The twin with every fault cleared (as left by the previous test)."""
    twin.faults.latency, twin.faults.drop_rate = 0.0, 0.0
    twin.stall_serial(False)
    twin.replug_sensor()
    twin.schedule.clear()
    return twin


def test_collection_through_the_real_drivers_validates(healthy, tmp_path):
    out = collect_dataset(tmp_path / "twin.h5", "desk", "large", steps=12, seed=1, wipe_config=WIPE,
                          progress=False, backend="mycobot",
                          hardware_config=healthy.hardware_config(**FAST))
    assert validate(out) == []
    (trial,) = read_trials(out)
    assert len(trial) == 12 and trial.attrs["status"] == "complete"
    assert np.std(trial.inputs[1:, 2]) > 5.0  # the random walk reached the arm
    assert trial.forces[-4:, :, 2].mean() > 50.0  # the simulated pad pressed on the simulated desk


def test_a_control_run_matches_the_simulator_backend(healthy, tmp_path, one_torch_thread):
    tiny = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                       window=8, segment=16, batch=8, epochs=1, checkpoint_interval=0.0, num_threads=1)
    model = train_on_trials(make_trials(steps=40), tmp_path / "m.pt", tiny, progress=False)
    steps = 25
    robot = create_robot("mycobot", hardware_config=healthy.hardware_config(**FAST))
    with robot:
        wire = run_control(model, "desk", 1, "0,0", steps, seed=0, warmup=WARMUP, wipe_config=SLOW_HOST,
                           robot=robot)
    sim = run_control(model, "desk", 1, "0,0", steps, seed=0, warmup=WARMUP, wipe_config=SLOW_HOST)
    assert wire.stopped is None and sim.stopped is None
    assert wire.inputs.shape == sim.inputs.shape == (steps, 3)
    assert np.abs(wire.inputs - sim.inputs).max() < U_TOLERANCE
    # (3,) [mm] after the approach (the pad descends 25 mm/s before contact: the lag shows in z there)
    position_error = np.abs(wire.positions[WARMUP:] - sim.positions[WARMUP:]).max(axis=0)
    assert position_error[[0, 2]].max() < POSITION_TOLERANCE
    assert position_error[1] < PATH_LAG_TOLERANCE
    mean_fz = lambda run: run.forces[:, :, 2].mean(axis=1)  # noqa: E731 - (T,) F^ave_z
    assert np.abs(mean_fz(wire)[-10:] - mean_fz(sim)[-10:]).max() < FZ_TOLERANCE


def test_the_first_mpc_steps_of_a_fresh_process_are_on_time(healthy, tmp_path):
    """``ttnpb control --backend mycobot`` in a process of its own, where no kernel was loaded yet: the MPC
    loads its compiled kernels (about a second) before the robot connects, so the first steps are on time
    under limits well below that second (without it the run stopped at its first step, on
    missed_control_step, with the defaults as with these)."""
    tiny = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                       window=8, segment=16, batch=8, epochs=1, checkpoint_interval=0.0, num_threads=1)
    train_on_trials(make_trials(steps=40), tmp_path / "m.pt", tiny, progress=False)
    (tmp_path / "hw.yaml").write_text(healthy.hw_yaml(**FAST))
    # well below the kernels' load, well above a busy 2-core host's pauses
    limits = {"safety": {"max_step_overrun": 0.4, "max_sensor_age": 0.4}}
    (tmp_path / "wipe.yaml").write_text(yaml.safe_dump(limits))
    steps = 12
    run = subprocess.run([sys.executable, "-m", "ttnpb.cli", "control", "--backend", "mycobot", "--config",
                          str(tmp_path / "hw.yaml"), "--wipe-config", str(tmp_path / "wipe.yaml"),
                          "--model", str(tmp_path / "m.pt"), "--surface", "desk", "--pb", "0,0", "--steps",
                          str(steps), "--out", str(tmp_path / "run"), "--no-progress"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "control.json").read_text())
    assert summary["steps"] == steps and summary["stopped"] is None


def _inject_after(step, action):
    def on_step(record):
        if record.step == step:
            action()
    return on_step


LOOSE_BOUND = 1.0  # [s] for the limits a fault is not about: far above any stall of a loaded 2-core host


def _bounds_loose_except(fault, wipe, config):
    """The wipe and hardware configs with the limits that ``fault`` does not test loosened to LOOSE_BOUND.

    A busy host (CI runs the tests on 2 shared cores) can hold the skin's or the arm's reader thread for
    a few hundred milliseconds; with every limit tight, such a pause before the injection trips a limit
    the fault is not about, and the test would say nothing of the fault. The limit under test keeps its
    tight bound, so the trip still has to come from the fault."""
    wipe_safety = {"max_step_overrun": LOOSE_BOUND}
    robot = {}
    if fault == "stalled_serial":  # joint replies stop: the skin's age is not under test
        wipe_safety["max_sensor_age"] = LOOSE_BOUND
    elif fault in ("dropped_frames", "unplugged_sensor"):  # skin frames stop: the arm's read age is not
        robot["max_read_age"] = LOOSE_BOUND
    loose_wipe = from_dict(WipeConfig, {**to_dict(wipe), "safety": {**to_dict(wipe.safety), **wipe_safety}})
    loose_config = from_dict(HardwareConfig, {**to_dict(config), "robot": {**to_dict(config.robot), **robot}})
    return loose_wipe, loose_config


@pytest.mark.parametrize("fault", ["latency", "dropped_frames", "stalled_serial", "unplugged_sensor"])
def test_each_injected_fault_makes_the_watchdog_lift_off(healthy, fault):
    twin = healthy
    config = twin.hardware_config(**FAST)
    injections = {
        "latency": lambda: setattr(twin.faults, "latency", 0.6),  # over robot.max_read_age 0.3 s
        "dropped_frames": lambda: setattr(twin.faults, "drop_rate", 1.0),
        "stalled_serial": None,  # scheduled on the twin: after the start move and 4 control steps
        "unplugged_sensor": twin.unplug_sensor,
    }
    if fault == "stalled_serial":
        twin.schedule.append(ScheduledFault("stall_serial", twin.arm.count + 5))
    wipe, config = _bounds_loose_except(fault, WIPE, config)
    robot = create_robot("mycobot", hardware_config=config)
    with robot:
        action = injections[fault]
        result = run_wipe(robot, ConstantInput((0.0, 0.0, 200.0)), 30, wipe,
                          on_step=_inject_after(4, action) if action else None)
        assert result.violation is not None, f"{fault}: the run finished without a trip"
        expected = {"latency": {"robot_read", "sensor_stale"}, "dropped_frames": {"sensor_stale"},
                    "stalled_serial": {"robot_read"}, "unplugged_sensor": {"sensor_stale"}}[fault]
        assert result.violation.limit in expected
        assert 4 <= result.steps < 30
        assert robot.lifted
        # the lift-off is the last joint command, on the wire at once: not held behind a read that waits
        # for a stalled reply (pymycobot gives up only after about 1.5 s)
        deadline = time.monotonic() + 0.3 + twin.faults.latency
        while twin.serial.sent[-1][2] != config.robot.lift_speed and time.monotonic() < deadline:
            time.sleep(0.05)
        assert twin.serial.sent[-1][2] == config.robot.lift_speed


def test_fault_settings_are_checked():
    with pytest.raises(FaultError, match="drop rate = 1.5"):
        Faults(drop_rate=1.5)
    with pytest.raises(FaultError, match="latency = -0.1"):
        Faults(latency=-0.1)
    with pytest.raises(FaultError, match="fault 'melt'"):
        ScheduledFault("melt", 3)
    with pytest.raises(FaultError, match="^latency = inf: expected a finite number$"):
        Faults(latency=float("inf"))
    with pytest.raises(FaultError, match="^latency = '1': expected a number$"):
        Faults(latency="1")
    with pytest.raises(FaultError, match="^seed = 'abc': expected an integer$"):
        Faults(seed="abc")
    for after in ("3", 2.5, -1):
        with pytest.raises(FaultError, match=f"^fault stall_serial after {after!r} commands: expected an "
                                             "integer >= 0$"):
            ScheduledFault("stall_serial", after)
    assert ScheduledFault("stall_serial", 0).after == 0


@pytest.mark.parametrize(("settings", "message"), [
    ({"rate": 0.0}, r"XelaServer rate = 0.0: expected a positive number"),
    ({"rate": -5.0}, r"XelaServer rate = -5.0: expected a positive number"),
    ({"rate": "fast"}, r"XelaServer rate = 'fast': expected a number"),
    ({"rotation": 7}, r"XelaServer rotation = 7: expected 0, 1, 2 or 3 quarter turns"),
    ({"port": 70000}, r"XelaServer port = 70000: expected a TCP port in 0..65535 \(0: any free one\)"),
    ({"encoding": "bogus"}, r"unknown XELA data encoding 'bogus'; expected one of \['hex', 'list'\]"),
])
def test_xela_server_settings_are_checked_before_it_serves(settings, message):
    with pytest.raises(ConfigError, match=f"^{message}$"):
        XelaServer(lambda sensor_id: np.zeros((24, 3)), **settings)


@pytest.mark.parametrize(("settings", "message"), [
    ({"servo_rate": 0.0}, r"TwinPhysics servo_rate = 0.0: expected a positive number"),
    ({"servo_rate": -2.0}, r"TwinPhysics servo_rate = -2.0: expected a positive number"),
    ({"ramp_time": -1.0}, r"TwinPhysics ramp_time = -1.0: expected seconds >= 0"),
    ({"ramp_time": float("nan")}, r"TwinPhysics ramp_time = nan: expected a finite number"),
])
def test_twin_physics_settings_are_checked(settings, message):
    robot = SimpleNamespace(control_period=0.2)  # the settings are checked before the robot is used
    with pytest.raises(ConfigError, match=f"^{message}$"):
        TwinPhysics(robot, None, **settings)


def test_the_twin_command_serves_hw_check_in_another_process(tmp_path):
    hw_yaml = tmp_path / "hw.yaml"
    twin = subprocess.Popen([sys.executable, "-m", "ttnpb.cli", "hw", "twin", "--out", str(hw_yaml),
                             "--encoding", "hex", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not hw_yaml.exists():
            assert twin.poll() is None, twin.stderr.read()
            assert time.monotonic() < deadline, "the twin wrote no hw.yaml"
            time.sleep(0.1)
        config = yaml.safe_load(hw_yaml.read_text())
        assert config["robot"]["port"].startswith("/dev/") and config["skin"]["host"] == "127.0.0.1"
        check = subprocess.run([sys.executable, "-m", "ttnpb.cli", "hw", "check", "--config", str(hw_yaml),
                                "--duration", "1", "--refresh", "5"], capture_output=True, text=True,
                               timeout=120)
        assert check.returncode == 0, check.stderr
        assert "frames/s" in check.stdout and "joint readings/s" in check.stdout
        assert "row 3 right" in check.stdout
    finally:
        twin.send_signal(signal.SIGINT)  # as Ctrl-C: it stops and reports what it served
        # with both cores loaded (make demo beside the tests) the twin was seen to take over 20 s to stop,
        # so the wait allows for a loaded machine
        _, err = twin.communicate(timeout=90)
    assert twin.returncode == 0 and "angle reads" in err

"""The hardware safety watchdog: its latch and heartbeat logic on a hand-driven clock, then every case on
the fake desk rig through run_wipe: stale and missing sensor frames, a failed and a slow robot read, a
force limit between steps (also the skin's own, converted from newtons), a missed control step and Ctrl-C.
Each one must leave the last command on the wire lifting the pad off along its normal."""

import logging
import time

import numpy as np
import pytest

from fakes.rig import FakeRig
from ttnpb.arm.kinematics import ArmKinematics
from ttnpb.arm.pose import PoseTarget
from ttnpb.config import WipeConfig, from_dict
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.base import RobotError
from ttnpb.robot.mycobot.robot import MyCobotRobot
from ttnpb.robot.mycobot.watchdog import Watchdog
from ttnpb.robot.safety import SafetyStop, SafetyViolation

# -- the latch and the heartbeat, on a clock the test drives -----------------------------------------


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def _watchdog(probe=lambda: None):
    clock, trips = Clock(), []
    dog = Watchdog(0.2, 0.1, probe, trips.append, clock=clock, time_origin=100.0)
    return dog, clock, trips


def test_a_step_later_than_period_plus_overrun_trips_once():
    dog, clock, trips = _watchdog()
    dog.arm()
    clock.now += 0.29
    assert dog.check() is None  # 0.09 s overdue: within the allowed overrun
    dog.beat()
    clock.now += 0.31
    violation = dog.check()
    assert violation.limit == "missed_control_step"
    assert violation.value == pytest.approx(0.11) and violation.bound == 0.1
    assert violation.time == pytest.approx(0.6)
    clock.now += 1.0
    dog.check()
    assert trips == [violation]  # latched: lifted off once
    with pytest.raises(SafetyStop, match="missed_control_step"):
        dog.raise_if_tripped()


def test_probe_violation_trips_and_rearming_clears_it():
    problem = SafetyViolation("sensor_stale", 0.5, 0.1, 1.0)
    dog, clock, trips = _watchdog(probe=lambda: problem)
    assert dog.check() is None  # disarmed: nothing is watched (start move, taring)
    dog.arm()
    assert dog.check() is problem and trips == [problem]
    assert not dog.armed
    dog.probe = lambda: None
    dog.arm()
    assert dog.violation is None
    dog.raise_if_tripped()


def test_background_thread_trips_without_anyone_calling():
    tripped = []
    dog = Watchdog(0.05, 0.02, lambda: None, tripped.append, check_interval=0.005)
    dog.start()
    try:
        dog.arm()
        time.sleep(0.3)  # no heartbeat at all
    finally:
        dog.stop()
    assert [v.limit for v in tripped] == ["missed_control_step"]


# -- every case on the rig ---------------------------------------------------------------------------

LIFT = 20.0  # [mm] SafetyConfig.lift_off_distance
# the sensor age a little looser than the default (2 cores shared by many test runs), and the step overrun
# looser still: a scheduling stall of the shared machine (once, in a full test run: no control step for
# 0.42 s at step 3) must not trip the missed-step limit in a test about another limit; that limit has its
# own test below, with MISSED_STEP_WIPE's tighter bound
WIPE = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.25, "max_step_overrun": 1.0}})
MISSED_STEP_WIPE = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.25, "max_step_overrun": 0.25}})


@pytest.fixture(scope="module")
def rig():
    with FakeRig() as rig:
        yield rig


@pytest.fixture(scope="module")
def robot(rig):
    robot = MyCobotRobot(rig.config())
    robot.connect()
    yield robot
    robot.disconnect()


@pytest.fixture
def healthy(rig, robot):
    """Undo the previous test's fault and wait until the arm answers again (an unanswered read gives
    up after about 1.5 s)."""
    rig.arm.silent, rig.arm.reply_delay = False, 0.0
    rig.skin.accepting = True
    rig.skin.pause(0.0)
    rig.surface.height = rig.surface_height
    deadline = time.monotonic() + 3.0
    while robot.link.read_age() > 0.05 and time.monotonic() < deadline:
        time.sleep(0.01)
    return robot


class Fault:
    """The Basic controller's u, with a fault injected at one step (a callable run in the policy)."""

    def __init__(self, at_step, fault):
        self.inner, self.at_step, self.fault = ConstantInput(), at_step, fault

    def reset(self, obs):
        self.inner.reset(obs)

    def __call__(self, step, obs):
        if step == self.at_step:
            self.fault()
        return self.inner(step, obs)


def _assert_lifted_off(rig, robot, result):
    """The last joint command on the wire puts the pad LIFT mm back along its normal from the last pose
    target the loop sent, at the lift speed, and nothing was sent after it."""
    pressing = PoseTarget.from_array(result.records[-1].pose_target)
    deadline = time.monotonic() + 3.0
    while rig.arm.sent[-1][2] != robot.config.robot.lift_speed and time.monotonic() < deadline:
        time.sleep(0.01)
    _, angles, speed = rig.arm.sent[-1]
    assert speed == robot.config.robot.lift_speed
    # the pad's out-of-skin axis (towards the surface) for R = diag(1, -1, -1) Rx(roll) Ry(pitch), written
    # out rather than taken from lifted_target: the lift goes LIFT mm the other way
    r, p = np.deg2rad(pressing.roll), np.deg2rad(pressing.pitch)
    normal = np.array([np.sin(p), np.sin(r) * np.cos(p), -np.cos(r) * np.cos(p)])
    pose = ArmKinematics().pad_pose(angles)  # (6,) where the command on the wire puts the pad
    np.testing.assert_allclose(pose[:3], [pressing.x, pressing.y, pressing.z] - LIFT * normal, atol=0.2)
    assert pose[2] > pressing.z + 0.9 * LIFT  # up, away from the surface
    np.testing.assert_allclose(pose[3:5], [pressing.roll, pressing.pitch], atol=0.1)
    assert robot.lifted
    if robot.watchdog.violation:
        with pytest.raises(SafetyStop, match=robot.watchdog.violation.limit):
            robot.send_action(pressing)  # refuses to move until the next trial
    else:
        with pytest.raises(RobotError, match="the pad has been lifted off; start a new trial"):
            robot.send_action(pressing)


def _run(robot, policy, steps=12, wipe=WIPE):
    return run_wipe(robot, policy, steps, wipe)


def test_healthy_run_does_not_trip(rig, healthy):
    result = _run(healthy, ConstantInput(), steps=8)
    assert result.violation is None and result.steps == 8
    assert result.records[-1].forces[:, 2].mean() > 50.0  # it pressed


@pytest.mark.parametrize("case, limit", [
    ("stale sensor", "sensor_stale"),
    ("missing sensor", "sensor_stale"),
    ("failed robot read", "robot_read"),
    ("slow robot read", "robot_read"),
])
def test_hardware_faults_lift_off_and_say_which_and_when(rig, healthy, caplog, case, limit):
    robot = healthy

    def fault():
        if case == "stale sensor":
            rig.skin.pause(1.0)
        elif case == "missing sensor":
            rig.skin.accepting = False
            rig.skin.drop_connections()
        elif case == "failed robot read":
            rig.arm.silent = True
        else:
            rig.arm.reply_delay = 0.6

    with caplog.at_level(logging.WARNING):
        result = _run(robot, Fault(5, fault))
    assert result.violation is not None and result.violation.limit == limit
    assert 6 <= result.steps < 12  # stopped within the allowed age (0.25 s) of the fault
    _assert_lifted_off(rig, robot, result)
    logged = [r.getMessage() for r in caplog.records if r.name == "ttnpb.robot.mycobot.watchdog"]
    assert any(limit in message and " at t=" in message for message in logged)
    if case == "missing sensor":
        assert "closed" in result.violation.detail


def test_force_limit_between_steps(rig, healthy):
    robot = healthy

    def surface_jumps_up():  # e.g. something slid under the pad
        rig.surface.height = rig.surface_height + 15.0

    result = _run(robot, Fault(5, surface_jumps_up))
    assert result.violation.limit in ("max_taxel_force", "max_total_force")
    _assert_lifted_off(rig, robot, result)


def test_skin_limit_in_newtons_is_converted_and_enforced():
    # 0.25 N per taxel at 400 units per newton = 100 units, below the loop's limit and the 200 pressed for
    skin = {"max_taxel_newton": 0.25, "units_per_newton": 400.0}
    with FakeRig() as own_rig, MyCobotRobot(own_rig.config(skin=skin)) as robot:
        result = _run(robot, ConstantInput(), steps=20)
    assert result.violation.limit == "max_taxel_force"
    assert result.violation.bound == pytest.approx(100.0)
    assert 100.0 < result.violation.value < WIPE.safety.max_taxel_force  # the loop's would not have


def test_missed_control_step_lifts_off_while_the_loop_is_stuck(rig, healthy):
    robot = healthy
    stuck = {}

    def slow_policy_step():  # e.g. an MPC step that takes far longer than the period
        time.sleep(0.8)
        stuck["until"] = time.monotonic()

    result = _run(robot, Fault(5, slow_policy_step), wipe=MISSED_STEP_WIPE)
    assert result.violation.limit == "missed_control_step"
    lift_time = rig.arm.sent[-1][0]
    assert lift_time < stuck["until"]  # the watchdog lifted off before the loop came back
    _assert_lifted_off(rig, robot, result)


def test_ctrl_c_lifts_off(rig, healthy, caplog):
    robot = healthy
    def ctrl_c():
        raise KeyboardInterrupt

    with caplog.at_level(logging.WARNING):
        result = _run(robot, Fault(5, ctrl_c))
    assert result.interrupted and result.steps == 5
    _assert_lifted_off(rig, robot, result)
    assert any("Ctrl-C" in r.getMessage() for r in caplog.records)


def test_next_trial_rearms_after_a_stop(rig, healthy):
    robot = healthy
    assert robot.watchdog.trips  # the tests above stopped it several times
    trips_before = len(robot.watchdog.trips)
    result = _run(robot, ConstantInput(), steps=4)
    assert result.violation is None and result.steps == 4
    assert len(robot.watchdog.trips) == trips_before  # a trial that ends normally trips nothing
    assert robot.lifted  # the loop lifts the pad off at the end of every trial
    assert np.isfinite(result.records[-1].hand_position).all()

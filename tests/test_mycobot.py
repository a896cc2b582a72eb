"""The myCobot 280 backend through pymycobot's own code against a fake arm on a pseudo-terminal (and the
fake XELA server): fresh mode, asynchronous joint streaming with host IK, FK of the measured angles,
failed reads that never block a step, the start move and taring, configs and clear errors."""

import re
import time
from pathlib import Path

import numpy as np
import pytest

from fakes.rig import FakeRig
from ttnpb.arm.kinematics import ArmKinematics
from ttnpb.arm.pose import PoseTarget, start_pose
from ttnpb.config import ConfigError, WipeConfig
from ttnpb.robot.base import RobotError
from ttnpb.robot.factory import create_robot
from ttnpb.robot.mycobot.config import HardwareConfig, MyCobotConfig
from ttnpb.robot.mycobot.robot import LinkStats, MyCobotRobot, lifted_target, valid_angles
from ttnpb.twin.mycobot_serial import SET_FRESH_MODE, frame

START = start_pose(WipeConfig())  # the trials' start pose, above the fake surface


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


@pytest.fixture(autouse=True)
def healthy(rig):
    rig.arm.silent, rig.arm.reply_delay = False, 0.0
    yield


def _start_unwatched(robot):
    """start_trial, then disarm the watchdog: these tests pause between steps on purpose
    (tests/test_watchdog.py covers the stops)."""
    obs = robot.start_trial(START)
    robot.watchdog.disarm()
    return obs


def _wait_for_fresh_reading(robot, timeout=3.0):
    deadline = time.monotonic() + timeout
    while robot.link.read_age() > 0.05 and time.monotonic() < deadline:
        time.sleep(0.01)


def test_connect_sets_fresh_mode_and_reads_the_joints(rig, robot):
    assert rig.arm.fresh_mode == 1
    assert robot.is_connected and robot.backend == "mycobot"
    obs = robot.get_observation()
    assert np.allclose(obs.joint_angles, rig.arm.current_angles(), atol=0.02)
    time.sleep(0.3)
    assert robot.link.stats.read_rate > 10.0  # the background thread keeps reading (read_rate 50 Hz)


def test_start_trial_moves_to_the_start_pose_and_tares(rig, robot):
    obs = _start_unwatched(robot)
    assert np.allclose(obs.hand_position, [START.x, START.y, START.z], atol=0.5)
    assert np.allclose(obs.forces, 0.0, atol=1e-9)  # no contact above the surface: tared to zero
    assert robot.sensor_offset is not None and np.allclose(robot.sensor_offset[:, 2], rig.raw_counts(1)[:, 2])
    assert rig.arm.sent[-1][2] == robot.config.robot.move_speed
    robot.lift_off(5.0)


def test_send_action_streams_host_ik_joint_targets_asynchronously(rig, robot):
    _start_unwatched(robot)
    target = PoseTarget(START.x + 5.0, START.y + 10.0, START.z - 4.0, roll=2.0, pitch=-1.5)
    sent = robot.send_action(target)
    assert sent == target  # reachable: nothing clipped
    deadline = time.monotonic() + 1.0
    while rig.arm.sent[-1][2] != robot.config.robot.speed and time.monotonic() < deadline:
        time.sleep(0.01)
    received = rig.arm.last_sent()  # what pymycobot put on the wire, degrees x 100 as int16
    d_position, d_angle = ArmKinematics().pose_error(target, received)
    assert d_position < 0.1 and d_angle < 0.05
    assert np.allclose(received, robot.get_observation().joint_targets, atol=0.011)
    robot.lift_off(5.0)


def test_hand_position_is_fk_of_the_measured_angles_not_of_the_targets(rig, robot):
    _start_unwatched(robot)
    robot.send_action(START.replace(z=START.z - 10.0))
    obs = robot.get_observation()  # the fake arm moves at a finite speed: measured lags the target
    measured_fk, _ = ArmKinematics().fk(obs.joint_angles)
    assert np.allclose(obs.hand_position, measured_fk)
    time.sleep(0.4)
    _wait_for_fresh_reading(robot)
    assert robot.get_observation().hand_position[2] == pytest.approx(START.z - 10.0, abs=0.3)
    robot.lift_off(5.0)


def test_unreachable_target_returns_the_pose_really_commanded(robot):
    _start_unwatched(robot)
    sent = robot.send_action(START.replace(x=600.0))
    assert sent.x < 400.0  # beyond the 280 mm reach: the pose the joint limits allow
    reached = ArmKinematics().pad_pose(robot.get_observation().joint_targets)
    assert np.allclose(sent.as_array(), reached[:5], atol=1e-6)
    assert np.all(np.abs(robot.get_observation().joint_targets) <= robot.kinematics.joint_limits_deg)
    robot.lift_off(5.0)


def test_a_failed_read_never_blocks_the_control_step(rig, robot):
    _start_unwatched(robot)
    _wait_for_fresh_reading(robot)
    rig.arm.silent = True  # pymycobot now retries and gives up after about 1.5 s with -1
    time.sleep(0.1)
    started = time.monotonic()
    robot.get_observation()  # the newest good reading, still young enough
    robot.send_action(START.replace(z=START.z - 2.0))
    assert time.monotonic() - started < 0.05
    time.sleep(0.35)
    with pytest.raises(RobotError, match=r"joint reading is \d\.\d\d s old"):
        robot.get_observation()
    time.sleep(1.4)  # pymycobot's three tries of one read all go unanswered: it returns -1
    rig.arm.silent = False
    _wait_for_fresh_reading(robot)
    assert robot.link.stats.failed_reads >= 1
    assert "get_angles() failed (reply -1" in robot.link.stats.last_error
    assert robot.get_observation().joint_angles.shape == (6,)


@pytest.mark.parametrize(
    "reply, ok",
    [([1.0, 2, 3, 4, 5, 6], True), (-1, False), ([], False), ([1.0] * 5, False),
     ([1.0] * 5 + [float("nan")], False), ([1.0] * 5 + [655.35], False), (None, False)],
)
def test_joint_replies_are_validated(reply, ok):
    assert (valid_angles(reply) is not None) == ok


def test_variants_give_port_and_baud():
    assert (MyCobotConfig().serial_port, MyCobotConfig().serial_baudrate) == ("/dev/ttyUSB0", 115200)
    pi = MyCobotConfig(variant="pi")
    assert (pi.serial_port, pi.serial_baudrate) == ("/dev/ttyAMA0", 1000000)
    custom = MyCobotConfig(variant="pi", port="/dev/ttyS3", baudrate=500000)
    assert (custom.serial_port, custom.serial_baudrate) == ("/dev/ttyS3", 500000)


def test_documented_example_config_loads_and_shows_the_defaults():
    example = Path(__file__).resolve().parents[1] / "examples" / "hw.yaml"
    assert HardwareConfig.from_yaml(example) == HardwareConfig()


def test_factory_builds_the_backend_from_a_yaml_file(tmp_path, rig):
    path = tmp_path / "hw.yaml"
    path.write_text(f"robot:\n  port: {rig.arm.port}\n  variant: m5\nskin:\n  port: {rig.skin.port}\n")
    robot = create_robot("mycobot", hardware_config=path)
    assert isinstance(robot, MyCobotRobot) and not robot.is_connected
    assert robot.config.robot.serial_port == rig.arm.port and robot.config.skin.port == rig.skin.port
    with pytest.raises(RobotError, match="not connected"):
        robot.get_observation()


@pytest.mark.parametrize(
    "text, where",
    [("robot:\n  variant: uno\n", "robot.variant"), ("robot:\n  speed: 0\n", "robot.speed"),
     ("skin:\n  port: 70000\n", "skin.port"), ("arm: {}\n", "unknown key"),
     ("control_period: 0.2\nrobot:\n  read_rate: 2.0\n", "robot.read_rate")],
)
def test_bad_hardware_config_names_the_field(tmp_path, text, where):
    path = tmp_path / "hw.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=where):
        HardwareConfig.from_yaml(path)


@pytest.mark.parametrize("load", [HardwareConfig.from_yaml, MyCobotRobot.from_config])
@pytest.mark.parametrize("argument", [123, {"robot": {}}, None])
def test_a_hardware_config_that_is_not_a_path_is_a_clear_error(load, argument):
    with pytest.raises(ConfigError, match=f"^hardware config {re.escape(repr(argument))}: expected the path "
                                          r"of a YAML file \(hw.yaml\)$"):
        load(argument)


def test_missing_serial_port_is_a_clear_error(rig):
    robot = MyCobotRobot(rig.config(robot={"port": "/dev/ttyUSB_not_there"}))
    with pytest.raises(RobotError, match="cannot open serial port /dev/ttyUSB_not_there"):
        robot.connect()
    assert not robot.is_connected and not robot.skin.is_running


def _last_command_at(arm, speed, timeout=2.0):
    """The newest command the fake arm received, once one at ``speed`` is the newest (the fake parses the
    bytes on its own thread, a moment after they are written)."""
    deadline = time.monotonic() + timeout
    while arm.sent[-1][2] != speed and time.monotonic() < deadline:
        time.sleep(0.01)
    return arm.sent[-1]


def _lifted_by_hand(target, distance):
    """``target`` moved ``distance`` [mm] back out of the skin, written out: the pad's out-of-skin axis for
    R = diag(1, -1, -1) Rx(roll) Ry(pitch) is (sin p, sin r cos p, -cos r cos p), pointing at the surface."""
    r, p = np.deg2rad(target.roll), np.deg2rad(target.pitch)
    return np.array([target.x - distance * np.sin(p), target.y - distance * np.sin(r) * np.cos(p),
                     target.z + distance * np.cos(r) * np.cos(p)])


@pytest.mark.parametrize("roll, pitch", [(0.0, 0.0), (30.0, 0.0), (0.0, 30.0), (8.0, -12.0)])
def test_lifted_target_moves_the_pad_back_out_of_the_skin(roll, pitch):
    target = PoseTarget(200.0, -10.0, 40.0, roll=roll, pitch=pitch)
    lifted = lifted_target(target, 20.0)
    np.testing.assert_allclose([lifted.x, lifted.y, lifted.z], _lifted_by_hand(target, 20.0), atol=1e-9)
    assert (lifted.roll, lifted.pitch) == (roll, pitch)
    assert lifted.z > target.z + 10.0  # away from the surface below, never into it
    if roll == pitch == 0.0:
        assert (lifted.x, lifted.y, lifted.z) == (200.0, -10.0, 60.0)


def test_lift_off_raises_the_tilted_pad_along_its_normal_and_refuses_further_motion(rig, robot):
    _start_unwatched(robot)
    pressing = START.replace(z=START.z - 3.0, roll=4.0, pitch=10.0)
    robot.send_action(pressing)
    robot.lift_off(20.0)
    _, angles, speed = _last_command_at(rig.arm, robot.config.robot.lift_speed)
    assert speed == robot.config.robot.lift_speed
    pose = ArmKinematics().pad_pose(angles)  # (6,) what the joints sent put the pad at
    np.testing.assert_allclose(pose[:3], _lifted_by_hand(pressing, 20.0), atol=0.2)
    np.testing.assert_allclose(pose[3:5], [4.0, 10.0], atol=0.1)  # the same orientation
    assert robot.lifted
    sent_before = rig.arm.commands_received
    with pytest.raises(RobotError, match="the pad has been lifted off; start a new trial"):
        robot.send_action(pressing)
    time.sleep(0.1)
    assert rig.arm.commands_received == sent_before  # nothing more reached the arm


def test_a_lift_off_the_vanished_port_refuses_is_reported_not_claimed(caplog):
    """The USB cable pulled mid-trial: pymycobot logs the port's write error and returns as if the command
    had been sent; the driver must say that the lift-off never reached the arm."""
    with FakeRig() as own_rig:
        robot = MyCobotRobot(own_rig.config())
        robot.connect()
        try:
            _start_unwatched(robot)
            robot.send_action(START.replace(z=START.z - 3.0))
            own_rig.arm.unplug()
            with caplog.at_level("ERROR", logger="ttnpb.robot.mycobot.robot"):
                robot.lift_off(20.0)
            errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"
                      and r.name == "ttnpb.robot.mycobot.robot"]
            assert len(errors) == 1, errors
            assert re.search(r"the lift-off did not reach the arm \(SerialWriteError: .*\); it may still be "
                             r"pressing: switch it off", errors[0])
            assert robot.lifted and robot.link.stats.failed_writes >= 1
        finally:
            robot.disconnect()  # closing the dead port is no error


def test_a_lift_off_is_never_followed_by_an_older_queued_command(rig, robot):
    _start_unwatched(robot)
    _wait_for_fresh_reading(robot)
    rig.arm.reply_delay = 0.4  # the serial thread now waits for each read's reply
    time.sleep(0.1)  # a read is in flight
    robot.send_action(START.replace(z=START.z - 5.0))  # queued behind that read
    robot.lift_off(20.0)  # written at once by this thread
    time.sleep(0.8)  # the read has returned: the serial thread is free to write again
    rig.arm.reply_delay = 0.0
    _wait_for_fresh_reading(robot)
    speeds = [speed for _, _, speed in rig.arm.sent]
    assert speeds[-1] == robot.config.robot.lift_speed, speeds[-5:]  # the pad stays lifted
    pose = ArmKinematics().pad_pose(rig.arm.last_sent())
    assert pose[2] == pytest.approx(START.z - 5.0 + 20.0, abs=0.2)


def test_a_start_pose_out_of_reach_is_refused_before_any_move(rig, robot):
    _wait_for_fresh_reading(robot)
    sent_before = rig.arm.commands_received
    with pytest.raises(RobotError, match=r"start pose .* is out of reach \(IK error \d+\.\d mm"):
        robot.start_trial(START.replace(x=600.0))
    assert rig.arm.commands_received == sent_before


def test_a_start_move_that_does_not_arrive_in_time_is_a_clear_error():
    with FakeRig() as own_rig:
        robot = MyCobotRobot(own_rig.config(robot={"move_speed": 1, "start_timeout": 0.3}))
        robot.connect()
        try:
            started = time.monotonic()
            with pytest.raises(RobotError, match=r"start pose not reached within 0.3 s \(\d+\.\d deg off; "
                                                 r"robot.start_tolerance = 2 deg\)"):
                robot.start_trial(START.replace(z=START.z + 40.0))  # at 10 deg/s: seconds away
            assert time.monotonic() - started < 1.5
            assert not robot.watchdog.armed
        finally:
            robot.disconnect()


def test_disconnecting_during_a_trial_lifts_the_pad_off_first():
    with FakeRig() as own_rig:
        robot = MyCobotRobot(own_rig.config())
        robot.connect()
        robot.start_trial(START)
        robot.watchdog.beat()
        pressing = START.replace(z=START.z - 2.0)
        robot.send_action(pressing)
        robot.disconnect()
        _, angles, speed = _last_command_at(own_rig.arm, robot.config.robot.lift_speed)
        assert speed == robot.config.robot.lift_speed and robot.lifted and not robot.is_connected
        lifted = ArmKinematics().pad_pose(angles)[:3]
        np.testing.assert_allclose(lifted, _lifted_by_hand(pressing, robot.safety.lift_off_distance),
                                   atol=0.2)


def test_an_arm_that_does_not_confirm_fresh_mode_is_refused():
    with FakeRig() as own_rig:
        arm = own_rig.arm
        answer = arm._answer

        def old_firmware(cmd, payload):  # acknowledges SET_FRESH_MODE but stays in queue mode
            if cmd == SET_FRESH_MODE:
                arm._reply(frame(SET_FRESH_MODE, bytes([1])))
            else:
                answer(cmd, payload)

        arm._answer = old_firmware
        robot = MyCobotRobot(own_rig.config())
        with pytest.raises(RobotError, match=r"fresh mode not confirmed \(get_fresh_mode\(\) = 0\)"):
            robot.connect()
        assert not robot.is_connected and not robot.skin.is_running


def test_an_arm_that_gives_no_joint_angles_at_connect_is_a_clear_error():
    with FakeRig() as own_rig:
        own_rig.arm.silent = True
        robot = MyCobotRobot(own_rig.config())
        with pytest.raises(RobotError, match=r"no joint angles from .* at 115200 baud; check the cable"):
            robot.connect()
        assert not robot.is_connected and not robot.skin.is_running


def test_an_old_joint_reading_is_a_clear_error_before_its_read_has_failed():
    """The arm stops answering: until pymycobot gives up (~1.5 s) there is no failed read to name, and
    the message then ends at the age (it used to end in an empty '()')."""
    with FakeRig() as own_rig:
        robot = MyCobotRobot(own_rig.config())
        robot.connect()
        try:
            own_rig.arm.silent = True
            deadline = time.monotonic() + 10.0
            while robot.link.read_age() <= robot.config.robot.max_read_age and time.monotonic() < deadline:
                time.sleep(0.01)
            with pytest.raises(RobotError) as caught:
                robot.get_observation()
            assert re.fullmatch(r"myCobot: newest joint reading is \d+\.\d\d s old"
                                r"( \(get_angles\(\) failed \(reply -1 after \d\.\d\d s\)\))?",
                                str(caught.value)), str(caught.value)
        finally:
            own_rig.arm.silent = False
            robot.disconnect()


def test_read_rate_counts_the_intervals_between_good_readings():
    assert LinkStats(reads=11, first_read=5.0, last_read=7.0).read_rate == pytest.approx(5.0)
    assert LinkStats(reads=1, first_read=5.0, last_read=5.0).read_rate == 0.0
    assert LinkStats().read_rate == 0.0

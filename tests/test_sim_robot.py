"""The simulated myCobot 280 with the uSkin pad: the Robot contract, forces in the right place and axis,
low rigidity, determinism, no aliasing, surface changes and a P-controller that settles."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from ttnpb.arm.pose import PoseTarget, start_pose
from ttnpb.config import ConfigError, WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.base import Robot
from ttnpb.robot.factory import create_robot
from ttnpb.robot.sim import SimRobot
from ttnpb.sensor.layout import TAXEL_XY_MM, as_grid, moments
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import PRESETS, UnknownSurfaceError

CENTRE = start_pose(WipeConfig())  # path centre, start height, pad level


@pytest.fixture()
def robot() -> SimRobot:
    with SimRobot("desk") as sim:
        yield sim


def press(robot: SimRobot, depth: float, steps: int = 6, **pose: float) -> None:
    """Move the pad ``depth`` [mm] below the desk top at the path centre and hold."""
    target = CENTRE.replace(z=robot.surface_top - depth, **pose)
    for _ in range(steps):
        robot.send_action(target)
        robot.wait_next_step()


def test_contract_and_factory() -> None:
    robot = create_robot("sim", surface="foam")
    assert isinstance(robot, SimRobot) and isinstance(robot, Robot)
    assert robot.backend == "sim" and robot.control_period == pytest.approx(0.2)
    assert robot.config.substeps == 100 and robot.config.physics_timestep == pytest.approx(0.002)
    with pytest.raises(Exception, match="not connected"):
        robot.get_observation()
    with pytest.raises(UnknownSurfaceError, match="desk"):
        SimRobot("lava")


def test_offset_removed_and_no_contact_reads_near_zero(robot: SimRobot) -> None:
    obs = robot.start_trial(CENTRE, seed=1)
    assert np.abs(robot.skin.reading).max() > 100.0  # raw readings carry the per-taxel offsets
    offset = robot.sensor_offset
    assert offset is not None and offset.shape == (24, 3)
    np.testing.assert_allclose(obs.forces, robot.skin.reading - offset)
    assert np.abs(obs.forces).max() < 10.0  # offset removed: only noise and a little drift remain
    assert obs.true_pad_pose is not None and obs.true_pad_pose.shape == (6,)
    assert obs.sensor_age == 0.0


def test_firm_press_reads_about_200_and_fz_is_positive(robot: SimRobot) -> None:
    robot.start_trial(CENTRE, seed=0)
    press(robot, depth=8.0)
    obs = robot.get_observation()
    assert 100.0 < obs.mean_fz < 400.0
    assert np.all(obs.forces[:, 2] > 0.0)  # every taxel presses


@pytest.mark.parametrize(("pose", "heavier", "axis"),
                         [({"pitch": 2.5}, "back", 1), ({"pitch": -2.5}, "front", 1),
                          ({"roll": 2.5}, "left", 0), ({"roll": -2.5}, "right", 0)])
def test_pressing_one_side_loads_those_taxels(robot: SimRobot, pose: dict, heavier: str, axis: int) -> None:
    """A tilted pad presses one side: those taxels read more, and the moment has the documented sign."""
    robot.start_trial(CENTRE, seed=0)
    press(robot, depth=6.0, **pose)
    fz = robot.get_observation().forces[:, 2]
    grid = as_grid(fz)  # (4, 6): row 0 left .. 3 right, column 0 front .. 5 back
    sides = {"left": grid[0].mean(), "right": grid[3].mean(),
             "front": grid[:, 0].mean(), "back": grid[:, 5].mean()}
    opposite = {"left": "right", "right": "left", "front": "back", "back": "front"}[heavier]
    assert sides[heavier] > 1.5 * sides[opposite]
    tau = moments(fz)  # (τ_roll, τ_pitch)
    expected_sign = 1.0 if heavier in ("left", "back") else -1.0
    assert np.sign(tau[axis]) == expected_sign
    assert TAXEL_XY_MM[0, 1] > 0 and TAXEL_XY_MM[0, 0] > 0  # taxel 0 is front-left in the pad frame


def test_sliding_along_world_y_gives_fy_of_the_documented_sign(robot: SimRobot) -> None:
    """F is the load the pad puts on the surface: it points the way the pad slides. Pad y is world -y,
    so sliding along world +y gives F^ave_y < 0, along world -y gives F^ave_y > 0, both near μ F^ave_z."""
    robot.start_trial(CENTRE, seed=0)
    press(robot, depth=8.0)
    mu = robot.surface.friction
    for direction in (+1.0, -1.0):
        target = robot.get_observation().pose_target
        for i in range(1, 6):
            robot.send_action(target.replace(y=target.y + direction * 4.0 * i))
            robot.wait_next_step()
        mean_f = robot.get_observation().forces.mean(axis=0)
        assert np.sign(mean_f[1]) == -direction
        assert abs(mean_f[1]) / mean_f[2] == pytest.approx(mu, rel=0.2)
        assert abs(mean_f[0]) < 0.3 * abs(mean_f[1])  # friction shows along y, not x


def test_true_pose_differs_from_fk_of_measured_angles_under_load(robot: SimRobot) -> None:
    rest = robot.start_trial(CENTRE, seed=0)
    press(robot, depth=8.0)
    loaded = robot.get_observation()
    kinematics = robot.kinematics
    gaps = []
    for obs in (rest, loaded):
        fk = kinematics.pad_pose(obs.joint_angles)
        gap = obs.true_pad_pose - fk
        gaps.append(gap)
        np.testing.assert_allclose(obs.hand_position, fk[:3], atol=1e-9)  # x_t is FK of the measured angles
        assert np.linalg.norm(gap[:3]) > 1.0  # millimetres
    assert max(abs(gaps[0][4]), abs(gaps[1][4])) > 0.8  # about a degree of pitch
    assert np.linalg.norm(gaps[1][:3] - gaps[0][:3]) > 2.0  # depends on the load


def test_rigid_model_agrees_with_fk() -> None:
    """With every compliance made stiff and gravity held, the true pose is FK of the measured angles."""
    from ttnpb.sim.config import ArmConfig

    stiff = ArmConfig(backlash_deg=(0.0,) * 6, link_flex_stiffness=(5e4, 5e4), lateral_flex_stiffness=5e4,
                      mount_stiffness=5e4, skin_tilt_stiffness=(50.0, 50.0), skin_mount_stiffness=200.0,
                      flex_damping=50.0, skin_mount_damping=300.0, skin_tilt_damping=0.3)
    with SimRobot("desk", config=SimConfig(arm=stiff)) as sim:
        obs = sim.start_trial(CENTRE, seed=0)
        fk = sim.kinematics.pad_pose(obs.joint_angles)
        np.testing.assert_allclose(obs.true_pad_pose[:3], fk[:3], atol=0.2)


def run_steps(seed: int, steps: int = 12) -> list:
    with SimRobot("foam") as sim:
        result = run_wipe(sim, ConstantInput(), steps, seed=seed)
    return result.records


def test_same_seed_gives_bit_identical_observations() -> None:
    first, second, other = run_steps(3), run_steps(3), run_steps(4)
    for a, b in zip(first, second, strict=True):
        for name in ("forces", "joint_angles", "hand_position", "true_pad_pose", "pose_target"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(first[-1].forces, other[-1].forces)  # the seed drives the sensor noise


class _SensorsInEveryStep(SimRobot):
    """The backend stepped as before the speed work: the contact sensors computed in every physics step."""

    def _step_physics(self, nstep: int) -> None:
        mujoco.mj_step(self.model, self.data, nstep=nstep)


@pytest.mark.parametrize("surface", ["foam", "cardboard"])
def test_sensors_only_in_the_sampled_step_keep_physics_and_readings_bit_for_bit(surface: str) -> None:
    def slide(robot_class: type[SimRobot]) -> tuple[list, np.ndarray]:
        with robot_class(surface) as sim:
            observations = [sim.start_trial(CENTRE, seed=1)]
            for i in range(6):  # press into the surface, then slide along the path
                target = CENTRE.replace(z=sim.surface_top - 7.0, y=CENTRE.y + 3.0 * max(i - 2, 0))
                sim.send_action(target)
                sim.wait_next_step()
                observations.append(sim.get_observation())
            assert sim.model is not None and sim.data is not None
            assert sim.model.opt.disableflags == 0  # the sensors are back on after every sample
            return observations, sim.data.qpos.copy()

    (fast, fast_qpos), (reference, reference_qpos) = slide(SimRobot), slide(_SensorsInEveryStep)
    assert fast[-1].forces[:, 2].mean() > 50  # pressing: the contacts carry load
    np.testing.assert_array_equal(fast_qpos, reference_qpos)
    for a, b in zip(fast, reference, strict=True):
        for name in ("forces", "joint_angles", "true_pad_pose"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_observation_arrays_are_owned_copies(robot: SimRobot) -> None:
    first = robot.start_trial(CENTRE, seed=0)
    snapshot = first.forces.copy(), first.joint_angles.copy(), first.true_pad_pose.copy()
    press(robot, depth=5.0, steps=2)
    second = robot.get_observation()
    for array, before in zip((first.forces, first.joint_angles, first.true_pad_pose), snapshot, strict=True):
        np.testing.assert_array_equal(array, before)  # the physics moved on; the old reading did not
    for name in ("forces", "joint_angles", "hand_position", "joint_targets", "true_pad_pose"):
        a, b = getattr(first, name), getattr(second, name)
        assert not np.shares_memory(a, b)
        for buffer in (robot.data.qpos, robot.data.sensordata, robot.data.site_xpos, robot.skin.reading):
            assert not np.shares_memory(b, buffer)


def test_set_surface_keeps_the_arm_state_and_shows_in_the_forces(robot: SimRobot) -> None:
    robot.start_trial(CENTRE, seed=0)
    press(robot, depth=8.0)

    def slide(steps: int) -> float:
        target = robot.get_observation().pose_target
        for i in range(1, steps + 1):
            robot.send_action(target.replace(y=target.y + 4.0 * i))
            robot.wait_next_step()
        mean_f = robot.get_observation().forces.mean(axis=0)
        return abs(mean_f[1]) / mean_f[2]  # |F^ave_y| / F^ave_z

    on_desk = slide(4)
    before = robot.get_observation()
    qpos, qvel = robot.data.qpos.copy(), robot.data.qvel.copy()
    robot.set_surface("foam")
    assert robot.surface.name == "foam"
    np.testing.assert_array_equal(robot.data.qpos, qpos)
    np.testing.assert_array_equal(robot.data.qvel, qvel)
    after = robot.get_observation()
    np.testing.assert_array_equal(after.joint_angles, before.joint_angles)
    np.testing.assert_array_equal(after.forces, before.forces)  # same reading until the next sample
    assert after.time == before.time
    on_foam = slide(5)
    assert on_desk == pytest.approx(PRESETS["desk"].friction, rel=0.2)
    assert on_foam == pytest.approx(PRESETS["foam"].friction, rel=0.2)


def test_basic_controller_settles_on_the_rigid_desk() -> None:
    """Force rises slowly enough per mm of z that k_z = 0.03 settles at 200 without ringing."""
    with SimRobot("desk") as sim:
        result = run_wipe(sim, ConstantInput(), 45, seed=0)
    assert result.violation is None
    fz = np.array([r.forces[:, 2].mean() for r in result.records])
    assert abs(fz[-15:].mean() - 200.0) < 10.0
    z = np.array([r.pose_target[2] for r in result.records])
    dz = np.diff(z[-15:])
    assert np.all(np.abs(dz) < 1.0)  # no 5 mm saw-tooth
    roll_pitch = np.array([r.pose_target[3:5] for r in result.records[-15:]])
    assert np.all(np.abs(np.diff(roll_pitch, axis=0)) < 0.5)  # the tilt loop does not ring either


def test_sim_config_yaml_errors(tmp_path: Path) -> None:
    path = tmp_path / "sim.yaml"
    path.write_text("arm:\n  servo_kp: [60, 90, 90, 60, 60, 20]\nsensor:\n  noise_std: 0.5\n")
    config = SimConfig.from_yaml(path)
    assert config.sensor.noise_std == 0.5 and config.arm.servo_kp[1] == 90.0
    path.write_text("arm:\n  servo_stiffness: 3\n")
    with pytest.raises(ConfigError, match="servo_stiffness"):
        SimConfig.from_yaml(path)
    path.write_text("sensor:\n  gain: -5\n")
    with pytest.raises(ConfigError, match="sensor.gain"):
        SimConfig.from_yaml(path)
    path.write_text("control_period: 0.201\n")
    with pytest.raises(ConfigError, match="control_period"):
        SimConfig.from_yaml(path)
    path.write_text("physics_timestep: 1e-9\n")  # a control step of 2e8 physics steps: no end in sight
    with pytest.raises(ConfigError, match=r"sim\.yaml: control_period = 0\.2 over physics_timestep = 1e-09: "
                                          r"2e\+08 physics steps per control step, expected at most 10000"):
        SimConfig.from_yaml(path)
    path.write_text("control_period: 1e6\n")  # its skin samples alone would fill 54 GiB
    with pytest.raises(ConfigError, match=r"control_period = 1000000\.0 over physics_timestep = 0\.002"):
        SimConfig.from_yaml(path)
    path.write_text("settle_time: 1e9\n")
    with pytest.raises(ConfigError, match=r"settle_time = 1000000000\.0: expected at most 60\.0 s"):
        SimConfig.from_yaml(path)


def test_unreachable_target_returns_the_reachable_pose(robot: SimRobot) -> None:
    robot.start_trial(CENTRE, seed=0)
    sent = robot.send_action(PoseTarget(400.0, 0.0, 0.0))
    assert sent.x < 330.0  # the arm's reach, not the request
    assert robot.kinematics.pose_error(sent, robot.get_observation().joint_targets)[0] < 1e-6

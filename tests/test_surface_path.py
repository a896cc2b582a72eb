"""The wiping path along a fitted surface: tilt to the normal, press along it, depth limit along it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ttnpb.arm.pose import PoseTarget, pad_rotation
from ttnpb.cli import main
from ttnpb.config import ControllerConfig, PathConfig, SafetyConfig, WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.control.surface_path import (
    SurfaceFollowingController,
    SurfacePath,
    SurfaceSafetyMonitor,
    normal_offset,
    normal_tilt,
)
from ttnpb.perception import fit_surface, path_footprint
from ttnpb.robot.base import Observation
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import get_surface
from ttnpb.sim.model_builder import place_shape
from ttnpb.sim.shapes import get_shape


def _fitted(shape: str):  # noqa: ANN202 (FittedSurface)
    """The fit of a dense, noise-free cloud of the true surface (no rendering needed)."""
    truth = place_shape(SimConfig(), get_surface("foam"), get_shape(shape))
    x, y = np.meshgrid(np.arange(150.0, 230.0, 1.0), np.arange(-135.0, 8.0, 1.0))
    cloud = np.column_stack([x.ravel(), y.ravel(), truth.height(x, y).ravel()])
    return fit_surface(cloud, path_footprint(PathConfig()))


@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (0.0, -0.26, 0.97), (0.2, 0.1, 0.97), (-0.3, 0.3, 0.9)])
def test_normal_tilt_turns_the_pad_against_the_normal(normal: tuple[float, float, float]) -> None:
    n = np.asarray(normal) / np.linalg.norm(normal)
    roll, pitch = normal_tilt(n)
    assert np.allclose(pad_rotation(roll, pitch)[:, 2], -n, atol=1e-9)
    if normal[0] == 0.0:
        assert pitch == pytest.approx(0.0)


def test_press_step_acts_along_the_normal() -> None:
    surface = _fitted("tilted")
    controller = SurfaceFollowingController(ControllerConfig(), surface)
    controller.reset(SurfacePath(surface, clearance=5.0).start_pose(WipeConfig()))
    assert controller.offset == pytest.approx(5.0, abs=1e-6)
    no_force = np.zeros((24, 3))
    xy = (190.0, -63.4)
    first = controller.step(no_force, np.array([0.0, 0.0, 200.0]), xy)
    second = controller.step(no_force, np.array([0.0, 0.0, 200.0]), xy)
    move = second.as_array()[:3] - first.as_array()[:3]
    normal = surface.normal(*xy)
    assert np.linalg.norm(move) == pytest.approx(ControllerConfig().dz_max)
    assert np.allclose(move / np.linalg.norm(move), -normal, atol=1e-6)  # into the surface
    assert first.roll == pytest.approx(normal_tilt(normal)[0])  # tilted 10 deg with the plane


def test_depth_limit_is_along_the_fitted_surface() -> None:
    surface = _fitted("cylinder")
    monitor = SurfaceSafetyMonitor(SafetyConfig(max_depth_below_contact=10.0), surface)
    obs = Observation(forces=np.zeros((24, 3)), joint_angles=np.zeros(6), hand_position=np.zeros(3),
                      joint_targets=np.zeros(6), pose_target=PoseTarget(190.0, -23.4, 30.0), time=1.0)
    x, y = 190.0, -23.4
    h = float(surface.height(x, y))
    n = surface.normal(x, y)
    shallow = PoseTarget(*(np.array([x, y, h]) - 9.0 * n), 0.0, 0.0)
    deep = PoseTarget(*(np.array([x, y, h]) - 11.0 * n), 0.0, 0.0)
    assert normal_offset(surface, shallow) == pytest.approx(-9.0, abs=0.05)
    assert monitor.check(obs, shallow) is None
    violation = monitor.check(obs, deep)
    assert violation is not None and violation.limit == "max_depth_below_surface"


def _run(shape: str, surface_path: SurfacePath | None, steps: int = 80) -> tuple[np.ndarray, object]:
    with SimRobot("foam", shape=shape) as robot:
        result = run_wipe(robot, ConstantInput(), steps, seed=0, surface_path=surface_path)
    return np.array([r.forces[:, 2].mean() for r in result.records]), result  # (T,)


def test_following_the_wave_keeps_contact_and_an_even_force() -> None:
    following, result = _run("wave", SurfacePath(_fitted("wave")))
    assert result.violation is None and result.steps == 80
    first = int(np.argmax(following > 20.0))
    assert np.mean(following[first:] > 20.0) >= 0.98
    poses = np.array([r.pose_target for r in result.records])  # (T, 5)
    assert np.ptp(poses[:, 3]) > 20.0  # the roll target follows the wave's slopes (about ±21 deg)
    flat, _ = _run("wave", None)
    assert np.std(following[first + 10:]) < 0.5 * np.std(flat[first + 10:])


def test_sim_command_follows_a_scanned_surface(tmp_path: Path) -> None:
    _fitted("cylinder").save(tmp_path / "surface.npz")
    code = main(["sim", "--surface", "foam", "--shape", "cylinder", "--follow", str(tmp_path / "surface.npz"),
                 "--steps", "20", "--no-plots", "--out", str(tmp_path / "run")])
    assert code == 0
    log = np.load(tmp_path / "run" / "log.npz")
    assert np.ptp(log["pose_target"][:, 3]) > 10.0  # the roll target follows the cylinder (±15 deg)
    assert main(["sim", "--follow", str(tmp_path / "none.npz"), "--steps", "5", "--out", str(tmp_path)]) == 2


def test_control_study_refuses_shapes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["control", "--model", str(tmp_path / "m.pt"), "--out", str(tmp_path), "--study",
                 "--shape", "cylinder"])
    assert code == 2 and "--study runs on flat surfaces" in capsys.readouterr().err

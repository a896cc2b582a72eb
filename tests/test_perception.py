"""Shape from a depth camera: camera geometry, point-cloud files, the surface fit and its error aims."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ttnpb.cli import main
from ttnpb.config import ConfigError, PathConfig
from ttnpb.perception import (
    DepthCameraConfig,
    FitConfig,
    FittedSurface,
    PointCloudError,
    RenderError,
    SurfaceFitError,
    fit_errors,
    fit_surface,
    load_point_cloud,
    path_region,
    scan_surface,
)
from ttnpb.perception.depth_camera import add_depth_noise, depth_to_points
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import get_surface
from ttnpb.sim.model_builder import place_shape
from ttnpb.sim.shapes import get_shape

PATH = PathConfig()


def _truth(shape: str | None):  # noqa: ANN202 (PlacedShape)
    return place_shape(SimConfig(), get_surface("foam"), get_shape(shape))


def _synthetic_cloud(shape: str, noise: float, seed: int = 0) -> np.ndarray:
    """(N, 3) points [mm] on the true surface, 0.8 mm apart, with Gaussian height noise."""
    truth = _truth(shape)
    x, y = np.meshgrid(np.arange(150.0, 230.0, 0.8), np.arange(-135.0, 8.0, 0.8))
    z = truth.height(x, y) + np.random.default_rng(seed).normal(0.0, noise, x.shape)
    return np.column_stack([x.ravel(), y.ravel(), z.ravel()])


def test_depth_to_points_inverts_the_pinhole_camera() -> None:
    camera = DepthCameraConfig(width=64, height=48, noise_std=0.0, dropout=0.0)
    # looking straight down at a level plane 450 mm below: every pixel is at z = 0
    points = depth_to_points(np.full((48, 64), 450.0), camera)
    assert points.shape == (48 * 64, 3)
    assert np.allclose(points[:, 2], 0.0, atol=1e-9)
    # the image's right is +y and its top is -x (towards the robot) in the base frame
    first, last_in_row = points[0], points[63]
    assert last_in_row[1] > first[1] and np.isclose(last_in_row[0], first[0])
    assert points[-1][0] > first[0]
    half_height = 450.0 * np.tan(np.radians(camera.fovy / 2))
    assert np.ptp(points[:, 0]) == pytest.approx(2 * half_height * (47 / 48), rel=1e-6)


def test_depth_noise_grows_with_depth_and_drops_pixels() -> None:
    camera = DepthCameraConfig(noise_std=1.0, reference_depth=450.0, dropout=0.1)
    rng = np.random.default_rng(0)
    near = add_depth_noise(np.full((200, 200), 450.0), camera, rng)
    far = add_depth_noise(np.full((200, 200), 900.0), camera, rng)
    assert np.nanstd(near) == pytest.approx(1.0, rel=0.05)
    assert np.nanstd(far) == pytest.approx(4.0, rel=0.05)
    assert np.mean(np.isnan(near)) == pytest.approx(0.1, abs=0.01)


@pytest.mark.parametrize(("field", "value"), [("fovy", 0.0), ("width", 2), ("noise_std", -1.0),
                                              ("dropout", 1.0), ("target", (190.0, -63.4, 450.0))])
def test_bad_camera_config(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        DepthCameraConfig(**{field: value})


@pytest.mark.parametrize("shape", ["cylinder", "wave", "tilted", "bowl"])
def test_fit_meets_the_aims_on_a_noisy_cloud(shape: str) -> None:
    fitted = fit_surface(_synthetic_cloud(shape, noise=1.0), path_region(PATH))
    errors = fit_errors(fitted, _truth(shape), PATH)
    assert errors.height_max < 1.0 and errors.normal_max < 2.0


def test_fit_of_a_wrong_surface_shows_its_error() -> None:
    fitted = fit_surface(_synthetic_cloud("cylinder", noise=0.0), path_region(PATH))
    errors = fit_errors(fitted, _truth(None), PATH)  # against the flat sheet: the cylinder's drop
    assert errors.height_max > 4.0 and errors.normal_max > 14.0


def test_fit_needs_points_over_the_whole_path() -> None:
    cloud = _synthetic_cloud("wave", noise=0.5)
    with pytest.raises(SurfaceFitError, match="does not cover the wiping path"):
        fit_surface(cloud[cloud[:, 1] < -70.0], path_region(PATH))
    with pytest.raises(SurfaceFitError, match=r"points have shape \(5, 2\), expected \(N, 3\)"):
        fit_surface(np.zeros((5, 2)), path_region(PATH))
    with pytest.raises(SurfaceFitError, match="0 points, where the fit needs at least 40: the camera saw too "
                       "little"):  # e.g. a surface beyond the camera's max_depth
        fit_surface(np.zeros((0, 3)), path_region(PATH))
    with pytest.raises(ConfigError, match="degree"):
        FitConfig(degree=5)


def test_fitted_surface_file_round_trip_and_bad_file(tmp_path: Path) -> None:
    fitted = fit_surface(_synthetic_cloud("tilted", noise=0.5), path_region(PATH))
    loaded = FittedSurface.load(fitted.save(tmp_path / "surface.npz"))
    assert np.array_equal(loaded.heights, fitted.heights)
    assert np.allclose(loaded.normal(190.0, -50.0), fitted.normal(190.0, -50.0))
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(SurfaceFitError, match="not a fitted surface"):
        FittedSurface.load(tmp_path / "other.npz")


def _write_ply(path: Path, points: np.ndarray, fmt: str) -> None:
    header = (f"ply\nformat {fmt} 1.0\ncomment test\nelement vertex {len(points)}\nproperty float x\n"
              "property float y\nproperty float z\nproperty uchar red\nend_header\n")
    if fmt == "ascii":
        body = "".join(f"{x} {y} {z} 7\n" for x, y, z in points).encode()
    else:
        table = np.zeros(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1")])
        table["x"], table["y"], table["z"] = points.T
        body = table.tobytes()
    path.write_bytes(header.encode() + body)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
def test_ply_clouds_in_camera_frame_and_metres(tmp_path: Path, fmt: str) -> None:
    base = np.array([[190.0, -63.4, 1.0], [200.0, -50.0, 3.5], [170.0, -90.0, -2.0]])  # [mm] base frame
    camera_to_base = np.eye(4)
    camera_to_base[:3, :3] = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]  # looking down
    camera_to_base[:3, 3] = [0.19, -0.0634, 0.45]  # [m]
    rotation, shift = camera_to_base[:3, :3], camera_to_base[:3, 3]
    in_camera = (base / 1000.0 - shift) @ rotation  # [m] R^T (p - t)
    _write_ply(tmp_path / "cloud.ply", in_camera, fmt)
    np.save(tmp_path / "T.npy", camera_to_base)
    loaded = load_point_cloud(tmp_path / "cloud.ply", units="m", transform=tmp_path / "T.npy")
    assert np.allclose(loaded, base, atol=1e-3)  # float32 in the file


def test_point_cloud_errors(tmp_path: Path) -> None:
    np.save(tmp_path / "flat.npy", np.zeros((10, 2)))
    with pytest.raises(PointCloudError, match=r"shape \(10, 2\)"):
        load_point_cloud(tmp_path / "flat.npy")
    with pytest.raises(PointCloudError, match="expected .npy or .ply"):
        load_point_cloud(tmp_path / "cloud.pcd")
    with pytest.raises(PointCloudError, match="cannot read"):
        load_point_cloud(tmp_path / "missing.npy")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\n"
                                       b"end_header\n1\n")
    with pytest.raises(PointCloudError, match="no x, y, z"):
        load_point_cloud(tmp_path / "bad.ply")
    np.save(tmp_path / "ok.npy", np.ones((4, 3)))
    with pytest.raises(PointCloudError, match="units"):
        load_point_cloud(tmp_path / "ok.npy", units="inch")
    with pytest.raises(PointCloudError, match="4 x 4"):
        load_point_cloud(tmp_path / "ok.npy", transform=np.eye(3))


def _scan_or_skip(shape: str | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    try:
        return scan_surface("foam", shape, seed=seed)
    except RenderError as err:
        pytest.skip(f"no offscreen OpenGL backend: {err}")


@pytest.mark.parametrize("shape", ["cylinder", "wave"])
def test_rendered_depth_camera_fit_meets_the_aims(shape: str) -> None:
    depth, points = _scan_or_skip(shape)
    camera = DepthCameraConfig()
    assert depth.shape == (camera.height, camera.width)
    assert 0.005 < np.mean(np.isnan(depth)) < 0.02  # the dropout
    errors = fit_errors(fit_surface(points, path_region(PATH)), _truth(shape), PATH)
    assert errors.height_max < 1.0 and errors.normal_max < 2.0


def test_scan_command_with_a_point_cloud_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "cloud.npy", _synthetic_cloud("tilted", noise=0.5))
    assert main(["scan", "--points", str(tmp_path / "cloud.npy"), "--out", str(tmp_path / "out")]) == 0
    fitted = FittedSurface.load(tmp_path / "out" / "surface.npz")
    assert np.degrees(np.arccos(fitted.normal(190.0, -63.4)[2])) == pytest.approx(10.0, abs=0.5)
    assert json.loads((tmp_path / "out" / "fit.json").read_text())["source"].endswith("cloud.npy")
    assert main(["scan", "--points", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "o2")]) == 2
    assert "missing.ply" in capsys.readouterr().err

"""Shape from a depth camera: camera geometry, point-cloud files, the surface fit and its error aims."""

from __future__ import annotations

import json
import math
import re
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
    path_footprint,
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
    fitted = fit_surface(_synthetic_cloud(shape, noise=1.0), path_footprint(PATH))
    errors = fit_errors(fitted, _truth(shape), PATH)
    assert errors.height_max < 1.0 and errors.normal_max < 2.0


def test_fit_of_a_wrong_surface_shows_its_error() -> None:
    fitted = fit_surface(_synthetic_cloud("cylinder", noise=0.0), path_footprint(PATH))
    errors = fit_errors(fitted, _truth(None), PATH)  # against the flat sheet: the cylinder's drop
    assert errors.height_max > 4.0 and errors.normal_max > 14.0


def test_fit_needs_points_over_the_whole_path() -> None:
    cloud = _synthetic_cloud("wave", noise=0.5)
    with pytest.raises(SurfaceFitError, match="does not cover the wiping path"):
        fit_surface(cloud[cloud[:, 1] < -70.0], path_footprint(PATH))
    with pytest.raises(SurfaceFitError, match=r"points have shape \(5, 2\), expected \(N, 3\)"):
        fit_surface(np.zeros((5, 2)), path_footprint(PATH))
    with pytest.raises(SurfaceFitError, match="0 points, where the fit needs at least 40: the camera saw too "
                       "little"):  # e.g. a surface beyond the camera's max_depth
        fit_surface(np.zeros((0, 3)), path_footprint(PATH))
    with pytest.raises(ConfigError, match="degree"):
        FitConfig(degree=5)


def test_fitted_surface_file_round_trip_and_bad_file(tmp_path: Path) -> None:
    fitted = fit_surface(_synthetic_cloud("tilted", noise=0.5), path_footprint(PATH))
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


_REFLECTION = np.diag([1.0, 1.0, -1.0, 1.0])  # R R^T = I, but det R = -1: a mirror
_NAN_ENTRY = np.eye(4)
_NAN_ENTRY[0, 3] = np.nan


@pytest.mark.parametrize(("transform", "message"), [
    (_NAN_ENTRY, "transform: has NaN or infinite entries, expected a 4 x 4 matrix of finite numbers"),
    (_REFLECTION, "transform: its 3 x 3 block is a reflection (determinant -1), not a rotation"),
    ([["a"] * 4] * 4, "transform: expected an array of real numbers, got text"),
    ([[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
     "transform: ragged (rows of different lengths), expected an array of numbers"),
    ({}, "transform: expected an array of real numbers, got a dict"),
    (np.eye(4) * (1 + 1j), "transform: expected an array of real numbers, got complex numbers"),
    (np.diag([1.0, 1.0, 1.0, 2.0]), "transform: expected a 4 x 4 homogeneous matrix, its last row is "
     "[0.0, 0.0, 0.0, 2.0] where [0, 0, 0, 1] is needed"),
])
def test_transform_must_be_a_finite_rigid_motion(tmp_path: Path, transform: object, message: str) -> None:
    np.save(tmp_path / "ok.npy", np.ones((4, 3)))
    with pytest.raises(PointCloudError, match=f"^{re.escape(message)}$"):
        load_point_cloud(tmp_path / "ok.npy", transform=transform)


def test_transform_file_with_a_reflection_is_named(tmp_path: Path) -> None:
    np.save(tmp_path / "ok.npy", np.ones((4, 3)))
    np.save(tmp_path / "T.npy", _REFLECTION)
    with pytest.raises(PointCloudError, match=re.escape(f"transform {tmp_path / 'T.npy'}: its 3 x 3 block "
                                                        "is a reflection")):
        load_point_cloud(tmp_path / "ok.npy", transform=tmp_path / "T.npy")


_PLY = ("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "end_header\n1 2 3\n4 5 6\n")


@pytest.mark.parametrize(("old", "new", "message"), [
    ("format ascii 1.0", "format", "bad PLY header line 'format': expected "
     "'format ascii|binary_little_endian|binary_big_endian 1.0'"),
    ("element vertex 2", "element", "bad PLY header line 'element': expected 'element <name> <count>'"),
    ("property float z", "property float", "bad PLY header line 'property float': expected "
     "'property <type> <name>'"),
    ("format ascii 1.0\nelement vertex 2", "format binary_little_endian 1.0\nelement vertex -1",
     "bad PLY header line 'element vertex -1': the count must be a whole number >= 0"),
    ("element vertex 2", "element vertex many", "bad PLY header line 'element vertex many': the count must "
     "be a whole number >= 0"),
    ("property float z", "property float z\nproperty float x",
     "the vertex element names a property twice (['x', 'y', 'z', 'x'])"),
    ("4 5 6", "4 5", "expected 2 vertices of 3 values"),  # numpy: "inhomogeneous shape"
])
def test_malformed_ply_is_refused_with_its_line(tmp_path: Path, old: str, new: str, message: str) -> None:
    assert old in _PLY
    cloud = tmp_path / "cloud.ply"
    cloud.write_bytes(_PLY.replace(old, new).encode())
    with pytest.raises(PointCloudError, match=f"^{re.escape(f'{cloud}: {message}')}$"):
        load_point_cloud(cloud)
    cloud.write_bytes(_PLY.encode())  # the unbroken header reads
    assert np.array_equal(load_point_cloud(cloud), [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])


def test_point_cloud_of_text_or_complex_numbers_and_bad_units(tmp_path: Path) -> None:
    np.save(tmp_path / "text.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(PointCloudError, match=re.escape(f"{tmp_path / 'text.npy'}: expected an array of "
                                                        "real numbers, got text")):
        load_point_cloud(tmp_path / "text.npy")
    np.save(tmp_path / "complex.npy", np.ones((4, 3)) * (1 + 2j))  # not cast to real, dropping 2j
    with pytest.raises(PointCloudError, match="got complex numbers"):
        load_point_cloud(tmp_path / "complex.npy")
    np.save(tmp_path / "ok.npy", np.ones((4, 3)))
    with pytest.raises(PointCloudError, match=re.escape("units = ['mm']: expected one of ['m', 'mm']")):
        load_point_cloud(tmp_path / "ok.npy", units=["mm"])  # type: ignore[arg-type]


def test_fit_drops_non_finite_rows_as_the_cloud_loader_does() -> None:
    cloud = _synthetic_cloud("tilted", noise=0.5)
    damaged = cloud.copy()
    damaged[::50, 0] = np.nan  # x and y as well as z: scipy's k-d tree would refuse them
    damaged[1::50, 1] = np.inf
    damaged[2::50, 2] = np.nan
    kept = np.all(np.isfinite(damaged), axis=1)
    fitted = fit_surface(damaged, path_footprint(PATH))
    assert np.all(np.isfinite(fitted.heights))
    assert np.array_equal(fitted.heights, fit_surface(cloud[kept], path_footprint(PATH)).heights)
    no_heights = np.column_stack([cloud[:, :2], np.full(len(cloud), np.nan)])
    message = ("0 points, where the fit needs at least 40: the camera saw too little of the surface (check "
               "its pose and max_depth, or a cloud's frame and units); "
               f"{len(cloud)} of {len(cloud)} rows had a NaN or infinite coordinate")
    with pytest.raises(SurfaceFitError, match=f"^{re.escape(message)}$"):
        fit_surface(no_heights, path_footprint(PATH))


_REGION_MESSAGE = ("expected (x_min, x_max, y_min, y_max), four finite numbers [mm] with x_min < x_max and "
                   "y_min < y_max")


@pytest.mark.parametrize("region", [(150.0, 230.0, -135.0), (150.0, math.nan, -135.0, 8.0),
                                    (230.0, 150.0, -135.0, 8.0), ("a", "b", "c", "d")])
def test_fit_refuses_a_bad_region(region: tuple) -> None:
    message = f"region = {region!r}: " + ("expected an array of real numbers, got text" if region[0] == "a"
                                          else _REGION_MESSAGE)
    with pytest.raises(SurfaceFitError, match=f"^{re.escape(message)}$"):
        fit_surface(np.zeros((50, 3)), region)


def test_fit_refuses_ragged_points_and_a_config_that_is_no_fit_config() -> None:
    with pytest.raises(SurfaceFitError, match=re.escape("points: ragged (rows of different lengths), "
                                                        "expected an array of numbers")):
        fit_surface([[1.0, 2.0, 3.0], [1.0, 2.0]], path_footprint(PATH))
    for config in ({"radius": 3.0}, {}):  # {} is falsy: it must not pass for the default
        with pytest.raises(ConfigError, match=re.escape(f"config = {config!r}: expected a FitConfig")):
            fit_surface(np.zeros((50, 3)), path_footprint(PATH), config)  # type: ignore[arg-type]


@pytest.mark.parametrize(("field", "value", "message"), [
    ("outlier_sigma", -1.0, "fit.outlier_sigma = -1.0: expected a number > 0 [robust standard deviations]"),
    ("outlier_sigma", 0.0, "fit.outlier_sigma = 0.0: expected a number > 0 [robust standard deviations]"),
    ("radius", -2.0, "fit.radius = -2.0: expected a number > 0 [mm]"),
    ("radius", math.inf, "fit.radius = inf: expected a finite number"),  # check_field_types
    ("spacing", (4.0, 0.0), "fit.spacing = (4.0, 0.0): expected two numbers > 0 [mm]"),
    ("margin", -1.0, "fit.margin = -1.0: expected a number >= 0 [mm]"),
])
def test_bad_fit_config(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
        FitConfig(**{field: value})


def _grid(**changes: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of a 3 x 5 fitted-surface file, with ``changes``."""
    grid = {"x": np.arange(0.0, 10.0, 2.0), "y": np.array([0.0, 1.0, 2.0]), "heights": np.zeros((3, 5)),
            "gradients": np.zeros((3, 5, 2)), "points_used": np.full((3, 5), 40)}
    return {**grid, **changes}


@pytest.mark.parametrize(("changes", "problem"), [
    ({"x": np.array([0.0, 5.0, 3.0, 8.0, 10.0])}, "x is not strictly ascending finite numbers [mm]"),
    ({"x": np.zeros((5, 1))}, "x has shape (5, 1), expected (n,) with n >= 2 grid nodes"),
    ({"heights": np.full((3, 5), np.nan)}, "heights has NaN or infinite values"),
    ({"points_used": np.zeros(3, dtype=int)}, "points_used has shape (3,), expected (3, 5) (y has 3 nodes, "
     "x 5)"),
    ({"points_used": np.full((3, 5), -1)}, "points_used is not whole numbers >= 0"),
])
def test_fitted_surface_file_with_a_bad_grid(tmp_path: Path, changes: dict, problem: str) -> None:
    np.savez(tmp_path / "surface.npz", **_grid(**changes))
    message = f"{tmp_path / 'surface.npz'}: not a usable fitted surface: {problem}"
    with pytest.raises(SurfaceFitError, match=f"^{re.escape(message)}$"):
        FittedSurface.load(tmp_path / "surface.npz")
    np.savez(tmp_path / "good.npz", **_grid())
    assert FittedSurface.load(tmp_path / "good.npz").height(3.0, 1.0) == 0.0


@pytest.mark.parametrize("samples", [0, -3, 2.5])
def test_fit_errors_needs_a_positive_number_of_samples(samples: object) -> None:
    surface = FittedSurface(**_grid())
    with pytest.raises(SurfaceFitError, match=f"^samples = {samples}: expected a positive integer$"):
        fit_errors(surface, surface, PATH, samples=samples)  # type: ignore[arg-type]


def test_fitted_surface_save_returns_the_file_it_wrote(tmp_path: Path) -> None:
    surface = FittedSurface(**_grid())
    written = surface.save(tmp_path / "saved_surface")
    assert written == tmp_path / "saved_surface.npz" and written.is_file()
    assert np.array_equal(FittedSurface.load(written).points_used, surface.points_used)
    with pytest.raises(SurfaceFitError, match=re.escape(f"{tmp_path / 'nodir' / 'x.npz'}: cannot write the "
                                                        "fitted surface (No such file or directory)")):
        surface.save(tmp_path / "nodir" / "x.npz")
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(SurfaceFitError, match=re.escape(f"{tmp_path / 'folder.npz'}: cannot write the fitted "
                                                        "surface (Is a directory)")):
        surface.save(tmp_path / "folder.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder.npz", "saved_surface.npz"]  # no temp file


def test_depth_image_must_fit_the_camera() -> None:
    camera = DepthCameraConfig(width=64, height=48)
    for shape in ((10, 7), (70,)):
        with pytest.raises(ConfigError, match=re.escape(f"depth has shape {shape}, expected (camera.height, "
                                                        "camera.width) = (48, 64) pixels")):
            depth_to_points(np.full(shape, 450.0), camera)
    with pytest.raises(ConfigError, match=re.escape("camera = None: expected a DepthCameraConfig")):
        add_depth_noise(np.full((48, 64), 450.0), None, np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=re.escape("rng = 0: expected a numpy Generator")):
        add_depth_noise(np.full((48, 64), 450.0), camera, 0)  # type: ignore[arg-type]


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
    errors = fit_errors(fit_surface(points, path_footprint(PATH)), _truth(shape), PATH)
    assert errors.height_max < 1.0 and errors.normal_max < 2.0


def test_scan_command_with_a_point_cloud_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "cloud.npy", _synthetic_cloud("tilted", noise=0.5))
    assert main(["scan", "--points", str(tmp_path / "cloud.npy"), "--out", str(tmp_path / "out")]) == 0
    fitted = FittedSurface.load(tmp_path / "out" / "surface.npz")
    assert np.degrees(np.arccos(fitted.normal(190.0, -63.4)[2])) == pytest.approx(10.0, abs=0.5)
    assert json.loads((tmp_path / "out" / "fit.json").read_text())["source"].endswith("cloud.npy")
    assert main(["scan", "--points", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "o2")]) == 2
    assert "missing.ply" in capsys.readouterr().err
    # a cloud the fit refuses (none of its points near the wiping path) leaves no output folder behind;
    # before, the folder and its points.npy were written first
    np.save(tmp_path / "far.npy", _synthetic_cloud("tilted", noise=0.5) + [1000.0, 0.0, 0.0])
    assert main(["scan", "--points", str(tmp_path / "far.npy"), "--out", str(tmp_path / "o3")]) == 2
    assert "ttnpb: error:" in capsys.readouterr().err and not (tmp_path / "o3").exists()

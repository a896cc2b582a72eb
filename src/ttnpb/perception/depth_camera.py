"""A simulated depth camera over the surface: MuJoCo offscreen depth, sensor noise, and its point cloud.

The camera stands at a fixed pose given in the robot base frame (:class:`DepthCameraConfig`: where it is
and the point it looks at, in millimetres) and renders the surface alone, as a scan taken before the
wipe with the arm parked out of view. Frames: MuJoCo's camera frame has x to the right of the image, y
up and looks along -z; a pixel (row r, column c) with depth d [mm] along the optical axis is the point
``((c + 0.5 - W/2) d / f, -(r + 0.5 - H/2) d / f, -d)`` in it, with ``f = (H/2) / tan(fovy/2)``
pixels, and :func:`depth_to_points` returns the points in the base frame [mm].

Noise, as a stereo or structured-light camera has it: Gaussian depth noise whose std grows with the
square of the depth (``noise_std`` at ``reference_depth``), and a share ``dropout`` of pixels that
return nothing (NaN).

Rendering needs offscreen OpenGL, chosen by ``MUJOCO_GL`` when mujoco loads: :func:`render_depth_offscreen`
renders in a child process with ``MUJOCO_GL=egl``, then ``osmesa``, as the report's picture does, and
raises :class:`RenderError` with each backend's reason where neither works.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import ConfigError, check_field_types, from_dict, load_yaml
from ttnpb.errors import TTNPBError
from ttnpb.perception.point_cloud import real_array

GL_BACKENDS = ("egl", "osmesa")
CAMERA_NAME = "depth_camera"


class RenderError(TTNPBError, RuntimeError):
    """No offscreen OpenGL backend could render the depth image; the message gives each one's reason."""


@dataclass(frozen=True)
class DepthCameraConfig:
    """Pose, optics and noise of the simulated depth camera (base frame, millimetres)."""

    position: tuple[float, float, float] = (190.0, -63.4, 450.0)  # [mm] optical centre
    target: tuple[float, float, float] = (190.0, -63.4, 0.0)  # [mm] the point on the optical axis
    fovy: float = 45.0  # [deg] vertical field of view
    width: int = 640  # [pixel]
    height: int = 480  # [pixel]
    noise_std: float = 1.0  # [mm] depth noise std at reference_depth
    reference_depth: float = 450.0  # [mm]
    dropout: float = 0.01  # [-] share of pixels without a return
    max_depth: float = 2000.0  # [mm] farther returns are dropped (the background)

    def __post_init__(self) -> None:
        check_field_types(self, "camera")
        if len(self.position) != 3 or len(self.target) != 3:
            raise ConfigError("camera.position and camera.target: expected three numbers [mm] each")
        if np.allclose(self.position, self.target):
            raise ConfigError(f"camera.target = {self.target!r}: must differ from camera.position")
        if not 1.0 <= self.fovy <= 170.0:
            raise ConfigError(f"camera.fovy = {self.fovy!r}: expected degrees in [1, 170]")
        for name in ("width", "height"):
            if not 8 <= getattr(self, name) <= 4096:
                raise ConfigError(f"camera.{name} = {getattr(self, name)!r}: expected pixels in [8, 4096]")
        # the ranges are written "not value >= 0" so that a NaN fails them too
        for name in ("noise_std",):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"camera.{name} = {getattr(self, name)!r}: expected a number >= 0")
        for name in ("reference_depth", "max_depth"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"camera.{name} = {getattr(self, name)!r}: expected a number > 0")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"camera.dropout = {self.dropout!r}: expected a share in [0, 1)")

    @classmethod
    def from_yaml(cls, path: str | Path) -> DepthCameraConfig:
        return from_dict(cls, load_yaml(path), where=str(path))

    def rotation(self) -> np.ndarray:
        """(3, 3) camera frame -> base frame: columns are the camera's x (image right), y (image up)
        and z (backwards, away from the target)."""
        z = np.asarray(self.position, dtype=np.float64) - np.asarray(self.target, dtype=np.float64)
        z /= np.linalg.norm(z)
        hint = np.array([-1.0, 0.0, 0.0]) if abs(z[2]) > 0.99 else np.array([0.0, 0.0, 1.0])
        x = np.cross(hint, z)  # image right; looking down, the image's up is towards the robot (-x)
        x /= np.linalg.norm(x)
        return np.column_stack([x, np.cross(z, x), z])

    @property
    def focal_pixels(self) -> float:
        return (self.height / 2.0) / math.tan(math.radians(self.fovy) / 2.0)


def camera_xml(camera: DepthCameraConfig) -> str:
    """The MJCF ``camera`` element (metres)."""
    rotation = camera.rotation()
    position = " ".join(repr(v / 1000.0) for v in camera.position)
    axes = " ".join(repr(float(v)) for v in np.concatenate([rotation[:, 0], rotation[:, 1]]))
    return f'<camera name="{CAMERA_NAME}" pos="{position}" xyaxes="{axes}" fovy="{camera.fovy!r}"/>'


def scene_xml(sim_config: Any, surface: Any, shape: Any, camera: DepthCameraConfig) -> str:
    """MJCF of the surface alone (``surface``/``shape`` as :class:`ttnpb.robot.sim.SimRobot` takes them)
    with the camera, large enough an offscreen buffer for its image."""
    from ttnpb.sim.config import SimConfig
    from ttnpb.sim.materials import get_surface
    from ttnpb.sim.model_builder import surface_parts
    from ttnpb.sim.shapes import get_shape

    config = sim_config or SimConfig()
    asset, body, _ = surface_parts(config, get_surface(surface), get_shape(shape))
    return (f'<mujoco model="depth_scan"><visual><global offwidth="{camera.width}" '
            f'offheight="{camera.height}"/><map znear="0.001" zfar="20"/></visual>{asset}'
            f'<worldbody><light pos="0.2 0 1" dir="0 0 -1"/>{body}{camera_xml(camera)}</worldbody></mujoco>')


def render_depth(xml: str, camera: DepthCameraConfig) -> np.ndarray:
    """(H, W) depth [mm] along the optical axis, noise-free, rendered in this process (needs
    ``MUJOCO_GL`` set to an offscreen backend before mujoco loaded)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, camera.height, camera.width)
    try:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=CAMERA_NAME)
        depth = renderer.render().astype(np.float64) * 1000.0  # (H, W) [mm]
    finally:
        renderer.close()
    return depth


_CHILD = """
import json, sys
import numpy as np
from ttnpb.perception.depth_camera import DepthCameraConfig, render_depth
xml, camera, out = open(sys.argv[1]).read(), DepthCameraConfig(**json.loads(sys.argv[2])), sys.argv[3]
np.save(out, render_depth(xml, camera))
"""


def render_depth_offscreen(xml: str, camera: DepthCameraConfig, timeout_s: float = 300.0) -> np.ndarray:
    """:func:`render_depth` in a child process, with ``MUJOCO_GL=egl``, then ``osmesa``."""
    reasons = []
    with tempfile.TemporaryDirectory(prefix="ttnpb-scan-") as folder:
        scene = Path(folder) / "scene.xml"
        scene.write_text(xml)
        out = Path(folder) / "depth.npy"
        settings = json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(camera).items()})
        for backend in GL_BACKENDS:
            env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
            try:
                done = subprocess.run([sys.executable, "-c", _CHILD, str(scene), settings, str(out)], env=env,
                                      capture_output=True, text=True, timeout=timeout_s)
            except subprocess.TimeoutExpired:
                reasons.append(f"{backend}: timed out")
                continue
            if done.returncode == 0 and out.is_file():
                return np.load(out)
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            reasons.append(f"{backend}: {last[:200]}")
    raise RenderError("no offscreen OpenGL for MuJoCo (" + "; ".join(reasons) + "); install Mesa's EGL "
                      "(libegl-mesa0) or libosmesa6")


def _check_depth(depth: Any, camera: Any) -> np.ndarray:
    """``depth`` as a float64 array [mm], or :class:`ConfigError` naming the argument where ``camera`` is
    no :class:`DepthCameraConfig` or ``depth`` no array of numbers."""
    if not isinstance(camera, DepthCameraConfig):
        raise ConfigError(f"camera = {camera!r}: expected a DepthCameraConfig")
    return real_array(depth, "depth", ConfigError)


def add_depth_noise(depth: np.ndarray, camera: DepthCameraConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W) depth [mm] with the camera's noise; pixels without a return are NaN. The noise is per
    pixel, so any image size is taken."""
    depth = _check_depth(depth, camera)
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng = {rng!r}: expected a numpy Generator (numpy.random.default_rng(seed))")
    std = camera.noise_std * (depth / camera.reference_depth) ** 2  # (H, W) [mm]
    noisy = depth + rng.normal(0.0, 1.0, depth.shape) * std
    noisy[rng.random(depth.shape) < camera.dropout] = np.nan
    noisy[~(depth < camera.max_depth)] = np.nan
    return noisy


def depth_to_points(depth: np.ndarray, camera: DepthCameraConfig) -> np.ndarray:
    """(N, 3) points [mm] in the base frame from a (H, W) depth image [mm] (NaN pixels skipped); the image
    must be the camera's size: the pixel geometry (image centre, focal length) comes from the config, so
    an image of another size would give points in the wrong places rather than an error."""
    depth = _check_depth(depth, camera)
    if depth.shape != (camera.height, camera.width):
        raise ConfigError(f"depth has shape {depth.shape}, expected (camera.height, camera.width) = "
                          f"({camera.height}, {camera.width}) pixels")
    rows, cols = np.indices(depth.shape)
    f = camera.focal_pixels
    valid = np.isfinite(depth) & (depth > 0)
    d = depth[valid]
    local = np.column_stack([(cols[valid] + 0.5 - camera.width / 2.0) * d / f,
                             -(rows[valid] + 0.5 - camera.height / 2.0) * d / f, -d])  # (N, 3) camera frame
    return local @ camera.rotation().T + np.asarray(camera.position, dtype=np.float64)


def scan_surface(surface: Any = "foam", shape: Any = None, *, sim_config: Any = None,
                 camera: DepthCameraConfig | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Render the simulated surface with the depth camera and add its noise: (depth (H, W) [mm],
    points (N, 3) [mm], base frame)."""
    camera = camera or DepthCameraConfig()
    clean = render_depth_offscreen(scene_xml(sim_config, surface, shape, camera), camera)
    depth = add_depth_noise(clean, camera, np.random.default_rng(seed))
    return depth, depth_to_points(depth, camera)

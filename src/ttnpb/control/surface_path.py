"""A wiping path along a fitted surface: the path, the pad's tilt, the press direction and the depth limit.

The flat-plane path of :class:`ttnpb.control.proportional.ProportionalController` keeps the pad level
(up to the tilt loop's ±θ_max) and presses along world z. On a curved surface that tilts the pad
against the sheet and turns part of the press into a sideways push. :class:`SurfacePath` takes a
:class:`ttnpb.perception.FittedSurface` and, in the same closed loop (:func:`ttnpb.control.loop.run_wipe`
with ``surface_path=``):

* the target follows the surface: at the path point (x, y) the fitted point ``q = (x, y, h(x, y))``
  and normal ``n``, the pad centre goes to ``q + s n`` where ``s`` [mm] is the controller's offset
  along the normal (negative: pressed into the sheet);
* the pad's roll and pitch targets are the tilt that puts the pad's z axis along ``-n``
  (:func:`normal_tilt`) plus the tilt loop's own θ_ref_roll, θ_ref_pitch (still clipped at ±θ_max, now
  relative to the surface);
* the P-controller's step Δx_z acts along the local normal: ``s`` moves by ``-Δx_z``;
* the depth limit is along the normal too (:class:`SurfaceSafetyMonitor`): ``max_depth_below_contact``
  below the offset of first contact, and never that far below the fitted surface itself.

A trial starts ``clearance`` [mm] above the fitted surface along its normal, the pad already tilted to it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ttnpb.arm.pose import PoseTarget
from ttnpb.config import ConfigError, ControllerConfig, SafetyConfig, WipeConfig
from ttnpb.control.proportional import PRESS_DIRECTION, ProportionalController
from ttnpb.perception.surface_fit import FittedSurface
from ttnpb.robot.base import Observation
from ttnpb.robot.safety import SafetyMonitor, SafetyViolation

NOMINAL_PAD = np.diag([1.0, -1.0, -1.0])  # pad frame -> world with roll = pitch = 0 (pad facing down)


def normal_tilt(normal: np.ndarray) -> tuple[float, float]:
    """(roll, pitch) [deg] that turn the pad's z axis (out of the skin) to ``-normal`` (3,), in the
    convention of :func:`ttnpb.robot.base.pad_rotation`: R_nominal Rx(roll) Ry(pitch) e_z = -n."""
    v = NOMINAL_PAD.T @ (-np.asarray(normal, dtype=np.float64))  # Rx(r) Ry(p) e_z
    v = v / np.linalg.norm(v)
    pitch = np.arcsin(np.clip(v[0], -1.0, 1.0))  # v = (sin p, -sin r cos p, cos r cos p)
    roll = np.arctan2(-v[1], v[2])
    return float(np.degrees(roll)), float(np.degrees(pitch))


def normal_offset(surface: FittedSurface, pose: PoseTarget) -> float:
    """[mm] signed distance of the pose's pad centre from the fitted surface, along the normal at its x, y
    (positive above)."""
    point = np.array([pose.x, pose.y, float(surface.height(pose.x, pose.y))])
    return float(np.dot(np.array([pose.x, pose.y, pose.z]) - point, surface.normal(pose.x, pose.y)))


class SurfaceFollowingController(ProportionalController):
    """The paper's clipped P-controller with the path, tilt and press direction on a fitted surface.

    ``roll`` and ``pitch`` hold the tilt loop's θ_ref relative to the surface normal; ``offset`` [mm] is
    the pad centre's distance above the surface along the normal; ``z`` the world z of the last target.
    """

    def __init__(self, config: ControllerConfig | None, surface: FittedSurface) -> None:
        super().__init__(config)
        self.surface = surface
        self.offset = 0.0  # [mm]

    def reset(self, start: PoseTarget) -> None:
        roll_n, pitch_n = normal_tilt(self.surface.normal(start.x, start.y))
        self.roll, self.pitch = start.roll - roll_n, start.pitch - pitch_n
        self.offset = normal_offset(self.surface, start)
        self.z = start.z

    def target(self, xy: tuple[float, float]) -> PoseTarget:
        """The pose target at path point ``xy`` [mm] for the current offset and tilt."""
        x, y = float(xy[0]), float(xy[1])
        normal = self.surface.normal(x, y)  # (3,)
        position = np.array([x, y, float(self.surface.height(x, y))]) + self.offset * normal
        roll_n, pitch_n = normal_tilt(normal)
        self.z = float(position[2])
        return PoseTarget(float(position[0]), float(position[1]), self.z, roll_n + self.roll,
                          pitch_n + self.pitch)

    def step(self, forces: np.ndarray, u: np.ndarray, xy: tuple[float, float]) -> PoseTarget:
        c = self.config
        d_roll, d_pitch, d_z = self.increments(forces, u)
        self.roll = float(np.clip(self.roll + d_roll, -c.theta_max, c.theta_max))
        self.pitch = float(np.clip(self.pitch + d_pitch, -c.theta_max, c.theta_max))
        self.offset = self.offset + PRESS_DIRECTION * d_z
        return self.target(xy)


class SurfaceSafetyMonitor(SafetyMonitor):
    """:class:`SafetyMonitor` with the depth limit measured along the fitted surface's normal, and the
    same limit below the fitted surface itself (before and after first contact)."""

    def __init__(self, config: SafetyConfig | None, surface: FittedSurface) -> None:
        super().__init__(config)
        self.surface = surface

    def depth_coordinate(self, pose: PoseTarget) -> float:
        return normal_offset(self.surface, pose)

    def check(self, obs: Observation, target: PoseTarget | None = None) -> SafetyViolation | None:
        violation = super().check(obs, target)
        if violation is None and target is not None:
            below = -normal_offset(self.surface, target)  # [mm] under the fitted surface
            if below > self.config.max_depth_below_contact:
                return SafetyViolation("max_depth_below_surface", below, self.config.max_depth_below_contact,
                                       obs.time, "pose target below the fitted surface [mm]")
        return violation


class SurfacePath:
    """What :class:`ttnpb.control.loop.WipeSession` needs to wipe along a fitted surface."""

    def __init__(self, surface: FittedSurface, clearance: float = 18.0) -> None:
        if not clearance > 0:
            raise ConfigError(f"clearance = {clearance!r}: expected millimetres > 0")
        self.surface = surface
        self.clearance = float(clearance)  # [mm] start height above the surface, along its normal

    @classmethod
    def from_file(cls, path: str | Path, clearance: float = 18.0) -> SurfacePath:
        return cls(FittedSurface.load(path), clearance)

    def controller(self, config: ControllerConfig) -> SurfaceFollowingController:
        return SurfaceFollowingController(config, self.surface)

    def safety(self, config: SafetyConfig) -> SurfaceSafetyMonitor:
        return SurfaceSafetyMonitor(config, self.surface)

    def start_pose(self, config: WipeConfig) -> PoseTarget:
        """The path's first point, ``clearance`` above the surface along its normal, tilted to it."""
        controller = self.controller(config.controller)
        controller.offset = self.clearance
        return controller.target(config.path.xy(0.0))

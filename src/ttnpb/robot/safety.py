"""The safety layer shared by every backend: force, depth, joint and workspace limits, and NaN or infinite
readings, inputs and pose targets.

:meth:`SafetyMonitor.check` looks at one observation (and the pose target about to be sent) and returns
a :class:`SafetyViolation` naming the limit and the value, or ``None``. The wiping loop lifts the pad off
along its normal and stops on the first violation. Hardware adds a watchdog (stale sensor frames, failed
reads, missed control steps) on top of the same record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ttnpb.arm.kinematics import JOINT_LIMITS_DEG
from ttnpb.arm.pose import PoseTarget
from ttnpb.config import SafetyConfig
from ttnpb.robot.base import Observation, RobotError


@dataclass(frozen=True)
class SafetyViolation:
    limit: str  # which limit, e.g. "max_taxel_force"
    value: float  # the measured or commanded value that broke it
    bound: float  # the limit it broke
    time: float  # [s] observation time
    detail: str = ""

    def __str__(self) -> str:
        extra = f" ({self.detail})" if self.detail else ""
        if self.limit in NOT_FINITE_LIMITS:  # no bound: the value is NaN or infinite
            return f"safety limit {self.limit}: value {self.value:.4g} at t={self.time:.2f} s{extra}"
        return (f"safety limit {self.limit}: value {self.value:.4g} beyond {self.bound:.4g} "
                f"at t={self.time:.2f} s{extra}")


# the limits a NaN or an infinity breaks: a NaN fails no comparison with a bound, so it is caught here before
# it could pass the force limits unseen or reach the arm as a set point
SENSOR_NOT_FINITE = "sensor_not_finite"  # a skin frame or joint reading
INPUT_NOT_FINITE = "input_not_finite"  # the policy's u
TARGET_NOT_FINITE = "target_not_finite"  # the pose target about to be sent
NOT_FINITE_LIMITS = (SENSOR_NOT_FINITE, INPUT_NOT_FINITE, TARGET_NOT_FINITE)


def first_not_finite(values: np.ndarray) -> tuple[int, float] | None:
    """(index, value) of the first NaN or infinite entry of ``values`` (flattened), or None."""
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = np.isfinite(flat)
    if finite.all():  # every control step: one pass, no search
        return None
    index = int(np.argmin(finite))  # the first False
    return index, float(flat[index])


class SafetyStop(RobotError):
    """Raised by a backend whose own watchdog stopped the arm (stale sensor frames, a failed robot read,
    a missed control step, a force limit between steps). The wiping loop records ``violation``, lifts
    off and ends the trial, as for a violation it found itself."""

    def __init__(self, violation: SafetyViolation) -> None:
        super().__init__(str(violation))
        self.violation = violation


class SafetyMonitor:
    """Checks each step against :class:`SafetyConfig`; remembers the height of the first contact."""

    def __init__(self, config: SafetyConfig | None = None,
                 joint_limits_deg: np.ndarray = JOINT_LIMITS_DEG) -> None:
        self.config = config or SafetyConfig()
        self.joint_limits_deg = np.asarray(joint_limits_deg, dtype=np.float64)
        self.contact_z: float | None = None  # [mm] x_ref_z when contact was first made

    def reset(self) -> None:
        self.contact_z = None

    def depth_coordinate(self, pose: PoseTarget) -> float:
        """[mm] the height that ``max_depth_below_contact`` is measured in: world z of the pose target
        here; a curved surface's monitor measures along the surface normal instead."""
        return pose.z

    def check(self, obs: Observation, target: PoseTarget | None = None) -> SafetyViolation | None:
        c = self.config
        for name, values in (("skin frame", obs.forces), ("joint angles", obs.joint_angles)):
            bad = first_not_finite(values)
            if bad is not None:
                return SafetyViolation(SENSOR_NOT_FINITE, bad[1], float("nan"), obs.time,
                                       f"{name}, entry {bad[0]}")
        if target is not None and (bad := first_not_finite(target.as_array())) is not None:
            axis = ("x", "y", "z", "roll", "pitch")[bad[0]]
            return SafetyViolation(TARGET_NOT_FINITE, bad[1], float("nan"), obs.time, f"pose target {axis}")
        fz = obs.forces[:, 2]
        worst = int(np.argmax(np.abs(fz)))
        if abs(fz[worst]) > c.max_taxel_force:
            return SafetyViolation("max_taxel_force", float(fz[worst]), c.max_taxel_force, obs.time,
                                   f"taxel {worst}")
        total = float(fz.sum())
        if total > c.max_total_force:
            return SafetyViolation("max_total_force", total, c.max_total_force, obs.time)
        over = np.abs(obs.joint_angles) - self.joint_limits_deg
        if np.any(over > 0):
            j = int(np.argmax(over))
            return SafetyViolation("joint_limit", float(obs.joint_angles[j]), float(self.joint_limits_deg[j]),
                                   obs.time, f"joint {j + 1}")
        if self.contact_z is None and float(fz.mean()) > c.contact_threshold:
            self.contact_z = self.depth_coordinate(obs.pose_target)
        if target is not None:
            position = (target.x, target.y, target.z)
            for axis, name in enumerate("xyz"):
                if not c.workspace_min[axis] <= position[axis] <= c.workspace_max[axis]:
                    below = position[axis] < c.workspace_min[axis]
                    bound = c.workspace_min[axis] if below else c.workspace_max[axis]
                    return SafetyViolation("workspace", float(position[axis]), float(bound), obs.time,
                                           f"pose target {name}")
            if self.contact_z is not None:
                depth = self.contact_z - self.depth_coordinate(target)
                if depth > c.max_depth_below_contact:
                    return SafetyViolation("max_depth_below_contact", depth, c.max_depth_below_contact,
                                           obs.time, "pose target z below first contact [mm]")
        return None

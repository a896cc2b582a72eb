"""Poses of the pad: the pose target every backend takes, the pad frame's rotation, and where a trial starts.

The pad frame sits at the outer surface of the skin: x forward (along the 6 taxels of a line), y left,
z out of the skin. A pose target fixes the pad centre in the robot base frame and tilts the pad by roll
and pitch about its own axes; yaw stays 0.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ttnpb.config import WipeConfig


@dataclass(frozen=True)
class PoseTarget:
    """A pad pose target in the robot base frame; yaw is fixed at 0, as in the paper.

    roll and pitch rotate the pad about its own x and y axes, away from the nominal pressing pose (pad
    facing straight down, pad x along world x).
    """

    x: float  # [mm]
    y: float  # [mm]
    z: float  # [mm]
    roll: float = 0.0  # [deg]
    pitch: float = 0.0  # [deg]

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z, self.roll, self.pitch], dtype=np.float64)  # (5,)

    @classmethod
    def from_array(cls, values: np.ndarray) -> PoseTarget:
        x, y, z, roll, pitch = (float(v) for v in np.asarray(values).reshape(5))
        return cls(x, y, z, roll, pitch)

    def replace(self, **changes: float) -> PoseTarget:
        return dataclasses.replace(self, **changes)


def pad_rotation(roll_deg: float, pitch_deg: float) -> np.ndarray:
    """Rotation (3, 3) from the pad frame to the world frame for a pose target's roll and pitch.

    Nominal pose: pad x = world x, pad z (out of the skin) = world −z, so pad y = world −y; roll and
    pitch then rotate about the pad's own x and y axes: R = R_nominal · Rx(roll) · Ry(pitch).
    """
    r, p = np.deg2rad(roll_deg), np.deg2rad(pitch_deg)
    nominal = np.diag([1.0, -1.0, -1.0])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    return nominal @ rx @ ry


def pad_normal(target: PoseTarget) -> np.ndarray:
    """(3,) unit vector out of the skin (towards the surface) in the world frame."""
    return pad_rotation(target.roll, target.pitch)[:, 2]


def start_pose(config: WipeConfig) -> PoseTarget:
    """Where every trial starts: the path's first point, ``start_z`` high, pad level."""
    x, y = config.path.xy(0.0)
    return PoseTarget(x, y, config.path.start_z, 0.0, 0.0)

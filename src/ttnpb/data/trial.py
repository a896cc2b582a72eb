"""One recorded trial in memory: what the dataset store reads and writes and what training consumes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class Trial:
    """The arrays of one trial (T steps) and its attributes.

    Consecutive rows are consecutive control steps: F_{t+1} = h(F_t, x_t, u_t) between row t and t+1.
    """

    name: str  # e.g. "trial_003"
    surface: str  # material name, e.g. "foam"
    sigma: tuple[float, float]  # (σ_θ, σ_z) of the random walk
    forces: np.ndarray  # (T, 24, 3) [sensor unit], offset removed, pad frame
    position: np.ndarray  # (T, 3) x_t [mm], FK of the measured joint angles
    inputs: np.ndarray  # (T, 3) u_t = (τ_ref_roll, τ_ref_pitch, f_ref_z)
    joint_angles: np.ndarray | None = None  # (T, 6) [deg]
    joint_targets: np.ndarray | None = None  # (T, 6) [deg]
    pose_targets: np.ndarray | None = None  # (T, 5) [mm, deg]
    time: np.ndarray | None = None  # (T,) [s]
    true_pad_pose: np.ndarray | None = None  # (T, 6) [mm, deg]; NaN on hardware
    attrs: dict[str, Any] = field(default_factory=dict)  # seed, backend, config, offsets, ...

    def __post_init__(self) -> None:
        n = len(self.forces)
        if self.forces.shape != (n, 24, 3):
            raise ValueError(f"trial {self.name}: forces has shape {self.forces.shape}, expected (T, 24, 3)")
        for name, width in (("position", 3), ("inputs", 3)):
            arr = getattr(self, name)
            if arr.shape != (n, width):
                raise ValueError(f"trial {self.name}: {name} has shape {arr.shape}, expected ({n}, {width})")

    def __len__(self) -> int:
        return len(self.forces)

    @property
    def flat_forces(self) -> np.ndarray:
        """(T, 72) F flattened taxel-major: [Fx0, Fy0, Fz0, Fx1, ...]."""
        return self.forces.reshape(len(self), 72)

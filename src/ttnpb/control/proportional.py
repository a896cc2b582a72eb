"""The paper's clipped proportional controller: u -> pad pose targets, every control step.

All sign conventions live here:
- a positive roll step raises τ_roll and a positive pitch step raises τ_pitch (see
  :func:`ttnpb.sensor.layout.moments` and :func:`ttnpb.arm.pose.pad_rotation`), so the tilt steps are
  ``+k_θ (τ_ref − τ)``;
- pressing harder means moving the pad down in world z, so ``x_ref_z`` moves by ``PRESS_DIRECTION · Δx_z``
  with ``Δx_z = clip(k_z (f_ref_z − F^ave_z))``, positive when the force is too low.
"""

from __future__ import annotations

import numpy as np

from ttnpb.arm.pose import PoseTarget
from ttnpb.config import ControllerConfig
from ttnpb.sensor.layout import moments

PRESS_DIRECTION = -1.0  # world z moves this way [per mm of Δx_z] to press harder


class ProportionalController:
    """Holds θ_ref_roll, θ_ref_pitch and x_ref_z; the xy of the target comes from the wiping path."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()
        self.roll = 0.0  # [deg] θ_ref_roll
        self.pitch = 0.0  # [deg] θ_ref_pitch
        self.z = 0.0  # [mm] x_ref_z

    def reset(self, start: PoseTarget) -> None:
        self.roll, self.pitch, self.z = start.roll, start.pitch, start.z

    def increments(self, forces: np.ndarray, u: np.ndarray) -> tuple[float, float, float]:
        """The clipped steps (Δθ_roll [deg], Δθ_pitch [deg], Δx_z [mm]) for forces (24, 3) [sensor unit]
        and u (3,); Δx_z > 0 means press harder."""
        c = self.config
        tau_roll, tau_pitch = moments(forces[:, 2])
        mean_fz = float(np.mean(forces[:, 2]))
        d_roll = float(np.clip(c.k_theta * (u[0] - tau_roll), -c.dtheta_max, c.dtheta_max))
        d_pitch = float(np.clip(c.k_theta * (u[1] - tau_pitch), -c.dtheta_max, c.dtheta_max))
        d_z = float(np.clip(c.k_z * (u[2] - mean_fz), -c.dz_max, c.dz_max))
        return d_roll, d_pitch, d_z

    def step(self, forces: np.ndarray, u: np.ndarray, xy: tuple[float, float]) -> PoseTarget:
        """One update. forces: (24, 3) [sensor unit]; u: (3,) (τ_ref_roll, τ_ref_pitch, f_ref_z);
        xy: the path point [mm]. Returns the new pose target."""
        c = self.config
        d_roll, d_pitch, d_z = self.increments(forces, u)
        self.roll = float(np.clip(self.roll + d_roll, -c.theta_max, c.theta_max))
        self.pitch = float(np.clip(self.pitch + d_pitch, -c.theta_max, c.theta_max))
        self.z = self.z + PRESS_DIRECTION * d_z
        return PoseTarget(float(xy[0]), float(xy[1]), self.z, self.roll, self.pitch)

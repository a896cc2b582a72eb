"""The MuJoCo backend: the low-rigidity myCobot 280 with the uSkin pad on one surface.

One control step (:meth:`SimRobot.wait_next_step`) integrates ``control_period / physics_timestep``
physics steps (100 of 2 ms), sampling the skin at its own rate on the way; the observation carries the
newest sample. Joint targets come from the nominal rigid kinematics (:class:`ArmKinematics`, mink), as on
the real arm; the simulated arm then misses them through its compliance (see
:mod:`ttnpb.sim.model_builder`). Measured joint angles are the actuated hinges only. Within a step the
servo set points ramp linearly from the previous joint targets to the new ones (the firmware's
speed-limited move), so the pad slides steadily instead of jumping and resting, and kinetic friction
acts all through the step. The servos also hold the arm's own weight (a gravity feed-forward on the
actuated joints, ``SimConfig.arm.servo_gravity_hold``).

``start_trial`` resets the physics with the arm at rest at the start pose (the IK solution, servos
holding), lets it settle for ``SimConfig.settle_time`` while the skin samples, then averages
``SimConfig.sensor.baseline_samples`` no-contact readings as the offset, as the real driver does. The
seed drives the sensor's offsets, drift and noise; the physics is deterministic, so the same seed gives
bit-identical observations.

Forces (:class:`Observation.forces`): per taxel, the load the taxel applies to the surface, in the pad
frame, in sensor units, offset removed. So Fz > 0 when pressing; Fx, Fy point the way the pad drags the
surface, i.e. the way the pad slides over it (sliding along +y of the pad gives Fy > 0; in the nominal
pose pad y is world -y, so sliding along world +y gives Fy < 0).

Changing the surface during a run (:meth:`SimRobot.set_surface`): the model is rebuilt with the new
surface and the whole dynamic state (qpos, qvel, actuator activations and controls, the constraint solver's
warm start, time) is copied over. The arm's degrees of freedom do not depend on the surface, so the arm
carries on where it was; the sensor keeps its offsets and drift. A thicker surface raises the top under
the pad at once, as if the pad slid onto a thicker sheet.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from ttnpb.arm.kinematics import READY_POSTURE_DEG, ArmKinematics, rotation_to_rpy
from ttnpb.arm.pose import PoseTarget, start_pose
from ttnpb.config import PathConfig, WipeConfig, config_or_default
from ttnpb.robot.base import Observation, Robot
from ttnpb.robot.safety import SafetyStop, SafetyViolation
from ttnpb.robot.surface import SurfaceLike, simulated_spec
from ttnpb.sensor.layout import N_TAXELS
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import SurfaceSpec
from ttnpb.sim.model_builder import (
    build_model,
    contact_off_patch,
    place_shape,
    surface_top,
    tangent_plane_name,
)
from ttnpb.sim.shapes import PlacedShape, SurfaceShape, get_shape
from ttnpb.sim.skin import BaselineRemoval, SimulatedSkin

# a pose target that IK meets within these is returned as it is; otherwise the reachable pose is returned
_REACH_TOLERANCE_MM = 0.5
_REACH_TOLERANCE_DEG = 0.2


OFF_PATCH = "off_patch"  # the safety limit of a taxel touching the surface beyond the surface patch [mm]


class SimRobot(Robot):
    """The simulated arm and skin. ``surface``: a preset name, a YAML path, a :class:`SurfaceSpec` or a
    :class:`~ttnpb.robot.surface.SurfaceRef` (:attr:`surface` holds its spec); ``shape``: None (the flat
    sheet), a shape preset name, a shape YAML path or a :class:`ttnpb.sim.shapes.SurfaceShape` that the
    sheet takes (see :mod:`ttnpb.sim.shapes`)."""

    backend = "sim"

    def __init__(self, surface: SurfaceLike = "desk", config: SimConfig | None = None,
                 wipe: WipeConfig | None = None, shape: str | Path | SurfaceShape | None = None) -> None:
        super().__init__()
        self.config = config_or_default("SimRobot config", config, SimConfig)
        self.wipe = config_or_default("SimRobot wipe", wipe, WipeConfig)
        self.surface = simulated_spec(surface)
        self.shape = get_shape(shape)
        self.placed_shape: PlacedShape | None = None
        if self.shape is not None:
            self.placed_shape = place_shape(self.config, self.surface, self.shape)  # checks the patch
        self.kinematics = ArmKinematics(self.config.arm.tool_offset_mm)
        self.skin = SimulatedSkin.from_config(self.config.sensor)
        self.offset_removal = BaselineRemoval()
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self._rng = np.random.default_rng()
        self._joint_targets = READY_POSTURE_DEG.copy()  # (6,) [deg]
        self._pose_target = start_pose(self.wipe)
        self._clock_offset = 0.0  # [s] time before the current model's data.time started
        self._lifting_off = False  # in lift_off: the pad leaves the surface, wherever it touched it
        # physics steps per sensor sample (5 at 100 Hz and 2 ms)
        self._sample_steps = max(1, round(1.0 / (self.config.sensor.sample_rate
                                                 * self.config.physics_timestep)))

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def control_period(self) -> float:
        return self.config.control_period

    def connect(self) -> None:
        if self._connected:
            return
        self._load(self.surface)
        self._connected = True
        self._place_arm(self._pose_target)

    def disconnect(self) -> None:
        self.model = None
        self.data = None
        self._connected = False

    def _load(self, surface: SurfaceSpec) -> None:
        self.model = build_model(self.config, surface, self.shape)
        if self.shape is not None:
            self.placed_shape = place_shape(self.config, surface, self.shape)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._joint_qpos = np.array([m.jnt_qposadr[m.joint(f"joint{i}").id] for i in range(1, 7)])  # (6,)
        self._pad_site = m.site("pad").id
        self._taxel_sensor_adr = np.array([m.sensor_adr[m.sensor(f"taxel{k}").id] for k in range(N_TAXELS)])
        self._joint_dof = np.array([m.jnt_dofadr[m.joint(f"joint{i}").id] for i in range(1, 7)])  # (6,)
        # (24, 3) indices of each taxel's world-frame force in sensordata
        self._force_index = self._taxel_sensor_adr[:, None] + np.arange(3)[None, :]
        self._taxel_geoms = np.array([m.geom(f"taxel{k}").id for k in range(N_TAXELS)])  # (24,)
        self._contact_xy: np.ndarray | None = None  # (24, 2) [mm] the tangent points of the last sample
        self._tangent_mocap = (np.array([m.body_mocapid[m.body(tangent_plane_name(k)).id]
                                         for k in range(N_TAXELS)]) if self.shape is not None else None)

    def _step_physics(self, nstep: int) -> None:
        """``nstep`` physics steps, the skin's contact sensors computed in the last one only (the one
        whose reading is taken); on a curved surface each taxel's tangent plane is first moved to the
        point of the surface nearest to the taxel (see :mod:`ttnpb.sim.shapes`).

        The sensors feed nothing back into the physics, so the trajectory is bit for bit the one with
        sensors in every step; ``mj_step`` computes them from the state at the start of a step, so the
        reading is that of the same instant either way. Skipping them saves the 24 sensors' scan of
        the contacts in 4 of every 5 steps."""
        assert self.model is not None and self.data is not None
        if self.placed_shape is not None:
            self._place_tangent_planes()
        if nstep > 1:
            flags = self.model.opt.disableflags
            self.model.opt.disableflags = flags | mujoco.mjtDisableBit.mjDSBL_SENSOR
            try:
                mujoco.mj_step(self.model, self.data, nstep=nstep - 1)
            finally:
                self.model.opt.disableflags = flags
        mujoco.mj_step(self.model, self.data)

    def _forward_after_jump(self) -> None:
        """mj_forward after the arm's state was set directly; on a curved surface the tangent points
        start afresh from there (the arm jumped) and the forward pass is repeated with them in place."""
        mujoco.mj_forward(self.model, self.data)
        if self.placed_shape is not None:
            self._contact_xy = None
            self._place_tangent_planes()
            mujoco.mj_forward(self.model, self.data)

    def _place_tangent_planes(self) -> None:
        assert self.data is not None and self.placed_shape is not None
        centres = self.data.geom_xpos[self._taxel_geoms] * 1000.0  # (24, 3) [mm]
        # warm start from the last contact points: a taxel moves well under a millimetre per sample
        iterations = 4 if self._contact_xy is None else 2
        points, normals = self.placed_shape.nearest_points(centres, iterations, start_xy=self._contact_xy)
        self._contact_xy = points[:, :2]
        self.data.mocap_pos[self._tangent_mocap] = points / 1000.0
        # the plane's z axis along the normal: the shortest rotation from world z
        axis = np.cross([0.0, 0.0, 1.0], normals)  # (24, 3), |axis| = sin(angle)
        half = 0.5 * np.arctan2(np.linalg.norm(axis, axis=1), normals[:, 2])  # (24,)
        unit = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
        quat = np.column_stack([np.cos(half), unit * np.sin(half)[:, None]])  # (24, 4) w, x, y, z
        self.data.mocap_quat[self._tangent_mocap] = quat

    # -- surface -----------------------------------------------------------------------------------
    def set_surface(self, surface: SurfaceLike) -> None:
        """Swap the surface under the pad, keeping the arm's state (see the module docstring)."""
        spec = simulated_spec(surface)
        self.surface = spec
        if not self._connected:
            return
        old = self.data
        self._load(spec)
        new = self.data
        new.time = old.time
        new.qpos[:] = old.qpos
        new.qvel[:] = old.qvel
        new.act[:] = old.act
        new.ctrl[:] = old.ctrl
        new.qacc_warmstart[:] = old.qacc_warmstart
        new.qfrc_applied[:] = old.qfrc_applied
        self._forward_after_jump()

    @property
    def surface_top(self) -> float:
        """[mm] height of the current surface's flat top in the base frame (a curved surface's height
        is ``placed_shape.height(x, y)``)."""
        return surface_top(self.config, self.surface)

    # -- per trial ---------------------------------------------------------------------------------
    def _place_arm(self, target: PoseTarget) -> None:
        """Reset the physics with the arm at rest at ``target`` (servos holding), the skin not sampled."""
        assert self.model is not None and self.data is not None
        self._clock_offset += self.data.time
        mujoco.mj_resetData(self.model, self.data)
        q = self.kinematics.ik(target, READY_POSTURE_DEG)
        self.data.qpos[self._joint_qpos] = np.deg2rad(q)
        self.data.ctrl[:] = np.deg2rad(q)
        self._forward_after_jump()
        self._ramp_start = np.deg2rad(q)  # (6,) [rad] servo set points at the start of the next step
        self._joint_targets = q
        self._pose_target = target

    def check_path(self, path: PathConfig) -> None:
        """Refuse a wiping path whose pad footprint the surface patch does not cover
        (:meth:`ttnpb.sim.config.SimConfig.check_path_on_patch`): the sheet's contact has no edge, so the
        pad would wipe beyond the patch as if the sheet were there."""
        self.config.check_path_on_patch(path)

    def lift_off(self, distance: float, steps: int = 3) -> None:
        """:meth:`Robot.lift_off`, which must end the trial even where the pad touched down off the patch."""
        self._lifting_off = True
        try:
            super().lift_off(distance, steps)
        finally:
            self._lifting_off = False

    def _stop_if_off_patch(self) -> None:
        """Stop the trial (:class:`~ttnpb.robot.safety.SafetyStop`, limit ``off_patch``) if a taxel touched
        the surface outside the patch in the last physics step (:func:`contact_off_patch`): a contact the
        simulated sheet could not give, wherever the pad went (a path on the patch is checked before the
        trial, :meth:`check_path`; this catches the pad straying off it)."""
        assert self.data is not None
        off = None if self._lifting_off else contact_off_patch(self.config, self.data)
        if off is None:
            return
        x, y, distance = off
        x0, x1, y0, y1 = self.config.patch_bounds
        raise SafetyStop(SafetyViolation(
            OFF_PATCH, distance, 0.0, self._clock_offset + float(self.data.time),
            f"a taxel touched the surface at (x, y) = ({x:.1f}, {y:.1f}) mm, off the patch x {x0:g}..{x1:g}, "
            f"y {y0:g}..{y1:g} mm (surface_center, surface_size)"))

    def start_trial(self, start: PoseTarget, seed: int | None = None) -> Observation:
        self._require_connected()
        assert self.model is not None and self.data is not None
        self._rng = np.random.default_rng(seed)
        self.skin.reset(self._rng)
        self._place_arm(start)
        settle = round(self.config.settle_time / (self._sample_steps * self.config.physics_timestep))
        samples = np.empty((settle + self.config.sensor.baseline_samples, N_TAXELS, 3))  # (n, 24, 3) [N]
        for i in range(len(samples)):
            self._hold_weight()
            self._step_physics(self._sample_steps)
            samples[i] = self._true_taxel_forces()
        readings = self.skin.process(samples)  # the skin runs while the arm settles
        self.offset_removal.calibrate(readings[settle:])
        return self.get_observation()

    @property
    def sensor_offset(self) -> np.ndarray | None:
        """(24, 3) the no-contact reading [sensor unit] removed at the last start_trial (None before)."""
        if not np.any(self.offset_removal.baseline):
            return None
        return self.offset_removal.baseline.copy()

    # -- real-time driving (the digital twin, ttnpb.twin) --------------------------------------------
    @property
    def sample_period(self) -> float:
        """[s] one skin sample: the physics advanced by one :meth:`step_servos`."""
        return self._sample_steps * self.config.physics_timestep

    def rest_at(self, target: PoseTarget, seed: int | None = None) -> np.ndarray:
        """Reset the physics with the arm at rest at ``target`` and the skin reseeded; returns the joint
        angles (6,) [deg]. The twin starts (and restarts) from here; it never tares: its client does."""
        self._require_connected()
        self._rng = np.random.default_rng(seed)
        self.skin.reset(self._rng)
        self._place_arm(target)
        return self._joint_targets.copy()

    def step_servos(self, set_points: np.ndarray) -> np.ndarray:
        """Advance one skin sample period with the servos holding ``set_points`` (6,) [deg]; returns the
        skin's new raw reading (24, 3) [sensor unit], offset included (what the device would stream)."""
        assert self.model is not None and self.data is not None
        self.data.ctrl[:] = np.deg2rad(set_points)
        self._hold_weight()
        self._step_physics(self._sample_steps)
        return self.skin.process(self._true_taxel_forces()[None])[0]

    # -- per control step --------------------------------------------------------------------------
    def _true_taxel_forces(self) -> np.ndarray:
        """(24, 3) [N] load each taxel applies to the surface, in the pad frame."""
        assert self.data is not None
        # the contact sensor's net force (geom1 = the taxel) is the force the taxel applies to the surface
        on_surface_world = self.data.sensordata[self._force_index]  # (24, 3) [N] world frame
        rotation = self.data.site_xmat[self._pad_site].reshape(3, 3)  # pad -> world
        return on_surface_world @ rotation  # (24, 3): rows are R^T f

    def _hold_weight(self) -> None:
        """The servos' gravity feed-forward: a share of the weight torque on each actuated joint."""
        assert self.model is not None and self.data is not None
        share = self.config.arm.servo_gravity_hold
        if share == 0:
            return
        # qfrc_bias of the last physics step: gravity plus Coriolis terms, which are negligible at the
        # arm's slow joint speeds (under 1 rad/s)
        self.data.qfrc_applied[self._joint_dof] = share * self.data.qfrc_bias[self._joint_dof]

    def true_pad_pose(self) -> np.ndarray:
        """(6,) the pad's real pose: x, y, z [mm], roll, pitch, yaw [deg] (pad_rotation convention)."""
        assert self.data is not None
        position = self.data.site_xpos[self._pad_site] * 1000.0
        rotation = self.data.site_xmat[self._pad_site].reshape(3, 3)
        return np.concatenate([position, rotation_to_rpy(rotation)])

    def measured_joint_angles(self) -> np.ndarray:
        """(6,) [deg] the actuated hinges (the encoders see neither backlash nor flex)."""
        assert self.data is not None
        return np.rad2deg(self.data.qpos[self._joint_qpos])

    def get_observation(self) -> Observation:
        self._require_connected()
        assert self.data is not None
        measured = self.measured_joint_angles()
        hand, _ = self.kinematics.fk(measured)
        return Observation(
            forces=self.offset_removal(self.skin.reading),
            joint_angles=measured,
            hand_position=hand,
            joint_targets=self._joint_targets.copy(),
            pose_target=self._pose_target,
            time=self._clock_offset + float(self.data.time),
            true_pad_pose=self.true_pad_pose(),
            sensor_age=0.0,
        )

    def send_action(self, target: PoseTarget) -> PoseTarget:
        self._require_connected()
        assert self.data is not None
        q = self.kinematics.ik(target, self._joint_targets)
        position_error, angle_error = self.kinematics.pose_error(target, q)
        if position_error > _REACH_TOLERANCE_MM or angle_error > _REACH_TOLERANCE_DEG:
            reached = self.kinematics.pad_pose(q)
            target = PoseTarget(*(float(v) for v in reached[:5]))
        self._joint_targets = q
        self._pose_target = target
        return target

    def wait_next_step(self) -> float:
        self._require_connected()
        assert self.model is not None and self.data is not None
        # the servos ramp their set points from the previous joint targets to the new ones over the
        # control period (the firmware's speed-limited move of send_angles), so the pad slides steadily
        start = self._ramp_start
        goal = np.deg2rad(self._joint_targets)
        total = self.config.substeps
        samples = np.empty((-(-total // self._sample_steps), N_TAXELS, 3))  # (n, 24, 3) [N]
        done = 0
        for i in range(len(samples)):
            n = min(self._sample_steps, total - done)
            done += n
            self.data.ctrl[:] = start + (goal - start) * (done / total)
            self._hold_weight()
            self._step_physics(n)
            samples[i] = self._true_taxel_forces()
        self.skin.process(samples)
        self._ramp_start = goal
        self._stop_if_off_patch()
        return 0.0

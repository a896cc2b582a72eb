"""Nominal (rigid) kinematics of the myCobot 280 with the uSkin pad: FK and mink-based IK.

The arm is the vendor's standard DH table, written as an MJCF chain of 6 hinges with a
site at the pad centre, so that the same model serves mink (IK), the simulator (which adds compliance
around the same frames, see :mod:`ttnpb.sim.model_builder`) and the real-arm backend.

Frames. The base frame is the DH frame 0 (z up along joint 1, x forward), in millimetres at this API and
metres inside MJCF. DH frame 6 is the flange (z out of the flange). The pad frame sits
``tool_offset_mm`` along the flange z axis, at the outer surface of the skin: x forward (along the 6
taxels of a line), y left, z out of the skin, as in :mod:`ttnpb.robot.base`. Its rotation relative to the
flange (:data:`PAD_IN_FLANGE`) is chosen so that, with the pad level and yaw 0 (pad x = world x), joint
6 sits near 0 rather than at its ±180 deg limit.

Angles. ``q_deg`` are the vendor's joint angles [deg] (the DH offsets are inside the model, so q = 0 is
the vendor's zero pose). Orientations use the convention of :func:`ttnpb.arm.pose.pad_rotation`:
R = R_nominal · Rx(roll) · Ry(pitch) · Rz(yaw), with R_nominal the pad facing straight down.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from ttnpb.arm.pose import PoseTarget, pad_rotation

N_JOINTS = 6
# vendor joint limits of the myCobot 280 [deg] (the tighter set of the vendor docs)
JOINT_LIMITS_DEG = np.array([168.0, 135.0, 150.0, 145.0, 165.0, 180.0])
DEFAULT_TOOL_OFFSET_MM = 35.0  # [mm] flange to the outer surface of the skin (holder + uSkin module)


@dataclass(frozen=True)
class DHRow:
    d: float  # [mm] along the previous z
    a: float  # [mm] along the new x
    alpha: float  # [rad] about the new x
    offset: float  # [rad] added to the joint angle


# standard DH of the myCobot 280 (the vendor's "myCobot 280 algorithm" page)
DH_TABLE: tuple[DHRow, ...] = (
    DHRow(131.22, 0.0, np.pi / 2, 0.0),
    DHRow(0.0, -110.4, 0.0, -np.pi / 2),
    DHRow(0.0, -96.0, 0.0, 0.0),
    DHRow(63.4, 0.0, np.pi / 2, -np.pi / 2),
    DHRow(75.05, 0.0, -np.pi / 2, np.pi / 2),
    DHRow(45.6, 0.0, 0.0, 0.0),
)

# a posture on the elbow-up branch with the pad facing down in front of the robot (pad at about x = 179,
# y = -63.4, z = 20 mm, joint 1 at 0): the warm start for the first IK of a trial
READY_POSTURE_DEG = np.array([0.0, -54.4, -117.0, 81.4, 0.0, 0.0])

# pad frame relative to the flange frame (rotation about the flange z axis by -90 deg): with it the level,
# yaw-0 pressing pose has joint 6 near 0 deg (checked in tests/test_kinematics.py)
PAD_IN_FLANGE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def dh_child_frame(row: DHRow) -> tuple[np.ndarray, np.ndarray]:
    """The fixed part of one DH step at joint angle 0: frame i in frame i-1's hinge frame.

    T = Rz(offset) · Tz(d) · Tx(a) · Rx(alpha); the hinge rotates about z of frame i-1 before it.
    Returns (position (3,) [mm], rotation (3, 3)).
    """
    rz = _rot_z(row.offset)
    position = np.array([0.0, 0.0, row.d]) + rz @ np.array([row.a, 0.0, 0.0])
    return position, rz @ _rot_x(row.alpha)


def mat_to_quat(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) -> (4,) unit quaternion w, x, y, z (MuJoCo's order)."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rotation, dtype=np.float64).reshape(9))
    return quat


def fmt(values: np.ndarray) -> str:
    """Numbers for an MJCF attribute, full precision."""
    return " ".join(repr(float(v)) for v in np.asarray(values).ravel())


def rotation_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """Pad rotation (3, 3) in the world -> (roll, pitch, yaw) [deg] with R = R_nominal Rx Ry Rz.

    Inverse of :func:`ttnpb.arm.pose.pad_rotation` (extended by a final yaw about the pad z axis).
    """
    m = pad_rotation(0.0, 0.0).T @ rotation  # Rx(r) Ry(p) Rz(y)
    pitch = np.arcsin(np.clip(m[0, 2], -1.0, 1.0))
    roll = np.arctan2(-m[1, 2], m[2, 2])
    yaw = np.arctan2(-m[0, 1], m[0, 0])
    return np.rad2deg(np.array([roll, pitch, yaw]))


def nominal_arm_xml(tool_offset_mm: float = DEFAULT_TOOL_OFFSET_MM) -> str:
    """MJCF of the rigid arm: 6 hinges with the vendor limits and a ``pad`` site (metres)."""
    body_open: list[str] = []
    body_close: list[str] = []
    for i, row in enumerate(DH_TABLE):
        limit = float(np.deg2rad(JOINT_LIMITS_DEG[i]))
        body_open.append(
            f'<body name="link{i + 1}"><inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>'
            f'<joint name="joint{i + 1}" type="hinge" axis="0 0 1" range="{-limit!r} {limit!r}"/>'
        )
        position, rotation = dh_child_frame(row)
        # the next body is frame i expressed in this hinge frame; the last one is the flange
        body_open.append(f'<body name="frame{i + 1}" pos="{fmt(position / 1000.0)}" '
                         f'quat="{fmt(mat_to_quat(rotation))}">')
        body_close.extend(["</body>", "</body>"])
    pad = (f'<site name="pad" pos="0 0 {tool_offset_mm / 1000.0!r}" '
           f'quat="{fmt(mat_to_quat(PAD_IN_FLANGE))}" size="0.005"/>')
    return ("<mujoco model=\"mycobot280_nominal\"><compiler angle=\"radian\" autolimits=\"true\"/>"
            "<worldbody>" + "".join(body_open) + pad + "".join(body_close) + "</worldbody></mujoco>")


class ArmKinematics:
    """FK and IK of the rigid myCobot 280 with the pad.

    IK is differential (mink): a :class:`mink.FrameTask` on the pad site, a small
    :class:`mink.PostureTask` towards the warm start (keeps the redundant-free 6-DOF solution on the
    branch it started on and regularises near singularities) and :class:`mink.ConfigurationLimit` with
    the vendor limits, solved with daqp and integrated a few times until the pose error is small.
    """

    def __init__(self, tool_offset_mm: float = DEFAULT_TOOL_OFFSET_MM, *, max_iterations: int = 20,
                 position_tolerance_mm: float = 0.02, orientation_tolerance_deg: float = 0.02) -> None:
        self.tool_offset_mm = float(tool_offset_mm)
        self.max_iterations = int(max_iterations)
        self.position_tolerance_mm = float(position_tolerance_mm)
        self.orientation_tolerance_deg = float(orientation_tolerance_deg)
        self.model = mujoco.MjModel.from_xml_string(nominal_arm_xml(self.tool_offset_mm))
        self._data = mujoco.MjData(self.model)
        self._site = self.model.site("pad").id
        self.joint_limits_deg = JOINT_LIMITS_DEG.copy()  # (6,) symmetric [deg]
        self._configuration = mink.Configuration(self.model)
        self._frame_task = mink.FrameTask("pad", "site", position_cost=1.0, orientation_cost=0.5)
        self._posture_task = mink.PostureTask(self.model, cost=1e-5)  # a regulariser only
        self._limits = [mink.ConfigurationLimit(self.model)]
        self.last_iterations = 0  # iterations the last ik() call used

    # -- forward -----------------------------------------------------------------------------------
    def fk(self, q_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pad centre frame for joint angles (6,) [deg] -> (position (3,) [mm], rotation (3, 3))."""
        self._data.qpos[:] = np.deg2rad(np.asarray(q_deg, dtype=np.float64).reshape(N_JOINTS))
        mujoco.mj_kinematics(self.model, self._data)
        position = self._data.site_xpos[self._site] * 1000.0
        rotation = self._data.site_xmat[self._site].reshape(3, 3)
        return position.copy(), rotation.copy()

    def pad_pose(self, q_deg: np.ndarray) -> np.ndarray:
        """(6,) x, y, z [mm], roll, pitch, yaw [deg] of the pad for joint angles (6,) [deg]."""
        position, rotation = self.fk(q_deg)
        return np.concatenate([position, rotation_to_rpy(rotation)])

    # -- inverse -----------------------------------------------------------------------------------
    def ik(self, target: PoseTarget, q_init_deg: np.ndarray) -> np.ndarray:
        """Joint angles (6,) [deg] that put the pad at ``target`` (yaw 0), starting from ``q_init_deg``.

        Within the vendor limits; where the target is out of reach the result is the closest pose the
        limits allow (check it with :meth:`pad_pose`).
        """
        q0 = np.deg2rad(np.asarray(q_init_deg, dtype=np.float64).reshape(N_JOINTS))
        limits = np.deg2rad(self.joint_limits_deg)
        q0 = np.clip(q0, -limits, limits)
        configuration = self._configuration
        configuration.update(q0)
        goal = mink.SE3.from_rotation_and_translation(
            mink.SO3.from_matrix(pad_rotation(target.roll, target.pitch)),
            np.array([target.x, target.y, target.z]) / 1000.0,
        )
        self._frame_task.set_target(goal)
        self._posture_task.set_target(q0)
        tasks = [self._frame_task, self._posture_task]
        dt = 1.0  # [s] the step is integrated in one go: velocity * dt is the joint update
        position_tolerance = self.position_tolerance_mm / 1000.0
        orientation_tolerance = np.deg2rad(self.orientation_tolerance_deg)
        iterations = 0
        for iterations in range(1, self.max_iterations + 1):  # noqa: B007 (kept for last_iterations)
            error = self._frame_task.compute_error(configuration)  # (6,) translation [m], rotation [rad]
            if (np.linalg.norm(error[:3]) <= position_tolerance
                    and np.linalg.norm(error[3:]) <= orientation_tolerance):
                iterations -= 1
                break
            velocity = mink.solve_ik(configuration, tasks, dt, solver="daqp", damping=1e-6,
                                     limits=self._limits)
            configuration.integrate_inplace(velocity, dt)
        self.last_iterations = iterations
        q = np.clip(configuration.q.copy(), -limits, limits)
        return np.rad2deg(q)

    def pose_error(self, target: PoseTarget, q_deg: np.ndarray) -> tuple[float, float]:
        """(position error [mm], orientation error [deg]) of joint angles against a pose target."""
        position, rotation = self.fk(q_deg)
        goal = pad_rotation(target.roll, target.pitch)
        d_position = float(np.linalg.norm(position - np.array([target.x, target.y, target.z])))
        cos_angle = np.clip((np.trace(goal.T @ rotation) - 1.0) / 2.0, -1.0, 1.0)
        return d_position, float(np.rad2deg(np.arccos(cos_angle)))

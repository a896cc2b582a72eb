"""Nominal kinematics of the myCobot 280: FK against the DH table, mink IK the mink way."""

from __future__ import annotations

import numpy as np
import pytest

from ttnpb.arm.kinematics import (
    DH_TABLE,
    JOINT_LIMITS_DEG,
    PAD_IN_FLANGE,
    READY_POSTURE_DEG,
    ArmKinematics,
    rotation_to_rpy,
)
from ttnpb.arm.pose import PoseTarget, pad_rotation


@pytest.fixture(scope="module")
def kinematics() -> ArmKinematics:
    return ArmKinematics()


def dh_forward(q_deg: np.ndarray, tool_offset_mm: float) -> np.ndarray:
    """(4, 4) pad pose from the standard DH product, written out independently of the MJCF."""
    transform = np.eye(4)
    for row, q in zip(DH_TABLE, np.deg2rad(q_deg), strict=True):
        theta = q + row.offset
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(row.alpha), np.sin(row.alpha)
        transform = transform @ np.array([
            [ct, -st * ca, st * sa, row.a * ct],
            [st, ct * ca, -ct * sa, row.a * st],
            [0.0, sa, ca, row.d],
            [0.0, 0.0, 0.0, 1.0],
        ])
    tool = np.eye(4)
    tool[:3, :3] = PAD_IN_FLANGE
    tool[2, 3] = tool_offset_mm
    return transform @ tool


@pytest.mark.parametrize("q", [np.zeros(6), READY_POSTURE_DEG,
                               np.array([30.0, -20.0, 40.0, -60.0, 25.0, 90.0])])
def test_fk_matches_the_dh_table(kinematics: ArmKinematics, q: np.ndarray) -> None:
    position, rotation = kinematics.fk(q)
    expected = dh_forward(q, kinematics.tool_offset_mm)
    np.testing.assert_allclose(position, expected[:3, 3], atol=1e-9)
    np.testing.assert_allclose(rotation, expected[:3, :3], atol=1e-12)


def test_tool_offset_moves_the_pad_along_its_normal() -> None:
    q = READY_POSTURE_DEG
    near, rotation = ArmKinematics(tool_offset_mm=10.0).fk(q)
    far, _ = ArmKinematics(tool_offset_mm=50.0).fk(q)
    np.testing.assert_allclose(far - near, 40.0 * rotation[:, 2], atol=1e-9)


def test_rotation_to_rpy_inverts_pad_rotation() -> None:
    for roll, pitch, yaw in [(0.0, 0.0, 0.0), (3.0, -4.0, 0.0), (-10.0, 20.0, 35.0)]:
        yaw_rotation = np.array([[np.cos(np.deg2rad(yaw)), -np.sin(np.deg2rad(yaw)), 0.0],
                                 [np.sin(np.deg2rad(yaw)), np.cos(np.deg2rad(yaw)), 0.0], [0.0, 0.0, 1.0]])
        rotation = pad_rotation(roll, pitch) @ yaw_rotation
        np.testing.assert_allclose(rotation_to_rpy(rotation), [roll, pitch, yaw], atol=1e-9)


TARGETS = [PoseTarget(190.0, -63.4, 0.0), PoseTarget(190.0, -23.4, -10.0, 3.0, -2.0),
           PoseTarget(170.0, -103.4, 15.0, -5.0, 5.0), PoseTarget(210.0, -60.0, -25.0, 0.0, 4.0)]


@pytest.mark.parametrize("target", TARGETS)
def test_ik_round_trip(kinematics: ArmKinematics, target: PoseTarget) -> None:
    q = kinematics.ik(target, READY_POSTURE_DEG)
    position_error, angle_error = kinematics.pose_error(target, q)
    assert position_error < 0.05 and angle_error < 0.05
    pose = kinematics.pad_pose(q)
    expected = [target.x, target.y, target.z, target.roll, target.pitch, 0.0]
    np.testing.assert_allclose(pose, expected, atol=0.05)
    assert np.all(np.abs(q) <= JOINT_LIMITS_DEG)


def test_yaw_zero_convention_at_the_path_centre(kinematics: ArmKinematics) -> None:
    q = kinematics.ik(PoseTarget(190.0, -63.4, 0.0), READY_POSTURE_DEG)
    _, rotation = kinematics.fk(q)
    np.testing.assert_allclose(rotation[:, 0], [1.0, 0.0, 0.0], atol=1e-3)  # pad x = world x
    np.testing.assert_allclose(rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-3)  # skin faces down
    assert abs(q[5]) < 30.0  # joint 6 far from its ±180 deg stop


def test_satisfied_target_gives_no_motion(kinematics: ArmKinematics) -> None:
    q0 = kinematics.ik(TARGETS[1], READY_POSTURE_DEG)
    pose = kinematics.pad_pose(q0)
    q = kinematics.ik(PoseTarget(*pose[:5]), q0)
    assert kinematics.last_iterations == 0
    np.testing.assert_array_equal(q, q0)


def test_error_falls_with_iterations() -> None:
    target = PoseTarget(200.0, -40.0, -15.0, 4.0, -3.0)
    errors = []
    for iterations in (1, 2, 3):
        solver = ArmKinematics(max_iterations=iterations)
        errors.append(solver.pose_error(target, solver.ik(target, READY_POSTURE_DEG))[0])
    assert errors[0] > 1.0  # a 20 mm jump is not solved in one linearised step
    assert errors[2] < errors[1] < errors[0]
    assert errors[2] < 0.05


def test_unreachable_target_stays_within_joint_limits(kinematics: ArmKinematics) -> None:
    far = PoseTarget(400.0, 0.0, 0.0)  # beyond the 280 mm reach
    q = kinematics.ik(far, READY_POSTURE_DEG)
    assert np.all(np.abs(q) <= JOINT_LIMITS_DEG + 1e-9)
    assert kinematics.pose_error(far, q)[0] > 50.0

"""Each safety limit triggers, names the limit and value, and is quiet inside the limits."""

import numpy as np
import pytest

from ttnpb.arm.pose import PoseTarget
from ttnpb.config import SafetyConfig
from ttnpb.robot.base import Observation
from ttnpb.robot.safety import SafetyMonitor


def _obs(fz=0.0, joints=None, z=60.0):
    forces = np.zeros((24, 3))
    forces[:, 2] = fz
    return Observation(
        forces=forces,
        joint_angles=np.zeros(6) if joints is None else np.asarray(joints, dtype=float),
        hand_position=np.array([190.0, 0.0, z]),
        joint_targets=np.zeros(6),
        pose_target=PoseTarget(190.0, 0.0, z),
        time=1.5,
    )


def test_quiet_inside_limits():
    monitor = SafetyMonitor(SafetyConfig())
    assert monitor.check(_obs(200.0), PoseTarget(190.0, 0.0, 55.0)) is None


def test_taxel_force_limit_names_the_taxel():
    obs = _obs(100.0)
    obs.forces[7, 2] = 700.0
    violation = SafetyMonitor(SafetyConfig(max_taxel_force=600.0)).check(obs)
    assert violation.limit == "max_taxel_force" and violation.value == 700.0 and "taxel 7" in str(violation)


def test_total_force_limit():
    violation = SafetyMonitor(SafetyConfig(max_total_force=4000.0)).check(_obs(200.0))
    assert violation.limit == "max_total_force" and violation.value == pytest.approx(4800.0)


def test_joint_limit_names_the_joint():
    violation = SafetyMonitor().check(_obs(0.0, joints=[0, 0, 0, 150.0, 0, 0]))
    assert violation.limit == "joint_limit" and "joint 4" in violation.detail and violation.bound == 145.0


def test_workspace_limit():
    violation = SafetyMonitor(SafetyConfig()).check(_obs(0.0), PoseTarget(190.0, 0.0, -50.0))
    assert violation.limit == "workspace" and violation.value == -50.0


def test_depth_below_first_contact():
    monitor = SafetyMonitor(SafetyConfig(max_depth_below_contact=10.0, contact_threshold=20.0))
    assert monitor.check(_obs(0.0, z=60.0), PoseTarget(190.0, 0.0, 40.0)) is None  # no contact yet
    assert monitor.check(_obs(50.0, z=55.0), PoseTarget(190.0, 0.0, 50.0)) is None  # contact at 55 mm
    assert monitor.contact_z == 55.0
    violation = monitor.check(_obs(50.0, z=50.0), PoseTarget(190.0, 0.0, 44.0))
    assert violation.limit == "max_depth_below_contact" and violation.value == pytest.approx(11.0)
    monitor.reset()
    assert monitor.contact_z is None


@pytest.mark.parametrize(("where", "detail"), [("forces", "skin frame, entry 5"),
                                               ("joint_angles", "joint angles, entry 1")])
def test_a_nan_reading_is_a_violation_though_it_fails_no_bound(where, detail):
    obs = _obs(200.0)
    getattr(obs, where).reshape(-1)[5 if where == "forces" else 1] = np.nan  # NaN > bound is False
    violation = SafetyMonitor().check(obs, PoseTarget(190.0, 0.0, 55.0))
    assert violation.limit == "sensor_not_finite" and detail in str(violation)
    assert str(violation).startswith("safety limit sensor_not_finite: value nan at t=1.50 s")


def test_a_pose_target_with_a_nan_angle_is_never_sent():
    violation = SafetyMonitor().check(_obs(200.0), PoseTarget(190.0, 0.0, 55.0, float("nan"), 0.0))
    assert violation.limit == "target_not_finite" and "pose target roll" in violation.detail

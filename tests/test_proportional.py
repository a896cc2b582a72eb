"""The clipped P-controller: signs, gains, clips and bounds, hand-computed."""

import numpy as np
import pytest

from ttnpb.arm.pose import PoseTarget, pad_normal, pad_rotation
from ttnpb.config import ControllerConfig
from ttnpb.control.proportional import PRESS_DIRECTION, ProportionalController
from ttnpb.sensor.layout import TAXEL_XY_MM, moments


def _controller(z=50.0):
    c = ProportionalController(ControllerConfig())
    c.reset(PoseTarget(190.0, 0.0, z))
    return c


def _forces(fz):
    f = np.zeros((24, 3))
    f[:, 2] = fz
    return f


def test_presses_down_when_force_too_low_and_clips_at_5mm():
    c = _controller(z=50.0)
    target = c.step(_forces(100.0), np.array([0.0, 0.0, 200.0]), (190.0, 5.0))
    # Δx_z = 0.03 * (200 - 100) = 3 mm, pressing = world z down
    assert PRESS_DIRECTION == -1.0
    assert target.z == pytest.approx(47.0)
    assert (target.x, target.y) == (190.0, 5.0)
    target = c.step(_forces(0.0), np.array([0.0, 0.0, 300.0]), (190.0, 5.0))
    assert target.z == pytest.approx(47.0 - 5.0)  # 0.03 * 300 = 9 mm, clipped to 5 mm


def test_lifts_when_force_too_high():
    c = _controller(z=50.0)
    target = c.step(_forces(250.0), np.array([0.0, 0.0, 200.0]), (190.0, 0.0))
    assert target.z == pytest.approx(50.0 + 0.03 * 50.0)


def test_tilt_steps_move_torque_towards_reference():
    c = _controller()
    # left side pressed harder -> τ_roll > 0; with τ_ref = 0 the roll must decrease
    fz = np.where(TAXEL_XY_MM[:, 1] > 0, 300.0, 100.0)
    tau_roll, _ = moments(fz)
    target = c.step(_forces(fz), np.array([0.0, 0.0, 200.0]), (190.0, 0.0))
    assert target.roll == pytest.approx(-0.01 * tau_roll)
    assert target.roll < 0
    # back pressed harder -> τ_pitch > 0 -> pitch decreases
    c = _controller()
    fz = np.where(TAXEL_XY_MM[:, 0] < 0, 300.0, 100.0)
    _, tau_pitch = moments(fz)
    assert tau_pitch > 0
    target = c.step(_forces(fz), np.array([0.0, 0.0, 200.0]), (190.0, 0.0))
    assert target.pitch == pytest.approx(-0.01 * tau_pitch)


def test_tilt_clips_per_step_and_in_total():
    c = _controller()
    u = np.array([1000.0, -1000.0, 200.0])  # far beyond the range, to hit the clips
    target = c.step(_forces(200.0), u, (0.0, 0.0))
    assert (target.roll, target.pitch) == (3.0, -3.0)
    target = c.step(_forces(200.0), u, (0.0, 0.0))
    assert (target.roll, target.pitch) == (5.0, -5.0)
    target = c.step(_forces(200.0), u, (0.0, 0.0))
    assert (target.roll, target.pitch) == (5.0, -5.0)


def test_positive_roll_lowers_left_side_and_positive_pitch_lowers_back():
    """The geometry behind the tilt signs: pad frame z points to the surface (world down)."""
    np.testing.assert_allclose(pad_normal(PoseTarget(0, 0, 0)), [0, 0, -1], atol=1e-12)
    left = np.array([0.0, 10.0, 0.0])  # pad frame [mm]
    back = np.array([-10.0, 0.0, 0.0])
    # world z of the point after the tilt; lower = closer to the surface
    assert (pad_rotation(2.0, 0.0) @ left)[2] < (pad_rotation(0.0, 0.0) @ left)[2]
    assert (pad_rotation(0.0, 2.0) @ back)[2] < (pad_rotation(0.0, 0.0) @ back)[2]

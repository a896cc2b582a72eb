"""Taxel geometry and the moment / right-left maps against hand-computed values."""

import numpy as np

from ttnpb.sensor import layout


def test_grid_shape_pitch_and_centre():
    xy = layout.TAXEL_XY_MM
    assert xy.shape == (24, 2)
    np.testing.assert_allclose(xy.mean(axis=0), [0.0, 0.0], atol=1e-12)
    # row 0 column 0 is the front-left corner; columns run along x, rows across y
    np.testing.assert_allclose(xy[0], [2.5 * 7.24, 1.5 * 7.17])
    np.testing.assert_allclose(xy[1] - xy[0], [-7.24, 0.0])
    np.testing.assert_allclose(xy[6] - xy[0], [0.0, -7.17])
    # the taxels fit on the 51.5 x 31 mm pad
    assert np.all(np.abs(xy[:, 0]) < 51.5 / 2) and np.all(np.abs(xy[:, 1]) < 31.0 / 2)


def test_right_line_is_the_six_most_negative_y():
    assert layout.RIGHT_MASK.sum() == 6 and layout.LEFT_MASK.sum() == 18
    right_y = layout.TAXEL_XY_MM[layout.RIGHT_MASK, 1]
    np.testing.assert_allclose(right_y, -1.5 * 7.17)
    assert list(np.flatnonzero(layout.RIGHT_MASK)) == [18, 19, 20, 21, 22, 23]


def test_moments_hand_computed():
    fz = np.zeros(24)
    fz[0] = 240.0  # front-left corner: x = +1.81 cm, y = +1.0755 cm
    tau_roll, tau_pitch = layout.moments(fz)
    assert np.isclose(tau_roll, 240.0 * 1.0755 / 24)
    assert np.isclose(tau_pitch, -240.0 * 1.81 / 24)
    # uniform pressure has no moment
    np.testing.assert_allclose(layout.moments(np.full(24, 200.0)), [0.0, 0.0], atol=1e-9)
    # force on the right line gives a negative roll moment (task 3 pushes τ_roll negative)
    fz = np.where(layout.RIGHT_MASK, 100.0, 0.0)
    assert layout.moments(fz)[0] < 0


def test_moments_batched_and_grid():
    fz = np.random.default_rng(0).normal(size=(5, 7, 24))
    assert layout.moments(fz).shape == (5, 7, 2)
    grid = layout.as_grid(np.arange(24))
    assert grid.shape == (4, 6) and grid[3, 0] == 18

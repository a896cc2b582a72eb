"""Geometry of the 4 x 6 uSkin pad and the maps the method defines on it (moments, spatial modes).

Pad frame: x forward (along the 51.5 mm side, the lines of 6 taxels), y left, z out of the skin (towards
the surface when pressing). Taxel k = row * 6 + column, as the XELA server orders them (row by row from
the top left): row 0 is the leftmost line (largest y), row 3 the rightmost; column 0 is the front (largest
x). Every module that needs taxel positions, moments or the right/left split uses this file.
"""

from __future__ import annotations

import numpy as np

N_ROWS = 4  # lines across y
N_COLS = 6  # taxels along x in each line
N_TAXELS = N_ROWS * N_COLS  # 24
N_AXES = 3  # Fx, Fy, Fz
N_FORCE = N_TAXELS * N_AXES  # 72: the flattened F
PAD_SIZE_MM = (51.5, 31.0)  # [mm] along x, along y
PITCH_X_MM = 7.24  # [mm] between taxels along x (XELA's URDF)
PITCH_Y_MM = 7.17  # [mm] between lines along y

_rows, _cols = np.divmod(np.arange(N_TAXELS), N_COLS)
TAXEL_XY_MM = np.stack(
    [(2.5 - _cols) * PITCH_X_MM, (1.5 - _rows) * PITCH_Y_MM], axis=1
)  # (24, 2) [mm] taxel centres in the pad frame
TAXEL_XY_MM.setflags(write=False)
TAXEL_XY_CM = TAXEL_XY_MM / 10.0  # (24, 2) [cm], the unit of the moments
TAXEL_XY_CM.setflags(write=False)

RIGHT_MASK = _rows == N_ROWS - 1  # (24,) the 6 taxels of the rightmost line (x forward)
RIGHT_MASK.setflags(write=False)
LEFT_MASK = ~RIGHT_MASK  # (24,) the other 18 ("left" in the paper's task 3)
LEFT_MASK.setflags(write=False)


# (24, 3) weights of one axis's forces in its three lowest spatial modes over the pad:
# f @ FZ_SUMMARY = (mean(f·y), −mean(f·x), mean(f)), positions in cm. For the normal forces these are the
# three quantities the P-controller acts on, (τ_roll, τ_pitch, F^ave_z).
FZ_SUMMARY = np.stack([TAXEL_XY_CM[:, 1], -TAXEL_XY_CM[:, 0], np.ones(N_TAXELS)], axis=1) / N_TAXELS
FZ_SUMMARY.setflags(write=False)
AXIS_NAMES = "xyz"  # the axes of F, in the order of the sensor's frame (Fx, Fy, Fz)


def valid_axes(axes: object) -> bool:
    """Whether ``axes`` names axes of F for :func:`force_modes`: a non-empty string of distinct letters of
    AXIS_NAMES."""
    if not isinstance(axes, str) or not axes:
        return False
    return set(axes) <= set(AXIS_NAMES) and len(set(axes)) == len(axes)


def force_modes(axes: str = AXIS_NAMES) -> np.ndarray:
    """(72, 3·len(axes)) weights of the flat F (72,), taxel-major (Fx, Fy, Fz of taxel 0, then taxel 1,
    ...), in the spatial modes (FZ_SUMMARY's columns) of each of ``axes`` ("x", "y", "z"), in that order.
    A pad pressed flat or tilted has forces that vary about linearly over it, so these modes hold most of
    each axis's spread among the taxels (``scripts/spatial_modes_share.py`` measures how much)."""
    if not valid_axes(axes):
        raise ValueError(f"force_modes: axes = {axes!r}, expected distinct letters of {AXIS_NAMES!r}")
    weights = np.zeros((N_FORCE, 3 * len(axes)))
    for k, axis in enumerate(axes):
        weights[AXIS_NAMES.index(axis)::N_AXES, 3 * k : 3 * k + 3] = FZ_SUMMARY
    return weights


SUMMARY_NAMES = ("tau_roll", "tau_pitch", "f_ave_z")  # the columns of FZ_SUMMARY and FORCE_SUMMARY
# the controlled summary on the flat F (72,): F @ FORCE_SUMMARY = (τ_roll, τ_pitch, F^ave_z)
FORCE_SUMMARY = force_modes("z")
FORCE_SUMMARY.setflags(write=False)


def moments(fz: np.ndarray) -> np.ndarray:
    """Moments (τ_roll, τ_pitch) of the normal forces about the pad's centre axes.

    τ_roll = mean_i(Fz_i · y_i), τ_pitch = −mean_i(Fz_i · x_i), positions in cm.
    A positive roll of the pad (about its x axis) presses the left side harder and raises τ_roll; a
    positive pitch (about its y axis) presses the back harder and raises τ_pitch.

    fz: (..., 24) [sensor unit] -> (..., 2) [sensor unit * cm]
    """
    return np.asarray(fz, dtype=np.float64) @ FZ_SUMMARY[:, :2]


def as_grid(values: np.ndarray) -> np.ndarray:
    """(..., 24) per-taxel values -> (..., 4, 6): grid row r is line r (row 0 left), column c is column c
    (column 0 front), the XELA server's order."""
    values = np.asarray(values)
    return values.reshape(*values.shape[:-1], N_ROWS, N_COLS)

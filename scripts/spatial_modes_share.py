#!/usr/bin/env python3
"""How much of each axis's spread among the taxels the low spatial modes hold (mean and the two first
moments over the pad, :func:`ttnpb.sensor.layout.force_modes`: what the training loss's summary term
weighs).

    .venv/bin/python scripts/spatial_modes_share.py runs/demo/replica0/control/runs/task2_*_seed0.npz

For every run log (``log.npz`` of ``ttnpb control``, or the study's ``runs/*.npz``: ``forces`` (T, 24, 3))
and axis: the mean over steps of the variance of the forces among the 24 taxels, the mean variance left
after a least-squares fit of a + b·x + c·y over the taxel positions, and the share the fit explains.
The first ``--skip`` steps (the approach, default 10) are left out.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ttnpb.sensor.layout import AXIS_NAMES, N_AXES, N_TAXELS, TAXEL_XY_CM


def modes_share(forces: np.ndarray) -> list[tuple[float, float]]:
    """forces (T, 24, 3) -> per axis (mean variance among taxels, mean variance left after the fit)."""
    design = np.column_stack([np.ones(N_TAXELS), TAXEL_XY_CM])  # (24, 3): 1, x, y [cm]
    result = []
    for axis in range(N_AXES):
        values = forces[:, :, axis].T  # (24, T)
        coefficients, *_ = np.linalg.lstsq(design, values, rcond=None)  # (3, T)
        residual = values - design @ coefficients
        result.append((float(values.var(axis=0).mean()), float(residual.var(axis=0).mean())))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("logs", nargs="+", type=Path, help="run logs (.npz with forces (T, 24, 3))")
    parser.add_argument("--skip", type=int, default=10, help="first steps left out (default 10)")
    args = parser.parse_args()
    print(f"{'log':<40}{'axis':>5}{'variance':>12}{'left':>10}{'share':>8}")
    for path in args.logs:
        with np.load(path) as log:
            if "forces" not in log:
                raise SystemExit(f"{path}: no 'forces' array (expected a ttnpb control log)")
            forces = np.asarray(log["forces"], dtype=np.float64)
        if forces.ndim != 3 or forces.shape[1:] != (N_TAXELS, N_AXES) or len(forces) <= args.skip:
            raise SystemExit(f"{path}: forces of shape {forces.shape}, expected (T > {args.skip}, 24, 3)")
        for name, (variance, left) in zip(AXIS_NAMES, modes_share(forces[args.skip :]), strict=True):
            print(f"{path.name:<40}{name:>5}{variance:>12.1f}{left:>10.1f}{1 - left / variance:>8.0%}")


if __name__ == "__main__":
    main()

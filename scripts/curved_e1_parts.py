#!/usr/bin/env python3
"""How much of task 1's E_ave on a curved sheet the inputs can reach: E1 split into level, tilt and shape.

    PYTHONPATH=src .venv/bin/python scripts/curved_e1_parts.py runs/demo [--json out.json]

E1 = ||F_z − 200||_2 over the 24 taxels (task 1). Per frame, d = F_z − 200 splits orthogonally into

- the **level**: the mean of d on every taxel (what f_ref_z sets);
- the **tilt**: the least-squares plane a·x + b·y over the taxels' positions (x, y [mm] on the pad,
  ``ttnpb.sensor.layout.TAXEL_XY_MM``), what the roll and pitch torque targets τ_ref can shift;
- the **shape part**: what is left, F_z's uneven load that no plane describes, such as the centre of a
  rigid flat pad pressing harder than its ends on a convex sheet;

so that E1² = level² + tilt² + shape². The inputs u = (τ_ref_roll, τ_ref_pitch, f_ref_z) act on the
level and the tilt; the shape part at a given load is out of their first-order reach, so its mean over
the frames is a floor of E_ave for any controller pressing that way (pressing harder or softer also
changes the shape part; the figures are those of the run at the load its controller chose).

For every curved study in the folder (``curved.json``: a reproduction's ``replica<r>/curved/`` or a
``benchmarks/bench_curved.py`` output's ``seed<k>/``): each MPC run on each shape (along the fitted surface
and along the flat plane) and the flat sheet's reference run: E_ave and the mean of each part over the
frames after the warm-up.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ttnpb.errors import TTNPBError
from ttnpb.planning.tasks import F_REF_Z
from ttnpb.sensor.layout import TAXEL_XY_MM

PARTS = ("level", "tilt", "shape")
MPC_RUNS = {"mpc_follow": "along the surface", "mpc_flat_path": "flat plane"}


def e1_parts(forces: np.ndarray, f_ref: float = F_REF_Z) -> np.ndarray:
    """(T, 3) the level, tilt and shape parts [sensor unit] of E1 per frame; forces (T, 24, 3)."""
    deviation = forces[:, :, 2] - f_ref  # (T, 24)
    level = deviation.mean(axis=1, keepdims=True)  # (T, 1)
    xy = TAXEL_XY_MM - TAXEL_XY_MM.mean(axis=0)  # (24, 2) centred, so the plane is orthogonal to the level
    coefficients, *_ = np.linalg.lstsq(xy, (deviation - level).T, rcond=None)  # (2, T)
    tilt = (xy @ coefficients).T  # (T, 24)
    shape = deviation - level - tilt  # (T, 24)
    n_taxels = deviation.shape[1]
    return np.stack([np.abs(level[:, 0]) * np.sqrt(n_taxels), np.linalg.norm(tilt, axis=1),
                     np.linalg.norm(shape, axis=1)], axis=1)


def run_figures(path: Path) -> dict[str, float]:
    """E_ave and the mean of each part after the run's warm-up, from a control log (.npz)."""
    try:
        with np.load(path) as log:
            forces = np.asarray(log["forces"])  # (T, 24, 3)
            warmup = int(json.loads(str(log["attrs"]))["warmup"])
    except (OSError, KeyError, ValueError) as err:
        raise TTNPBError(f"{path}: not a control log with forces and a warm-up ({err})") from None
    if forces.ndim != 3 or forces.shape[1:] != (24, 3) or len(forces) <= warmup:
        raise TTNPBError(f"{path}: forces of shape {forces.shape}, expected (T > {warmup}, 24, 3)")
    parts = e1_parts(forces[warmup:])  # (T', 3)
    e1 = np.sqrt((parts ** 2).sum(axis=1))  # (T',) equals task 1's E1
    return {"e_ave": float(e1.mean()), **{part: float(parts[:, i].mean()) for i, part in enumerate(PARTS)}}


def reference_log(study: Path, entry: dict) -> Path:
    """The flat sheet's task-1 run of the study: its own ``flat_mpc.npz``, or the control stage's log."""
    reference = entry.get("reference") or {}
    if reference.get("log") == "control stage":
        return study.parent / "control" / "runs" / f"task1_correct_seed{entry['seed']}.npz"
    return study / "flat_mpc.npz"


def read_study(path: Path) -> dict | None:
    """One seed's curved.json, or None for a summary over seeds (bench_curved.py's top-level file)."""
    try:
        entry = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise TTNPBError(f"{path}: unreadable ({err})") from None
    if not isinstance(entry, dict):
        raise TTNPBError(f"{path}: expected a JSON object")
    return entry if "seed" in entry or "reason" in entry else None


def study_figures(study: Path, entry: dict) -> dict[str, dict[str, dict[str, float]]]:
    """{sheet: {run: figures}} of one curved study folder (the one with curved.json)."""
    if "reason" in entry:
        raise TTNPBError(f"{study}: the curved study has no figures ({entry['reason']})")
    figures = {"flat": {"mpc_follow": run_figures(reference_log(study, entry))}}
    for shape in entry.get("shapes", {}):
        figures[shape] = {run: run_figures(study / shape / f"{run}.npz") for run in MPC_RUNS
                          if (study / shape / f"{run}.npz").is_file()}
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a reproduction's or bench_curved.py's output folder")
    parser.add_argument("--json", type=Path, help="also write every run's figures here")
    args = parser.parse_args(argv)
    try:
        studies = {path.parent: entry for path in sorted(args.run_dir.rglob("curved.json"))
                   if (entry := read_study(path)) is not None}
        if not studies:
            raise TTNPBError(f"{args.run_dir}: no curved study (no one seed's curved.json below it)")
        table = {str(study.relative_to(args.run_dir)): study_figures(study, entry)
                 for study, entry in studies.items()}
    except TTNPBError as err:
        print(f"curved_e1_parts: error: {err}", file=sys.stderr)
        return 2
    print("| study | sheet | path | E_ave | level | tilt | shape part | shape part / flat E_ave |")
    print("|---|---|---|---|---|---|---|---|")
    for name, sheets in table.items():
        flat = sheets["flat"]["mpc_follow"]["e_ave"]
        for sheet, runs in sheets.items():
            for run, f in runs.items():
                path = "flat sheet" if sheet == "flat" else MPC_RUNS[run]
                cells = " | ".join(f"{f[key]:.1f}" for key in ("e_ave", *PARTS))
                print(f"| {name} | {sheet} | {path} | {cells} | {f['shape'] / flat:.2f} |")
    if args.json:
        args.json.write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""What task 2's E_ave is made of: E2 frame by frame in every control run of a reproduction.

    PYTHONPATH=src .venv/bin/python scripts/task2_frames.py runs/demo [--task task2] [--json out.json]

For each replica's control runs of the task (``replica<r>/control/runs/<task>_<controller>_seed<k>.npz``,
or ``control/runs`` of a one-replica run folder) and each controller: E_ave (the mean of E2 over the
steps after the warm-up, what the claims judge), the median frame's E2, the share of E_ave's sum that
comes from the tenth of the frames with the smallest mean |F_y| (where the wiping direction reverses and
F_y passes through 0, E2 = Std(F_y) / mean |F_y| is a ratio of two small numbers), the task's own loss on
the measured forces (L_ave, what the planner minimises) and the mean applied f_ref_z. One line per
replica and controller, each figure per seed.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from ttnpb.errors import TTNPBError
from ttnpb.experiments.control import WARMUP_STEPS
from ttnpb.experiments.reproduce import replica_dirs
from ttnpb.planning.tasks import load_task

LOW_SHEAR_SHARE = 0.10  # the tenth of the frames with the smallest mean |F_y|
RUN_NAME = re.compile(r"^(?P<task>.+)_(?P<controller>[a-z]+)_seed(?P<seed>\d+)\.npz$")


def run_folders(run_dir: Path) -> list[Path]:
    """The control-run folders of a reproduction: one per replica, or the run's own."""
    replicas = [p / "control" / "runs" for p in replica_dirs(run_dir) if (p / "control" / "runs").is_dir()]
    if replicas:
        return replicas
    if (run_dir / "control" / "runs").is_dir():
        return [run_dir / "control" / "runs"]
    raise TTNPBError(f"{run_dir}: no control runs (expected replica<r>/control/runs or control/runs)")


def frame_figures(path: Path, task, warmup: int = WARMUP_STEPS) -> dict[str, float]:
    """The figures of one logged run (see the module docstring)."""
    with np.load(path) as log:
        forces = np.asarray(log["forces"])[warmup:]  # (T, 24, 3)
        inputs = np.asarray(log["inputs"])[warmup:]  # (T, 3)
    errors = np.array([task.evaluate(f) for f in forces])  # (T,)
    shear = np.abs(forces[:, :, 1]).mean(axis=1)  # (T,) mean |F_y|
    lowest = shear <= np.quantile(shear, LOW_SHEAR_SHARE)
    return {"e_ave": float(errors.mean()), "e_median": float(np.median(errors)),
            "low_shear_share": float(errors[lowest].sum() / errors.sum()),
            "loss_ave": float(np.mean([task.frame_loss(f) for f in forces])),
            "f_ref_z": float(inputs[:, 2].mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--task", default="task2", help="the task's name in the run files (default task2)")
    parser.add_argument("--json", type=Path, help="also write every run's figures here")
    args = parser.parse_args(argv)
    try:
        task = load_task(args.task)
        table: dict[str, dict[str, list[dict[str, float]]]] = {}
        for replica, folder in enumerate(run_folders(args.run_dir)):
            runs = sorted((m for p in folder.glob(f"{args.task}_*.npz") if (m := RUN_NAME.match(p.name))
                           and m["task"] == args.task), key=lambda m: (m["controller"], int(m["seed"])))
            if not runs:
                raise TTNPBError(f"{folder}: no runs of {args.task!r}")
            for match in runs:
                table.setdefault(str(replica), {}).setdefault(match["controller"], []).append(
                    {"seed": int(match["seed"]), **frame_figures(folder / match.string, task)})
    except (TTNPBError, OSError, KeyError, ValueError) as err:
        print(f"task2_frames: error: {err}", file=sys.stderr)
        return 2
    for replica, controllers in table.items():
        for controller, runs in controllers.items():
            cells = {key: " ".join(f"{r[key]:.4g}" for r in runs)
                     for key in ("e_ave", "e_median", "low_shear_share", "loss_ave", "f_ref_z")}
            low = f"share from the {LOW_SHEAR_SHARE:.0%} lowest-|F_y| frames {cells['low_shear_share']}"
            print(f"replica {replica} {controller:<9} E_ave {cells['e_ave']} | "
                  f"median E {cells['e_median']} | {low} | L_ave {cells['loss_ave']} | "
                  f"f_ref_z {cells['f_ref_z']}")
    if args.json:
        args.json.write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python3
"""Is Adaptive's gap to Correct the online PB's motion or its offset? Control runs with a fixed PB.

    PYTHONPATH=src .venv/bin/python scripts/adaptive_pb_offset.py runs/demo [--task 2] [--surface foam] \\
        [--jitter 0.01 --directions 8] [--workers 2] [--json out.json] [--figure out.png]

For each replica of a reproduction (``replica<r>/model/ttnpb.pt`` and the control stage's logs
``replica<r>/control/runs/task<k>_{adaptive,correct}_seed<s>.npz``; or a one-replica run folder) and each
seed of the task's Adaptive runs:

- Adaptive's and Correct's E_ave, read from the logs;
- the mean of Adaptive's online PB after the warm-up, and its distance to the surface's trained PB;
- **fixed at that mean**: E_ave of the same run (surface, task, seed, steps) with the PB held at that
  mean from the start. If it lands near Adaptive's E_ave, Adaptive's gap comes from where its PB sits, not
  from the PB moving while the planner plans with it;
- **Correct rerun**: the same with the surface's trained PB, which must give Correct's logged E_ave (the
  check that these runs are the control stage's);
- the PB that :func:`~ttnpb.model.recognition.fit_pb` fits offline to Correct's own log (the PB that
  best explains the closed-loop data under the model, whatever the estimator), its distance to the
  trained PB, and **fixed at the fit**: E_ave of the same run with that PB held. Far from the trained PB,
  an estimator that fits the data it sees while controlling lands off it, however well it fits.

With ``--jitter R``: also Correct with its PB moved by R in each of ``--directions`` directions
(R (cos θ, sin θ), θ evenly spaced), the same seed: the spread of E_ave under PB offsets far smaller than
any estimator's error, i.e. how much of a gap to Correct one seed's E_ave can show at all. Beside E_ave,
the moved runs record the E of each run's median frame, L_ave (the task's loss on the measured forces,
what the planner minimises) and the mean applied u after the warm-up, as Correct's rerun does: where E_ave
moved by far more than these, a few frames of E would move it (task 2's E2 is a ratio whose denominator
falls towards 0 where the stroke reverses); where these move with it, the control itself changed, and
the mean u says how (e.g. which press force f_ref_z the plan settled at).

Each (replica, seed) is a unit of work on ``--workers`` local processes. With ``--json out.json`` each
finished unit is also appended to ``out.units.jsonl`` at once, so an interrupted run keeps them and a
rerun with the same arguments runs only the missing ones. ``--figure`` plots each seed's E_ave of every
run above as a ratio to its Correct and, with ``--jitter``, each moved run's E_ave against its mean
f_ref_z.

The runs use the control stage's defaults (``WipeConfig()``, the simulator's defaults, the paper's planner);
a run folder made with other settings gives a Correct rerun unequal to the log, and the script says so.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ttnpb.errors import TTNPBError
from ttnpb.experiments.control import WARMUP_STEPS, ControlRun, run_control
from ttnpb.experiments.reproduce import replica_dirs
from ttnpb.model.checkpoint import load_model
from ttnpb.model.recognition import fit_pb

CHECK_TOLERANCE = 1e-6  # relative: the Correct rerun must give the logged E_ave to round-off


def replica_folders(run_dir: Path) -> list[Path]:
    """The folders with a model and control logs: each ``replica<r>``, or the run folder itself."""
    folders = replica_dirs(run_dir) or [run_dir]
    for folder in folders:
        if not (folder / "model" / "ttnpb.pt").is_file() or not (folder / "control" / "runs").is_dir():
            raise TTNPBError(f"{folder}: expected model/ttnpb.pt and control/runs (a reproduction's folder)")
    return folders


def fixed_pb_run(model, surface: str, task: int, pb: np.ndarray, steps: int, seed: int) -> ControlRun:
    """The control run (surface, task, seed, steps) with ``pb`` (2,) held fixed from the start."""
    spec = f"{float(pb[0])!r},{float(pb[1])!r}"  # exact: repr of a float reads back as the same float
    return run_control(model, surface, task, spec, steps=steps, seed=seed)


def seed_figures(model, folder: Path, task: int, surface: str, seed: int, jitter: float = 0.0,
                 directions: int = 8) -> dict[str, Any]:
    """The figures of one seed (see the module docstring)."""
    logs = {}
    for controller in ("adaptive", "correct"):
        path = folder / "control" / "runs" / f"task{task}_{controller}_seed{seed}.npz"
        with np.load(path) as log:
            logs[controller] = {k: np.asarray(log[k]) for k in ("forces", "positions", "inputs", "pbs")}
            logs[controller]["attrs"] = json.loads(str(log["attrs"]))
    steps = len(logs["adaptive"]["forces"])
    trained = model.pb_for_surface(surface)  # (2,)
    mean_pb = logs["adaptive"]["pbs"][WARMUP_STEPS:].mean(axis=0)  # (2,)
    fitted = fit_pb(model, logs["correct"]).pb  # (2,)
    angles = np.linspace(0.0, 2.0 * np.pi, directions, endpoint=False) if jitter else []
    moved = [fixed_pb_run(model, surface, task, trained + jitter * np.array([np.cos(a), np.sin(a)]), steps,
                          seed) for a in angles]
    rerun = fixed_pb_run(model, surface, task, trained, steps, seed)
    return {"seed": seed, "adaptive": logs["adaptive"]["attrs"]["e_ave"],
            "correct": logs["correct"]["attrs"]["e_ave"],
            "correct_rerun": rerun.e_ave, "correct_median": rerun.e_median, "correct_loss": rerun.loss_ave,
            "correct_input": rerun.input_ave,
            "fixed_at_adaptive_mean": fixed_pb_run(model, surface, task, mean_pb, steps, seed).e_ave,
            "fixed_at_fit_to_correct_log": fixed_pb_run(model, surface, task, fitted, steps, seed).e_ave,
            "adaptive_mean_pb_distance": float(np.linalg.norm(mean_pb - trained)),
            "fit_to_correct_log_distance": float(np.linalg.norm(fitted - trained)),
            "adaptive_mean_pb": mean_pb.tolist(), "fit_to_correct_log": fitted.tolist(),
            "jittered": [run.e_ave for run in moved], "jittered_median": [run.e_median for run in moved],
            "jittered_loss": [run.loss_ave for run in moved],
            "jittered_input": [run.input_ave for run in moved]}


def _seed_unit(unit: tuple[str, int, str, int, float, int]) -> dict[str, Any]:
    """One (replica folder, task, surface, seed, jitter, directions) unit: its figures, in a worker."""
    folder, task, surface, seed, jitter, directions = unit
    torch.set_num_threads(1)
    model = load_model(Path(folder) / "model" / "ttnpb.pt")
    return seed_figures(model, Path(folder), task, surface, seed, jitter, directions)


def _line(replica: str, row: dict[str, Any], surface: str, jitter: float) -> str:
    same = abs(row["correct_rerun"] - row["correct"]) <= CHECK_TOLERANCE * abs(row["correct"])
    return (f"{replica} seed {row['seed']}: E_ave Correct {row['correct']:.4g}"
            f"{'' if same else ' (RERUN DIFFERS: ' + format(row['correct_rerun'], '.4g') + ')'}, "
            f"Adaptive {row['adaptive']:.4g}, fixed at Adaptive's mean PB "
            f"{row['fixed_at_adaptive_mean']:.4g}; "
            f"that PB {row['adaptive_mean_pb_distance']:.3f} from {surface}'s trained PB; the PB fitted to "
            f"Correct's log {row['fit_to_correct_log_distance']:.3f} from it, fixed there "
            f"{row['fixed_at_fit_to_correct_log']:.4g}"
            + (f"; Correct's PB moved by {jitter}: {min(row['jittered']):.4g}–{max(row['jittered']):.4g} "
               f"(median {np.median(row['jittered']):.4g}); over Correct's: E_ave "
               f"{_ratio_range(row['jittered'], row['correct'])}, median frame "
               f"{_ratio_range(row['jittered_median'], row['correct_median'])}, L_ave "
               f"{_ratio_range(row['jittered_loss'], row['correct_loss'])}; mean f_ref_z Correct "
               f"{row['correct_input'][2]:.0f}, moved {_f_ref_z(row['jittered_input'], row['jittered'])}"
               if row["jittered"] else ""))


def _f_ref_z(inputs: list[list[float]], e_aves: list[float]) -> str:
    """Each moved run's mean f_ref_z with its E_ave, by f_ref_z."""
    pairs = sorted((u[2], e) for u, e in zip(inputs, e_aves, strict=True))
    return ", ".join(f"{f:.0f} ({e:.4g})" for f, e in pairs)


def press_force_summary(results: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Lines on the moved runs: per replica, the range of the mean f_ref_z their plans settled at and of
    their E_ave, median frame and L_ave over Correct's; then the share of the moved runs' E_ave variance
    within each seed that a quadratic in that f_ref_z accounts for (fitted per seed with 3 distinct
    forces or more)."""
    lines, residual, total = [], 0.0, 0.0
    for replica, rows in results.items():
        rows = [row for row in rows if row["jittered"]]
        if not rows:
            continue
        force = [u[2] for row in rows for u in row["jittered_input"]]
        lines.append(f"{replica}: moved runs' mean f_ref_z {min(force):.0f}–{max(force):.0f} (Correct "
                     f"{', '.join(format(row['correct_input'][2], '.0f') for row in rows)}); over Correct's: "
                     f"E_ave {_pooled_range(rows, 'jittered', 'correct')}, median frame "
                     f"{_pooled_range(rows, 'jittered_median', 'correct_median')}, L_ave "
                     f"{_pooled_range(rows, 'jittered_loss', 'correct_loss')}")
        for row in rows:
            f, e = np.array([u[2] for u in row["jittered_input"]]), np.array(row["jittered"])
            if len(np.unique(f)) >= 3:  # a quadratic needs 3 distinct forces
                residual += float(np.sum((e - np.polyval(np.polyfit(f, e, 2), f)) ** 2))
                total += float(np.sum((e - e.mean()) ** 2))
    if total > 0:
        lines.append(f"a quadratic in the mean f_ref_z accounts for {1 - residual / total:.2f} of the moved "
                     "runs' E_ave variance within seeds")
    return lines


def _pooled_range(rows: list[dict[str, Any]], key: str, reference: str) -> str:
    """The range of ``row[key]`` over ``row[reference]`` pooled over the rows (seeds) of a replica."""
    return _range_text([value / row[reference] for row in rows for value in row[key]], digits=2)


def _ratio_range(values: list[float], reference: float) -> str:
    return _range_text([value / reference for value in values], digits=3)


def _range_text(ratios: list[float], digits: int) -> str:
    return f"{min(ratios):.{digits}f}–{max(ratios):.{digits}f}"


def plot_ratios(results: dict[str, list[dict[str, Any]]], path: Path, task: int, jitter: float) -> None:
    """Left: per replica and seed, each run's E_ave over that seed's Correct (see the module docstring).
    Right (with ``jitter``): each moved run's E_ave against the mean f_ref_z its plan applied, by replica,
    with Correct's runs: whether E_ave follows the press force the plan settles at."""
    from ttnpb.plotting import pyplot

    plt = pyplot()
    moved = any(row["jittered"] for rows in results.values() for row in rows)
    figure, panels = plt.subplots(1, 2 if moved else 1, figsize=(12.5 if moved else 7.5, 3.8),
                                  constrained_layout=True, squeeze=False)
    axes = panels[0, 0]
    labels = []
    for x, (replica, row) in enumerate((r, row) for r, rows in results.items() for row in rows):
        labels.append(f"{replica[7:] or replica}/{row['seed']}")
        correct = row["correct"]
        first = x == 0  # label each kind of marker once
        if row["jittered"]:
            axes.scatter([x] * len(row["jittered"]), np.array(row["jittered"]) / correct, s=12, color="grey",
                         label=f"Correct's PB moved by {jitter}" if first else None)
        axes.scatter(x, row["adaptive"] / correct, marker="x", color="C3",
                     label="Adaptive" if first else None)
        axes.scatter(x, row["fixed_at_adaptive_mean"] / correct, marker="^", facecolor="none",
                     edgecolor="C0", label="fixed at Adaptive's mean PB" if first else None)
        axes.scatter(x, row["fixed_at_fit_to_correct_log"] / correct, marker="s", facecolor="none",
                     edgecolor="C2", label="fixed at the PB fitted to Correct's log" if first else None)
    axes.axhline(1.0, color="black", linewidth=0.8)
    axes.axhline(1.1, color="black", linewidth=0.8, linestyle=":")
    axes.set_xticks(range(len(labels)), labels)
    axes.set_xlabel("replica / seed")
    axes.set_ylabel("E_ave / Correct's E_ave")
    axes.set_title(f"task {task}: E_ave with the PB held off the trained PB")
    axes.legend(fontsize=7)
    if moved:
        axes = panels[0, 1]
        for index, (replica, rows) in enumerate(results.items()):
            color = f"C{index}"
            axes.scatter([u[2] for row in rows for u in row["jittered_input"]],
                         [e for row in rows for e in row["jittered"]], s=12, color=color,
                         label=f"{replica}: Correct's PB moved by {jitter}")
            axes.scatter([row["correct_input"][2] for row in rows], [row["correct"] for row in rows],
                         marker="*", s=70, color=color, edgecolor="black", linewidth=0.5,
                         label=f"{replica}: Correct")
        axes.set_xlabel("mean f_ref_z applied after the warm-up [sensor unit]")
        axes.set_ylabel("E_ave")
        axes.set_title(f"task {task}: E_ave against the press force the plan settled at")
        axes.legend(fontsize=7)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _run_units(units: list[tuple], workers: int, log: Path | None) -> dict[int, dict[str, Any]]:
    """{index into units: figures}; with ``log``, each finished unit is appended to it at once and the
    units already there are not run again (:func:`~ttnpb.execution.finished_units`)."""
    from ttnpb.execution import finished_units, make_executor

    keys = [json.dumps(unit) for unit in units]
    done = finished_units(log) if log is not None else {}
    # a unit logged by an older version of this script lacks the newer figures: it runs again
    done = {key: row for key, row in done.items() if {"correct_input", "jittered_input"} <= set(row)}
    rows = {i: done[key] for i, key in enumerate(keys) if key in done}
    todo = [i for i in range(len(units)) if i not in rows]
    with contextlib.ExitStack() as stack:
        handle = stack.enter_context(log.open("a")) if log is not None else None
        for index, row in make_executor(workers).as_completed(_seed_unit, [units[i] for i in todo]):
            rows[todo[index]] = row
            if handle is not None:
                handle.write(json.dumps({"unit": keys[todo[index]], "record": row}) + "\n")
                handle.flush()
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--task", type=int, default=2, help="task number (default 2)")
    parser.add_argument("--surface", default="foam", help="the control stage's surface (default foam)")
    parser.add_argument("--jitter", type=float, default=0.0, metavar="R",
                        help="also run Correct with its PB moved by R (PB units) in --directions directions")
    parser.add_argument("--directions", type=int, default=8, help="directions of --jitter (default 8)")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (default 1)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures to this JSON file")
    parser.add_argument("--figure", type=Path, default=None, help="plot the ratios to Correct (PNG)")
    args = parser.parse_args(argv)
    if args.jitter < 0 or args.directions < 1 or args.workers < 1:
        print(f"adaptive_pb_offset: --jitter {args.jitter}, --directions {args.directions}, --workers "
              f"{args.workers}: expected >= 0, >= 1 and >= 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        units = []
        for folder in replica_folders(args.run_dir):
            seeds = sorted(int(p.stem.rsplit("seed", 1)[1]) for p in
                           (folder / "control" / "runs").glob(f"task{args.task}_adaptive_seed*.npz"))
            if not seeds:
                raise TTNPBError(f"{folder / 'control' / 'runs'}: no task{args.task}_adaptive_seed*.npz")
            units += [(str(folder), args.task, args.surface, s, args.jitter, args.directions) for s in seeds]
        log = None if args.json is None else args.json.with_suffix(".units.jsonl")
        rows = _run_units(units, args.workers, log)
    except (TTNPBError, OSError, KeyError) as err:
        print(f"adaptive_pb_offset: {err}", file=sys.stderr)
        return 1
    results: dict[str, list[dict[str, Any]]] = {}
    for index, unit in enumerate(units):  # in the order of the units, whatever order they finished in
        results.setdefault(Path(unit[0]).name, []).append(rows[index])
        print(_line(Path(unit[0]).name, rows[index], args.surface, args.jitter))
    for line in press_force_summary(results):
        print(line)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    if args.figure is not None:
        plot_ratios(results, args.figure, args.task, args.jitter)
    return 0


if __name__ == "__main__":
    sys.exit(main())

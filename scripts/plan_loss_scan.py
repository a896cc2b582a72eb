#!/usr/bin/env python3
"""Where can the plan settle? The planner's predicted task loss along one input, scanned during its own
closed-loop runs with the PB held fixed.

    PYTHONPATH=src .venv/bin/python scripts/plan_loss_scan.py MODEL.pt --task 2 --seed 1 \\
        [--input f_ref_z] [--surface foam] [--jitter 0.01 --directions 8] [--at 30,50,70,90,110,130] \\
        [--points 81] [--simulate 6] [--json scan.json]

For the surface's trained PB and, with ``--jitter R``, that PB moved by R in each of ``--directions``
directions (as ``adaptive_pb_offset.py`` moves it), the script makes the control stage's fixed-PB run
(the same robot, seed, planner and policy as ``run_control``, so its E_ave is that run's) and, at each
step of ``--at``, evaluates the planner's loss (what the MPC minimises, from that step's F_t, x_t, LSTM
state and PB) for ``--points`` values of one input (``--input``, default the task's key input) over its
whole range, held over the horizon, the other inputs as the step's plan has them. It prints, per run,
E_ave, the mean applied value of that input after the warm-up and, per scanned step, the applied value,
the scan's local minima and its lowest point, and counts the steps whose lowest point is an end of the
input's range. A loss with two basins (an interior minimum and an end of the range) whose depths the PB
reorders lets a small PB move send the warm-started descent of the plan (the paper's 3 line-search
iterations a step, which only go downhill from the last plan) to another press force.

``--simulate K`` asks whether the simulator agrees: at each scanned step, for K of the scanned values
evenly over the range, the run is replayed up to that step and the step's plan, with the input held at
the value, is applied over the horizon; the task's objective on the measured forces sits beside the
model's. The script prints, per run, at how many steps the two pick the same lowest value and at how many
the simulator's lowest is the top of the range.

With ``--json scan.json`` each finished run is also appended to ``scan.units.jsonl`` at once, so an
interrupted scan keeps them and a rerun with the same arguments makes only the missing ones.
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

from ttnpb.config import WipeConfig
from ttnpb.control.loop import run_wipe
from ttnpb.errors import TTNPBError
from ttnpb.execution import finished_units
from ttnpb.experiments.control import WARMUP_STEPS
from ttnpb.model.checkpoint import load_model
from ttnpb.planning.policies import make_policy
from ttnpb.planning.tasks import INPUT_NAMES, load_task
from ttnpb.robot.factory import create_robot
from ttnpb.robot.surface import surface_ref


def local_minima(values: np.ndarray, grid: np.ndarray) -> list[float]:
    """The grid points (N,) where ``values`` (N,) is below both neighbours (interior points only)."""
    inner = (values[1:-1] < values[:-2]) & (values[1:-1] < values[2:])
    return [float(g) for g in grid[1:-1][inner]]


class ScanningPolicy:
    """The MPC policy, unchanged, that also scans its own loss along ``key`` at the steps of ``at``."""

    def __init__(self, policy, key: int, at: set[int], points: int) -> None:
        self.policy, self.key, self.at = policy, key, at
        scaler = policy.scaler
        low, high = scaler.low_np[key], scaler.high_np[key]
        self.grid = np.linspace(low, high, points)  # (points,) the key input [its unit]
        self.scans: list[dict[str, Any]] = []

    def reset(self, obs) -> None:
        self.policy.reset(obs)

    def __call__(self, step: int, obs) -> np.ndarray:
        u = self.policy(step, obs)
        if step in self.at:
            plan = self.policy.solution  # (H, 3) scaled, the sequence just optimised
            sequences = plan[None].repeat(len(self.grid), 1, 1).clone()  # (points, H, 3)
            physical = torch.zeros(len(self.grid), 3, dtype=plan.dtype)
            physical[:, self.key] = torch.as_tensor(self.grid, dtype=plan.dtype)
            sequences[:, :, self.key] = self.policy.scaler.scale(physical)[:, None, self.key]
            with torch.no_grad():
                losses = self.policy.sequence_loss(obs)(sequences).numpy()  # (points,)
            lowest = int(np.argmin(losses))
            self.scans.append({"step": step, "applied": float(u[self.key]), "losses": losses.tolist(),
                               "local_minima": local_minima(losses, self.grid),
                               "lowest": float(self.grid[lowest]),
                               "lowest_at": ("low end" if lowest == 0 else
                                             "high end" if lowest == len(losses) - 1 else "inside")})
        return u


class BranchPolicy:
    """The MPC policy until step ``at``; from there, for the horizon, the plan it made at ``at`` with input
    ``key`` held at ``value`` [its unit]: what the scan's model loss at ``value`` predicts, done."""

    def __init__(self, policy, key: int, at: int, value: float) -> None:
        self.policy, self.key, self.at, self.value = policy, key, at, value
        self.held: torch.Tensor | None = None  # (H, 3) scaled

    def reset(self, obs) -> None:
        self.policy.reset(obs)

    def __call__(self, step: int, obs) -> np.ndarray:
        if step < self.at:
            return self.policy(step, obs)
        if step == self.at:
            self.policy(step, obs)  # the same plan as the scanned run's (the run is deterministic)
            held = self.policy.solution.clone()  # (H, 3)
            physical = torch.zeros(1, 3, dtype=held.dtype)
            physical[0, self.key] = self.value
            held[:, self.key] = self.policy.scaler.scale(physical)[0, self.key]
            self.held = held
        row = self.held[min(step - self.at, len(self.held) - 1)]
        return self.policy.scaler.clip(self.policy.scaler.unscale(row).numpy().astype(np.float64))


def _fixed_pb_run(model, surface: str, task, pb: np.ndarray, steps: int, seed: int, policy_of):
    """The records of the fixed-PB run with ``policy_of(mpc_policy)`` as its input policy."""
    wipe_config = WipeConfig()
    policy = policy_of(make_policy(model, task, pb, None, None, wipe_config, "paper", None))
    with create_robot("sim", surface=surface_ref(surface, simulated=True)) as robot:
        return policy, run_wipe(robot, policy, steps, wipe_config, seed=seed).records


def scan_run(model, surface: str, task_spec: int | str, pb: np.ndarray, steps: int, seed: int,
             at: set[int], points: int, key: int | None = None, simulate: int = 0) -> dict[str, Any]:
    """One fixed-PB control run as :func:`~ttnpb.experiments.control.run_control` makes it, scanned
    along input ``key`` (index into u; None: the task's key input). With ``simulate`` K: at each scanned
    step also the simulator's value of the planner's loss (the task's objective on the measured forces
    of the horizon, the same held sequence) at K of the scan's values, evenly over the range, each from
    a rerun of the run up to that step (:class:`BranchPolicy`)."""
    task = load_task(task_spec)
    key = task.key_input if key is None else key
    scanning, records = _fixed_pb_run(model, surface, task, pb, steps, seed,
                                      lambda mpc: ScanningPolicy(mpc, key, at, points))
    errors = np.array([task.evaluate(record.forces) for record in records])  # (T,)
    applied = np.array([record.u[key] for record in records])  # (T,)
    after = slice(WARMUP_STEPS, None) if len(applied) > WARMUP_STEPS else slice(None)  # as ControlRun
    for scan in scanning.scans if simulate else []:
        chosen = np.unique(np.linspace(0, points - 1, simulate).round().astype(int))  # grid indices
        t, simulated = scan["step"], []
        for index in chosen:
            branch, branch_records = _fixed_pb_run(
                model, surface, task, pb, t + 1 + scanning.policy.planner.horizon, seed,
                lambda mpc, v=float(scanning.grid[index]), t=t: BranchPolicy(mpc, key, t, v))
            measured = np.stack([r.forces for r in branch_records[t + 1:]])  # (H, 24, 3)
            with torch.no_grad():
                value = task.objective(torch.as_tensor(measured, dtype=branch.held.dtype)[None],
                                       branch.held[None])
            simulated.append(float(value[0]))
        scan["simulated"] = {"values": [float(scanning.grid[i]) for i in chosen], "simulator": simulated,
                             "model": [scan["losses"][i] for i in chosen]}
    return {"pb": [float(v) for v in pb], "e_ave": float(np.mean(errors[after])),
            "mean_applied": float(np.mean(applied[after])),
            "input": INPUT_NAMES[key], "scans": scanning.scans}


def _line(name: str, run: dict[str, Any]) -> str:
    ends = {end: sum(scan["lowest_at"] == end for scan in run["scans"]) for end in ("low end", "high end")}
    steps = "; ".join(f"step {s['step']}: applied {s['applied']:.0f}, minima "
                      f"{', '.join(format(m, '.0f') for m in s['local_minima']) or '-'}, "
                      f"lowest {s['lowest']:.0f}" for s in run["scans"])
    line = (f"{name}: E_ave {run['e_ave']:.4g}, mean {run['input']} {run['mean_applied']:.0f}; "
            f"the lowest point at the range's high end at {ends['high end']} and its low end at "
            f"{ends['low end']} of {len(run['scans'])} scanned steps; {steps}")
    branched = [scan["simulated"] for scan in run["scans"] if "simulated" in scan]
    if branched:
        agree = sum(b["values"][int(np.argmin(b["model"]))] == b["values"][int(np.argmin(b["simulator"]))]
                    for b in branched)
        top = sum(int(np.argmin(b["simulator"])) == len(b["values"]) - 1 for b in branched)
        line += (f"; simulated at {len(branched[0]['values'])} values: the model and the simulator pick the "
                 f"same lowest value at {agree} of {len(branched)} steps, the simulator's lowest is the "
                 f"range's high end at {top}; " + "; ".join(
                     f"step {scan['step']}: simulator " + ", ".join(f"{v:.0f} {x:.3g}" for v, x in zip(
                         scan["simulated"]["values"], scan["simulated"]["simulator"], strict=True))
                     + " / model " + ", ".join(f"{x:.3g}" for x in scan["simulated"]["model"])
                     for scan in run["scans"] if "simulated" in scan))
    return line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--surface", default="foam",
                        help="the trained surface whose PB is held, and the simulated one (default foam)")
    parser.add_argument("--task", default="2", help="task number or module:NAME (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="the run's seed (default 0)")
    parser.add_argument("--input", choices=INPUT_NAMES, default=None,
                        help="the input scanned (default: the task's key input)")
    parser.add_argument("--steps", type=int, default=150, help="control steps (default 150)")
    parser.add_argument("--jitter", type=float, default=0.0, metavar="R",
                        help="also the trained PB moved by R in --directions directions")
    parser.add_argument("--directions", type=int, default=8, help="directions of --jitter (default 8)")
    parser.add_argument("--at", default="30,50,70,90,110,130", help="steps to scan at (comma-separated)")
    parser.add_argument("--points", type=int, default=81, help="values of the key input scanned (default 81)")
    parser.add_argument("--simulate", type=int, default=0, metavar="K",
                        help="also the simulator's value of the loss at K of the scanned values (default 0)")
    parser.add_argument("--json", type=Path, default=None, help="write the runs and their scans to this file")
    args = parser.parse_args(argv)
    try:
        at = {int(step) for step in args.at.split(",")}
    except ValueError:
        print(f"plan_loss_scan: --at {args.at!r}: expected steps separated by commas", file=sys.stderr)
        return 2
    if (args.jitter < 0 or args.directions < 1 or args.points < 3 or args.steps < 1 or args.simulate < 0
            or not all(0 <= step < args.steps for step in at)):
        print(f"plan_loss_scan: --jitter {args.jitter}, --directions {args.directions}, --points "
              f"{args.points}, --simulate {args.simulate}, --at {args.at}: expected >= 0, >= 1, >= 3, >= 0 "
              "and steps from 0 to --steps - 1", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        model = load_model(args.model)
        trained = model.pb_for_surface(args.surface)  # (2,)
        angles = np.linspace(0.0, 2.0 * np.pi, args.directions, endpoint=False) if args.jitter else []
        moved = {f"moved {a:.2f} rad": trained + args.jitter * np.array([np.cos(a), np.sin(a)])
                 for a in angles}
        pbs = {"trained": trained, **moved}
        task = int(args.task) if args.task.isdigit() else args.task
        key = None if args.input is None else INPUT_NAMES.index(args.input)
        log = None if args.json is None else args.json.with_suffix(".units.jsonl")
        done = finished_units(log) if log is not None else {}
        runs = {}
        with contextlib.ExitStack() as stack:
            handle = stack.enter_context(log.open("a")) if log is not None else None
            for name, pb in pbs.items():
                unit = json.dumps([str(args.model), args.surface, args.task, [float(v) for v in pb],
                                   args.steps, args.seed, sorted(at), args.points, key, args.simulate])
                if unit not in done:  # each finished run is logged at once: a rerun skips it
                    done[unit] = scan_run(model, args.surface, task, pb, args.steps, args.seed, at,
                                          args.points, key, args.simulate)
                    if handle is not None:
                        handle.write(json.dumps({"unit": unit, "record": done[unit]}) + "\n")
                        handle.flush()
                runs[name] = done[unit]
        for name, run in runs.items():
            print(_line(name, run))
        if args.json is not None:
            args.json.write_text(json.dumps(runs, indent=1))
    except (TTNPBError, OSError) as err:
        print(f"plan_loss_scan: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Does a model know what an input does? Its predicted task loss for a few held inputs against the
simulator's, from the same state.

    .venv/bin/python scripts/check_input_effect.py --model runs/demo/replica0/model/ttnpb.pt --surface foam

How: the simulator runs a start input (default the constant (0, 0, 50)) for ``--before`` steps; from the
state it reached, each candidate input is held for ``--horizon`` steps (the MPC's N_step), once in the
simulator (the same seed, so everything up to the switch is identical) and once in the model (its LSTM
state warmed up, teacher forced, over the same ``--before`` steps, the PB of ``--pb``, x held, as the MPC
rolls it out). Both losses are the task's loss on F_{t+1}..F_{t+H} (without the smoothing term). The
MPC can only use an input whose effect the model predicts: a model whose column is flat where the
simulator's changes gives the planner no gradient for that input.

``--grid "τr values/τp values/f values"`` holds every combination (e.g. the task-3 landscape
``--grid "-50,-25,0,25,50/-50,-25,0,25,50/50,100,200"``); ``--pb all`` gives the model's column for
each trained surface's PB (and p = 0), so one sees what the PB changes in the predicted loss surface;
``--json FILE`` writes the table with each column's best input and the Spearman correlation of each
model column with the simulator's.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from ttnpb.control.loop import run_wipe
from ttnpb.model.checkpoint import load_model
from ttnpb.model.features import PositionFeatureError, require_xyz
from ttnpb.planning.tasks import load_task
from ttnpb.robot.factory import create_robot

CANDIDATES = ((0.0, 0.0, 50.0), (-50.0, 0.0, 50.0), (50.0, 0.0, 50.0), (0.0, -50.0, 50.0),
              (0.0, 50.0, 50.0), (0.0, 0.0, 100.0))


class _SwitchAt:
    """The input policy: ``start`` until step ``at``, then ``after``."""

    def __init__(self, start: np.ndarray, after: np.ndarray, at: int) -> None:
        self.start, self.after, self.at = start, after, at

    def reset(self, obs) -> None:
        pass

    def __call__(self, step: int, obs) -> np.ndarray:
        return self.after if step >= self.at else self.start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="model file from ttnpb train")
    parser.add_argument("--surface", default="foam", help="simulated surface (default foam)")
    parser.add_argument("--pb", default=None,
                        help="trained surface whose PB the model uses (default --surface); 'all': one "
                             "column per trained surface and one for p = 0")
    parser.add_argument("--task", default="3", help="task whose loss is compared (default 3)")
    parser.add_argument("--start", default="0,0,50", help="input before the switch (default 0,0,50)")
    parser.add_argument("--before", type=int, default=60, help="steps before the switch (default 60)")
    parser.add_argument("--horizon", type=int, default=4, help="steps each candidate is held (default 4)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    parser.add_argument("--candidates", default=None,
                        help="held inputs to compare, 'a,b,c;d,e,f' (default: 0 and ±50 on each τ at "
                             "f_ref_z 50, and f_ref_z 100)")
    parser.add_argument("--grid", default=None,
                        help="every combination of 'τr,../τp,../f,..' as the candidates (overrides "
                             "--candidates)")
    parser.add_argument("--json", default=None, help="write the table and its summary to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model)
    try:  # it builds x_t from the hand position alone
        require_xyz(model.network.config, "scripts/check_input_effect.py")
    except PositionFeatureError as err:
        raise SystemExit(f"check_input_effect: {err}") from None
    task = load_task(args.task)
    start = np.array([float(v) for v in args.start.split(",")])
    candidates = CANDIDATES
    if args.candidates is not None:
        try:
            candidates = [tuple(float(v) for v in c.split(",")) for c in args.candidates.split(";")]
        except ValueError:
            parser.error(f"--candidates {args.candidates!r}: expected numbers like '0,0,200;-30,0,200'")
        if any(len(c) != 3 for c in candidates):
            parser.error(f"--candidates {args.candidates!r}: each input needs 3 values (τ_roll, τ_pitch, f)")
    if args.grid is not None:
        try:
            axes = [[float(v) for v in part.split(",")] for part in args.grid.split("/")]
        except ValueError:
            parser.error(f"--grid {args.grid!r}: expected numbers like '-50,0,50/-50,0,50/50,200'")
        if len(axes) != 3:
            parser.error(f"--grid {args.grid!r}: expected 3 lists separated by '/' (τ_roll, τ_pitch, f)")
        candidates = list(itertools.product(*axes))
    n_pb = model.network.config.n_pb
    if args.pb == "all" and model.uses_pb:
        pbs = {s: model.pb_for_surface(s) for s in model.surfaces} | {"p=0": np.zeros(n_pb)}
    elif model.uses_pb:
        pbs = {args.pb or args.surface: model.pb_for_surface(args.pb or args.surface)}
    else:
        pbs = {"no PB": np.zeros(n_pb)}
    pb = torch.tensor(np.stack(list(pbs.values())), dtype=torch.float32)  # (P, n_pb)
    steps = args.before + args.horizon + 1

    def simulate(after: np.ndarray) -> list:
        robot = create_robot("sim", surface=args.surface)
        robot.connect()
        try:
            return run_wipe(robot, _SwitchAt(start, after, args.before), steps, seed=args.seed).records
        finally:
            robot.disconnect()

    history = simulate(start)
    forces = torch.tensor(np.stack([r.forces.reshape(72) for r in history]), dtype=torch.float32)[None]
    position = torch.tensor(np.stack([r.hand_position for r in history]), dtype=torch.float32)[None]
    inputs = torch.tensor(np.stack([r.u for r in history]), dtype=torch.float32)[None]
    t, h = args.before, args.horizon
    n = len(pbs)
    with torch.no_grad():  # one warm-up per PB, the same measured history
        _, state = model.network(forces[:, :t].expand(n, -1, -1), position[:, :t].expand(n, -1, -1),
                                 inputs[:, :t].expand(n, -1, -1), pb)
    print(f"{task.name} loss over {h} steps from step {t} on {args.surface} (start input {args.start}):")
    print(f"{'held input u':<26}{'simulator':>12}" + "".join(f"{name:>12}" for name in pbs))
    rows = []
    for candidate in candidates:
        u = np.asarray(candidate)
        records = simulate(u)
        measured = torch.tensor(np.stack([r.forces for r in records[t + 1 : t + 1 + h]]),
                                dtype=torch.float32)[None]  # (1, H, 24, 3) F_{t+1}..F_{t+H}
        u_seq = torch.tensor(u, dtype=torch.float32)[None, None].expand(n, h, 3)
        with torch.no_grad():
            predicted, _ = model.network.rollout(forces[:, t].expand(n, -1),
                                                 position[:, t : t + 1].expand(n, h, 3), u_seq, pb, state)
        true_loss = float(task.loss(measured, u_seq[:1]))
        model_losses = task.loss(predicted.reshape(n, h, 24, 3), u_seq).tolist()  # (P,)
        rows.append({"u": [float(v) for v in u], "simulator": true_loss,
                     "model": dict(zip(pbs, model_losses, strict=True))})
        print(f"{str(tuple(float(v) for v in u)):<26}{true_loss:>12.3f}"
              + "".join(f"{value:>12.3f}" for value in model_losses))
    summary = {"simulator_best": min(rows, key=lambda r: r["simulator"])["u"]}
    true_column = [r["simulator"] for r in rows]
    for name in pbs:
        column = [r["model"][name] for r in rows]
        best = rows[int(np.argmin(column))]
        summary[name] = {"best": best["u"], "simulator_loss_at_best": best["simulator"],
                         "spearman_with_simulator": float(spearmanr(column, true_column).statistic)
                         if len(rows) > 2 else float("nan")}
        print(f"{name}: best {tuple(best['u'])} (simulator there {best['simulator']:.3f}), Spearman with "
              f"the simulator {summary[name]['spearman_with_simulator']:.2f}")
    print(f"simulator: best {tuple(summary['simulator_best'])}, loss {min(true_column):.3f}")
    if len(pbs) > 1:
        spread = [float(np.ptp(list(r["model"].values()))) for r in rows]
        print(f"spread of the model's loss across the PBs: median {np.median(spread):.3f}, max "
              f"{np.max(spread):.3f} (the simulator's own range over the inputs {np.ptp(true_column):.3f})")
    if args.json is not None:
        table = {"args": vars(args), "pbs": {k: v.tolist() for k, v in pbs.items()}, "rows": rows,
                 "summary": summary}
        Path(args.json).write_text(json.dumps(table, indent=1))

if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Where does an online PB go while controlling, and why? Fit of the PBs to a control run's own data.

    PYTHONPATH=src .venv/bin/python scripts/online_pb_fit.py --model runs/demo/replica0/model/ttnpb.pt \\
        runs/demo/control/runs/task2_adaptive_seed0.npz [more .npz ...]

For each control log (``ttnpb control`` / the control stage: forces, positions, inputs and the PB used
at each step): the online PB at the end, in the PCA plane of the trained PBs (PC1, PC2) beside the
trained surfaces' range on each axis, and the model's one-step prediction error over the logged steps
after the warm-up (teacher forced from the log's start, the MSE in normalised units the PB estimator
minimises) with each trained surface's PB, with p = 0 and with the run's final online PB. An online PB
that fits the run's data better than the run surface's trained PB shows the estimator doing its job on
a model that mispredicts under the run's inputs (they differ from the random walk it was trained on);
one outside the trained PBs' range on PC2 sits where no training trial constrained the network.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from ttnpb.experiments.evaluation import pb_pca, project_pbs
from ttnpb.model.checkpoint import load_model
from ttnpb.model.features import PositionFeatureError, require_xyz


def one_step_error(model, log: dict[str, np.ndarray], pb: np.ndarray, start: int) -> float:
    """MSE (normalised by the force std) of the one-step predictions F_{t+1} over steps start.. of the log."""
    forces = torch.tensor(log["forces"].reshape(len(log["forces"]), 72), dtype=torch.float32)[None]
    positions = torch.tensor(log["positions"], dtype=torch.float32)[None]
    inputs = torch.tensor(log["inputs"], dtype=torch.float32)[None]
    p = torch.tensor(pb, dtype=torch.float32)[None]
    with torch.no_grad():
        predicted, _ = model.network(forces[:, :-1], positions[:, :-1], inputs[:, :-1], p)  # (1, T-1, 72)
    std = model.network.normalizer.force_std
    squared = ((predicted - forces[:, 1:]) / std).pow(2).mean(-1)[0]  # (T-1,)
    return float(squared[start:].mean())


def window_errors(model, log: dict[str, np.ndarray], pbs: dict[str, np.ndarray], window: int,
                  start: int) -> dict[str, np.ndarray]:
    """The PB estimator's own loss at each step t >= start: the one-step MSE over the last ``window``
    transitions from the zero LSTM state, with each fixed PB of ``pbs`` and with the online PB of step t.
    -> {name: (S,)}."""
    n = len(log["forces"])
    forces = torch.tensor(log["forces"].reshape(n, 72), dtype=torch.float32)
    positions = torch.tensor(log["positions"], dtype=torch.float32)
    inputs = torch.tensor(log["inputs"], dtype=torch.float32)
    std = model.network.normalizer.force_std
    steps = range(max(start, window), n)
    # windows of transitions t-window .. t-1 -> targets t-window+1 .. t, one batch row per step
    rows = [slice(t - window, t) for t in steps]
    f = torch.stack([forces[r] for r in rows])  # (S, W, 72)
    x = torch.stack([positions[r] for r in rows])
    u = torch.stack([inputs[r] for r in rows])
    target = torch.stack([forces[t - window + 1 : t + 1] for t in steps])
    candidates = {**pbs, "online (that step)": np.stack([log["pbs"][t] for t in steps])}
    result = {}
    for name, pb in candidates.items():
        p = torch.as_tensor(np.broadcast_to(pb, (len(rows), pb.shape[-1])).copy(), dtype=torch.float32)
        with torch.no_grad():
            predicted, _ = model.network(f, x, u, p)
        result[name] = ((predicted - target) / std).pow(2).mean(dim=(1, 2)).numpy()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="model file from ttnpb train")
    parser.add_argument("logs", nargs="+", help="control logs (.npz) of runs with an online PB")
    parser.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model)
    try:  # it builds x_t from the hand position alone
        require_xyz(model.network.config, "scripts/online_pb_fit.py")
    except PositionFeatureError as err:
        raise SystemExit(f"online_pb_fit: {err}") from None
    mean, components = pb_pca(model)
    trained = {s: model.pb_for_surface(s) for s in model.surfaces}
    trained_pc = {s: project_pbs(p, mean, components) for s, p in trained.items()}
    all_pc = project_pbs(model.pbs_numpy(), mean, components)  # (K, 2)
    low, high = all_pc.min(axis=0), all_pc.max(axis=0)
    print(f"trained PBs' range: PC1 [{low[0]:.3f}, {high[0]:.3f}], PC2 [{low[1]:.3f}, {high[1]:.3f}]")
    results = {}
    for path in args.logs:
        data = np.load(path)
        log = {k: data[k] for k in ("forces", "positions", "inputs", "pbs")}
        attrs = json.loads(str(data["attrs"]))
        if len(log["pbs"]) == 0:
            print(f"{path}: no PB in this log (Basic); skipped")
            continue
        final = log["pbs"][-1]
        final_pc = project_pbs(final, mean, components)
        surface = attrs["surface"]
        start = int(attrs.get("warmup", 0))
        candidates = {**trained, "p=0": np.zeros_like(final), "online (final)": final}
        errors = {name: one_step_error(model, log, pb, start) for name, pb in candidates.items()}
        distance = {s: float(np.linalg.norm(final - p)) for s, p in trained.items()}
        results[path] = {"surface": surface, "controller": attrs.get("controller"),
                         "final_pb": final.tolist(),
                         "final_pc": final_pc.tolist(), "nearest": min(distance, key=distance.get),
                         "distance": distance, "one_step_error": errors,
                         "mean_inputs_after_warmup": log["inputs"][start:].mean(0).tolist(),
                         "e_ave": attrs.get("e_ave")}
        own = trained_pc.get(surface)
        print(f"{Path(path).name}: final PB {np.round(final, 3).tolist()}, "
              f"PC {np.round(final_pc, 3).tolist()}"
              + (f" ({surface}'s trained PC {np.round(own, 3).tolist()})" if own is not None else "")
              + f", nearest {results[path]['nearest']}; mean u after warm-up "
              f"{np.round(results[path]['mean_inputs_after_warmup'], 1).tolist()}")
        print("   one-step error with: " + ", ".join(f"{k} {v:.4f}" for k, v in errors.items()))
        if surface in trained:
            own = window_errors(model, log, {surface: trained[surface]}, window=30, start=start)
            better = own["online (that step)"] < own[surface]
            results[path]["window_fit"] = {"online_better_fraction": float(better.mean()),
                                           "median_ratio": float(np.median(own["online (that step)"]
                                                                           / own[surface]))}
            print(f"   estimator's 30-step window: the online PB of that step fits it better than "
                  f"{surface}'s trained PB at {better.mean():.0%} of the steps (median error ratio "
                  f"{results[path]['window_fit']['median_ratio']:.2f}); PB path norm at steps 20/50/100/end: "
                  + ", ".join(f"{np.linalg.norm(log['pbs'][min(t, len(log['pbs']) - 1)]):.3f}"
                              for t in (20, 50, 100, len(log["pbs"]) - 1)))
    if args.json is not None:
        Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

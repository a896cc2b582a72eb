#!/usr/bin/env python3
"""What shapes the trained PB map? Train TTNPB variants on one data set over several seeds and tabulate
the PB map's figures for each.

    PYTHONPATH=src .venv/bin/python scripts/pb_map_ablation.py runs/demo/data/train.h5 --out runs/ablation \\
        --variants main,z,mse,row --seeds 0,1 [--epochs 400]

Each variant is a set of :class:`ttnpb.model.training.TrainConfig` overrides (``VARIANTS``; ``main`` is
the defaults) trained once per seed with one torch thread; a model file already in ``--out`` is reused,
so an interrupted run goes on where it stopped. Per model: PC1's share of the PBs' variance, the
Spearman correlations of PC1 with friction and PC2 with softness (``pb_map_metrics``), whether the
nearest other trial is of the same surface, the held-out loss against persistence's, and how close the
PBs lie to the diagonals of PB space: the mean of |sin 2θ| over the trials' PBs (θ their angle about the
origin, where every PB starts; 1 on the diagonals, 0 on the axes, 0.64 for directions drawn at random);
and ``pc2_separation``, the spread of the surfaces' centres on PC2 over the spread of one surface's two
σ settings on PC2 (between-surface std / within-surface RMS deviation): about 1 or less when PC2 holds
no more about the surface than the noise between two trials of one surface, so its ordering is a draw.
Writes ``ablation.json`` and prints a markdown table (means over seeds and each seed's figures).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.experiments.evaluation import pb_map_metrics
from ttnpb.model.checkpoint import load_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.training import train

VARIANTS: dict[str, dict[str, Any]] = {
    "main": {},  # the defaults: summary term of all three axes, weight 1, per-element Adam on the PBs
    "z": {"summary_axes": "z"},  # the summary term of F_z alone
    "mse": {"summary_weight": 0.0},  # the plain MSE of F
    "row": {"pb_second_moment": "row"},  # Adam's second moment shared over each PB
    "pblr1e-3": {"pb_lr": 1e-3},
    "pblr1e-2": {"pb_lr": 1e-2},
}


def config_for(variant: str, seed: int, epochs: int | None) -> TrainConfig:
    config = replace(TrainConfig(), seed=seed, num_threads=1, **VARIANTS[variant])
    if epochs is not None:
        config = replace(config, epochs=epochs)
    return config


def diagonality(pbs: np.ndarray) -> float:
    """Mean |sin 2θ| of the PBs' first two coordinates' angle about the origin (see the module docstring)."""
    angles = np.arctan2(pbs[:, 1], pbs[:, 0])
    return float(np.mean(np.abs(np.sin(2 * angles))))


def pc2_separation(metrics: dict[str, Any]) -> float:
    """Between-surface std of the PC2 centres / within-surface RMS deviation from them (module docstring)."""
    by_surface: dict[str, list[float]] = {}
    for point in metrics["points"]:
        by_surface.setdefault(point["surface"], []).append(point["pc"][1])
    centres = {s: float(np.mean(v)) for s, v in by_surface.items()}
    within = [(v - centres[s]) ** 2 for s, values in by_surface.items() for v in values]
    return float(np.std(list(centres.values())) / max(math.sqrt(np.mean(within)), 1e-12))


def figures(path: Path) -> dict[str, Any]:
    model = load_model(path)
    pbs = model.pbs_numpy()
    metrics = pb_map_metrics(model)
    meta = model.metadata
    return {
        "pc1_share": metrics["explained_variance"][0],
        "pc1_friction_spearman": metrics.get("pc1_friction_spearman", math.nan),
        "pc2_softness_spearman": metrics.get("pc2_softness_spearman", math.nan),
        "pc2_order": metrics["pc2_order"],
        "nn_same_surface": metrics["nn_same_surface"],
        "silhouette": metrics["silhouette"],
        "diagonality": diagonality(pbs),
        "pc2_separation": pc2_separation(metrics),
        "validation_vs_persistence": meta["validation_loss"] / meta["persistence_validation_loss"],
        "epochs_run": meta.get("epochs_run"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", help="HDF5 file from ttnpb collect")
    parser.add_argument("--out", required=True, help="folder for the models and ablation.json")
    parser.add_argument("--variants", default="main,z,mse,row",
                        help=f"comma-separated, of {sorted(VARIANTS)}")
    parser.add_argument("--seeds", default="0,1", help="training seeds (default 0,1)")
    parser.add_argument("--epochs", type=int, default=None, help="maximum epochs (default: TrainConfig's)")
    parser.add_argument("--reuse", action="append", default=[],
                        help="VARIANT:SEED=MODEL: use an existing model file for that cell (e.g. main:0=...)")
    args = parser.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"--variants: unknown {unknown}; valid: {sorted(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    reuse = {}
    for item in args.reuse:
        cell, _, path = item.partition("=")
        reuse[cell] = Path(path)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for variant in variants:
        for seed in seeds:
            path = reuse.get(f"{variant}:{seed}", out / f"{variant}_seed{seed}.pt")
            if not path.is_file():
                print(f"training {variant} seed {seed} -> {path}", flush=True)
                train(args.dataset, path, config_for(variant, seed, args.epochs), resume=True, progress=False)
            results.setdefault(variant, {})[str(seed)] = figures(path)
            (out / "ablation.json").write_text(json.dumps(results, indent=1))

    keys = ("pc1_share", "pc2_softness_spearman", "pc2_separation", "pc1_friction_spearman",
            "nn_same_surface", "diagonality", "validation_vs_persistence")
    print("| variant | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    for variant, per_seed in results.items():
        cells = []
        for key in keys:
            values = [r[key] for r in per_seed.values()]
            cells.append(f"{np.mean(values):.3f} ({', '.join(f'{v:.3f}' for v in values)})")
        print(f"| {variant} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

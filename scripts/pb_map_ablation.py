#!/usr/bin/env python3
"""What shapes the trained PB map? Train TTNPB variants on one or more data sets over several seeds and
tabulate the PB map's figures for each.

    PYTHONPATH=src .venv/bin/python scripts/pb_map_ablation.py runs/demo/replica0/data/train.h5 \\
        --out runs/ablation --variants main,z,mse,row --seeds 0,1 [--epochs 400]
    PYTHONPATH=src .venv/bin/python scripts/pb_map_ablation.py --run runs/demo --out runs/ablation \\
        --variants main,pb3,mse --workers 2

Each variant is a set of :class:`ttnpb.model.training.TrainConfig` overrides (``VARIANTS``; ``main`` is
the defaults) trained once per data set and seed with one torch thread; a model file already in ``--out``
is reused, so an interrupted run goes on where it stopped. With several data sets (the replicas of one
``make demo``, say) each gets its own subfolder ``data<i>`` of ``--out``, and ``--seeds`` may give each
data set its own seeds (``0,1,2/3,4,5/6,7,8``: the replicas' training seeds). ``--run`` takes a
reproduction's folder instead: each replica's data set and TTNPB training seeds, with its trained models
as ``main``'s (nothing to train for it). Per model: PC1's share of the PBs' variance, the Spearman
correlations of PC1 with friction and PC2 with softness (``pb_map_metrics``), whether the nearest other
trial is of the same surface, the held-out loss against persistence's, and how close the PBs lie to the
diagonals of PB space: the mean of |sin 2θ| over the trials' PBs (θ the angle of their first two
coordinates about the origin, where every PB starts; 1 on the diagonals, 0 on the axes, 0.64 for
directions drawn at random); and ``pc2_separation``, the spread of the surfaces' centres on PC2 over the
spread of one surface's two σ settings on PC2 (between-surface std / within-surface RMS deviation): about
1 or less when PC2 holds no more about the surface than the noise between two trials of one surface, so
its ordering is a draw. Writes ``ablation.json`` and prints a markdown table (means over the models and
each model's figures), with the number of models whose PC2 follows softness by the report's rule
(:func:`ttnpb.experiments.report.paper_claims`: |Spearman| at least ``SOFTNESS_SPEARMAN_MIN``).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.execution import LocalExecutor
from ttnpb.experiments.evaluation import pb_map_metrics, spearman
from ttnpb.experiments.report import SOFTNESS_SPEARMAN_MIN, paper_claims
from ttnpb.model.checkpoint import load_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import train

VARIANTS: dict[str, dict[str, Any]] = {
    "main": {},  # the defaults: summary term of all three axes, weight 1, per-element Adam on the PBs
    "z": {"summary_axes": "z"},  # the summary term of F_z alone
    "mse": {"summary_weight": 0.0},  # the plain MSE of F
    "row": {"pb_second_moment": "row"},  # Adam's second moment shared over each PB
    "pblr1e-3": {"pb_lr": 1e-3},
    "pblr1e-2": {"pb_lr": 1e-2},
    "pb3": {"network": NetworkConfig(n_pb=3)},  # a 3-D PB (the paper's is 2-D)
    "pb4": {"network": NetworkConfig(n_pb=4)},
    "wd0.1": {"weight_decay": 0.1},  # decoupled weight decay of the weights (AdamW)
    "pbwd0.1": {"pb_weight_decay": 0.1},  # ... of the PBs: a pull towards p = 0
    "pbwd1": {"pb_weight_decay": 1.0},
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


# the paper's description of the training surfaces' softness, as ranks: Desk, Paper and Plastic rigid (tied),
# Foam and Cardboard soft, in that order
PAPER_SOFTNESS_RANK = {"desk": 0, "paper": 0, "plastic": 0, "foam": 1, "cardboard": 2}


def pc2_by_surface(metrics: dict[str, Any]) -> dict[str, list[float]]:
    """Each surface's trials' PC2 coordinates, from :func:`pb_map_metrics`' points."""
    by_surface: dict[str, list[float]] = {}
    for point in metrics["points"]:
        by_surface.setdefault(point["surface"], []).append(point["pc"][1])
    return by_surface


def pc2_paper_order_spearman(metrics: dict[str, Any]) -> float:
    """|Spearman| of the surfaces' PC2 centres against :data:`PAPER_SOFTNESS_RANK` (ties kept): a
    diagnostic of whether PC2 separates the soft surfaces from the rigid ones, whatever the order of the
    three rigid ones (their simulated contact time constants, 6, 33 and 37 ms, lie far below Foam's 90 and
    Cardboard's 150). Not the report's rule, which ranks all five by the simulator's softness."""
    by_surface = pc2_by_surface(metrics)
    names = [s for s in by_surface if s in PAPER_SOFTNESS_RANK]
    if len(names) < 3:
        return math.nan
    return abs(spearman([np.mean(by_surface[s]) for s in names], [PAPER_SOFTNESS_RANK[s] for s in names]))


def pc2_separation(metrics: dict[str, Any]) -> float:
    """Between-surface std of the PC2 centres / within-surface RMS deviation from them (module docstring)."""
    by_surface = pc2_by_surface(metrics)
    centres = {s: float(np.mean(v)) for s, v in by_surface.items()}
    within = [(v - centres[s]) ** 2 for s, values in by_surface.items() for v in values]
    return float(np.std(list(centres.values())) / max(math.sqrt(np.mean(within)), 1e-12))


def pc2_follows_softness(metrics: dict[str, Any]) -> bool | None:
    """The report's verdict on "PC2 follows softness" for one model's PB map (None: it cannot say, as with
    too few trained surfaces for a rank correlation)."""
    claim = next((c for c in paper_claims({"pb_map": metrics}) if c.key == "pb_map_pc2_softness"), None)
    return None if claim is None else claim.holds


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
        "pc2_paper_order_spearman": pc2_paper_order_spearman(metrics),
        "pc2_follows_softness": pc2_follows_softness(metrics),
        "validation_vs_persistence": meta["validation_loss"] / meta["persistence_validation_loss"],
        "epochs_run": meta.get("epochs_run"),
    }


def parse_seeds(text: str, n_datasets: int) -> list[list[int]]:
    """``--seeds``: one comma-separated list for every data set, or one per data set separated by "/"."""
    groups = [[int(seed) for seed in group.split(",") if seed.strip()] for group in text.split("/")]
    if len(groups) == 1:
        groups *= n_datasets
    if len(groups) != n_datasets or not all(groups):
        raise ValueError(f"{len(groups)} seed lists for {n_datasets} data sets")
    return groups


def run_cells(run: Path) -> tuple[list[str], list[list[int]], dict[str, Path]]:
    """A reproduction's replicas (``run``/replica<r>/): their data sets, each replica's TTNPB training seeds
    (its model's, then the seeds stage's) and ``main``'s cells of those models, keyed as ``--reuse`` is."""
    datasets, seeds, reuse = [], [], {}
    replicas = sorted((p for p in run.glob("replica*") if p.name[len("replica"):].isdigit()),
                      key=lambda p: int(p.name[len("replica"):]))
    for index, replica in enumerate(replicas):
        dataset, model = replica / "data" / "train.h5", replica / "model" / "ttnpb.pt"
        if not (dataset.is_file() and model.is_file()):
            raise ValueError(f"{replica.name} has no data/train.h5 or model/ttnpb.pt")
        models = {load_model(model).config.seed: model}
        for path in (replica / "seeds").glob("ttnpb_seed*.pt"):
            seed = path.stem[len("ttnpb_seed"):]
            if seed.isdigit():  # not a training checkpoint, ttnpb_seed<s>.resume.pt
                models[int(seed)] = path
        datasets.append(str(dataset))
        seeds.append(sorted(models))
        key = "main:{}:{}" if len(replicas) > 1 else "main:{1}"
        reuse.update({key.format(index, seed): path for seed, path in models.items()})
    if not datasets:
        raise ValueError("no replica<r> folder in it (the output of ttnpb reproduce)")
    return datasets, seeds, reuse


def train_cell(cell: tuple[str, Path, TrainConfig]) -> Path:
    """Train one model (data set, model file, config); with --workers > 1 in a process of the pool."""
    dataset, path, config = cell
    train(dataset, path, config, resume=True, progress=False)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", nargs="*", help="HDF5 files from ttnpb collect (or --run)")
    parser.add_argument("--run", type=Path, default=None,
                        help="a reproduction's folder (runs/demo): its replicas' data sets, their TTNPBs' "
                             "training seeds (the model and the seeds stage's), and those models as main's")
    parser.add_argument("--out", required=True, help="folder for the models and ablation.json")
    parser.add_argument("--variants", default="main,z,mse,row",
                        help=f"comma-separated, of {sorted(VARIANTS)}")
    parser.add_argument("--seeds", default=None,
                        help="training seeds (default 0,1, or with --run the run's), or one list per data "
                             "set: 0,1,2/3,4,5")
    parser.add_argument("--epochs", type=int, default=None, help="maximum epochs (default: TrainConfig's)")
    parser.add_argument("--reuse", action="append", default=[],
                        help="VARIANT:SEED=MODEL (one data set) or VARIANT:DATA:SEED=MODEL (DATA its index "
                             "from 0): use an existing model file for that cell (e.g. main:0=...)")
    parser.add_argument("--workers", type=int, default=1, help="models trained at once (one thread each)")
    args = parser.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"--variants: unknown {unknown}; valid: {sorted(VARIANTS)}")
    reuse: dict[str, Path] = {}
    if args.run is not None:
        if args.datasets:
            parser.error("give the data sets or --run, not both")
        try:
            args.datasets, run_seeds, reuse = run_cells(args.run)
        except ValueError as error:
            parser.error(f"--run {args.run}: {error}")
    elif not args.datasets:
        parser.error("give the data sets, or --run")
    try:
        seeds = (run_seeds if args.run is not None and args.seeds is None
                 else parse_seeds(args.seeds or "0,1", len(args.datasets)))
    except ValueError as error:
        parser.error(f"--seeds {args.seeds!r}: {error}")
    if args.workers < 1:
        parser.error(f"--workers {args.workers}: expected at least 1")
    several = len(args.datasets) > 1
    for item in args.reuse:
        cell, _, path = item.partition("=")
        reuse[cell] = Path(path)
    out = Path(args.out)
    cells = []  # (variant, data index, seed, model path)
    for variant in variants:
        for index in range(len(args.datasets)):
            folder = out / f"data{index}" if several else out
            folder.mkdir(parents=True, exist_ok=True)
            for seed in seeds[index]:
                key = f"{variant}:{index}:{seed}" if several else f"{variant}:{seed}"
                cells.append((variant, index, seed, reuse.get(key, folder / f"{variant}_seed{seed}.pt")))
    missing = [(v, i, s, path) for v, i, s, path in cells if not path.is_file()]
    print(f"{len(missing)} of {len(cells)} models to train", flush=True)
    units = [(args.datasets[index], path, config_for(variant, seed, args.epochs))
             for variant, index, seed, path in missing]
    for done, path in LocalExecutor(args.workers).as_completed(train_cell, units):
        variant, index, seed, _ = missing[done]
        print(f"trained {variant} on {args.datasets[index]} seed {seed} -> {path}", flush=True)

    results: dict[str, dict[str, Any]] = {}
    for variant, index, seed, path in cells:
        name = f"data{index}_seed{seed}" if several else str(seed)
        results.setdefault(variant, {})[name] = figures(path)
    (out / "ablation.json").write_text(json.dumps(results, indent=1))

    keys = ("pc1_share", "pc2_softness_spearman", "pc2_paper_order_spearman", "pc2_separation",
            "pc1_friction_spearman", "nn_same_surface", "diagonality", "validation_vs_persistence",
            "epochs_run")
    print(f"| variant | PC2 follows softness (|ρ| ≥ {SOFTNESS_SPEARMAN_MIN}) | " + " | ".join(keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for variant, per_model in results.items():
        holds = sum(r["pc2_follows_softness"] is True for r in per_model.values())
        cells_text = []
        for key in keys:
            values = [r[key] for r in per_model.values()]
            cells_text.append(f"{np.mean(values):.3f} ({', '.join(f'{v:.3f}' for v in values)})")
        print(f"| {variant} | {holds} of {len(per_model)} | " + " | ".join(cells_text) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

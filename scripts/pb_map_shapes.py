#!/usr/bin/env python3
"""Does the PB separate material from shape, or mix them? Collect flat and curved trials in one data set,
train TTNPB on all of them, and measure how the trained PBs group by material and by shape.

    PYTHONPATH=src .venv/bin/python scripts/pb_map_shapes.py --out runs/pb_map_shapes \\
        [--surfaces desk,foam,plastic,paper,cardboard,foam@cylinder,foam@wave,plastic@cylinder,...] \\
        [--steps 1000] [--seeds 0] [--workers 2] [--position-features xyz+orientation]

A surface ``material@shape`` is a curved sheet of that material wiped along its scanned surface
(``ttnpb collect``); a plain name is the flat sheet (shape ``flat``). The data set (``train.h5``) and each
seed's model (``ttnpb_seed<k>.pt``) in ``--out`` are resumed (``ttnpb collect --resume``, ``ttnpb train
--resume``), so an interrupted run goes on where it stopped and a finished one is read back. Per model,
over the trained PBs (2 per surface: the two σ settings):

- ``nn_same_material`` / ``nn_same_shape``: the share of trials whose nearest trial of *another* surface
  (Euclidean, in PB space; the other σ setting of its own surface left out, since it shares both) has the
  same material / the same shape;
- ``silhouette_material`` / ``silhouette_shape``: the silhouette score of the PBs grouped by material /
  by shape (scikit-learn; 1 well separated, about 0 mixed);
- ``shape_shift`` per material on more than one shape: the distance from the flat sheet's mean PB to the
  curved sheet's, over the distance from the flat sheet's mean PB to the nearest other flat material's
  (above 1: the shape moves the PB further than a change of material does);
- ``nearest_flat`` per curved sheet: the flat sheet whose mean PB is nearest the curved sheet's mean PB
  (what the nearest-surface rule would call it among the flat materials).

Writes ``pb_map_shapes.json`` and ``pb_map_shapes_seed<k>.png`` (the PB map coloured by material, marked by
shape) and prints a markdown table. ``--position-features xyz+orientation`` trains with x_t holding the
pad's commanded roll and pitch too (:mod:`ttnpb.model.features`) on the same data set: its files are
``ttnpb_orientation_seed<k>.pt``, ``pb_map_shapes_orientation.json`` and
``pb_map_shapes_orientation_seed<k>.png``, beside the default's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.experiments.evaluation import pb_pca, project_pbs, silhouette_score
from ttnpb.model.config import TrainConfig
from ttnpb.model.features import POSITION_FEATURES
from ttnpb.model.network import NetworkConfig

DEFAULT_SURFACES = ("desk,foam,plastic,paper,cardboard,"
                    "foam@cylinder,foam@wave,plastic@cylinder,plastic@wave")


def split_surface(name: str) -> tuple[str, str]:
    """'foam@wave' -> ('foam', 'wave'); 'foam' -> ('foam', 'flat')."""
    material, _, shape = name.partition("@")
    return material, shape or "flat"


def nearest_other_surface(pbs: np.ndarray, surfaces: list[str]) -> list[int]:
    """For each trial (row of pbs (K, D)), the index of the nearest trial of another surface."""
    distance = np.linalg.norm(pbs[:, None] - pbs[None, :], axis=-1)  # (K, K)
    same = np.array([[a == b for b in surfaces] for a in surfaces])
    distance[same] = np.inf
    return distance.argmin(axis=1).tolist()


def shape_metrics(pbs: np.ndarray, surfaces: list[str]) -> dict[str, Any]:
    """pbs (K, D), one surface name per trial -> the grouping figures of the module docstring."""
    materials = [split_surface(s)[0] for s in surfaces]
    shapes = [split_surface(s)[1] for s in surfaces]
    centres = {name: pbs[[i for i, s in enumerate(surfaces) if s == name]].mean(axis=0)
               for name in dict.fromkeys(surfaces)}
    flat = {m: centres[m] for m in dict.fromkeys(materials) if m in centres}
    shifts: dict[str, float] = {}
    nearest_flat: dict[str, str] = {}
    for name, centre in centres.items():
        material, shape = split_surface(name)
        others = [np.linalg.norm(flat[material] - c) for m, c in flat.items() if m != material]
        if shape != "flat" and flat:
            nearest_flat[name] = min(flat, key=lambda m: float(np.linalg.norm(flat[m] - centre)))
        if shape == "flat" or material not in flat or not others:
            continue
        shifts[name] = float(np.linalg.norm(centre - flat[material]) / min(others))
    nearest = nearest_other_surface(pbs, surfaces)
    return {
        "nn_same_material": float(np.mean([materials[i] == materials[j] for i, j in enumerate(nearest)])),
        "nn_same_shape": float(np.mean([shapes[i] == shapes[j] for i, j in enumerate(nearest)])),
        "silhouette_material": silhouette_score(pbs, materials),
        "silhouette_shape": silhouette_score(pbs, shapes),
        "shape_shift": shifts,
        "nearest_flat": nearest_flat,
    }


def plot_shape_map(model: Any, path: Path, metrics: dict[str, Any]) -> None:
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    mean, components = pb_pca(model)
    points = project_pbs(model.pbs_numpy(), mean, components)  # (K, 2)
    surfaces = [t.surface for t in model.trials]
    materials = list(dict.fromkeys(split_surface(s)[0] for s in surfaces))
    markers = {"flat": "o", "cylinder": "^", "wave": "s", "bowl": "v", "tilted": "D"}
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for (x, y), name in zip(points, surfaces, strict=True):
        material, shape = split_surface(name)
        ax.scatter(x, y, color=colours[materials.index(material) % len(colours)],
                   marker=markers.get(shape, "x"), s=60, edgecolor="k", linewidth=0.5)
        ax.annotate(name, (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("PC1")
    ax.set_ylabel("PC2")
    ax.set_title(f"PBs by material (colour) and shape (marker): silhouette material "
                 f"{metrics['silhouette_material']:.2f}, shape {metrics['silhouette_shape']:.2f}", fontsize=9)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--surfaces", default=DEFAULT_SURFACES)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--seeds", default="0", help="training seeds, comma-separated")
    parser.add_argument("--collection-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=TrainConfig().epochs)
    parser.add_argument("--position-features", choices=tuple(POSITION_FEATURES), default="xyz",
                        help="what x_t holds (default xyz: the hand position; xyz+orientation: also the "
                        "pad's commanded roll and pitch)")
    args = parser.parse_args()

    from ttnpb.data.collection import collect_dataset
    from ttnpb.model.training import train

    args.out.mkdir(parents=True, exist_ok=True)
    dataset = args.out / "train.h5"
    surfaces = [s.strip() for s in args.surfaces.split(",") if s.strip()]
    # an interrupted collection or training goes on where it stopped (a finished one is read back)
    collect_dataset(dataset, surfaces, "both", args.steps, seed=args.collection_seed, workers=args.workers,
                    resume=dataset.is_file(), progress=False)
    tag = "" if args.position_features == "xyz" else "_orientation"  # the files' names
    network = NetworkConfig().with_position_features(args.position_features)
    results: dict[str, Any] = {"dataset": str(dataset), "surfaces": surfaces,
                               "position_features": args.position_features, "seeds": {}}
    for seed in [int(s) for s in args.seeds.split(",")]:
        path = args.out / f"ttnpb{tag}_seed{seed}.pt"
        config = TrainConfig(network=network, seed=seed, epochs=args.epochs, num_threads=1)
        model = train(dataset, path, config, resume=True, progress=False)
        metrics = shape_metrics(model.pbs_numpy(), [t.surface for t in model.trials])
        metrics["validation_loss"] = model.metadata.get("validation_loss")
        metrics["persistence_validation_loss"] = model.metadata.get("persistence_validation_loss")
        plot_shape_map(model, args.out / f"pb_map_shapes{tag}_seed{seed}.png", metrics)
        results["seeds"][str(seed)] = metrics
    (args.out / f"pb_map_shapes{tag}.json").write_text(json.dumps(results, indent=2))
    print(f"position features: {args.position_features}")
    print("| seed | held-out loss (persistence) | nearest same material | nearest same shape | "
          "silhouette material | silhouette shape | shape shift (curved vs flat, in units of the nearest "
          "other material) | nearest flat sheet of each curved sheet |")
    print("|---|---|---|---|---|---|---|---|")
    for seed, m in results["seeds"].items():
        shifts = ", ".join(f"{k} {v:.2f}" for k, v in m["shape_shift"].items())
        print(f"| {seed} | {m['validation_loss']:.3f} ({m['persistence_validation_loss']:.3f}) | "
              f"{m['nn_same_material']:.2f} | {m['nn_same_shape']:.2f} | "
              f"{m['silhouette_material']:.2f} | {m['silhouette_shape']:.2f} | {shifts} | "
              + ", ".join(f"{k} {v}" for k, v in m["nearest_flat"].items()) + " |")


if __name__ == "__main__":
    from ttnpb.errors import TTNPBError

    try:
        main()
    except TTNPBError as err:  # a bad surface, shape, data set or model file: one line, no traceback
        raise SystemExit(f"pb_map_shapes: {err}") from None

"""Compare the trainings of two reproductions on the same data: held-out loss, epochs and time, pair by pair.

    python scripts/compare_trainings.py RUN_A RUN_B [--confidence 0.95]

RUN_A and RUN_B are reproduction folders (``runs/demo`` of two ``make demo`` runs, e.g. of two versions
of the code). Every model file both hold at the same place (each replica's ``model/ttnpb.pt``,
``model/no_pb.pt`` and ``seeds/*.pt``: the TTNPB and the no-PB network of each training seed) is a pair:
the same data set (checked by the digest training records), the same seed and configuration but what
was changed. For each pair it prints the epochs to the early stop, the median seconds per epoch, the
training's wall time and the best held-out loss of each; then, per network and over all pairs, the
geometric mean of the held-out loss ratio B / A with a paired bootstrap interval (of the mean log ratio,
the percentile method of the claims' rule, ``ttnpb.experiments.verdicts.paired_interval``), how many pairs
B trained to a lower loss, and the ratio of the summed wall times. The reproduction runs its replicas side
by side, so its wall times are indicative; ``benchmarks/bench_train.py`` times trainings on quiet cores.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

from ttnpb.errors import TTNPBError
from ttnpb.experiments.verdicts import paired_interval
from ttnpb.model.checkpoint import load_model

MODEL_GLOBS = ("replica*/model/ttnpb.pt", "replica*/model/no_pb.pt", "replica*/seeds/*_seed*.pt")


def model_files(run: Path) -> list[Path]:
    """The model files of a reproduction folder, relative to it (resume checkpoints left out)."""
    found = {p.relative_to(run) for pattern in MODEL_GLOBS for p in run.glob(pattern)
             if not p.name.endswith(".resume.pt")}
    return sorted(found)


def training_figures(path: Path) -> dict:
    model = load_model(path)
    meta = model.metadata
    try:
        return {"epochs": meta["epochs_run"], "best": meta["best_epoch"], "wall": meta["train_seconds"],
                "per_epoch": statistics.median(meta["history"]["seconds"]), "loss": meta["validation_loss"],
                "digest": meta.get("data_digest"), "seed": model.config.seed, "use_pb": model.config.use_pb,
                "kernels": model.config.mlp_kernels}
    except (KeyError, TypeError, statistics.StatisticsError) as error:
        raise TTNPBError(f"{path}: no training record to compare ({error!r} missing or empty in its "
                         "metadata; a model file that ttnpb train wrote has it)") from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path, help="reproduction folder A (the reference)")
    parser.add_argument("run_b", type=Path, help="reproduction folder B (the change)")
    parser.add_argument("--confidence", type=float, default=0.95, help="of the bootstrap interval")
    args = parser.parse_args(argv)
    for run in (args.run_a, args.run_b):
        if not run.is_dir():
            parser.error(f"{run}: not a folder")
    if not 0.5 <= args.confidence < 1.0:
        parser.error(f"--confidence {args.confidence}: expected a number in [0.5, 1)")
    shared = sorted(set(model_files(args.run_a)) & set(model_files(args.run_b)))
    if not shared:
        parser.error(f"{args.run_a} and {args.run_b} hold no model file at the same place")
    log_ratios: dict[str, list[float]] = {"TTNPB": [], "no-PB": []}
    walls: dict[str, list[tuple[float, float]]] = {"TTNPB": [], "no-PB": []}
    heads = [f"{run}: epochs (kernels), s/epoch, wall, loss" for run in "AB"]
    print(f"{'model file':<34} {heads[0]:<44} {heads[1]:<44} B/A")
    for relative in shared:
        a, b = (training_figures(run / relative) for run in (args.run_a, args.run_b))
        if a["digest"] != b["digest"]:
            raise TTNPBError(f"{relative}: trained on other data in A and B (the data digests differ)")
        if (a["seed"], a["use_pb"]) != (b["seed"], b["use_pb"]):
            raise TTNPBError(f"{relative}: another seed or network in A and B")
        network = "TTNPB" if a["use_pb"] else "no-PB"
        log_ratios[network].append(math.log(b["loss"] / a["loss"]))
        walls[network].append((a["wall"], b["wall"]))
        cells = [f"{f['epochs']:>3} ({f['kernels']}), {f['per_epoch']:.3f}, {f['wall']:6.1f} s, "
                 f"{f['loss']:.4f}" for f in (a, b)]
        print(f"{str(relative):<34} {cells[0]:<44} {cells[1]:<44} {b['loss'] / a['loss']:.3f}")
    groups = {**log_ratios, "all": log_ratios["TTNPB"] + log_ratios["no-PB"]}
    all_walls = walls["TTNPB"] + walls["no-PB"]
    for name, values in groups.items():
        if not values:
            continue
        interval = paired_interval(values, args.confidence)
        span = (f"{args.confidence:.0%} interval {math.exp(interval[0]):.3f}-{math.exp(interval[1]):.3f}"
                if interval else "too few pairs for an interval")
        pairs = all_walls if name == "all" else walls[name]
        wall_ratio = sum(p[0] for p in pairs) / sum(p[1] for p in pairs)
        print(f"{name}: {len(values)} pairs, held-out loss B / A geometric mean "
              f"{math.exp(statistics.mean(values)):.3f} ({span}), B lower in {sum(v < 0 for v in values)} of "
              f"{len(values)}; wall time A / B (summed) {wall_ratio:.2f}x")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except TTNPBError as error:
        sys.exit(f"compare_trainings: {error}")

"""Time to train the TTNPB on the paper-scale set (5 surfaces x 2 σ x 1000 steps = 10 000 steps) to its
early stop, on the configured number of CPU threads (default 2). Aim: under 5 minutes.

    ttnpb collect --surfaces desk,foam,plastic,paper,cardboard --sigmas both --steps 1000 --workers 2 \\
        --out data/train.h5
    python benchmarks/bench_train.py data/train.h5 [--threads 2] [--epochs N]
    python benchmarks/bench_train.py --smoke    # 2 epochs on a 2-trial set collected on the spot

Prints the wall time to the early stop, the number of epochs, the median time per epoch and per
gradient step, and the held-out loss against persistence. Then, on the trained model, it times the
per-epoch validation (``heldout_losses``, trials of equal length as one batch) against the reference
computation it replaced (one trial at a time, kept here), in turn, and prints both medians, their ratio
and the difference of the losses. Nothing here is asserted.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from ttnpb.model.config import TrainConfig
from ttnpb.model.training import (
    TrainingLoss,
    heldout_losses,
    prepare_trials,
    read_dataset,
    torch_threads,
    train_on_trials,
)


@torch.no_grad()
def reference_heldout_losses(network, pbs, sequences, loss) -> dict[str, float]:  # noqa: ANN001
    """The validation as it was computed before trials were batched: one trial at a time."""
    total, count = {"model": 0.0, "persistence": 0.0}, 0
    for k, seq in enumerate(sequences):
        predicted, _ = network(seq.forces[None, :-1], seq.position[None, :-1], seq.inputs[None, :-1],
                               pbs[k : k + 1])  # (1, T-1, 72)
        first = seq.n_train - 1
        target = seq.forces[None, seq.n_train :]
        total["model"] += loss(network, predicted[:, first:], target).item() * target.shape[1]
        total["persistence"] += loss(network, seq.forces[None, first:-1], target).item() * target.shape[1]
        count += target.shape[1]
    return {name: value / count for name, value in total.items()}


def time_validation(model, sequences, config: TrainConfig, repeats: int) -> None:  # noqa: ANN001
    """Median time of the batched validation and of the reference, in turn, and the losses' difference."""
    loss = TrainingLoss.for_training(config, sequences)
    times: dict[str, list[float]] = {"batched": [], "reference": []}
    results = {}
    with torch.no_grad():
        for _ in range(repeats):
            for name, function in (("batched", heldout_losses), ("reference", reference_heldout_losses)):
                started = time.perf_counter()
                results[name] = function(model.network, model.pbs, sequences, loss)
                times[name].append(time.perf_counter() - started)
    batched, reference = (statistics.median(times[name]) for name in ("batched", "reference"))
    difference = abs(results["batched"]["model"] - results["reference"]["model"])
    print(f"validation per epoch: batched {batched * 1e3:.1f} ms, reference (one trial at a time) "
          f"{reference * 1e3:.1f} ms, ratio {reference / batched:.2f}x; losses differ by {difference:.2g}")


def _smoke_dataset(out: Path) -> Path:
    """A 2-trial set of 40 steps on the Desk (both σ settings), enough for a couple of epochs."""
    from ttnpb.data.collection import collect_dataset

    collect_dataset(out, "desk", "both", 40, seed=0, workers=1, progress=False)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path, nargs="?", default=None,
                        help="HDF5 file from ttnpb collect (the paper-scale set); optional with --smoke")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--epochs", type=int, default=None, help="epoch limit (default: TrainConfig's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true",
                        help="2 epochs (on a tiny set collected here if no dataset is given), to check the "
                             "script runs (the test suite runs this)")
    args = parser.parse_args()
    if args.dataset is None and not args.smoke:
        parser.error("a dataset is required (or --smoke)")
    with tempfile.TemporaryDirectory() as scratch:
        dataset = args.dataset or _smoke_dataset(Path(scratch) / "smoke.h5")
        trials = read_dataset(dataset)
    config = replace(TrainConfig(), num_threads=args.threads, seed=args.seed)
    if args.epochs is not None:
        config = replace(config, epochs=args.epochs)
    if args.smoke:
        config = replace(config, epochs=2, window=8, segment=8, batch=4)
    sequences = prepare_trials(trials, config.validation_fraction)
    n_steps = sum(len(t) for t in trials)
    n_train = sum(s.n_train - 1 for s in sequences)
    print(f"dataset: {len(trials)} trials, {n_steps} steps ({n_train} training transitions); "
          f"torch {torch.__version__}, {args.threads} threads")
    print(f"config: window {config.window}, segment {config.segment}, batch {config.batch}, lr {config.lr}, "
          f"patience {config.patience}, max epochs {config.epochs}")
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        model = train_on_trials(trials, Path(folder) / "ttnpb.pt", config, progress=True)
        wall = time.perf_counter() - started
    meta = model.metadata
    epochs = meta["epochs_run"]
    per_epoch = statistics.median(meta["history"]["seconds"])  # [s] training + validation of one epoch
    steps_per_epoch = n_train / (config.window * config.batch)  # Adam steps per epoch, about
    print(f"wall time to {'early stop' if meta['stopped_early'] else 'epoch limit'}: {wall:.1f} s "
          f"({epochs} epochs, best {meta['best_epoch']})")
    print(f"median per epoch: {per_epoch:.2f} s; about {steps_per_epoch:.0f} gradient "
          f"steps per epoch, {1000 * per_epoch / max(steps_per_epoch, 1):.1f} ms each")
    with torch_threads(args.threads):
        time_validation(model, sequences, config, 3 if args.smoke else 11)
    print(f"held-out one-step loss {meta['validation_loss']:.4f} (persistence "
          f"{meta['persistence_validation_loss']:.4f})")


if __name__ == "__main__":
    main()

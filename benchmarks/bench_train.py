"""Time to train the TTNPB on the paper-scale set (5 surfaces x 2 σ x 1000 steps = 10 000 steps) to its
early stop, on the configured number of CPU threads (default 2). Aim: under 5 minutes.

    ttnpb collect --surfaces desk,foam,plastic,paper,cardboard --sigmas both --steps 1000 --workers 2 \\
        --out data/train.h5
    python benchmarks/bench_train.py data/train.h5 [--threads 2] [--epochs N]
    python benchmarks/bench_train.py --smoke    # 2 epochs on a 2-trial set collected on the spot

    python benchmarks/bench_train.py --compare-reference DATA.h5 [DATA.h5 ...] [--config train.yaml] [--no-pb]
    python benchmarks/bench_train.py DATA.h5 --compare-tanh [--epochs 20] [--rounds 3] [--threads 1]
    python benchmarks/bench_train.py DATA.h5 --compare-tanh --to-early-stop --rounds 1 --threads 1
    python benchmarks/bench_train.py DATA.h5 --compare-kernels [--epochs 20] [--rounds 3] [--threads 1]

Prints the wall time to the early stop, the number of epochs, the median time per epoch and per
gradient step, and the held-out loss against persistence. Then, on the trained model, it times the
per-epoch validation as training runs it (``heldout_losses``: trials of equal length as one batch, the
LSTM state warmed up over ``validation_warmup`` steps) against the batched validation over the whole
training part and against the reference computation both replaced (one trial at a time from its start,
kept here), in turn, and prints the medians, their ratios and the differences of the losses. Nothing
here is asserted.

``--compare-reference`` instead trains, on each data set, the reference training (``REFERENCE``, kept
here: the TrainConfig defaults of the measurements in benchmarks/README.md, validation from each trial's
start and ATen's kernels included) and the candidate (the TrainConfig of ``--config``, a YAML file as
``ttnpb train --config`` reads, else today's defaults) side by side, in two one-thread processes at once,
and prints for each the epochs to the early stop, the wall time, the best held-out loss and how well the
learned PBs separate the surfaces (the fraction of trials whose nearest other PB is of the same surface,
and the silhouette), then the ratio of the wall times and whether the two kept bit for bit the same
weights and PBs; with ``--no-pb`` the same for the no-PB network.

``--compare-tanh`` times a lever that changes the round-off, so it is measured here and not used: torch's CPU
tanh is not vectorised (benchmarks/README.md, Training), and the network's tanh written as
2 sigmoid(2x) - 1 (vectorised; its backward ATen's own tanh_backward) might shorten an epoch. It trains
``--epochs`` epochs (default 20; with ``--to-early-stop`` TrainConfig's limit, so each stops early as
training does) with torch.tanh and with the lever, in turn, ``--rounds`` times (default 3), and prints the
median time per epoch of each, their ratio, the epochs run, the wall time of each training, the held-out
loss each reached, and the lever's largest difference from torch.tanh over [-10, 10]. Both sides run ATen's
kernels (oneDNN's fuse the tanh into the matmul).

``--compare-kernels`` times the fully connected layers on ATen's kernels (``nn.Linear``, ``nn.Tanh``)
against oneDNN's fused linear and tanh (``TrainConfig.mlp_kernels``, the default): first each layer's
forward alone at the training batch (the product and, where the layer has one, with its tanh, medians
of 50 calls, and the products' GFLOP/s), then whole epochs as ``--compare-tanh`` does.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from ttnpb.config import to_dict
from ttnpb.errors import TTNPBError
from ttnpb.execution import LocalExecutor
from ttnpb.model.checkpoint import load_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB
from ttnpb.model.training import (
    TrainingLoss,
    heldout_losses,
    prepare_trials,
    read_dataset,
    torch_threads,
    train_on_trials,
)

# the reference training: TrainConfig's defaults of the measurements in benchmarks/README.md (Training),
# the fields a faster training would change; the others are the candidate's
REFERENCE = {"window": 32, "segment": 32, "batch": 32, "lr": 1e-3, "pb_lr": 3e-3, "lr_decay_patience": 8,
             "lr_decay_factor": 0.5, "lr_schedule": "plateau", "weight_average": 0.0, "patience": 25,
             "epochs": 400, "validation_warmup": None, "mlp_kernels": "aten"}


def _train_one(unit: tuple[str, str, TrainConfig]) -> dict[str, float]:
    """One training of the comparison (a unit of work in its own process): its figures."""
    from ttnpb.experiments.evaluation import pb_map_metrics

    dataset, _, config = unit
    trials = read_dataset(dataset)
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        model = train_on_trials(trials, Path(folder) / "model.pt", config, progress=False)
        wall = time.perf_counter() - started
    meta = model.metadata
    digest = hashlib.sha256()  # of the weights and PBs kept: equal digests, bit for bit the same model
    for tensor in (*model.network.state_dict().values(), model.pbs):
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    result = {"epochs": meta["epochs_run"], "best_epoch": meta["best_epoch"], "wall": wall,
              "loss": meta["validation_loss"], "persistence": meta["persistence_validation_loss"],
              "digest": digest.hexdigest()}
    if config.use_pb and len(model.surfaces) > 1:
        metrics = pb_map_metrics(model)
        result.update(nn_same_surface=metrics["nn_same_surface"], silhouette=metrics["silhouette"])
    return result


def compare_reference(datasets: list[Path], candidate: TrainConfig, shared: dict[str, Any],
                      no_pb: bool) -> None:
    """Train the reference and ``candidate`` on each data set, two at once (one thread each), both with the
    fields of ``shared`` (seed, epoch limit, ...), and print both and the ratio of their wall times to the
    early stop."""
    reference = replace(candidate, **{**REFERENCE, **shared})
    base = replace(candidate, **shared)
    units = []
    for dataset in datasets:
        for use_pb in (True, False) if no_pb else (True,):
            for name, config in (("reference", reference), ("new", base)):
                units.append((str(dataset), name, replace(config, use_pb=use_pb, num_threads=1)))
    changed = {k: v for k, v in to_dict(base).items() if k != "num_threads" and to_dict(reference)[k] != v}
    print(f"reference: {REFERENCE}; new: the reference with {changed or 'no change'}")
    results = LocalExecutor(workers=2).map(_train_one, units)
    ratios: dict[bool, list[float]] = {True: [], False: []}
    for i, ((dataset, name, config), result) in enumerate(zip(units, results, strict=True)):
        network = "TTNPB" if config.use_pb else "no-PB"
        pbs = (f", PB nearest same surface {result['nn_same_surface']:.2f}, silhouette "
               f"{result['silhouette']:.2f}" if "silhouette" in result else "")
        print(f"{dataset} {network} {name:9s}: {result['epochs']} epochs (best {result['best_epoch']}), "
              f"{result['wall']:.1f} s, best held-out loss {result['loss']:.4f} (persistence "
              f"{result['persistence']:.4f}){pbs}")
        if name == "new":
            before = results[i - 1]  # the reference on the same data set, network and seed
            ratio = before["wall"] / result["wall"]
            ratios[config.use_pb].append(ratio)
            same = "the same" if result["digest"] == before["digest"] else "other"
            print(f"{dataset} {network} time to early stop reference / new: {ratio:.2f}x, "
                  f"held-out loss new / reference {result['loss'] / before['loss']:.3f}; {same} weights and "
                  "PBs, bit for bit")
    for use_pb, values in ratios.items():
        if values:
            print(f"{'TTNPB' if use_pb else 'no-PB'}: median time ratio over {len(values)} data sets "
                  f"{statistics.median(values):.2f}x")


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


def time_validation(model, sequences, config: TrainConfig, repeats: int,  # noqa: ANN001
                    warmups: tuple[int, ...] = ()) -> None:
    """Median time of the per-epoch validation as training runs it (trials batched, the state warmed up
    over ``config.validation_warmup`` steps, no persistence reference), of the batched validation over the
    whole training part, and of the reference (one trial at a time, from its start), in turn; their ratios
    and the losses' differences from the reference; then, for each of ``warmups``, the time and the loss
    with that warm-up against the whole-trial loss."""
    loss = TrainingLoss.for_training(config, sequences)

    def training_validation(network, pbs, sequences, loss):  # noqa: ANN001, ANN202
        return heldout_losses(network, pbs, sequences, loss, warmup=config.validation_warmup,
                              persistence=False)

    ways = (("training", training_validation), ("batched", heldout_losses),
            ("reference", reference_heldout_losses))
    times: dict[str, list[float]] = {name: [] for name, _ in ways}
    results = {}
    with torch.no_grad():
        for _ in range(repeats):
            for name, function in ways:
                started = time.perf_counter()
                results[name] = function(model.network, model.pbs, sequences, loss)
                times[name].append(time.perf_counter() - started)
    for warmup in warmups:  # the held-out loss and the time of other warm-ups, against the whole trial
        elapsed = []
        for _ in range(repeats):
            started = time.perf_counter()
            result = heldout_losses(model.network, model.pbs, sequences, loss, warmup=warmup,
                                    persistence=False)
            elapsed.append(time.perf_counter() - started)
        print(f"validation with a warm-up of {warmup} steps: {statistics.median(elapsed) * 1e3:.1f} ms, loss "
              f"differs from the whole trial's by {result['model'] / results['batched']['model'] - 1:.1e} "
              "relative")
    medians = {name: statistics.median(values) for name, values in times.items()}
    reference = results["reference"]["model"]
    print(f"validation per epoch, medians of {repeats}: reference (one trial at a time, from its start) "
          f"{medians['reference'] * 1e3:.1f} ms; batched, from the start {medians['batched'] * 1e3:.1f} ms "
          f"({medians['reference'] / medians['batched']:.2f}x, loss differs by "
          f"{abs(results['batched']['model'] / reference - 1):.1e} relative); as training runs it (warm-up "
          f"{config.validation_warmup} steps, no persistence) {medians['training'] * 1e3:.1f} ms "
          f"({medians['reference'] / medians['training']:.2f}x, loss differs by "
          f"{abs(results['training']['model'] / reference - 1):.1e} relative)")


class _TanhFromSigmoid(torch.autograd.Function):
    """tanh(x) = 2 sigmoid(2x) - 1 in vectorised operations; the backward is ATen's tanh_backward,
    g (1 - y^2), the same formula torch.tanh's backward uses."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # noqa: ANN001 - autograd's context
        y = torch.sigmoid(x * 2.0).mul_(2.0).sub_(1.0)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # noqa: ANN001
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


@contextlib.contextmanager
def _tanh_from_sigmoid():  # noqa: ANN202 - a context manager
    """Every nn.Tanh module computes :class:`_TanhFromSigmoid` inside the block (the lever timed here)."""
    original = torch.nn.Tanh.forward
    torch.nn.Tanh.forward = lambda self, x: _TanhFromSigmoid.apply(x)  # type: ignore[method-assign]
    try:
        yield
    finally:
        torch.nn.Tanh.forward = original  # type: ignore[method-assign]


def compare_epochs(trials: list, variants: dict[str, tuple[TrainConfig, Any]], rounds: int
                   ) -> dict[str, float]:
    """Train each variant (its TrainConfig, and a context manager factory it trains inside), in turn,
    ``rounds`` times; print the median seconds per epoch of each, the epochs run, the wall time and the
    held-out loss of each training, and the ratio of the first variant's median to each other's. Returns
    the medians [s]."""
    seconds: dict[str, list[float]] = {name: [] for name in variants}
    losses: dict[str, list[float]] = {name: [] for name in variants}
    runs: dict[str, list[str]] = {name: [] for name in variants}  # per training: epochs run, wall time
    for _ in range(rounds):
        for name, (config, context) in variants.items():
            with tempfile.TemporaryDirectory() as folder, context():
                started = time.perf_counter()
                model = train_on_trials(trials, Path(folder) / "ttnpb.pt", config, progress=False)
                wall = time.perf_counter() - started
            seconds[name] += model.metadata["history"]["seconds"]
            losses[name].append(model.metadata["validation_loss"])
            runs[name].append(f"{model.metadata['epochs_run']} epochs in {wall:.1f} s")
    medians = {name: statistics.median(values) for name, values in seconds.items()}
    for name in variants:
        print(f"  {name:<18} median per epoch {medians[name]:.3f} s; " + "; ".join(runs[name])
              + "; held-out loss " + ", ".join(f"{v:.4f}" for v in losses[name]))
    first, *others = variants
    for name in others:
        print(f"{first} / {name} (median per epoch): {medians[first] / medians[name]:.2f}x")
    return medians


def compare_tanh(trials: list, config: TrainConfig, rounds: int) -> None:
    """torch.tanh against :class:`_TanhFromSigmoid`, both on ATen's kernels (oneDNN's fuse the tanh)."""
    x = torch.linspace(-10.0, 10.0, 200_001)
    gap = float((_TanhFromSigmoid.apply(x) - torch.tanh(x)).abs().max())
    print(f"at most {config.epochs} epochs x {rounds} rounds each, {config.num_threads} thread(s), ATen's "
          f"kernels; the lever's largest difference from torch.tanh over [-10, 10]: {gap:.1e}")
    aten = replace(config, mlp_kernels="aten")
    compare_epochs(trials, {"torch.tanh": (aten, contextlib.nullcontext),
                            "2 sigmoid(2x) - 1": (aten, _tanh_from_sigmoid)}, rounds)


def time_layers(config: TrainConfig, repeats: int) -> None:
    """The forward of each fully connected layer of the network at the training batch (batch x window
    rows), alone: ATen's ``addmm`` and ``tanh`` against oneDNN's fused linear and tanh, medians of
    ``repeats`` calls, and the plain products' speed [GFLOP/s] on each."""
    from ttnpb.model.mlp_kernels import LinearTanh

    network = TTNPB(config.network)
    rows = config.batch * config.window
    for mlp in (network.encoder, network.decoder):
        modules = list(mlp)
        for i, linear in enumerate(modules):
            if not isinstance(linear, torch.nn.Linear):
                continue
            activate = i + 1 < len(modules) and isinstance(modules[i + 1], torch.nn.Tanh)
            x = torch.randn(rows, linear.in_features)
            w, b = linear.weight.detach(), linear.bias.detach()
            ways = {"aten": lambda x=x, w=w, b=b: torch.addmm(b, x, w.t()),
                    "onednn": lambda x=x, w=w, b=b: LinearTanh.apply(x, w, b, False)}
            if activate:
                ways["aten tanh"] = lambda x=x, w=w, b=b: torch.tanh(torch.addmm(b, x, w.t()))
                ways["onednn tanh"] = lambda x=x, w=w, b=b: LinearTanh.apply(x, w, b, True)
            medians = {}
            for name, call in ways.items():
                call()
                times = []
                for _ in range(repeats):
                    started = time.perf_counter()
                    call()
                    times.append(time.perf_counter() - started)
                medians[name] = statistics.median(times)
            flop = 2.0 * rows * linear.in_features * linear.out_features
            line = (f"  layer {rows} x {linear.in_features} -> {linear.out_features}: product ATen "
                    f"{1e6 * medians['aten']:.0f} us ({flop / medians['aten'] / 1e9:.0f} GFLOP/s), oneDNN "
                    f"{1e6 * medians['onednn']:.0f} us ({flop / medians['onednn'] / 1e9:.0f} GFLOP/s)")
            if activate:
                line += (f"; with its tanh ATen {1e6 * medians['aten tanh']:.0f} us, oneDNN fused "
                         f"{1e6 * medians['onednn tanh']:.0f} us "
                         f"({medians['aten tanh'] / medians['onednn tanh']:.2f}x)")
            print(line)


def compare_kernels(trials: list, config: TrainConfig, rounds: int, *, layer_repeats: int = 50) -> None:
    """The fully connected layers on ATen's kernels against oneDNN's (``TrainConfig.mlp_kernels``): each
    layer's forward alone (:func:`time_layers`), then whole epochs (:func:`compare_epochs`)."""
    from ttnpb.model.mlp_kernels import onednn_available

    if not onednn_available():
        print("oneDNN's fused linear is missing from this torch build: training runs ATen's kernels either "
              "way")
        return
    with torch_threads(config.num_threads):
        print(f"each layer's forward alone, {config.num_threads} thread(s), medians of {layer_repeats} "
              "calls:")
        time_layers(config, layer_repeats)
    print(f"at most {config.epochs} epochs x {rounds} rounds each, {config.num_threads} thread(s):")
    compare_epochs(trials, {name: (replace(config, mlp_kernels=name), contextlib.nullcontext)
                            for name in ("aten", "onednn")}, rounds)


def _smoke_dataset(out: Path) -> Path:
    """A 2-trial set of 40 steps on the Desk (both σ settings), enough for a couple of epochs."""
    from ttnpb.data.collection import collect_dataset

    collect_dataset(out, "desk", "both", 40, seed=0, workers=1, progress=False)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dataset", type=Path, nargs="*", default=None,
                        help="HDF5 file from ttnpb collect (the paper-scale set); optional with --smoke; "
                             "several with --compare-reference")
    parser.add_argument("--compare-reference", action="store_true",
                        help="train the reference (the former defaults) and the current defaults side by "
                             "side on each data set and print both and the ratio of their times")
    parser.add_argument("--config", type=Path, default=None,
                        help="with --compare-reference: the candidate training (TrainConfig YAML; default: "
                             "today's defaults)")
    parser.add_argument("--no-pb", action="store_true",
                        help="with --compare-reference: also compare the no-PB network")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--epochs", type=int, default=None, help="epoch limit (default: TrainConfig's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--model", type=Path, default=None,
                        help="time the validation on this trained model (on the dataset) instead of training "
                             "one first")
    parser.add_argument("--compare-tanh", action="store_true",
                        help="time epochs with torch.tanh and with tanh as 2 sigmoid(2x) - 1, in turn "
                             "(a lever that changes the round-off; see the module docstring)")
    parser.add_argument("--compare-kernels", action="store_true",
                        help="time epochs with the fully connected layers on ATen's kernels and on oneDNN's "
                             "(TrainConfig.mlp_kernels), in turn")
    parser.add_argument("--to-early-stop", action="store_true",
                        help="with --compare-tanh or --compare-kernels: train to the early stop "
                             "(TrainConfig's epoch limit)")
    parser.add_argument("--rounds", type=int, default=None,
                        help="with --compare-tanh or --compare-kernels: rounds (default 3)")
    parser.add_argument("--profile", action="store_true",
                        help="profile 3 epochs of training (torch.profiler: the operations by self CPU time) "
                             "and stop")
    parser.add_argument("--warmups", default="10,20,50,100,200",
                        help="comma-separated validation warm-ups [steps] to compare with the whole trial")
    parser.add_argument("--smoke", action="store_true",
                        help="2 epochs (on a tiny set collected here if no dataset is given), to check the "
                             "script runs (the test suite runs this)")
    args = parser.parse_args()
    if not args.dataset and not args.smoke:
        parser.error("a dataset is required (or --smoke)")
    if len(args.dataset) > 1 and not args.compare_reference:
        parser.error("several datasets only with --compare-reference")
    try:
        warmups = tuple(int(w) for w in args.warmups.split(",") if w.strip())
    except ValueError:
        warmups = (-1,)
    if args.compare_tanh and args.compare_kernels:
        parser.error("--compare-tanh and --compare-kernels: one comparison at a time")
    if not (args.compare_tanh or args.compare_kernels) and (args.to_early_stop or args.rounds is not None):
        parser.error("--to-early-stop and --rounds go with --compare-tanh or --compare-kernels")
    if args.rounds is not None and args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: expected at least 1")
    if any(w < 0 for w in warmups):
        parser.error(f"--warmups {args.warmups!r}: expected comma-separated whole numbers of steps, >= 0")
    candidate = TrainConfig.from_yaml(args.config) if args.config else TrainConfig()
    shared: dict[str, Any] = {"seed": args.seed}  # what both sides of a comparison train with
    if args.epochs is not None:
        shared["epochs"] = args.epochs
    if args.smoke:
        shared.update(epochs=2, window=8, segment=8, batch=4)
    config = replace(candidate, num_threads=args.threads, **shared)
    with tempfile.TemporaryDirectory() as scratch:
        dataset = args.dataset[0] if args.dataset else _smoke_dataset(Path(scratch) / "smoke.h5")
        trials = read_dataset(dataset)
        if args.compare_reference or args.smoke:  # the smoke run checks the comparison too
            compare_reference(args.dataset or [dataset], candidate, shared, args.no_pb or args.smoke)
            if not args.smoke:
                return
    if args.compare_tanh or args.compare_kernels or args.smoke:  # the smoke run checks both
        epochs = 1 if args.smoke else (args.epochs or (config.epochs if args.to_early_stop else 20))
        rounds = 1 if args.smoke else (args.rounds or 3)
        if args.compare_tanh or args.smoke:
            compare_tanh(trials, replace(config, epochs=epochs), rounds)
        if args.compare_kernels or args.smoke:
            compare_kernels(trials, replace(config, epochs=epochs), rounds,
                            layer_repeats=3 if args.smoke else 50)
        if not args.smoke:
            return
    if args.profile:  # where an epoch's time goes
        from torch.profiler import profile

        with torch_threads(args.threads), tempfile.TemporaryDirectory() as folder, profile() as profiler:
            train_on_trials(trials, Path(folder) / "ttnpb.pt", replace(config, epochs=3), progress=False)
        print(profiler.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))
        return
    if args.model is not None:  # the validation alone, on a trained model
        model = load_model(args.model)
        sequences = prepare_trials(trials, model.config.validation_fraction,
                                   position_features=model.config.network.position_features)
        with torch_threads(args.threads):
            validated = replace(model.config, validation_warmup=config.validation_warmup)
            time_validation(model, sequences, validated, 11, warmups)
        return
    sequences = prepare_trials(trials, config.validation_fraction,
                               position_features=config.network.position_features)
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
        time_validation(model, sequences, config, 3 if args.smoke else 11, warmups)
    print(f"held-out one-step loss {meta['validation_loss']:.4f} (persistence "
          f"{meta['persistence_validation_loss']:.4f})")


if __name__ == "__main__":
    try:
        main()
    except TTNPBError as error:  # a missing or malformed data set or model file: one line, no traceback
        sys.exit(f"bench_train.py: error: {error}")

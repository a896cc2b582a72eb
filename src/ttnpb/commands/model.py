"""``ttnpb train`` (fit the TTNPB and its PBs to a dataset) and ``ttnpb evaluate`` (prove it learned).

torch is imported only when one of these commands runs, so ``ttnpb --help`` stays quick.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ttnpb.commands.common import (
    add_executor_arguments,
    check_output_file,
    executor_from_args,
    output_file_argument,
)
from ttnpb.config import check_count
from ttnpb.errors import TTNPBError
from ttnpb.model.features import POSITION_FEATURES

# TrainConfig fields that have a command-line flag: flag name -> (field, type, help)
_TRAIN_FLAGS: dict[str, tuple[str, type, str]] = {
    "--epochs": ("epochs", int, "maximum number of epochs (default 400)"),
    "--patience": ("patience", int, "early stop after this many epochs without improvement (default 25)"),
    "--window": ("window", int, "truncated-BPTT window [steps] (default 32)"),
    "--segment": ("segment", int, "steps over which the LSTM state is carried (default 32)"),
    "--batch": ("batch", int, "segments per batch (default 32)"),
    "--lr": ("lr", float, "Adam learning rate (default 1e-3)"),
    "--pb-lr": ("pb_lr", float, "Adam learning rate of the PBs (default 3e-3)"),
    "--validation-fraction": ("validation_fraction", float,
                              "held-out last part of each trial (default 0.2)"),
    "--seed": ("seed", int, "seed of the weight init and the data order (default 0)"),
    "--threads": ("num_threads", int, "torch threads; 0 leaves torch's choice (default 2)"),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train", help="train the TTNPB (one PB per trial) on a dataset file",
        description="Train the TTNPB on every trial of DATASET: one 2-D PB per trial, all "
        "starting at 0, learned with the weights by Adam on the next-step force MSE plus the MSE of its low "
        "spatial modes (summary_weight, summary_axes in --config; truncated BPTT), "
        "the last part of each trial held out for validation and early stopping. The model file is "
        "written atomically; a resume checkpoint beside it lets --resume continue an interrupted run.")
    train.add_argument("dataset", type=Path, metavar="DATASET", help="HDF5 file written by ttnpb collect")
    train.add_argument("--out", type=output_file_argument("ttnpb.pt"), required=True,
                       help="model file to write, e.g. models/ttnpb.pt")
    train.add_argument("--config", type=Path, default=None, metavar="YAML",
                       help="TrainConfig fields (network: nested); flags below override it")
    for flag, (_, kind, help_text) in _TRAIN_FLAGS.items():
        train.add_argument(flag, type=kind, default=None, help=help_text)
    train.add_argument("--no-pb", action="store_true", help="train the no-PB baseline (p fixed to 0)")
    train.add_argument("--position-features", choices=tuple(POSITION_FEATURES), default=None,
                       help="what x_t holds: the hand position (xyz, the default) or also the pad's "
                       "commanded roll and pitch (xyz+orientation: the local shape on a curved sheet; "
                       "docs/curved.md)")
    train.add_argument("--resume", action="store_true",
                       help="continue from the resume checkpoint beside --out (epochs/patience may grow)")
    train.add_argument("--log-dir", type=Path, default=None,
                       help="TensorBoard folder (default: runs/<name of --out> beside --out)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=run_train)

    evaluate = subparsers.add_parser(
        "evaluate", help="prediction error vs baselines and the PB map of a trained model",
        description="Measure a trained model on the held-out parts of its dataset: one-step and "
        "multi-step (rolled out on its own predictions) RMSE per surface, against persistence and the "
        "same network trained without PB (trained here unless --no-pb-model is given); and the PCA map "
        "of the trained PBs (pb_map.png) with the nearest-neighbour and silhouette figures. Writes "
        "evaluation.json and pb_map.png into --out.")
    evaluate.add_argument("model", type=Path, metavar="MODEL", help="model file written by ttnpb train")
    evaluate.add_argument("dataset", type=Path, metavar="DATASET", help="the dataset it was trained on")
    evaluate.add_argument("--out", type=Path, required=True, help="folder for pb_map.png and evaluation.json")
    evaluate.add_argument("--no-pb-model", type=Path, default=None,
                          help="a no-PB baseline from ttnpb train --no-pb (default: train one, "
                          "cached in --out)")
    evaluate.add_argument("--horizon", type=int, default=4, help="rollout steps of the multi-step error")
    evaluate.add_argument("--short-history", type=int, default=30, metavar="STEPS",
                          help="history of the second table (state warmed up over only this many steps "
                          "before each start; 0 skips the table)")
    evaluate.add_argument("--seeds", type=int, default=1, metavar="N",
                          help="also compare TTNPB and the no-PB network over N training seeds (the "
                          "model's and the next N-1; both networks are trained for each other seed, "
                          "cached in --out/seeds); default 1: the model's own seed only")
    add_executor_arguments(evaluate, workers_default=2,
                           workers_help="trainings run at once for --seeds (processes of one thread each)")
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bars")
    evaluate.set_defaults(func=run_evaluate)


def train_config_from_args(args: argparse.Namespace) -> Any:
    """The TrainConfig of ``--config`` (or the defaults) with the flags that were given applied."""
    from ttnpb.config import ConfigError
    from ttnpb.model.config import TrainConfig

    config = TrainConfig.from_yaml(args.config) if args.config else TrainConfig()
    given = {field: getattr(args, flag[2:].replace("-", "_")) for flag, (field, _, _) in _TRAIN_FLAGS.items()}
    changes: dict[str, Any] = {field: value for field, value in given.items() if value is not None}
    if args.no_pb:
        changes["use_pb"] = False
    if args.position_features is not None:
        changes["network"] = config.network.with_position_features(args.position_features)
    try:
        return dataclasses.replace(config, **changes)
    except ConfigError as err:
        raise ConfigError(f"command line: {err}") from None


def resume_command(args: argparse.Namespace) -> str:
    """The ``ttnpb train`` command line that continues the run ``args`` describe."""
    parts = ["ttnpb", "train", str(args.dataset), "--out", str(args.out)]
    if args.config:
        parts += ["--config", str(args.config)]
    for flag in _TRAIN_FLAGS:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None:
            parts += [flag, str(value)]
    if args.no_pb:
        parts.append("--no-pb")
    if args.position_features:
        parts += ["--position-features", args.position_features]
    if args.log_dir:
        parts += ["--log-dir", str(args.log_dir)]
    return shlex.join([*parts, "--resume"])


def run_train(args: argparse.Namespace) -> int:
    from ttnpb.model.training import train

    config = train_config_from_args(args)
    check_output_file("--out", args.out, args.dataset, args.config)
    log_dir = args.log_dir or args.out.parent / "runs" / args.out.stem
    try:
        model = train(args.dataset, args.out, config, resume=args.resume, progress=not args.no_progress,
                      log_dir=log_dir)
    except KeyboardInterrupt:
        print(f"\ntraining interrupted; the last completed epoch is saved. Continue with:\n"
              f"  {resume_command(args)}", file=sys.stderr)
        return 130
    meta = model.metadata
    how = "early stop" if meta["stopped_early"] else "epoch limit"
    print(f"model: {args.out} (best epoch {meta['best_epoch']} of {meta['epochs_run']}, {how}, "
          f"{meta['train_seconds']:.0f} s of training)")
    print(f"held-out one-step loss (normalised MSE): {meta['validation_loss']:.4f}  "
          f"(persistence {meta['persistence_validation_loss']:.4f})")
    if model.uses_pb:
        print("trained PBs:")
        for info, pb in zip(model.trials, model.pbs_numpy(), strict=True):
            print(f"  {info.name}  {info.surface:<14} σ=({info.sigma[0]:g}, {info.sigma[1]:g})  "
                  f"p = ({pb[0]:+.3f}, {pb[1]:+.3f})")
    print(f"TensorBoard: tensorboard --logdir {log_dir}")
    return 0


@contextlib.contextmanager
def removed_if_it_fails(out: Path) -> Iterator[None]:
    """The folder ``out`` and the parents of it that do not exist yet are removed again, deepest first,
    should the block fail while they are still empty: a refused command creates nothing, and one that
    fails later loses nothing (a folder holding anything, a cached baseline say, is kept)."""
    missing = []
    folder = Path(out)
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    try:
        yield
    except BaseException:
        for folder in missing:
            try:
                folder.rmdir()  # only an empty folder: anything written into it stays
            except OSError:
                break
        raise


def run_evaluate(args: argparse.Namespace) -> int:
    from ttnpb.experiments.evaluation import evaluate, format_prediction_table, format_seed_table
    from ttnpb.sensor.layout import SUMMARY_NAMES

    check_count("--horizon", args.horizon, TTNPBError)
    if args.short_history < 0:
        raise TTNPBError(f"--short-history = {args.short_history}: expected an integer >= 0 steps (0 skips "
                         "the table)")
    if args.out.exists() and not args.out.is_dir():
        raise TTNPBError(f"--out {args.out}: is a file, where a folder is needed")
    # evaluate() checks its inputs before it makes --out or trains a network; a failure after that
    # removes the folders it made while they are still empty
    with executor_from_args(args) as executor, removed_if_it_fails(args.out):
        result = evaluate(args.model, args.dataset, args.out, no_pb_model_path=args.no_pb_model,
                          horizon=args.horizon, progress=not args.no_progress,
                          short_history=args.short_history or None, seeds=args.seeds, executor=executor)
    h = result["horizon"]
    tables = [("prediction", "the LSTM state warmed up over the whole preceding trial")]
    if "prediction_short_history" in result:
        tables.append(("prediction_short_history",
                       f"the state warmed up over only the last {result['short_history']} steps"))
    for key, how in tables:
        print(f"prediction error on the held-out parts, {how}; RMSE [sensor unit] (* best {h}-step):")
        print(format_prediction_table(result[key], h))
        failing = [s for s, ok in result[f"{key}_beats_baselines"].items() if not ok]
        print(f"TTNPB beats both baselines on {h}-step error for "
              + ("every surface" if not failing else f"{len(result[key]) - len(failing)} of "
                 f"{len(result[key])} surfaces (not: {', '.join(failing)})") + "\n")
    r2 = result["summary_change_r2"]
    print("how well each network predicts the one-step change of what u moves (R² on the held-out "
          "steps; 1 is perfect, 0 no better than the mean change):")
    print(f"{'surface':<16}" + "".join(f"{f'{net} {name}':>20}" for net in r2 for name in SUMMARY_NAMES))
    for surface in r2["ttnpb"]:
        print(f"{surface:<16}" + "".join(f"{r2[net][surface][name]:>20.2f}" for net in r2
                                         for name in SUMMARY_NAMES))
    print()
    if "prediction_seeds" in result:
        comparison = result["prediction_seeds"]
        seeds = comparison["seeds"]
        print(f"over training seeds {', '.join(map(str, seeds))} (each trains both networks): {h}-step RMSE "
              "[sensor unit], mean ± std, and in how many seeds TTNPB beat the no-PB network:")
        print(format_seed_table(comparison, h))
        failing = [s for s, ok in comparison["beats_baselines"].items() if not ok]
        print("on the means, TTNPB beats both baselines for "
              + ("every surface" if not failing else f"{len(comparison['mean']) - len(failing)} of "
                 f"{len(comparison['mean'])} surfaces (not: {', '.join(failing)})") + "\n")
    pb = result["pb_map"]
    print(f"PB map: nearest other trial is the same surface for {pb['nn_same_surface']:.2f} of trials "
          f"(aim >= 0.8); silhouette by surface {pb['silhouette']:.2f} (aim >= 0.5)")
    print(f"  PC1 order: {' < '.join(pb['pc1_order'])}")
    print(f"  PC2 order: {' < '.join(pb['pc2_order'])}")
    for axis, prop in (("pc1", "friction"), ("pc2", "softness")):
        rho = pb.get(f"{axis}_{prop}_spearman")
        if rho is not None and not math.isnan(rho):
            print(f"  {axis.upper()} vs {prop}: Spearman {rho:+.2f}")
    print(f"wrote {Path(args.out) / 'pb_map.png'} and {Path(args.out) / 'evaluation.json'}")
    return 0

"""``ttnpb train-encoder``: fit the PB encoder (the amortised online estimate) of a trained model.

torch is imported only when the command runs, so ``ttnpb --help`` stays quick.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ttnpb.commands.common import check_output_file, output_file_argument


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train-encoder", help="fit the PB encoder (a PB from the last steps in one pass) of a trained model",
        description="Fit a small encoder that maps the last --window transitions (F, x, u, next F) to a "
        "PB, on windows of the training parts of the dataset's trials, each window's target the PB the "
        "model learned for its trial; the held-out parts give the validation figures. The encoder starts "
        "and re-initialises the online PB estimate (ttnpb recognize/control --estimator encoder|hybrid). "
        "Written beside MODEL (ttnpb.pt -> ttnpb.encoder.pt) unless --out is given.")
    parser.add_argument("model", type=Path, metavar="MODEL", help="model file from ttnpb train")
    parser.add_argument("dataset", type=Path, metavar="DATASET", help="the dataset the model was trained on")
    parser.add_argument("--out", type=output_file_argument("ttnpb.encoder.pt"), default=None,
                        help="encoder file (default: beside MODEL)")
    parser.add_argument("--window", type=int, default=None,
                        help="longest history [transitions] (10; at most the longest run of "
                        "training transitions in the dataset)")
    parser.add_argument("--iterations", type=int, default=None, help="Adam steps (default 3000)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the init and sampling (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from ttnpb.experiments.recognition import _progress_bar
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.encoder import EncoderConfig, encoder_path_for, fit_encoder, require_pb, save_encoder
    from ttnpb.model.training import read_dataset

    changes = {k: v for k, v in (("window", args.window), ("iterations", args.iterations),
                                 ("seed", args.seed)) if v is not None}
    config = dataclasses.replace(EncoderConfig(), **changes)  # checks the values
    if args.threads < 1:
        from ttnpb.config import ConfigError

        raise ConfigError(f"--threads = {args.threads}: expected an integer >= 1")
    out = args.out or encoder_path_for(args.model)
    check_output_file("--out", out, args.model, args.dataset)
    torch.set_num_threads(args.threads)
    model = load_model(args.model)
    require_pb(model)  # before the dataset is read
    trials = read_dataset(args.dataset)
    bar = _progress_bar(config.iterations, "train encoder", not args.no_progress)
    try:
        fitted, report = fit_encoder(model, trials, config, progress=bar.update)
    finally:
        bar.close()
    save_encoder(fitted, out)
    print(json.dumps({k: v for k, v in report.items() if k != "config"}, indent=2))
    print(f"wrote {out}")
    return 0

"""``ttnpb sweep CONFIG --out DIR``: a Ray Tune sweep of training and planner settings (see
:mod:`ttnpb.experiments.sweep`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ttnpb.commands.common import ray_arguments


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "sweep", help="sweep training and planner settings with Ray Tune (results.csv, sweep.png)",
        description="Train and evaluate one model per setting of the sweep CONFIG (YAML: dataset, search, "
        "objective, mode, samples, train, control; see examples/sweep.yaml) with Ray Tune, and write "
        "results.csv and sweep.png into --out. Running the same command again resumes the sweep; another "
        "config needs a new --out.")
    parser.add_argument("config", type=Path, metavar="CONFIG", help="the sweep YAML")
    parser.add_argument("--out", type=Path, required=True, help="folder for the results (shared storage)")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="CPUs of the local Ray instance (trials run at once) when --ray has no ADDRESS")
    parser.add_argument("--ray", nargs="?", const=True, default=True, metavar="ADDRESS",
                        help="the Ray cluster to run on (e.g. HEAD:6379 or auto); default: a local instance")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ttnpb.execution import ClusterLost, RayExecutor
    from ttnpb.experiments.sweep import check_sweep, load_sweep_config, run_sweep

    config = load_sweep_config(args.config)
    # a bad dataset or another sweep in --out: one line, before Ray starts
    check_sweep(config, args.out, f"{args.config}: ")
    executor = RayExecutor(None if args.ray is True else str(args.ray),
                           workers=args.workers if args.ray is True else None)
    command = shlex.join(["ttnpb", "sweep", str(args.config), "--out", str(args.out), *ray_arguments(args)])
    try:
        path = run_sweep(config, args.out)
    except (KeyboardInterrupt, ClusterLost):
        print(f"ttnpb sweep: stopped; finished trials are kept. Resume with: {command}", file=sys.stderr)
        return 130
    finally:
        executor.shutdown()
    print(f"wrote {path} and {path.parent / 'sweep.png'}")
    return 0

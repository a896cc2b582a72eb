"""``ttnpb reproduce --out runs/NAME [--quick] [--replicas K]``: the whole study in simulation, in K
independent replicas, cached and resumable, ending in report.html, report.md and metrics.json (see
:mod:`ttnpb.experiments.reproduce`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ttnpb.errors import TTNPBError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reproduce",
        help="run every experiment of the paper in simulation and write the report",
        description="Collect the training set (surfaces x σ settings), train TTNPB and its PB encoder, draw "
        "the PB map, run online recognition, the comparison of the online PB estimators (paper, encoder, "
        "hybrid) and the control experiment (tasks 1-3 x Basic, Correct, Wrong, Adaptive with the hybrid "
        "estimator), and write report.html, report.md and metrics.json into --out. Each stage is cached in "
        "the run folder and skipped when its inputs are unchanged; an interrupted run resumes when started "
        "again.",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="run folder, e.g. runs/demo (created; reused to skip or resume stages)")
    scale = parser.add_mutually_exclusive_group()
    scale.add_argument("--quick", action="store_true",
                       help="the same report on less data (about 3 minutes on 2 cores)")
    scale.add_argument("--preset", choices=("full", "quick", "tiny"), default=None,
                       help="full (the paper's scale, default), quick, or tiny (the CI end-to-end test)")
    parser.add_argument("--config", type=Path, default=None, metavar="YAML",
                        help="override fields of the preset (collect, train, encoder, recognition, "
                        "comparison, control, pb_value, curved, render)")
    parser.add_argument("--replicas", type=int, default=None, metavar="K",
                        help="independent replicas of everything random (collection, training and experiment "
                        "seeds), each in runs/NAME/replica<r>; every claim is judged in each and over them "
                        "(default: the preset's, 3 for full, 1 for quick, 2 for tiny)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="local cores to use: min(K, N) replicas side by side (default: the preset's "
                        "collect.workers, 2)")
    parser.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                        help="run the replicas as units of work on Ray: the cluster at ADDRESS, or without "
                        "ADDRESS a local Ray instance of --workers CPUs (see docs/cluster.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (stage lines only)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ttnpb.experiments.reproduce import ReproduceConfig, check_reproduce_config, preset, reproduce

    name = "quick" if args.quick else (args.preset or "full")
    config = preset(name)
    if args.config is not None:
        config = ReproduceConfig.from_yaml(args.config, base=config)
    import dataclasses

    from ttnpb.config import ConfigError

    for option, value in (("--replicas", args.replicas), ("--workers", args.workers)):
        if value is not None and value < 1:
            raise ConfigError(f"{option} {value}: expected a positive integer")
    if args.replicas is not None:
        config = dataclasses.replace(config, replicas=args.replicas)
    if args.workers is not None:
        collect = dataclasses.replace(config.collect, workers=args.workers)
        config = dataclasses.replace(config, collect=collect)
    command = ["ttnpb", "reproduce", "--out", str(args.out)] + (["--quick"] if args.quick else [])
    if args.preset:
        command += ["--preset", args.preset]
    if args.config:
        command += ["--config", str(args.config)]
    for option, value in (("--replicas", args.replicas), ("--workers", args.workers)):
        if value is not None:
            command += [option, str(value)]
    if args.ray is not None:
        command += ["--ray"] if args.ray is True else ["--ray", str(args.ray)]
    check_reproduce_config(config)  # a bad config: one line, before Ray starts or any stage runs
    print(f"ttnpb reproduce: preset {name}, {config.replicas} replica(s), run folder {args.out}",
          file=sys.stderr)
    from ttnpb.data.collection import CollectionInterrupted
    from ttnpb.execution import make_executor, shutdown_executor

    executor = make_executor(config.collect.workers, ray=args.ray) if args.ray is not None else None
    try:
        result = reproduce(args.out, config, progress=not args.no_progress, executor=executor)
    except (KeyboardInterrupt, CollectionInterrupted):
        print(f"ttnpb reproduce: interrupted; finished stages are kept. Resume with: {shlex.join(command)}",
              file=sys.stderr)
        return 130
    except TTNPBError:
        print(f"ttnpb reproduce: stopped; finished stages are kept, the failed one resumes with: "
              f"{shlex.join(command)}", file=sys.stderr)
        raise
    finally:
        if executor is not None:
            shutdown_executor(executor)
    report = result.results["report"]
    from ttnpb.experiments.report import load_metrics

    metrics = load_metrics(args.out / report["metrics"])
    claims = metrics["claims"]
    held = sum(1 for c in claims if c["holds"] is True)
    for claim in claims:
        verdict = {True: "holds", False: "DOES NOT HOLD", None: "not checked"}[claim["holds"]]
        print(f"  [{verdict}] {claim['topic']}: {claim['paper']} -- {claim['measured']}")
        for replica in claim["per_replica"]:
            print(f"      replica {replica['replica']}: {replica['measured']}")
    print(f"{held} of {len(claims)} claims hold over {metrics['replicas']} replica(s); "
          f"stages took {metrics['timing']['total_s']:.0f} s, "
          f"peak memory {metrics['resources']['peak_rss_mb']:.0f} MiB "
          f"({len(result.ran)} stages run, {len(result.skipped)} cached)")
    print(f"report: {args.out / report['html']}  (also {args.out / report['markdown']}, "
          f"{args.out / report['metrics']})")
    return 0

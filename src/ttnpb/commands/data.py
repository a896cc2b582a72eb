"""``ttnpb collect`` (record the random-walk trials) and ``ttnpb data info|validate`` (inspect a file)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ttnpb.commands.common import (
    add_backend_arguments,
    add_executor_arguments,
    executor_from_args,
    output_file_argument,
    ray_arguments,
    sim_config_from_args,
    wipe_config_from_args,
)
from ttnpb.data.collection import (
    DEFAULT_FLUSH_INTERVAL,
    CollectionInterrupted,
    CollectionLost,
    collect_dataset,
)
from ttnpb.data.dataset import TrialHeader, read_root_attrs, summarize, validate
from ttnpb.errors import TTNPBError
from ttnpb.sim.materials import TRAINING_SURFACES


def register(subparsers: argparse._SubParsersAction) -> None:
    collect = subparsers.add_parser(
        "collect", help="record random-walk trials (the paper's training data) into an HDF5 file",
        description="Record one trial per surface and sigma setting: u performs the paper's clipped "
        "Gaussian random walk through the P-controller and the safety layer. Steps are written as they "
        "are recorded; a killed or interrupted run is continued with --resume.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    collect.add_argument("--surfaces", default=",".join(TRAINING_SURFACES),
                         help="comma-separated surface presets or surface YAML files, material@shape for a "
                              "curved sheet wiped along its scanned surface (sim); names (hardware)")
    collect.add_argument("--sigmas", default="both", choices=("both", "large", "small"),
                         help="random-walk step sizes (σ_θ, σ_z): large (10, 30), small (3, 10), or both")
    collect.add_argument("--steps", type=int, default=1000, help="control steps per trial (5 Hz)")
    collect.add_argument("--out", type=output_file_argument("dataset.h5"), required=True,
                         help="the HDF5 file to write")
    collect.add_argument("--seed", type=int, default=0, help="collection seed (each trial's derives from it)")
    collect.add_argument("--resume", action="store_true",
                         help="continue --out to the requested length (after a kill or Ctrl-C)")
    collect.add_argument("--overwrite", action="store_true",
                         help="record --out afresh if it exists (its old trials are deleted)")
    collect.add_argument("--split", default="train", help="name of the mask listing this collection's trials")
    collect.add_argument("--flush-interval", type=float, default=DEFAULT_FLUSH_INTERVAL, metavar="S",
                         help="[s] most wall time between writes of a running trial's steps")
    collect.add_argument("--no-progress", action="store_true", help="no progress bars")
    collect.add_argument("--yes", action="store_true",
                         help="hardware: do not wait for Enter before each trial (the simulator never waits)")
    add_backend_arguments(collect)
    add_executor_arguments(collect, workers_help="processes recording trials in parallel (sim)")
    collect.set_defaults(func=run_collect)

    data = subparsers.add_parser("data", help="inspect, check, export or import a dataset file",
                                 description="Inspect (info), check (validate), export or import a ttnpb "
                                 "HDF5 dataset (docs/dataset.md).")
    actions = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    info = actions.add_parser("info",
                              help="print a table of the trials in FILE; exit 1 if it fails validation")
    info.add_argument("file", type=Path, metavar="FILE")
    info.set_defaults(func=run_info)
    check = actions.add_parser("validate", help="check FILE; exit 1 with the reasons if anything is wrong")
    check.add_argument("file", type=Path, metavar="FILE")
    check.set_defaults(func=run_validate)
    export = actions.add_parser("export", help="write FILE as a LeRobotDataset v3.0 folder",
                                description="Write the trials of FILE as a LeRobotDataset v3.0 folder "
                                "(meta/info.json, meta/stats.json, meta/tasks.parquet, meta/episodes/, "
                                "data/chunk-000/*.parquet): observation.tactile (24, 3), observation.state, "
                                "action = u, plus every field at full precision for `ttnpb data import`.")
    export.add_argument("file", type=Path, metavar="FILE")
    export.add_argument("--format", choices=("lerobot",), default="lerobot", help="output format")
    export.add_argument("--out", type=Path, required=True, metavar="DIR", help="new (or empty) folder")
    export.set_defaults(func=run_export)
    imp = actions.add_parser("import", help="read a folder written by `ttnpb data export` into a file",
                             description="Write a LeRobotDataset v3.0 folder written by `ttnpb data export` "
                             "back into the HDF5 store (bit for bit the exported file's arrays and "
                             "attributes), for training.")
    imp.add_argument("folder", type=Path, metavar="DIR")
    imp.add_argument("--format", choices=("lerobot",), default="lerobot", help="input format")
    imp.add_argument("--out", type=output_file_argument("dataset.h5"), required=True, metavar="FILE",
                     help="new dataset file")
    imp.set_defaults(func=run_import)


def resume_command(args: argparse.Namespace, yes: bool = False) -> str:
    """The ``ttnpb collect`` command line that continues the collection ``args`` describe, as it was run:
    every option that shapes the file (the plan, the split, the backend and its configs, the workers) and
    every one that shapes how it runs (``--yes``, ``--flush-interval``, ``--no-progress``), so that the
    printed command parses to the same settings plus ``--resume`` (``--overwrite`` is left out: it would
    record the file afresh). ``yes``: add ``--yes`` even where the original lacked it (its prompt found no
    one to answer). ``--resume`` comes last."""
    parts = ["ttnpb", "collect", "--surfaces", args.surfaces, "--sigmas", args.sigmas,
             "--steps", str(args.steps), "--seed", str(args.seed), "--out", str(args.out)]
    parts += ray_arguments(args)
    if args.split != "train":
        parts += ["--split", args.split]
    if args.backend != "sim":
        parts += ["--backend", args.backend]
    for flag, value in (("--config", args.config), ("--sim-config", args.sim_config),
                        ("--wipe-config", args.wipe_config)):
        if value is not None:
            parts += [flag, str(value)]
    if args.flush_interval != DEFAULT_FLUSH_INTERVAL:
        parts += ["--flush-interval", repr(float(args.flush_interval))]
    if args.no_progress:
        parts.append("--no-progress")
    if args.yes or yes:  # a hardware collect without it waits for Enter before each trial
        parts.append("--yes")
    parts.append("--resume")
    return shlex.join(parts)


class NoAnswer(TTNPBError):
    """A hardware collection's prompt before a trial read the end of standard input (no terminal, a
    closed pipe): no one can confirm that the surface is in place."""


def _ask_for_surface(header: TrialHeader) -> None:
    try:
        input(f"{header.name}: put the surface '{header.surface}' under the pad (σ = {header.sigma_name}), "
              "then press Enter (Ctrl-C stops) ")
    except EOFError:
        print()  # end the prompt's line
        raise NoAnswer(f"{header.name}: standard input is closed, so no one can press Enter once the "
                       f"surface '{header.surface}' is under the pad; put it there and run with --yes, which "
                       "does not wait (every step recorded so far is kept)") from None


def run_collect(args: argparse.Namespace) -> int:
    if args.shape is not None:
        raise TTNPBError(f"--shape {args.shape}: name a curved surface in --surfaces as material@shape "
                         "(e.g. foam@cylinder), so flat and curved trials can share one file")
    sim_config = sim_config_from_args(args)
    wipe_config = wipe_config_from_args(args)
    try:
        with executor_from_args(args) as executor:
            out = collect_dataset(
                args.out, args.surfaces, args.sigmas, args.steps, seed=args.seed, executor=executor,
                resume=args.resume, overwrite=args.overwrite, wipe_config=wipe_config, sim_config=sim_config,
                progress=not args.no_progress, backend=args.backend, hardware_config=args.config,
                split=args.split, flush_interval=args.flush_interval,
                before_trial=_ask_for_surface if args.backend != "sim" and not args.yes else None)
    except CollectionInterrupted as stopped:
        print(f"ttnpb: {stopped}\nto continue, run:\n  {resume_command(args)}", file=sys.stderr)
        return 130
    except CollectionLost as lost:
        print(f"ttnpb: error: {lost}\nto continue, run:\n  {resume_command(args)}", file=sys.stderr)
        return 2
    except NoAnswer as unanswered:
        print(f"ttnpb: error: {unanswered}\nto continue, run:\n  {resume_command(args, yes=True)}",
              file=sys.stderr)
        return 2
    rows = summarize(out)
    print(f"{out}: {len(rows)} trials, {sum(r.steps for r in rows)} steps")
    return 0


def format_table(rows: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows)
    return "\n".join(lines)


def run_info(args: argparse.Namespace) -> int:
    rows = summarize(args.file)
    attrs = read_root_attrs(args.file)
    print(f"{args.file}: {len(rows)} trials, {sum(r.steps for r in rows)} steps, "
          f"backend {attrs.get('backend')}, "
          f"split {attrs.get('split')}, seed {attrs.get('collection_seed')}, written by ttnpb "
          f"{attrs.get('ttnpb_version')} on {attrs.get('created_utc', '?')}")
    table = [["trial", "surface", "σ_θ", "σ_z", "seed", "steps", "time [s]", "status"]]
    for r in rows:
        table.append([r.name, r.surface, f"{r.sigma[0]:g}", f"{r.sigma[1]:g}", str(r.seed),
                      f"{r.steps}/{r.steps_requested}", f"{r.duration:.1f}", r.status])
    print(format_table(table))
    problems = validate(args.file)  # the table alone would not show a NaN value or a corrupt chunk
    if problems:
        print(f"{args.file}: fails validation with {len(problems)} problem(s), the first: {problems[0]} "
              f"(all of them: ttnpb data validate {args.file})", file=sys.stderr)
        return 1
    return 0


def run_validate(args: argparse.Namespace) -> int:
    problems = validate(args.file)
    if problems:
        print(f"{args.file}: {len(problems)} problem(s)", file=sys.stderr)
        for problem in problems:
            print(f"  {problem}", file=sys.stderr)
        return 1
    rows = summarize(args.file)
    unfinished = [r.name for r in rows if r.steps < r.steps_requested]
    note = f"; unfinished: {', '.join(unfinished)}" if unfinished else ""
    print(f"{args.file}: ok ({len(rows)} trials, {sum(r.steps for r in rows)} steps{note})")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from ttnpb.data.lerobot import export_lerobot

    info = export_lerobot(args.file, args.out)
    print(f"{args.out}: LeRobotDataset {info['codebase_version']}, {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps")
    return 0


def run_import(args: argparse.Namespace) -> int:
    from ttnpb.data.lerobot import import_lerobot

    out = import_lerobot(args.folder, args.out)
    rows = summarize(out)
    print(f"{out}: {len(rows)} trials, {sum(r.steps for r in rows)} steps (from {args.folder})")
    return 0

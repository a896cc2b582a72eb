"""Arguments and helpers shared by the subcommands that move the arm (sim, collect, recognize, control)."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

from ttnpb.config import WipeConfig, check_count, check_seed
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor, make_executor, shutdown_executor
from ttnpb.files import atomic_write_text
from ttnpb.robot.base import Robot
from ttnpb.robot.factory import BACKENDS, create_robot
from ttnpb.robot.surface import SurfaceRef, surface_ref

# the "stopped" of a single run's summary (control.json, recognition.json) while the run goes on, as a
# dataset's trial says "recording" while it records; at the end it becomes None (finished), the safety
# violation, "interrupted" (Ctrl-C) or "failed: <the error>", so a summary still saying "recording" is a
# run that was killed
RECORDING = "recording"


@contextlib.contextmanager
def recording_summary(path: Path, started: Mapping[str, object]) -> Iterator[None]:
    """A single run's summary file ``path`` while the run goes on: ``started`` (the run's settings) with
    ``"stopped": "recording"`` written before it, and, should the run end in an error or a Ctrl-C outside
    its steps, ``"stopped": "failed: <the error>"`` or ``"interrupted"`` written before the exception goes
    on, so that a summary still saying ``recording`` is a run that was killed. A run that ends writes its
    own summary over it."""
    atomic_write_text(path, json.dumps({**started, "stopped": RECORDING}, indent=2))
    try:
        yield
    except (Exception, KeyboardInterrupt) as err:
        stopped = "interrupted" if isinstance(err, KeyboardInterrupt) else f"failed: {err}"
        atomic_write_text(path, json.dumps({**started, "stopped": stopped}, indent=2))
        raise


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """--backend, --config (hardware YAML), --sim-config, --wipe-config."""
    group = parser.add_argument_group("robot backend")
    group.add_argument("--backend", choices=BACKENDS, default="sim",
                       help="sim (MuJoCo, default) or mycobot (real arm and uSkin)")
    group.add_argument("--config", type=Path, default=None, metavar="HW_YAML",
                       help="hardware config for --backend mycobot (see examples/hw.yaml)")
    group.add_argument("--sim-config", type=Path, default=None, metavar="YAML",
                       help="simulator parameters (arm compliance, sensor model); defaults if omitted")
    group.add_argument("--wipe-config", type=Path, default=None, metavar="YAML",
                       help="controller gains, input range, wiping path, safety limits")
    group.add_argument("--shape", default=None, metavar="SHAPE",
                       help="sim only: the surface's shape, a preset (cylinder, bowl, wave, tilted) or a "
                            "shape YAML file; flat if omitted")


def wipe_config_from_args(args: argparse.Namespace) -> WipeConfig:
    path = getattr(args, "wipe_config", None)
    return WipeConfig.from_yaml(path) if path else WipeConfig()


def surface_from_args(args: argparse.Namespace, value: str | None = None) -> SurfaceRef:
    """``value`` (default ``--surface``) as a surface reference: on the simulator a preset or a surface
    YAML file (an unknown name fails here, before anything moves); on the real arm a label."""
    return surface_ref(value if value is not None else args.surface, simulated=args.backend == "sim")


def sim_config_from_args(args: argparse.Namespace):
    """The simulator parameters of ``--sim-config`` (None: the defaults, or the real arm), after checking
    that every config flag given is one ``--backend`` reads: ``--config`` is the real arm's, ``--sim-config``
    and ``--shape`` the simulator's. A flag the backend would leave unread is refused, so that a run never
    ignores a file its user named. Returns a :class:`ttnpb.sim.config.SimConfig` or None."""
    simulated = args.backend == "sim"
    if simulated and args.config is not None:
        raise TTNPBError(f"--config {args.config}: a hardware config is read by --backend mycobot only; "
                         "the simulator's parameters go in --sim-config")
    sim_config_path = getattr(args, "sim_config", None)
    if not simulated and sim_config_path is not None:
        raise TTNPBError(f"--sim-config {sim_config_path}: simulator parameters are read by --backend sim "
                         f"only; --backend {args.backend} takes its hardware config from --config")
    shape = getattr(args, "shape", None)
    if not simulated and shape is not None:
        raise TTNPBError(f"--shape {shape}: shapes exist in the simulator only (--backend sim)")
    if sim_config_path is None:
        return None
    from ttnpb.sim.config import SimConfig

    return SimConfig.from_yaml(sim_config_path)


def make_output_folder(out: Path) -> None:
    """Make the command's --out folder; a command calls it once its inputs have been read, so that a bad
    input leaves no folder behind."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise TTNPBError(f"--out {out}: cannot create the folder ({err.strerror})") from None


def output_file_argument(example: str) -> Callable[[str], Path]:
    """The argparse ``type`` of a flag that names a file to write (``example``: a file name for the
    message, e.g. ``ttnpb.pt``). A name that ends in a path separator names a folder: ``Path`` would drop
    the separator and the command would write a file of the folder's name, so it is refused while the
    arguments are parsed, before any work."""
    def parse(text: str) -> Path:
        if text.endswith(("/", os.sep)):
            raise argparse.ArgumentTypeError(f"{text!r} ends in {text[-1]!r}, which names a folder; name the "
                                             f"file to write, e.g. {text}{example}")
        return Path(text)

    parse.__name__ = "output file"  # argparse names the type by it in its messages
    return parse


def check_output_file(flag: str, out: Path, *inputs: Path | None, needed: str = "a file",
                      example: str | None = None) -> None:
    """Refuse the output file ``out`` (the command's ``flag``) before any work is done if it is a folder
    (the work would be lost when the file is written at the end) or the same file as one of ``inputs``,
    the files the command reads (None: not given), which writing it would destroy. ``needed`` names the
    file in the message, and ``example`` (a file name) suggests one inside the folder."""
    if out.is_dir():
        suggestion = f" (e.g. {flag} {out / example})" if example else ""
        raise TTNPBError(f"{flag} {out}: is a folder, where {needed} is needed{suggestion}")
    for path in inputs:
        if path is not None and out.exists() and path.exists() and os.path.samefile(out, path):
            raise TTNPBError(f"{flag} {out}: is the input file {path}, which writing it would destroy; "
                             f"choose another {flag}")


def check_seed_arguments(args: argparse.Namespace) -> None:
    """Check every command's ``--seed`` (an integer from 0 to ``ttnpb.config.MAX_SEED``) and ``--seeds``
    (a positive count) before it runs: numpy refuses a negative seed only once a run has begun, with a
    traceback, and a study of no seeds would end in an empty table. A flag left out (None) is skipped."""
    seed = getattr(args, "seed", None)
    if seed is not None:
        check_seed("--seed", seed, TTNPBError)
    seeds = getattr(args, "seeds", None)
    if seeds is not None:
        check_count("--seeds", seeds, TTNPBError)


def require_simulator(args: argparse.Namespace, what: str) -> None:
    """Refuse ``--backend`` other than sim for ``what`` (a study: it builds every surface and seed it runs,
    which only the simulator can), rather than run it in simulation while the user named the real arm."""
    if args.backend != "sim":
        raise TTNPBError(f"{what} runs in the simulator only (it builds each surface it runs on); drop "
                         f"--backend {args.backend}, or run single trials on the real arm")


def refuse_unread(args: argparse.Namespace, what: str, *names: str) -> None:
    """Refuse each flag of ``names`` (argparse destinations, e.g. ``"sim_config"``) given with ``what``,
    which does not read it: a setting the user named is never silently left out."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None:
            raise TTNPBError(f"--{name.replace('_', '-')} {value}: {what} does not read it; drop it")


def settle_mode_flags(args: argparse.Namespace, mode: str, what: str,
                      flags: Mapping[str, Mapping[str, object]]) -> None:
    """The flags that only some modes of a command read (``flags``: argparse destination -> {mode that
    reads it: its default there}; ``None`` on the parser, so that a flag the user gave can be told from
    one left out): refuse each one given that ``mode`` does not read (``what`` names the mode), and give
    each one it reads and the user left out its default."""
    for name, defaults in flags.items():
        if mode not in defaults:
            refuse_unread(args, what, name)
        elif getattr(args, name) is None:
            setattr(args, name, defaults[mode])


def refuse_parallel_flags(args: argparse.Namespace, what: str) -> None:
    """Refuse --workers N (N != 1) and --ray for ``what``, a single run in this process."""
    given = [f"--workers {args.workers}"] if args.workers != 1 else []
    ray = getattr(args, "ray", None)
    if ray is not None:
        given.append("--ray" if ray is True else f"--ray {ray}")
    if given:
        raise TTNPBError(f"{' '.join(given)}: {what} runs in this process and does not read it; drop it")


def robot_from_args(args: argparse.Namespace, surface: SurfaceRef | None = None) -> Robot:
    """The robot the arguments name; ``surface`` is used by the simulator only."""
    sim_config = sim_config_from_args(args)
    return create_robot(args.backend, surface=surface, sim_config=sim_config, hardware_config=args.config,
                        shape=getattr(args, "shape", None))


def add_executor_arguments(parser: argparse.ArgumentParser, workers_default: int = 1,
                           workers_help: str = "local processes running units of work in parallel") -> None:
    """--workers N (local processes) and --ray [ADDRESS] (a Ray cluster, or a local Ray instance)."""
    group = parser.add_argument_group("parallel work")
    group.add_argument("--workers", type=int, default=workers_default, metavar="N", help=workers_help)
    group.add_argument("--ray", nargs="?", const=True, default=None, metavar="ADDRESS",
                       help="run the units of work on Ray: on the cluster at ADDRESS (e.g. HEAD:6379 or "
                       "auto; see docs/cluster.md), or without ADDRESS on a local Ray instance of "
                       "--workers CPUs")


def ray_arguments(args: argparse.Namespace) -> list[str]:
    """The --workers/--ray part of a command line that repeats ``args`` (e.g. the one that resumes)."""
    parts = ["--workers", str(args.workers)] if args.workers != 1 else []
    ray = getattr(args, "ray", None)
    if ray is True:
        parts.append("--ray")
    elif ray:
        parts += ["--ray", str(ray)]
    return parts


@contextlib.contextmanager
def executor_from_args(args: argparse.Namespace) -> Iterator[Executor]:
    """The executor ``--workers``/``--ray`` name, released (a local Ray instance stopped) at the end."""
    executor = make_executor(args.workers, ray=getattr(args, "ray", None))
    try:
        yield executor
    finally:
        shutdown_executor(executor)

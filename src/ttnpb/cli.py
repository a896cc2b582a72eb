"""The ``ttnpb`` command line. Each subcommand lives in its own module under ``ttnpb.commands`` with a
``register(subparsers)`` function that adds its parser and sets ``func``; this file lists them."""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from typing import Any

from ttnpb.commands.common import check_seed_arguments
from ttnpb.errors import TTNPBError
from ttnpb.version import __version__

# module names under ttnpb.commands, in the order --help lists them (explicit: no import side effects)
COMMAND_MODULES = ("sim", "scan", "data", "model", "encoder", "recognize", "control", "reproduce", "sweep",
                   "hardware")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ttnpb",
        description="Wiping with a tactile skin on a low-rigidity arm: simulate, collect, train, "
        "recognise surfaces, control contact, reproduce the paper.",
    )
    parser.add_argument("--version", action="version", version=f"ttnpb {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"ttnpb.commands.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    previous = stop_on_termination()
    try:
        check_seed_arguments(args)
        return int(args.func(args) or 0)
    except TTNPBError as err:
        print(f"ttnpb: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # the file system or the network refused: an --out that cannot be made, no
        # permission, a full disk. What and where, in one line (the commands' own checks name the flag)
        print(f"ttnpb: error: {describe_os_error(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ttnpb: interrupted", file=sys.stderr)
        return 130
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def stop_on_termination() -> dict[int, Any]:
    """SIGTERM and SIGHUP (a ``kill``, a closed terminal or SSH session) stop the command as Ctrl-C does,
    where Python's default ends the process at once: a hardware run would leave the arm pressing the pad
    on the surface and a collection would lose the steps not yet flushed. Each is passed to the SIGINT
    handler in force (a collection's first Ctrl-C ends the trials after their step, lifted off), or raised
    as KeyboardInterrupt. A signal already ignored (``nohup``) stays ignored. Returns the handlers it
    replaced (none outside the main thread, where Python allows no handler)."""
    def forward(signum: int, frame: object) -> None:
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler):
            handler(signal.SIGINT, frame)
        else:  # SIGINT ignored (a background job of a script): terminating must still stop it
            raise KeyboardInterrupt

    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous
    for signum in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if signum is not None and signal.getsignal(signum) is signal.SIG_DFL:
            previous[signum] = signal.signal(signum, forward)
    return previous


def describe_os_error(err: OSError) -> str:
    """``path: reason`` (``path -> other: reason`` for a rename or link) of an OSError, else its text."""
    if err.filename is None:
        return str(err)
    where = str(err.filename) + ("" if err.filename2 is None else f" -> {err.filename2}")
    if isinstance(err, FileExistsError) and err.filename2 is None and not os.path.isdir(err.filename):
        return f"{where}: is a file, where a folder is needed"  # mkdir on a file's path
    return f"{where}: {err.strerror or err}"


if __name__ == "__main__":
    sys.exit(main())

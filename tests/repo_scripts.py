"""Load a script of the repository's ``scripts/`` or ``benchmarks/`` folder as a module, so tests call its
functions and ``main(argv)`` in this process."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_script(path: str) -> ModuleType:
    """The module of ``ROOT / path`` (e.g. ``"scripts/task2_frames.py"``), registered in ``sys.modules``
    under its file's stem (a script's dataclasses look their module up there)."""
    file = ROOT / path
    spec = importlib.util.spec_from_file_location(file.stem, file)
    assert spec is not None and spec.loader is not None, f"no script at {file}"
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module

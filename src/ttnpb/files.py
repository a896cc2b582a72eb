"""Writing a file whole or not at all.

A model, a fitted surface, a stage's record or a report's metrics is read back by a later command (a
resumed run, a cluster worker, a script waiting for ``hw twin``'s config). If a crash, a full disk or
Ctrl-C stops the write halfway, the reader must find the old file, or none, but never half of a new one.
:func:`atomic_write` therefore writes to a temporary file in the same folder, flushes it to the disk, and
renames it onto the path (``os.replace``, atomic within one file system). Any failure removes the
temporary file and re-raises.

The temporary file is created with ``open(..., "x")``, so its permissions follow the umask as a plain
``open`` would. A file on shared storage stays readable by the others that need it; ``tempfile.mkstemp``
would make it 0600.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: str | Path, write: Callable[[IO[Any]], object], *, text: bool = False) -> Path:
    """Call ``write(handle)`` on a new temporary file beside ``path``, flush and fsync it, then rename it
    onto ``path``; returns ``path``. ``text``: the handle is opened for text (UTF-8), else binary. The
    folder must exist. On any failure (``write`` raising included) the temporary file is removed and the
    exception re-raised, and ``path`` is left as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "x" if text else "xb", **({"encoding": "utf-8"} if text else {})) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | Path, content: str) -> Path:
    """``content`` written to ``path`` as UTF-8 text by :func:`atomic_write`; returns ``path``."""
    return atomic_write(path, lambda handle: handle.write(content), text=True)


class StreamedLines:
    """A text file written a line at a time while a run goes on (a run's per-step log): ``header`` when it
    opens, then each :meth:`write` appended and flushed at once.

    A flush hands the line to the operating system, which keeps it when the process dies (SIGKILL, a crash
    of the interpreter), so a killed run leaves every line it wrote. It is no fsync: that would also keep
    the lines through a power cut, at the cost of a wait for the disk in every control step; the file is
    fsynced once, when it closes (at the end of the ``with`` block)."""

    def __init__(self, path: str | Path, header: str) -> None:
        self.path = Path(path)
        self._file = open(self.path, "w", encoding="utf-8")  # closed by close()
        self.write(header)

    def write(self, line: str) -> None:
        """Append ``line`` and its newline, and flush it to the operating system."""
        self._file.write(line + "\n")
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            try:
                os.fsync(self._file.fileno())
            finally:
                self._file.close()

    def __enter__(self) -> StreamedLines:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

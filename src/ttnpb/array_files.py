"""Reading the numpy files a user hands in (a point cloud, a camera transform, a heightfield, a fitted
surface, a run's log): numbers only, never unpickled, and one plain reason when a file is not what it
should be.

``numpy.load`` answers a file of another kind with messages that do not say what is wrong (it reads
anything that is neither ``.npy`` nor ``.npz`` as a pickle, and then suggests loading it unsafely), with a
``zipfile.BadZipFile`` for an archive cut short, and returns an archive where one array was asked for.
:func:`load_array` and :func:`load_arrays` turn each of these into a ``ValueError`` whose text is the
reason alone; callers add the path and what the file was for. An ``OSError`` (no such file, no
permission) passes through as it is.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np


def load_array(path: str | Path) -> np.ndarray:
    """The one array of an ``.npy`` file. Raises ValueError: not an ``.npy`` file of numbers, or an ``.npz``
    archive where one array is needed."""
    data = _load(path)
    if isinstance(data, np.lib.npyio.NpzFile):
        data.close()
        raise ValueError("an .npz archive, where one .npy array is needed")
    return data


def load_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive, by name. Raises ValueError: not an ``.npz`` archive (or one cut
    short), or a member that is damaged or holds Python objects."""
    data = _load(path)
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError("one .npy array, where an .npz archive is needed")
    with data:
        try:
            return {name: np.asarray(data[name]) for name in data.files}
        except (ValueError, zipfile.BadZipFile, EOFError):
            raise ValueError("a damaged array, or one of Python objects (which is never loaded)") from None


def _load(path: str | Path) -> np.ndarray | np.lib.npyio.NpzFile:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, zipfile.BadZipFile, EOFError):  # numpy took it for a pickle and refused it, or a cut
        # archive, or a file too short for its header
        raise ValueError("not a numpy .npy or .npz file of numbers") from None

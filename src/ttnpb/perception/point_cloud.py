"""Point clouds from files, for a real camera: ``.npy`` arrays and ``.ply`` files.

Frame convention: the fit (:mod:`ttnpb.perception.surface_fit`) wants points in the robot base frame
(the DH frame 0: z up along joint 1, x forward) in millimetres. A camera's cloud is usually in its own
optical frame and in metres; give ``units="m"`` and ``transform``, the 4 x 4 homogeneous matrix that maps
camera-frame points to the base frame (the hand-eye calibration; its translation in the cloud's units),
and :func:`load_point_cloud` applies ``p_base = R p_cam + t`` and scales to millimetres.

Formats: ``.npy`` holds an (N, 3) or (N, >3) float array whose first three columns are x, y, z; ``.ply``
is read for its ``vertex`` element's x, y, z properties, in ``ascii``, ``binary_little_endian`` or
``binary_big_endian`` form (other elements, e.g. faces, may follow and are ignored). Rows with a NaN
or infinite coordinate (pixels without a return) are dropped.

Checks: anything that is not what it should be raises :class:`PointCloudError`, one line naming the file
or argument: a cloud or transform that is no array of real numbers (text, complex, ragged), a malformed
PLY header, and a transform that is no rigid motion (non-finite entries, a last row other than
(0, 0, 0, 1), a 3 x 3 block that is not a rotation, a reflection included).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.array_files import load_array
from ttnpb.errors import TTNPBError

UNITS_TO_MM = {"mm": 1.0, "m": 1000.0}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PointCloudError(TTNPBError, ValueError):
    """A point-cloud file or its options are wrong; the message names the file and what."""


_KIND_NAMES = {"b": "true/false values", "c": "complex numbers", "U": "text", "S": "text",
               "O": "Python objects"}


def real_array(values: Any, where: str, error: type[TTNPBError] = PointCloudError) -> np.ndarray:
    """``values`` as a float64 array, or ``error`` naming ``where``: numpy's own answers would be a
    ValueError for ragged rows or text, a TypeError for a mapping, and a silent cast for complex numbers
    (their imaginary part dropped). Shared by the point cloud, the transform, the fit and the depth
    image."""
    try:
        array = np.asarray(values)
    except ValueError:  # ragged nesting: numpy refuses to build the array
        raise error(f"{where}: ragged (rows of different lengths), expected an array of numbers") from None
    if array.dtype.kind not in "iuf":
        got = f"a {type(values).__name__}" if array.dtype.kind == "O" and array.ndim == 0 else \
            _KIND_NAMES.get(array.dtype.kind, f"{array.dtype} values")
        raise error(f"{where}: expected an array of real numbers, got {got}")
    return array.astype(np.float64)


def finite_rows(points: np.ndarray) -> np.ndarray:
    """The rows of (N, k) ``points`` whose every coordinate is finite: a camera marks a pixel without a
    return with NaN (or inf), and such a row is no point at all."""
    return points[np.all(np.isfinite(points), axis=1)]


# keyword: (fewest words on the line, the line's syntax for the message)
_PLY_LINES = {"format": (2, "format ascii|binary_little_endian|binary_big_endian 1.0"),
              "element": (3, "element <name> <count>"), "property": (3, "property <type> <name>")}


def _ply_header(path: Path, lines: list[str]) -> tuple[str | None, int, list[tuple[str, str]]]:
    """(format, vertex count, the vertex element's properties as (name, numpy type code)) from the
    header's lines after the ``ply`` magic. A line too short for its keyword, an element count that is
    not a whole number >= 0, a list or unknown property type in the vertex element, or a vertex element
    after another element is refused with one line naming the file."""
    fmt, count, props, in_vertex, before = None, 0, [], False, 0
    for line in lines:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        fewest, syntax = _PLY_LINES.get(words[0], (0, ""))
        if len(words) < fewest:
            raise PointCloudError(f"{path}: bad PLY header line {line.strip()!r}: expected '{syntax}'")
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            if not (words[2].isascii() and words[2].isdigit()):  # a whole number >= 0; int() takes "-1"
                raise PointCloudError(f"{path}: bad PLY header line {line.strip()!r}: the count must be a "
                                      "whole number >= 0")
            in_vertex = words[1] == "vertex"
            if in_vertex:
                count = int(words[2])
            elif count == 0:
                before += 1
        elif words[0] == "property" and in_vertex:
            if words[1] == "list":
                raise PointCloudError(f"{path}: list properties in the vertex element are not supported")
            if words[1] not in _PLY_TYPES:
                raise PointCloudError(f"{path}: unknown PLY property type {words[1]!r}")
            props.append((words[2], _PLY_TYPES[words[1]]))
    if before:
        raise PointCloudError(f"{path}: the vertex element must come first")
    return fmt, count, props


def _read_ply(path: Path) -> np.ndarray:
    """(count, 3) x, y, z of the vertex element of a PLY file (see the module docstring)."""
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PointCloudError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    newline = raw.find(b"\n", end)
    body_start = len(raw) if newline < 0 else newline + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, count, props = _ply_header(path, header[1:])
    names = [name for name, _ in props]
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudError(f"{path}: the vertex element has no x, y, z properties (has {names})")
    if len(set(names)) != len(names):
        raise PointCloudError(f"{path}: the vertex element names a property twice ({names})")
    if fmt == "ascii":
        lines = raw[body_start:].decode("ascii", errors="replace").splitlines()[:count]
        rows = [line.split()[: len(names)] for line in lines]
        if len(rows) != count or any(len(row) != len(names) for row in rows):
            raise PointCloudError(f"{path}: expected {count} vertices of {len(names)} values")
        try:
            table = np.array([[float(v) for v in row] for row in rows]).reshape(count, len(names))
        except ValueError as err:
            raise PointCloudError(f"{path}: bad number in the vertex data ({err})") from None
        columns = [table[:, names.index(axis)] for axis in "xyz"]
    elif fmt in ("binary_little_endian", "binary_big_endian"):
        order = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(name, order + kind) for name, kind in props])
        if len(raw) - body_start < count * dtype.itemsize:
            raise PointCloudError(f"{path}: the file ends before its {count} vertices")
        table = np.frombuffer(raw, dtype=dtype, count=count, offset=body_start)
        columns = [table[axis].astype(np.float64) for axis in "xyz"]
    else:
        raise PointCloudError(f"{path}: unknown PLY format {fmt!r}")
    return np.column_stack(columns)


def _read_transform(transform: np.ndarray | str | Path) -> np.ndarray:
    """(4, 4) camera-to-base matrix from an array or a ``.npy``/text file, checked to be a rigid motion:
    finite entries, the last row (0, 0, 0, 1), and a 3 x 3 block that is orthonormal with determinant
    +1 (R R^T = I alone lets a reflection through, which would mirror the cloud)."""
    where = "transform"
    matrix = transform
    if isinstance(transform, (str, Path)):
        where = f"transform {transform}"
        try:
            matrix = load_array(transform) if str(transform).endswith(".npy") else np.loadtxt(transform)
        except (OSError, ValueError) as err:
            raise PointCloudError(f"{where}: cannot read a 4 x 4 matrix ({err})") from None
    matrix = real_array(matrix, where)
    if matrix.shape != (4, 4):
        raise PointCloudError(f"{where}: expected a 4 x 4 homogeneous matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise PointCloudError(f"{where}: has NaN or infinite entries, expected a 4 x 4 matrix of finite "
                              "numbers")
    if not np.allclose(matrix[3], [0, 0, 0, 1]):
        raise PointCloudError(f"{where}: expected a 4 x 4 homogeneous matrix, its last row is "
                              f"{matrix[3].tolist()} where [0, 0, 0, 1] is needed")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
        raise PointCloudError(f"{where}: its 3 x 3 block is not a rotation")
    if np.linalg.det(rotation) < 0:
        raise PointCloudError(f"{where}: its 3 x 3 block is a reflection (determinant -1), not a rotation")
    return matrix


def load_point_cloud(path: str | Path, units: str = "mm", transform: np.ndarray | str | Path | None = None
                     ) -> np.ndarray:
    """(N, 3) points [mm] in the base frame from a ``.npy`` or ``.ply`` file (see the module docstring).
    ``transform``: a (4, 4) array or a ``.npy``/text file holding it; None: the points are in the base
    frame already. Rows with a NaN or infinite coordinate are dropped; a file, ``units`` or ``transform``
    that is not what it should be raises :class:`PointCloudError`."""
    path = Path(path)
    if not isinstance(units, str) or units not in UNITS_TO_MM:
        raise PointCloudError(f"units = {units!r}: expected one of {sorted(UNITS_TO_MM)}")
    try:
        if path.suffix == ".npy":
            points = load_array(path)
        elif path.suffix == ".ply":
            points = _read_ply(path)
        else:
            raise PointCloudError(f"{path}: unknown point-cloud format; expected .npy or .ply")
    except OSError as err:
        raise PointCloudError(f"{path}: cannot read the point cloud ({err.strerror or err})") from None
    except ValueError as err:
        if isinstance(err, PointCloudError):
            raise
        raise PointCloudError(f"{path}: not a numeric array ({err})") from None
    points = real_array(points, str(path))
    if points.ndim != 2 or points.shape[1] < 3:
        raise PointCloudError(f"{path}: points have shape {points.shape}, expected (N, 3)")
    points = finite_rows(points[:, :3])
    if len(points) == 0:
        raise PointCloudError(f"{path}: no finite points")
    if transform is not None:
        matrix = _read_transform(transform)
        points = points @ matrix[:3, :3].T + matrix[:3, 3]
    return points * UNITS_TO_MM[units]

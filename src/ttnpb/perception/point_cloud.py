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
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ttnpb.array_files import load_array
from ttnpb.errors import TTNPBError

UNITS_TO_MM = {"mm": 1.0, "m": 1000.0}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class PointCloudError(TTNPBError, ValueError):
    """A point-cloud file or its options are wrong; the message names the file and what."""


def _read_ply(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PointCloudError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    body_start = raw.index(b"\n", end) + 1
    fmt, count, props, in_vertex, before = None, 0, [], False, 0
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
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
    names = [name for name, _ in props]
    if before:
        raise PointCloudError(f"{path}: the vertex element must come first")
    if not {"x", "y", "z"} <= set(names):
        raise PointCloudError(f"{path}: the vertex element has no x, y, z properties (has {names})")
    if fmt == "ascii":
        lines = raw[body_start:].decode("ascii", errors="replace").splitlines()[:count]
        try:
            table = np.array([[float(v) for v in line.split()[: len(names)]] for line in lines])
        except ValueError as err:
            raise PointCloudError(f"{path}: bad number in the vertex data ({err})") from None
        if table.shape != (count, len(names)):
            raise PointCloudError(f"{path}: expected {count} vertices of {len(names)} values")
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


def load_point_cloud(path: str | Path, units: str = "mm", transform: np.ndarray | str | Path | None = None
                     ) -> np.ndarray:
    """(N, 3) points [mm] in the base frame from a ``.npy`` or ``.ply`` file (see the module docstring).
    ``transform``: a (4, 4) array or a ``.npy``/text file holding it; None: the points are in the base
    frame already."""
    path = Path(path)
    if units not in UNITS_TO_MM:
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
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise PointCloudError(f"{path}: points have shape {points.shape}, expected (N, 3)")
    points = points[:, :3]
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        raise PointCloudError(f"{path}: no finite points")
    if transform is not None:
        matrix = transform
        if isinstance(transform, (str, Path)):
            try:
                matrix = load_array(transform) if str(transform).endswith(".npy") else np.loadtxt(transform)
            except (OSError, ValueError) as err:
                raise PointCloudError(f"transform {transform}: cannot read a 4 x 4 matrix ({err})") from None
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4) or not np.allclose(matrix[3], [0, 0, 0, 1]):
            raise PointCloudError(f"transform {transform if isinstance(transform, (str, Path)) else ''}: "
                                  f"expected a 4 x 4 homogeneous matrix, got shape {matrix.shape}")
        rotation = matrix[:3, :3]
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4):
            raise PointCloudError("transform: its 3 x 3 block is not a rotation")
        points = points @ rotation.T + matrix[:3, 3]
    return points * UNITS_TO_MM[units]

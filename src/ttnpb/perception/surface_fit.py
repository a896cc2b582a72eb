"""The surface under the wiping path, fitted from a point cloud: height and normal on a grid.

:func:`fit_surface` fits, at each node of a grid over the path's region
(:func:`ttnpb.sim.config.path_footprint`), a polynomial ``z = p(dx, dy)`` of degree 2 or 3 to the points
within ``radius`` of the node in x, y (a k-d tree finds them, numpy's least squares fits them, residuals
beyond ``outlier_sigma`` robust standard deviations are dropped and the fit repeated once). The node's
height is ``p(0, 0)`` and its gradient ``(p_x, p_y)(0, 0)``; :class:`FittedSurface` interpolates both
between nodes (bilinear) and gives the unit normal ``(-p_x, -p_y, 1) / |...|``. Points are in the base
frame [mm] (see :mod:`ttnpb.perception.point_cloud`); a fitted surface is saved as ``.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.array_files import load_arrays
from ttnpb.config import ConfigError, PathConfig, check_count, check_field_types
from ttnpb.errors import TTNPBError
from ttnpb.files import atomic_write
from ttnpb.perception.point_cloud import finite_rows, real_array


class SurfaceFitError(TTNPBError, ValueError):
    """The points do not cover the region to fit, or a fitted-surface file is wrong."""


@dataclass(frozen=True)
class FitConfig:
    """How the surface is fitted from the points."""

    radius: float = 12.0  # [mm] neighbourhood of each grid node, in x, y
    degree: int = 2  # polynomial degree of the local fit (2: quadratic, 3: cubic)
    spacing: tuple[float, float] = (4.0, 2.0)  # [mm] grid node spacing along x, y
    margin: float = 10.0  # [mm] beyond the pad's footprint along the path
    min_points: int = 40  # fewer in a neighbourhood: the region is not covered
    outlier_sigma: float = 3.0  # residuals beyond this many robust stds are dropped (one refit)

    def __post_init__(self) -> None:
        check_field_types(self, "fit")
        # each range is written "not value > 0" so that a NaN fails it too
        for name, unit in (("radius", " [mm]"), ("outlier_sigma", " [robust standard deviations]")):
            if not getattr(self, name) > 0:
                raise ConfigError(f"fit.{name} = {getattr(self, name)!r}: expected a number > 0{unit}")
        if not all(step > 0 for step in self.spacing):
            raise ConfigError(f"fit.spacing = {self.spacing!r}: expected two numbers > 0 [mm]")
        if not self.margin >= 0:
            raise ConfigError(f"fit.margin = {self.margin!r}: expected a number >= 0 [mm]")
        if self.degree not in (2, 3):
            raise ConfigError(f"fit.degree = {self.degree!r}: expected 2 or 3")
        if self.min_points < 10:
            raise ConfigError(f"fit.min_points = {self.min_points!r}: expected at least 10")


def _design(dx: np.ndarray, dy: np.ndarray, degree: int) -> np.ndarray:
    """(n, terms): 1, dx, dy, dx^2, dx dy, dy^2[, dx^3, dx^2 dy, dx dy^2, dy^3]."""
    columns = [np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy]
    if degree == 3:
        columns += [dx**3, dx * dx * dy, dx * dy * dy, dy**3]
    return np.column_stack(columns)


@dataclass(frozen=True)
class FittedSurface:
    """Heights and gradients on a grid; rows along y, columns along x (base frame, millimetres)."""

    x: np.ndarray  # (nx,) [mm]
    y: np.ndarray  # (ny,) [mm]
    heights: np.ndarray  # (ny, nx) [mm]
    gradients: np.ndarray  # (ny, nx, 2) [-] dz/dx, dz/dy
    points_used: np.ndarray  # (ny, nx) points in each node's fit

    def _interpolate(self, values: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        from scipy.interpolate import RegularGridInterpolator

        xq = np.clip(np.asarray(x, dtype=np.float64), self.x[0], self.x[-1])
        yq = np.clip(np.asarray(y, dtype=np.float64), self.y[0], self.y[-1])
        xq, yq = np.broadcast_arrays(xq, yq)
        interpolate = RegularGridInterpolator((self.y, self.x), values)
        result = interpolate(np.stack([yq.ravel(), xq.ravel()], axis=-1))  # (n, ...)
        return result.reshape(xq.shape + values.shape[2:])

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """[mm] the fitted height at (x, y) [mm] (held at the grid's edge beyond it)."""
        return self._interpolate(self.heights, x, y)

    def normal(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """(..., 3) the fitted unit normal, pointing up."""
        g = self._interpolate(self.gradients, x, y)  # (..., 2)
        n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def save(self, path: str | Path) -> Path:
        """Write the grid as ``.npz`` to ``path`` (``.npz`` appended where the name lacks it, as numpy
        would) and return the path written. The file is written whole or not at all
        (:func:`ttnpb.files.atomic_write`); a folder that does not exist or cannot be written raises
        :class:`SurfaceFitError` naming the path."""
        path = Path(path)
        if not path.name:
            raise SurfaceFitError(f"{str(path)!r}: expected a file name for the fitted surface")
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        try:
            return atomic_write(path, lambda handle: np.savez_compressed(
                handle, x=self.x, y=self.y, heights=self.heights, gradients=self.gradients,
                points_used=self.points_used))
        except OSError as err:  # no such folder, no permission, the disk is full, path is a folder
            raise SurfaceFitError(f"{path}: cannot write the fitted surface ({err.strerror or err})") \
                from None

    @classmethod
    def load(cls, path: str | Path) -> FittedSurface:
        path = Path(path)
        try:
            data = load_arrays(path)
        except OSError as err:
            raise SurfaceFitError(f"{path}: cannot read a fitted surface ({err.strerror or err})") from None
        except ValueError as err:
            raise SurfaceFitError(f"{path}: not a fitted surface from ttnpb scan ({err})") from None
        names = ("x", "y", "heights", "gradients", "points_used")  # what save() writes
        missing = [name for name in names if name not in data]
        if missing:
            raise SurfaceFitError(f"{path}: not a fitted surface from ttnpb scan (no {', '.join(missing)} "
                                  "array)")
        fields = {name: data[name] for name in names}
        problem = _grid_problem(fields)
        if problem:
            raise SurfaceFitError(f"{path}: not a usable fitted surface: {problem}")
        return cls(**fields)


def _grid_problem(fields: dict[str, np.ndarray]) -> str | None:
    """What keeps loaded arrays from being a grid that :meth:`FittedSurface.height` and ``normal`` can
    interpolate, or None: x (nx,) and y (ny,) strictly ascending finite numbers, two nodes or more each
    (scipy's interpolator refuses anything else, but only at the first query); heights (ny, nx) and
    gradients (ny, nx, 2) finite; points_used (ny, nx) whole numbers >= 0."""
    for name, values in fields.items():
        if values.dtype.kind not in "iuf":
            return f"{name} holds {values.dtype} values, expected numbers"
    for name in ("x", "y"):
        axis = fields[name]
        if axis.ndim != 1 or len(axis) < 2:
            return f"{name} has shape {axis.shape}, expected (n,) with n >= 2 grid nodes"
        if not (np.all(np.isfinite(axis)) and np.all(np.diff(axis) > 0)):
            return f"{name} is not strictly ascending finite numbers [mm]"
    ny, nx = len(fields["y"]), len(fields["x"])
    for name, shape in (("heights", (ny, nx)), ("gradients", (ny, nx, 2)), ("points_used", (ny, nx))):
        if fields[name].shape != shape:
            return f"{name} has shape {fields[name].shape}, expected {shape} (y has {ny} nodes, x {nx})"
    for name in ("heights", "gradients"):
        if not np.all(np.isfinite(fields[name])):
            return f"{name} has NaN or infinite values"
    if fields["points_used"].dtype.kind not in "iu" or np.any(fields["points_used"] < 0):
        return "points_used is not whole numbers >= 0"
    return None


def _check_region(region: Any) -> tuple[float, float, float, float]:
    """``region`` as (x_min, x_max, y_min, y_max) [mm], or :class:`SurfaceFitError` naming it: four finite
    numbers, each maximum above its minimum (else the grid below would be empty or numpy's arange would
    fail)."""
    values = real_array(region, f"region = {region!r}", SurfaceFitError)  # (4,) [mm]
    if (values.shape != (4,) or not np.all(np.isfinite(values))
            or not (values[0] < values[1] and values[2] < values[3])):
        raise SurfaceFitError(f"region = {region!r}: expected (x_min, x_max, y_min, y_max), four finite "
                              "numbers [mm] with x_min < x_max and y_min < y_max")
    x_min, x_max, y_min, y_max = (float(v) for v in values)
    return x_min, x_max, y_min, y_max


def fit_surface(points: np.ndarray, region: tuple[float, float, float, float],
                config: FitConfig | None = None) -> FittedSurface:
    """Fit the surface over ``region`` (x_min, x_max, y_min, y_max) [mm] from points (N, 3) [mm].

    Rows with a NaN or infinite coordinate are dropped, as :func:`ttnpb.perception.load_point_cloud`
    drops them (a pixel without a return), and the fit needs ``config.min_points`` finite points at
    least; points that are no (N, 3) array of numbers, a bad ``region`` or a ``config`` that is no
    :class:`FitConfig` raise one line naming the argument."""
    from scipy.spatial import cKDTree

    if config is None:
        config = FitConfig()
    elif not isinstance(config, FitConfig):
        raise ConfigError(f"config = {config!r}: expected a FitConfig")
    given = real_array(points, "points", SurfaceFitError)
    if given.ndim != 2 or given.shape[1] != 3:
        raise SurfaceFitError(f"points have shape {given.shape}, expected (N, 3)")
    points = finite_rows(given)  # (n, 3) [mm]
    if len(points) < config.min_points:
        dropped = len(given) - len(points)
        note = f"; {dropped} of {len(given)} rows had a NaN or infinite coordinate" if dropped else ""
        raise SurfaceFitError(f"{len(points)} points, where the fit needs at least {config.min_points}: the "
                              "camera saw too little of the surface (check its pose and max_depth, or a "
                              f"cloud's frame and units){note}")
    x_min, x_max, y_min, y_max = _check_region(region)
    xs = np.arange(x_min, x_max + 1e-9, config.spacing[0])  # (nx,)
    ys = np.arange(y_min, y_max + 1e-9, config.spacing[1])  # (ny,)
    if len(xs) < 2 or len(ys) < 2:
        raise SurfaceFitError(f"region {region}: too small for the grid spacing {config.spacing}")
    tree = cKDTree(points[:, :2])
    heights = np.empty((len(ys), len(xs)))
    gradients = np.empty((len(ys), len(xs), 2))
    used = np.zeros((len(ys), len(xs)), dtype=np.int64)
    for i, y in enumerate(ys):
        neighbourhoods = tree.query_ball_point(np.column_stack([xs, np.full_like(xs, y)]), config.radius)
        for j, index in enumerate(neighbourhoods):
            if len(index) < config.min_points:
                raise SurfaceFitError(f"only {len(index)} points within {config.radius} mm of "
                                      f"(x={xs[j]:.1f}, y={y:.1f}) mm: the cloud does not cover the wiping "
                                      "path (check its frame and units)")
            near = points[index]
            dx, dy = near[:, 0] - xs[j], near[:, 1] - y
            design = _design(dx, dy, config.degree)
            keep = np.ones(len(near), dtype=bool)
            for _ in range(2):
                coefficients = np.linalg.lstsq(design[keep], near[keep, 2], rcond=None)[0]
                residual = near[:, 2] - design @ coefficients
                spread = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
                keep = np.abs(residual) <= config.outlier_sigma * max(spread, 1e-9)
                if keep.sum() < config.min_points:
                    break
            heights[i, j] = coefficients[0]
            gradients[i, j] = coefficients[1:3]
            used[i, j] = int(keep.sum())
    return FittedSurface(xs, ys, heights, gradients, used)


@dataclass(frozen=True)
class FitErrors:
    """The fit against the true surface along the wiping path."""

    height_max: float  # [mm]
    height_rms: float  # [mm]
    normal_max: float  # [deg]
    normal_rms: float  # [deg]
    samples: int

    def as_dict(self) -> dict[str, Any]:
        return {"height_max_mm": self.height_max, "height_rms_mm": self.height_rms,
                "normal_max_deg": self.normal_max, "normal_rms_deg": self.normal_rms, "samples": self.samples}


def fit_errors(fitted: FittedSurface, truth: Any, path: PathConfig, samples: int = 201) -> FitErrors:
    """Height and normal errors of ``fitted`` against ``truth`` (anything with ``height(x, y)`` and
    ``normal(x, y)``, e.g. :class:`ttnpb.sim.shapes.PlacedShape`) at ``samples`` points of the path
    (a positive integer: the maxima and means below need one sample at least)."""
    samples = check_count("samples", samples, SurfaceFitError)
    y = np.linspace(path.center_y - path.amplitude, path.center_y + path.amplitude, samples)
    x = np.full_like(y, path.center_x)
    dh = fitted.height(x, y) - truth.height(x, y)
    cos = np.clip(np.sum(fitted.normal(x, y) * truth.normal(x, y), axis=-1), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return FitErrors(float(np.max(np.abs(dh))), float(np.sqrt(np.mean(dh**2))), float(np.max(angle)),
                     float(np.sqrt(np.mean(angle**2))), samples)

"""Curved surfaces for the simulator: the shape of the sheet under the pad, any material on any shape.

A :class:`SurfaceShape` is a height function ``h(u, v)`` [mm] over the surface patch, in patch
coordinates ``u = x - surface_center[0]``, ``v = y - surface_center[1]`` [mm] of the robot base frame
(the wiping path runs along y, i.e. along v). The material's top (``SimConfig.surface_height`` plus the
stack's thickness) is raised by ``h``, so every material and layer of :mod:`ttnpb.sim.materials` works on
every shape; a textured material adds its ridges on top of the shape.

Presets (:data:`SHAPE_PRESETS`):

* ``cylinder``: convex, axis along x (across the path), radius 150 mm, crest under the path centre;
* ``bowl``: concave spherical cap, radius 300 mm, lowest at the patch centre;
* ``wave``: a sheet rippled along the path, peak-to-valley amplitude 10 mm (the same meaning as a
  material's ``texture_amplitude``), wavelength 80 mm, a crest at the patch centre;
* ``tilted``: a plane rising by 10 degrees along +y.

Users define their own in YAML: ``type`` plus that class's fields, e.g. ``{type: cylinder, radius:
200}``, or ``{type: heightfield, file: bump.npy, spacing: 2.0}`` for a (rows along y, columns along x)
array of heights [mm] centred on the patch (``file`` relative to the YAML's folder). Bad input raises
:class:`ShapeError` naming the file and field.

How the simulator makes contact (:mod:`ttnpb.sim.model_builder`): a MuJoCo heightfield shows the shape
(the depth camera of :mod:`ttnpb.perception` renders it), while each taxel touches its own tangent plane
of ``h``, moved every sensor sample to the point of the surface nearest to the taxel. A sphere on a
plane is one contact with the material's solref/solimp, exactly as on the flat sheet, so contact
stiffness does not depend on a mesh or grid resolution (a heightfield collider gives each sphere up to
a few dozen prism contacts whose number changes as it slides, and so a stiffness that changes too). The
approximation holds where the surface's radius of curvature is large against the 3.5 mm taxel, which
is true for every preset (the wave's smallest radius is 32 mm); at the cusps between a texture's
ridges it is only approximate. :meth:`SurfaceShape.check_patch` refuses a shape whose hollows are
tighter than a taxel, and one with features shorter than a few cells of the grid the simulator
samples it on (the heightfield a camera sees would alias them, and so would a curvature check on
that grid).
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ttnpb.array_files import load_array
from ttnpb.config import ConfigError, from_dict, load_yaml
from ttnpb.errors import TTNPBError

CHECK_GRID_MM = 1.0  # [mm] spacing of the points at which check_patch tests a shape's curvature
# a shape's shortest wavelength must span at least this many cells of the grid the simulator samples it on
# (SHAPE_GRID_MM): two would be the Nyquist limit, at which the grid may still land on the zero crossings
MIN_FEATURE_CELLS = 4
# check_patch samples a shape's curvature at least this many times per shortest wavelength where that is
# finer than the grid (every 0.5 mm for a 4 mm wave): at 4 points a wavelength the grid would difference
# over half a wave and could miss a valley between its points
CHECK_SAMPLES_PER_FEATURE = 8


class ShapeError(TTNPBError, ValueError):
    """A shape name, file or parameter is wrong; the message names it and where."""


class SurfaceShape(abc.ABC):
    """Height of the sheet over the patch: ``height(u, v)`` [mm] and its gradient, vectorised."""

    name: str

    @abc.abstractmethod
    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """[mm] height above the flat top at patch coordinates (u, v) [mm] (any equal shapes)."""

    @abc.abstractmethod
    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dh/du, dh/dv) [-] at (u, v)."""

    def normal(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(..., 3) unit normal pointing up, out of the sheet."""
        gu, gv = self.gradient(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        n = np.stack([-gu, -gv, np.ones_like(gu)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def finest_feature(self) -> tuple[float, str] | None:
        """The shortest wavelength [mm] the shape contains and the setting that sets it, as it is named
        in a message (``"wavelength = 2.0 mm"``); None for a shape that only bends smoothly (a cylinder,
        a bowl, a plane), whose curvature the grid samples well whatever its size."""
        return None

    def check_resolution(self, where: str, grid: float = CHECK_GRID_MM) -> float:
        """Raise :class:`ShapeError` if the shape has features shorter than ``MIN_FEATURE_CELLS`` cells
        of ``grid`` [mm], the spacing at which the simulator samples it (the heightfield that shows it
        to a depth camera); otherwise return the spacing [mm] at which :meth:`check_patch` samples its
        curvature: ``grid``, or an eighth of the shortest wavelength where that is finer."""
        feature = self.finest_feature()
        if feature is None:
            return grid
        length, setting = feature
        shortest = MIN_FEATURE_CELLS * grid
        if not length >= shortest:
            raise ShapeError(
                f"{where}: shape {self.name!r}: {setting}: its features, {length:g} mm long, are shorter "
                f"than {MIN_FEATURE_CELLS} cells of the {grid:g} mm grid the simulator samples a shape on "
                f"(at least {shortest:g} mm), which would alias them (so would the heightfield a depth "
                "camera sees)")
        return min(grid, length / CHECK_SAMPLES_PER_FEATURE)

    def check_patch(self, half_extent: tuple[float, float], where: str, taxel_radius: float,
                    grid: float = CHECK_GRID_MM) -> None:
        """Raise :class:`ShapeError` if the simulator cannot represent this shape on the patch (half
        extents [mm] along u, v): where it has features shorter than a few cells of ``grid`` [mm]
        (:meth:`check_resolution`), or where it bends concavely more tightly than a taxel's sphere
        (``taxel_radius`` [mm]). Each taxel touches one tangent plane at its nearest point of the
        surface; in a hollow narrower than the sphere the sphere would touch the surface at more than
        one point, so that contact would be wrong. The curvature is sampled on points ``grid`` apart, or
        an eighth of the shortest wavelength where that is finer, symmetric about the patch centre.
        Shapes undefined somewhere on the patch override this to say so first, then call it."""
        step = self.check_resolution(where, grid)
        u = _samples(half_extent[0], step)  # (cols,) [mm]
        v = _samples(half_extent[1], step)  # (rows,) [mm]
        uu, vv = np.meshgrid(u, v)  # (rows, cols)
        gu, gv = self.gradient(uu, vv)  # (rows, cols) each [-]
        if not (np.all(np.isfinite(gu)) and np.all(np.isfinite(gv))):
            raise ShapeError(f"{where}: shape {self.name!r} has an undefined slope on the patch")
        # the height's Hessian by central differences of the gradient [1/mm]; its larger eigenvalue
        # over (1 + |grad h|²)^(3/2) is the sharpest concave (upward-opening) curvature there (exact
        # where that bend runs along the slope or the slope is 0, and close to it for gentle slopes)
        h_uu, h_uv = np.gradient(gu, u, axis=1), np.gradient(gu, v, axis=0)
        h_vu, h_vv = np.gradient(gv, u, axis=1), np.gradient(gv, v, axis=0)
        mean, off = 0.5 * (h_uu + h_vv), 0.5 * (h_uv + h_vu)
        concave = (mean + np.hypot(0.5 * (h_uu - h_vv), off)) / (1.0 + gu**2 + gv**2) ** 1.5  # [1/mm]
        worst = np.unravel_index(int(np.argmax(concave)), concave.shape)
        if concave[worst] * taxel_radius >= 1.0:
            raise _hollow_error(where, self.name, 1.0 / concave[worst], (uu[worst], vv[worst]), taxel_radius)


def _samples(half: float, step: float) -> np.ndarray:
    """(n,) [mm] points from -half to half: multiples of ``step`` (so a shape's features centred on the
    patch, a wave's crests and valleys, a heightfield's samples, fall on them) and the two ends."""
    count = int(math.floor(half / step + 1e-9))
    core = step * np.arange(-count, count + 1)
    if half - count * step <= 1e-6 * step:  # the ends are multiples already (or within round-off)
        return core
    return np.concatenate([[-half], core, [half]])


def _hollow_error(where: str, name: str, radius: float, at: tuple[float, float], taxel_radius: float,
                  because: str = "") -> ShapeError:
    return ShapeError(
        f"{where}: shape {name!r} bends concavely with a radius of {radius:.3g} mm at (u, v) = "
        f"({at[0]:.0f}, {at[1]:.0f}) mm, tighter than the {taxel_radius:g} mm taxel{because}: a taxel would "
        "touch it at more than one point, which the simulator's one contact per taxel cannot represent")


def _uv(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Patch coordinates as float arrays of one broadcast shape."""
    uu, vv = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    if uu.shape == vv.shape:  # the common case, and the cheap one (called per taxel every 10 ms)
        return uu, vv
    uu, vv = np.broadcast_arrays(uu, vv)
    return uu, vv


def _positive(name: str, field_name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and value > 0):
        raise ConfigError(f"shape {name!r}: {field_name} = {value!r}: expected a number > 0")


def _axis_check(value: str, name: str, field_name: str = "axis") -> None:
    if value not in ("x", "y"):
        raise ConfigError(f"shape {name!r}: {field_name} = {value!r}: expected 'x' or 'y'")


def _radius_check(name: str, radius: float, reach: float, where: str) -> None:
    if radius <= reach:
        raise ShapeError(f"{where}: shape {name!r}: radius = {radius!r} mm must exceed {reach:.1f} mm, "
                         "the patch's half extent it has to cover")


@dataclass(frozen=True)
class Cylinder(SurfaceShape):
    """Convex cylinder with its axis along ``axis`` ("x": across the path), crest at the centre."""

    radius: float = 150.0  # [mm]
    axis: str = "x"  # "x" (curves along the path, y) or "y" (curves across it)
    name: str = "cylinder"
    kind: ClassVar[str] = "cylinder"

    def __post_init__(self) -> None:
        _axis_check(self.axis, self.name)
        _positive(self.name, "radius", self.radius)

    def _across(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u, v = _uv(u, v)
        return v if self.axis == "x" else u

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        w = self._across(u, v)
        return np.sqrt(np.maximum(self.radius**2 - w**2, 0.0)) - self.radius

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = self._across(u, v)
        slope = -w / np.sqrt(np.maximum(self.radius**2 - w**2, 1e-9))
        zero = np.zeros_like(slope)
        return (zero, slope) if self.axis == "x" else (slope, zero)

    def check_patch(self, half_extent: tuple[float, float], where: str, taxel_radius: float,
                    grid: float = CHECK_GRID_MM) -> None:
        _radius_check(self.name, self.radius, half_extent[1 if self.axis == "x" else 0], where)
        super().check_patch(half_extent, where, taxel_radius, grid)


@dataclass(frozen=True)
class Bowl(SurfaceShape):
    """Concave spherical cap, lowest at the patch centre."""

    radius: float = 300.0  # [mm]
    name: str = "bowl"
    kind: ClassVar[str] = "bowl"

    def __post_init__(self) -> None:
        _positive(self.name, "radius", self.radius)

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u, v = _uv(u, v)
        r2 = u**2 + v**2
        return self.radius - np.sqrt(np.maximum(self.radius**2 - r2, 0.0))

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = _uv(u, v)
        root = np.sqrt(np.maximum(self.radius**2 - u**2 - v**2, 1e-9))
        return u / root, v / root

    def check_patch(self, half_extent: tuple[float, float], where: str, taxel_radius: float,
                    grid: float = CHECK_GRID_MM) -> None:
        _radius_check(self.name, self.radius, float(np.hypot(*half_extent)), where)
        super().check_patch(half_extent, where, taxel_radius, grid)


@dataclass(frozen=True)
class Wave(SurfaceShape):
    """A sinusoidal sheet, rippled along ``direction``; a crest at the patch centre."""

    amplitude: float = 10.0  # [mm] peak to valley
    wavelength: float = 80.0  # [mm]
    direction: str = "y"  # "y": ripples along the path; "x": across it
    name: str = "wave"
    kind: ClassVar[str] = "wave"

    def __post_init__(self) -> None:
        _axis_check(self.direction, self.name, "direction")
        _positive(self.name, "amplitude", self.amplitude)
        _positive(self.name, "wavelength", self.wavelength)

    def _along(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u, v = _uv(u, v)
        return v if self.direction == "y" else u

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        k = 2.0 * math.pi / self.wavelength
        return 0.5 * self.amplitude * np.cos(k * self._along(u, v))

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = 2.0 * math.pi / self.wavelength
        slope = -0.5 * self.amplitude * k * np.sin(k * self._along(u, v))
        zero = np.zeros_like(slope)
        return (zero, slope) if self.direction == "y" else (slope, zero)

    def finest_feature(self) -> tuple[float, str] | None:
        return self.wavelength, f"wavelength = {self.wavelength!r} mm"

    def check_patch(self, half_extent: tuple[float, float], where: str, taxel_radius: float,
                    grid: float = CHECK_GRID_MM) -> None:
        """As :meth:`SurfaceShape.check_patch`, with the valleys' curvature computed exactly: they are a
        wave's tightest hollows (slope 0 there), of radius 2 / (amplitude k²), k = 2π / wavelength.
        A wave longer than the patch may have no valley on it; the sampled check covers that case."""
        self.check_resolution(where, grid)
        along = half_extent[1 if self.direction == "y" else 0]
        if self.wavelength / 2.0 > along:
            super().check_patch(half_extent, where, taxel_radius, grid)
            return
        k = 2.0 * math.pi / self.wavelength
        radius = 2.0 / (self.amplitude * k * k)  # [mm]
        if radius <= taxel_radius:
            valley = self.wavelength / 2.0
            at = (0.0, valley) if self.direction == "y" else (valley, 0.0)
            raise _hollow_error(where, self.name, radius, at, taxel_radius,
                                f" (the valleys of amplitude = {self.amplitude!r} mm and wavelength = "
                                f"{self.wavelength!r} mm: radius wavelength² / (2π² amplitude))")


@dataclass(frozen=True)
class Tilted(SurfaceShape):
    """A plane through the patch centre, rising by ``angle`` degrees along +``direction``."""

    angle: float = 10.0  # [deg]
    direction: str = "y"
    name: str = "tilted"
    kind: ClassVar[str] = "tilted"

    def __post_init__(self) -> None:
        _axis_check(self.direction, self.name, "direction")
        if not -45.0 < self.angle < 45.0:
            raise ConfigError(f"shape {self.name!r}: angle = {self.angle!r}: "
                              "expected a tilt in (-45, 45) deg")

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        u, v = _uv(u, v)
        return math.tan(math.radians(self.angle)) * (v if self.direction == "y" else u)

    def check_patch(self, half_extent: tuple[float, float], where: str, taxel_radius: float,
                    grid: float = CHECK_GRID_MM) -> None:
        """A plane does not bend: nothing to check (and the flat sheet is a ``Tilted`` at 0 deg)."""

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.broadcast(np.asarray(u), np.asarray(v)).shape
        slope = np.full(shape, math.tan(math.radians(self.angle)))
        zero = np.zeros(shape)
        return (zero, slope) if self.direction == "y" else (slope, zero)


class Heightfield(SurfaceShape):
    """Heights [mm] on a regular grid centred on the patch, rows along v (y), columns along u (x),
    ``spacing`` [mm] apart; a bicubic spline between them (smooth normals), held flat beyond the grid."""

    kind: ClassVar[str] = "heightfield"

    def __init__(self, heights: np.ndarray, spacing: float | tuple[float, float], name: str = "heightfield",
                 where: str = "heightfield") -> None:
        from scipy.interpolate import RectBivariateSpline

        raw = np.asarray(heights)
        if raw.dtype.kind not in "iuf":  # strings, objects, complex or bools are not heights
            raise ShapeError(f"{where}: heights have dtype {raw.dtype}, expected real numbers [mm]")
        heights = raw.astype(np.float64)
        if heights.ndim != 2 or min(heights.shape) < 4:
            raise ShapeError(f"{where}: heights have shape {heights.shape}, expected a 2-D array with at "
                             "least 4 rows and 4 columns")
        if not np.all(np.isfinite(heights)):
            raise ShapeError(f"{where}: heights contain NaN or infinite values")
        du, dv = (spacing, spacing) if np.isscalar(spacing) else tuple(spacing)  # type: ignore[misc]
        if not (du > 0 and dv > 0):
            raise ShapeError(f"{where}: spacing = {spacing!r}: expected positive millimetres")
        self.name = name
        self.heights = heights  # (rows along v, columns along u) [mm]
        self.spacing = (float(du), float(dv))  # [mm] along u, v
        rows, cols = heights.shape
        self.u_grid = (np.arange(cols) - (cols - 1) / 2.0) * du  # (cols,) [mm]
        self.v_grid = (np.arange(rows) - (rows - 1) / 2.0) * dv  # (rows,) [mm]
        self._spline = RectBivariateSpline(self.v_grid, self.u_grid, heights, kx=3, ky=3)

    def _clamp(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.clip(np.asarray(u, dtype=np.float64), self.u_grid[0], self.u_grid[-1])
        v = np.clip(np.asarray(v, dtype=np.float64), self.v_grid[0], self.v_grid[-1])
        return np.broadcast_arrays(u, v)

    def height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        cu, cv = self._clamp(u, v)
        return self._spline.ev(cv, cu)

    def gradient(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = np.broadcast_arrays(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        cu, cv = self._clamp(u, v)
        inside_u = (u >= self.u_grid[0]) & (u <= self.u_grid[-1])
        inside_v = (v >= self.v_grid[0]) & (v <= self.v_grid[-1])
        gu = self._spline.ev(cv, cu, dx=0, dy=1) * inside_u
        gv = self._spline.ev(cv, cu, dx=1, dy=0) * inside_v
        return gu, gv

    def finest_feature(self) -> tuple[float, str] | None:
        """Two samples: the shortest wavelength the samples can hold (the spline adds none shorter)."""
        spacing = self.spacing[0] if self.spacing[0] == self.spacing[1] else self.spacing
        return 2.0 * min(self.spacing), f"spacing = {spacing!r} mm, features two samples long"

    def __repr__(self) -> str:
        return f"Heightfield(name={self.name!r}, shape={self.heights.shape}, spacing={self.spacing})"


SHAPE_TYPES: dict[str, type] = {"cylinder": Cylinder, "bowl": Bowl, "wave": Wave, "tilted": Tilted}
SHAPE_PRESETS: dict[str, SurfaceShape] = {"cylinder": Cylinder(), "bowl": Bowl(), "wave": Wave(),
                                          "tilted": Tilted()}


def load_heights(path: Path, where: str) -> np.ndarray:
    """A heightfield array [mm] from ``.npy`` or a whitespace or comma separated text file."""
    try:
        if path.suffix == ".npy":
            return load_array(path)
        return np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, ndmin=2)
    except OSError as err:
        raise ShapeError(f"{where}: cannot read heightfield file {path} ({err.strerror or err})") from None
    except ValueError as err:
        raise ShapeError(f"{where}: heightfield file {path} is not a numeric array ({err})") from None


def shape_from_dict(data: Any, where: str = "shape", folder: Path | None = None) -> SurfaceShape:
    """A shape from a mapping: ``type`` and that type's fields (see the module docstring)."""
    if not isinstance(data, Mapping):
        raise ShapeError(f"{where} = {data!r}: expected a mapping with a 'type' and its parameters")
    data = dict(data)
    kind = data.pop("type", None)
    valid = sorted([*SHAPE_TYPES, "heightfield"])
    if kind == "heightfield":
        unknown = set(data) - {"file", "spacing", "name"}
        if unknown:
            raise ShapeError(f"{where}: unknown field(s) {sorted(unknown)} for a heightfield; expected "
                             "file, spacing, name")
        if "file" not in data or "spacing" not in data:
            raise ShapeError(f"{where}: a heightfield needs 'file' (an array of heights [mm]) and "
                             "'spacing' [mm]")
        file = Path(str(data["file"]))
        if not file.is_absolute() and folder is not None:
            file = folder / file
        spacing = data["spacing"]
        if isinstance(spacing, list):
            spacing = tuple(spacing)
            if len(spacing) != 2:
                raise ShapeError(f"{where}.spacing = {data['spacing']!r}: expected one number or [du, dv]")
        values = spacing if isinstance(spacing, tuple) else (spacing,)
        if not all(isinstance(s, (int, float)) and not isinstance(s, bool) for s in values):
            raise ShapeError(f"{where}.spacing = {spacing!r}: expected millimetres")
        return Heightfield(load_heights(file, where), spacing, name=str(data.get("name", file.stem)),
                           where=f"{where} ({file})")
    if kind not in SHAPE_TYPES:
        raise ShapeError(f"{where}: type = {kind!r}: expected one of {valid}")
    try:
        return from_dict(SHAPE_TYPES[kind], data, where)
    except ConfigError as err:
        raise ShapeError(str(err)) from None


def load_shape(path: str | Path) -> SurfaceShape:
    """A shape from YAML (``name`` defaults to the file stem)."""
    path = Path(path)
    data = load_yaml(path)
    if isinstance(data, Mapping):
        data = {"name": path.stem, **data}
    return shape_from_dict(data, where=str(path), folder=path.parent)


def get_shape(name_or_shape: str | Path | SurfaceShape | None) -> SurfaceShape | None:
    """None (the flat sheet), a preset name, a :class:`SurfaceShape` as it is, or a YAML file."""
    if name_or_shape is None or isinstance(name_or_shape, SurfaceShape):
        return name_or_shape
    if isinstance(name_or_shape, Path) or str(name_or_shape).endswith((".yaml", ".yml")):
        return load_shape(name_or_shape)
    if name_or_shape in SHAPE_PRESETS:
        return SHAPE_PRESETS[str(name_or_shape)]
    raise ShapeError(f"unknown shape {name_or_shape!r}; valid names are {sorted(SHAPE_PRESETS)} or a path "
                     "to a shape YAML file")


def texture_height(v: np.ndarray, amplitude: float, wavelength: float) -> np.ndarray:
    """[mm] the ridges of a textured material (crests at 0, valleys ``-amplitude``), repeating along v:
    the same circular arcs as the flat sheet's capsules (:mod:`ttnpb.sim.model_builder`)."""
    half = wavelength / 2.0
    radius = (half**2 + amplitude**2) / (2.0 * amplitude)
    w = np.asarray(v, dtype=np.float64)
    offset = w - wavelength * np.round(w / wavelength)  # in [-λ/2, λ/2]
    return np.sqrt(np.maximum(radius**2 - offset**2, 0.0)) - radius


def texture_slope(v: np.ndarray, amplitude: float, wavelength: float) -> np.ndarray:
    """d(texture_height)/dv [-]."""
    half = wavelength / 2.0
    radius = (half**2 + amplitude**2) / (2.0 * amplitude)
    w = np.asarray(v, dtype=np.float64)
    offset = w - wavelength * np.round(w / wavelength)
    return -offset / np.sqrt(np.maximum(radius**2 - offset**2, 1e-12))


@dataclass(frozen=True)
class PlacedShape:
    """A shape put on the desk: the world height and normal of the sheet's top, texture included.

    ``center`` [mm] is the patch centre (x, y) in the base frame, ``top`` [mm] the flat top of the
    material stack there, ``texture`` the material's ridges (peak-to-valley [mm], wavelength [mm]; an
    amplitude of 0: none). Heights are world z [mm] of the top; normals point up out of the sheet.
    """

    shape: SurfaceShape
    center: tuple[float, float]  # [mm]
    top: float  # [mm]
    texture: tuple[float, float] = (0.0, 8.0)  # [mm] amplitude, wavelength

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """[mm] world z of the top at world (x, y) [mm]."""
        u, v = np.broadcast_arrays(np.asarray(x, dtype=np.float64) - self.center[0],
                                   np.asarray(y, dtype=np.float64) - self.center[1])
        h = self.top + self.shape.height(u, v)
        if self.texture[0] > 0:
            h = h + texture_height(v, *self.texture)
        return h

    def normal(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(..., 3) unit normal of the top at world (x, y) [mm]."""
        u, v = np.broadcast_arrays(np.asarray(x, dtype=np.float64) - self.center[0],
                                   np.asarray(y, dtype=np.float64) - self.center[1])
        gu, gv = self.shape.gradient(u, v)
        if self.texture[0] > 0:
            gv = gv + texture_slope(v, *self.texture)
        n = np.stack(np.broadcast_arrays(-gu, -gv, np.ones_like(gu)), axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def _height_and_normal(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) heights [mm] and (n, 3) normals at 1-D world coordinates (n,) [mm]."""
        u, v = x - self.center[0], y - self.center[1]
        h = self.top + self.shape.height(u, v)
        gu, gv = self.shape.gradient(u, v)
        if self.texture[0] > 0:
            h = h + texture_height(v, *self.texture)
            gv = gv + texture_slope(v, *self.texture)
        n = np.empty((len(u), 3))
        n[:, 0], n[:, 1], n[:, 2] = -gu, -gv, 1.0
        return h, n / np.sqrt(np.einsum("ij,ij->i", n, n))[:, None]

    def nearest_points(self, centres: np.ndarray, iterations: int = 4,
                       start_xy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """For sphere centres (n, 3) [mm]: the points of the top nearest to them (n, 3) [mm] and the
        normals there (n, 3): from ``start_xy`` (n, 2) (default: straight below the centres), project
        each centre onto the tangent plane at the current point and lift the projection back onto the
        surface, ``iterations`` times."""
        c = np.asarray(centres, dtype=np.float64)
        xy = c[:, :2].copy() if start_xy is None else np.array(start_xy, dtype=np.float64)
        h, n = self._height_and_normal(xy[:, 0], xy[:, 1])
        for _ in range(iterations):
            distance = (np.einsum("ij,ij->i", c[:, :2] - xy, n[:, :2])
                        + (c[:, 2] - h) * n[:, 2])  # (n,) [mm] to the tangent plane at the current point
            xy = c[:, :2] - distance[:, None] * n[:, :2]
            h, n = self._height_and_normal(xy[:, 0], xy[:, 1])
        return np.column_stack([xy, h]), n

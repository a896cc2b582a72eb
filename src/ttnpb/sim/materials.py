"""Surface materials of the simulator: the paper's six presets and user-defined ones.

A :class:`SurfaceSpec` describes what the pad touches. Softness is given as MuJoCo soft-contact
parameters with physical units:

* ``timeconst`` [s]: the contact's ``solref`` time constant; larger is softer. At least two physics steps
  (4 ms at 2 ms).
* ``dampratio`` [-]: ``solref`` damping ratio (1 = critical).
* ``compliant_depth`` [mm]: ``solimp`` width, the depth over which the contact stiffens to full impedance
  (about the thickness of a foam layer).

``friction`` [-] is the sliding friction against the tape-wrapped skin; the surface's geoms get MuJoCo
``priority`` 1, so their friction and contact parameters are the ones that act. ``texture_amplitude`` and
``texture_wavelength`` [mm] make ridges across the wiping direction, built from overlapping capsules.

Layers: ``base`` puts this sheet on another spec (Plastic on Foam). The contact acts at the top of the
stack with the top layer's friction and texture, and the base's give shows through in part: springs in
series, the base's scaled by ``base_transmission`` (0: a stiff plate, 1: a membrane). With the contact
stiffness ~ 1 / timeconst^2, that is ``timeconst^2 = timeconst_top^2 + (transmission * timeconst_base)^2``
and ``depth = depth_top + transmission * depth_base``. ``docs/simulator.md`` describes the presets and why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ttnpb.config import ConfigError, from_dict, load_yaml
from ttnpb.errors import TTNPBError

# [mm] the smallest ridge height: the ridges are capsules of radius ~ wavelength^2 / (8 * amplitude), and
# below a micrometre (far under any compliant depth, so flat to the pad) that radius grows past what
# MuJoCo's contact frames resolve (1e-300 mm failed with "xaxis of contact frame undefined")
MIN_TEXTURE_AMPLITUDE = 0.001


class UnknownSurfaceError(TTNPBError, ValueError):
    """A surface name that is neither a preset nor a YAML file; the message lists the valid names."""


@dataclass(frozen=True)
class SurfaceSpec:
    """One surface (or one layer of a stack). See the module docstring for the meaning of each field."""

    name: str
    friction: float  # [-] sliding friction against the tape-wrapped skin
    timeconst: float  # [s] solref time constant (softness; larger is softer)
    compliant_depth: float  # [mm] solimp width (depth of the compliant layer)
    thickness: float = 0.0  # [mm] height this layer adds above what it lies on
    texture_amplitude: float = 0.0  # [mm] peak-to-valley height of the ridges (0: flat)
    texture_wavelength: float = 8.0  # [mm] ridge spacing along y
    dampratio: float = 1.0  # [-] solref damping ratio
    base: SurfaceSpec | None = None  # the layer this one lies on (None: directly on the desk)
    base_transmission: float = 1.0  # [-] share of the base's give that shows through this layer

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> ConfigError:
            value = getattr(self, name)
            return ConfigError(f"surface {self.name!r}: {name} = {value!r}: expected {expected}")

        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"surface name = {self.name!r}: expected a non-empty string")
        if "/" in self.name or "\0" in self.name or self.name in (".", ".."):
            # the name keys the dataset's HDF5 masks (mask/<name>): a "/" would nest a group (and the file
            # then fail its own validation), "." and ".." are paths of their own
            raise ConfigError(f"surface name = {self.name!r}: expected a name without '/' or NUL, not '.' "
                              "or '..' (it names a mask in the dataset)")
        for name in ("friction", "timeconst", "compliant_depth", "thickness", "texture_amplitude",
                     "texture_wavelength", "dampratio", "base_transmission"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise bad(name, "a finite number")
        if not 0.0 < self.friction <= 3.0:
            raise bad("friction", "a number in (0, 3]")
        if not 0.004 <= self.timeconst <= 1.0:
            raise bad("timeconst", "a time constant in [0.004, 1] s (at least two 2 ms physics steps)")
        if not 0.0 < self.compliant_depth <= 50.0:
            raise bad("compliant_depth", "a depth in (0, 50] mm")
        if not 0.0 <= self.thickness <= 100.0:
            raise bad("thickness", "a thickness in [0, 100] mm")
        if not (self.texture_amplitude == 0.0 or MIN_TEXTURE_AMPLITUDE <= self.texture_amplitude <= 5.0):
            raise bad("texture_amplitude", f"0 (flat) or an amplitude in [{MIN_TEXTURE_AMPLITUDE}, 5] mm")
        if not 1.0 <= self.texture_wavelength <= 100.0:
            raise bad("texture_wavelength", "a wavelength in [1, 100] mm")
        if self.texture_amplitude > self.texture_wavelength / 2:
            raise bad("texture_amplitude", f"at most half the wavelength ({self.texture_wavelength / 2} mm)")
        if not 0.1 <= self.dampratio <= 10.0:
            raise bad("dampratio", "a damping ratio in [0.1, 10]")
        if not 0.0 <= self.base_transmission <= 1.0:
            raise bad("base_transmission", "a share in [0, 1]")
        if self.base is not None and not isinstance(self.base, SurfaceSpec):
            raise ConfigError(f"surface {self.name!r}: base = {self.base!r}: expected a SurfaceSpec or None")

    # -- the contact the pad feels ---------------------------------------------------------------
    @property
    def total_thickness(self) -> float:
        """[mm] height of the whole stack above the desk top."""
        return self.thickness + (self.base.total_thickness if self.base is not None else 0.0)

    @property
    def effective_timeconst(self) -> float:
        """[s] solref time constant of the stack (series composition, module docstring)."""
        if self.base is None:
            return self.timeconst
        shown = self.base_transmission * self.base.effective_timeconst
        return math.sqrt(self.timeconst**2 + shown**2)

    @property
    def effective_depth(self) -> float:
        """[mm] solimp width of the stack."""
        if self.base is None:
            return self.compliant_depth
        return self.compliant_depth + self.base_transmission * self.base.effective_depth

    def layers(self) -> list[SurfaceSpec]:
        """The stack from the bottom layer to this one."""
        below = self.base.layers() if self.base is not None else []
        return [*below, self]


def same_material(spec: SurfaceSpec, name: str, thickness: float, **changes: Any) -> SurfaceSpec:
    """A sheet of ``spec``'s material at another ``thickness`` [mm]: the same friction and damping, and
    the give of a layer of that material scaled to the new thickness.

    The layer's compliance (1 / stiffness) grows with its thickness, like springs in series, and the
    contact stiffness goes as 1 / timeconst^2 (module docstring), so ``timeconst`` scales with
    sqrt(thickness / spec.thickness) and ``compliant_depth`` (the working depth of the layer) with
    thickness / spec.thickness. ``changes`` sets the other fields (texture, base).
    """
    if spec.thickness <= 0:
        raise ConfigError(f"surface {spec.name!r}: same_material needs a layer with a thickness > 0")
    share = thickness / spec.thickness
    return replace(spec, name=name, thickness=thickness,
                   timeconst=spec.timeconst * math.sqrt(share),
                   compliant_depth=spec.compliant_depth * share, **changes)


# damped beyond critical: the soft, grippy foam otherwise rings (stick-slip) while sliding
FOAM = SurfaceSpec("foam", friction=0.9, timeconst=0.09, compliant_depth=2.0, thickness=2.0,
                   dampratio=2.0)
# 5 mm corrugated cardboard: low friction, softest, wavy
CARDBOARD = SurfaceSpec("cardboard", friction=0.32, timeconst=0.15, compliant_depth=4.0, thickness=5.0,
                        texture_amplitude=0.5, texture_wavelength=7.2)

PRESETS: dict[str, SurfaceSpec] = {
    # rigid table, low friction against the tape, flat
    "desk": SurfaceSpec("desk", friction=0.22, timeconst=0.006, compliant_depth=0.3),
    # 2 mm polyethylene foam sheet: high friction, soft, flat
    "foam": FOAM,
    # 0.5 mm plastic sheet on foam: high friction, rigid-ish (the sheet spreads the load), flat
    "plastic": SurfaceSpec("plastic", friction=0.75, timeconst=0.008, compliant_depth=0.3, thickness=0.5,
                           base=FOAM, base_transmission=0.35),
    # paper on foam: low friction, rigid-ish, flat
    "paper": SurfaceSpec("paper", friction=0.28, timeconst=0.007, compliant_depth=0.2, thickness=0.1,
                         base=FOAM, base_transmission=0.4),
    "cardboard": CARDBOARD,
    # 2 mm of Cardboard's material on foam (not used in training): its friction, the give of a 2 mm layer
    # of it (timeconst 0.095 s, depth 1.6 mm), less wavy; softer than the rigid sheets, less than Cardboard
    "thin_cardboard": same_material(CARDBOARD, "thin_cardboard", thickness=2.0, texture_amplitude=0.2,
                                    base=FOAM, base_transmission=0.6),
}
TRAINING_SURFACES = ("desk", "foam", "plastic", "paper", "cardboard")


def get_surface(name_or_spec: str | Path | SurfaceSpec) -> SurfaceSpec:
    """A preset by name, a :class:`SurfaceSpec` as it is, or a spec read from a ``.yaml``/``.yml`` file."""
    if isinstance(name_or_spec, SurfaceSpec):
        return name_or_spec
    if isinstance(name_or_spec, Path) or str(name_or_spec).endswith((".yaml", ".yml")):
        return load_surface(name_or_spec)
    if isinstance(name_or_spec, str) and name_or_spec in PRESETS:
        return PRESETS[name_or_spec]
    raise UnknownSurfaceError(f"unknown surface {name_or_spec!r}; valid names are {sorted(PRESETS)} "
                              "or a path to a surface YAML file")


def surface_from_dict(data: Any, where: str = "surface", _outer: tuple[int, ...] = ()) -> SurfaceSpec:
    """A spec from a mapping; ``base`` may be a preset name or a nested mapping (``_outer``: the ids of
    the mappings this one is the base of, to refuse a YAML anchor that makes a layer its own base)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} = {data!r}: expected a mapping of surface fields")
    if id(data) in _outer:
        raise ConfigError(f"{where}: the surface is its own base (a YAML alias refers back to a layer "
                          "above it); a stack must end in a layer without a base")
    outer = (*_outer, id(data))
    data = dict(data)
    base = data.get("base")
    if isinstance(base, str):
        try:
            data["base"] = get_surface(base)
        except UnknownSurfaceError as err:
            raise ConfigError(f"{where}.base: {err}") from None
    elif isinstance(base, Mapping):
        data["base"] = surface_from_dict(base, f"{where}.base", outer)
    return from_dict(SurfaceSpec, data, where)


def load_surface(path: str | Path) -> SurfaceSpec:
    """Read a surface from YAML: the :class:`SurfaceSpec` fields (``name`` defaults to the file stem)."""
    path = Path(path)
    key = path.resolve()
    if key in _LOADING:  # base: this file, directly or through other files
        raise ConfigError(f"{path}: the surface is its own base (its base files lead back to it)")
    data = load_yaml(path)
    if isinstance(data, Mapping):
        data = {"name": path.stem, **data}
    _LOADING.add(key)
    try:
        return surface_from_dict(data, where=str(path))
    finally:
        _LOADING.discard(key)


_LOADING: set[Path] = set()  # the surface files being read, outermost first (see load_surface)


# --------------------------------------------------------------------------------------------------
# Proxies: how friction, softness and texture show in the forces under the same constant-u wipe
# --------------------------------------------------------------------------------------------------

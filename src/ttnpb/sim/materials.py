"""Surface materials of the simulator: the paper's six presets, user-defined ones, and their proxies.

A :class:`SurfaceSpec` describes what the pad touches. Softness is given as MuJoCo soft-contact
parameters with physical units (choice, see METHOD.md):

* ``timeconst`` [s]: the contact's ``solref`` time constant; larger is softer (the contact gives more
  under the same load). Must be at least two physics steps (4 ms at 2 ms).
* ``dampratio`` [-]: ``solref`` damping ratio (1 = critical).
* ``compliant_depth`` [mm]: ``solimp`` width, the depth over which the contact stiffens from zero to
  full impedance, i.e. the working depth of the compliant layer (about its thickness for foam). The
  impedance ramps from 0, which keeps a sliding pad from chattering (REFERENCE.md).

``friction`` [-] is the sliding friction against the tape-wrapped skin. The surface's geoms get MuJoCo
``priority`` 1, so their friction and contact parameters are the ones that act (the skin's own
friction, :attr:`ttnpb.sim.config.SimConfig.skin_friction`, is the slippery tape and never wins).

Texture: ``texture_amplitude`` [mm] and ``texture_wavelength`` [mm] make ridges across the wiping
direction (lines along x, repeating along y), built from overlapping capsules (a heightfield made ~550
contacts and ran 20x slower, REFERENCE.md).

Layers: ``base`` puts this sheet on top of another spec (Plastic on Foam). The contact then acts at the
top of the stack (``thickness`` of every layer adds height), with the top layer's friction and texture,
and with the base's give showing through in part: springs in series, the base's scaled by
``base_transmission`` (0: a stiff plate that spreads the load so the base does not show, 1: a membrane
that follows the base). With the contact stiffness ~ 1 / timeconst^2, that is
``timeconst^2 = timeconst_top^2 + (transmission * timeconst_base)^2`` and
``depth = depth_top + transmission * depth_base``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import ConfigError, from_dict, load_yaml
from ttnpb.errors import TTNPBError


class UnknownSurfaceError(TTNPBError, ValueError):
    """A surface name that is neither a preset nor a YAML file; the message lists the valid names."""


class ProxyMeasurementError(TTNPBError, ValueError):
    """The proxies cannot be measured from a run (too short, no contact, stopped by safety)."""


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
        if not 0.0 <= self.texture_amplitude <= 5.0:
            raise bad("texture_amplitude", "an amplitude in [0, 5] mm")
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


# damped beyond critical: the soft, grippy foam otherwise rings (stick-slip) while sliding
FOAM = SurfaceSpec("foam", friction=0.9, timeconst=0.09, compliant_depth=2.0, thickness=2.0,
                   dampratio=2.0)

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
    # 5 mm corrugated cardboard: low friction, softest, wavy
    "cardboard": SurfaceSpec("cardboard", friction=0.32, timeconst=0.15, compliant_depth=4.0, thickness=5.0,
                             texture_amplitude=0.5, texture_wavelength=7.2),
    # 2 mm cardboard on foam (not used in training): low friction, between in softness, slightly wavy
    "thin_cardboard": SurfaceSpec("thin_cardboard", friction=0.32, timeconst=0.03, compliant_depth=1.0,
                                  thickness=2.0, texture_amplitude=0.2, texture_wavelength=7.2, base=FOAM,
                                  base_transmission=0.6),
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


def surface_from_dict(data: Any, where: str = "surface") -> SurfaceSpec:
    """A spec from a mapping; ``base`` may be a preset name or a nested mapping."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} = {data!r}: expected a mapping of surface fields")
    data = dict(data)
    base = data.get("base")
    if isinstance(base, str):
        try:
            data["base"] = get_surface(base)
        except UnknownSurfaceError as err:
            raise ConfigError(f"{where}.base: {err}") from None
    elif isinstance(base, Mapping):
        data["base"] = surface_from_dict(base, f"{where}.base")
    return from_dict(SurfaceSpec, data, where)


def load_surface(path: str | Path) -> SurfaceSpec:
    """Read a surface from YAML: the :class:`SurfaceSpec` fields (``name`` defaults to the file stem)."""
    path = Path(path)
    data = load_yaml(path)
    if isinstance(data, Mapping):
        data = {"name": path.stem, **data}
    return surface_from_dict(data, where=str(path))


# --------------------------------------------------------------------------------------------------
# Proxies: how friction, softness and texture show in the forces under the same constant-u wipe
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SurfaceProxies:
    """What one surface looks like in the forces (METHOD.md's table, measured)."""

    surface: str
    friction: float  # [-] mean |F^ave_y| / mean F^ave_z while sliding
    softness: float  # [mm] how far the pad sinks from first touching the top to pressing at f_ref_z
    commanded_travel: float  # [mm] commanded z from first contact to f_ref_z (arm compliance included)
    texture: float  # [sensor unit] std of the step-to-step change of F^ave_z while sliding
    mean_fz: float  # [sensor unit] mean F^ave_z while sliding

    def as_dict(self) -> dict[str, float | str]:
        return dataclasses.asdict(self)


def _crossing(z: np.ndarray, f: np.ndarray, level: float) -> float | None:
    """Commanded z [mm] at which the force first rises through ``level`` (linear interpolation)."""
    above = np.nonzero(f >= level)[0]
    if len(above) == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(z[0])
    share = (level - f[i - 1]) / (f[i] - f[i - 1])
    return float(z[i - 1] + share * (z[i] - z[i - 1]))


def proxies_from_records(surface: str, records: list, f_ref: float, contact_threshold: float,
                         surface_top: float, settle_steps: int = 10, turn_margin: int = 3) -> SurfaceProxies:
    """The three proxies from the step records of a constant-u wipe (:class:`ttnpb.control.loop.StepRecord`).

    Softness is the z travel of the pad itself from first contact (its skin at the surface's top,
    ``surface_top`` [mm]) to pressing at f_ref_z: the mean depth of the true pad z below the top while
    sliding. (The commanded z travel, also returned, adds the arm's own compliance, about 10 mm, and
    depends on where the 5 mm approach steps happen to meet the surface, so it separates the surfaces
    less well.) F_t is the response to the pose target sent at step t-1, so forces are paired with the
    previous step's commanded z. "Sliding" is every step from ``settle_steps`` after F^ave_z first
    reached ``f_ref`` to the end; the texture proxy also leaves out ``turn_margin`` steps either side of
    each turn of the path, where the reversing friction shakes the force whatever the texture.
    """
    if len(records) < 3:
        raise ProxyMeasurementError(f"surface {surface!r}: {len(records)} steps recorded, need at least 3")
    mean_f = np.array([r.forces.mean(axis=0) for r in records])  # (T, 3) F^ave per step
    commanded = np.array([r.pose_target for r in records])  # (T, 5) [mm, deg]
    fz = mean_f[1:, 2]  # (T-1,) response to commanded z of the step before
    z = commanded[:-1, 2]
    z_contact = _crossing(z, fz, contact_threshold)
    z_reached = _crossing(z, fz, f_ref)
    if z_contact is None or z_reached is None:
        raise ProxyMeasurementError(f"surface {surface!r}: F^ave_z never reached {f_ref} "
                                    f"in {len(records)} steps")
    first = int(np.nonzero(fz >= f_ref)[0][0]) + 1 + settle_steps  # first sliding step
    if len(records) - first < 5:
        raise ProxyMeasurementError(f"surface {surface!r}: too few sliding steps; run more steps")
    sliding = mean_f[first:]  # (S, 3)
    pad_z = np.array([r.true_pad_pose[2] for r in records[first:]])  # (S,) [mm]
    if not np.all(np.isfinite(pad_z)):
        raise ProxyMeasurementError(f"surface {surface!r}: the records carry no true pad pose "
                                    "(simulator only)")
    direction = np.sign(np.diff(commanded[:, 1]))  # (T-1,) sign of the path's y step
    turns = np.nonzero(direction[1:] != direction[:-1])[0] + 1  # steps where the path reverses
    near_turn = np.zeros(len(records), dtype=bool)
    for turn in turns:
        near_turn[max(turn - turn_margin, 0):turn + turn_margin + 2] = True
    change = np.diff(mean_f[:, 2])  # (T-1,) F^ave_z(t+1) - F^ave_z(t)
    steady = ~(near_turn[:-1] | near_turn[1:])
    steady[: first] = False
    if steady.sum() < 3:
        raise ProxyMeasurementError(f"surface {surface!r}: too few steady sliding steps; run more steps")
    return SurfaceProxies(
        surface=surface,
        friction=float(np.mean(np.abs(sliding[:, 1])) / np.mean(sliding[:, 2])),
        softness=float(surface_top - np.mean(pad_z)),
        commanded_travel=float(z_contact - z_reached),
        texture=float(np.std(change[steady])),
        mean_fz=float(np.mean(sliding[:, 2])),
    )


def measure_surface_proxies(surface: str | Path | SurfaceSpec, steps: int = 150, *, sim_config: Any = None,
                            wipe_config: Any = None, seed: int = 0) -> SurfaceProxies:
    """Run the Basic controller (constant u, f_ref_z = 200) on ``surface`` and measure its proxies."""
    from ttnpb.config import WipeConfig
    from ttnpb.control.loop import ConstantInput, run_wipe
    from ttnpb.robot.sim import SimRobot

    spec = get_surface(surface)
    wipe = wipe_config or WipeConfig()
    policy = ConstantInput()
    with SimRobot(surface=spec, config=sim_config, wipe=wipe) as robot:
        result = run_wipe(robot, policy, steps, wipe, seed=seed)
        top = robot.surface_top
    if result.violation is not None:
        raise ProxyMeasurementError(f"surface {spec.name!r}: the wipe stopped: {result.violation}")
    return proxies_from_records(spec.name, result.records, f_ref=float(policy.u[2]),
                                contact_threshold=wipe.safety.contact_threshold, surface_top=top)


def check_orderings(proxies: Mapping[str, SurfaceProxies]) -> list[tuple[str, bool]]:
    """METHOD.md's table as checks on the presets' proxies: (statement, holds) for each."""
    f = {k: v.friction for k, v in proxies.items()}
    s = {k: v.softness for k, v in proxies.items()}
    t = {k: v.texture for k, v in proxies.items()}
    low_friction = ("desk", "paper", "cardboard", "thin_cardboard")
    flat = ("desk", "foam", "plastic", "paper")
    return [
        ("friction: foam, plastic (high) > desk, paper, cardboard, thin_cardboard (low)",
         min(f["foam"], f["plastic"]) > max(f[k] for k in low_friction)),
        ("softness: desk (rigid) < plastic, paper (rigid-ish)", s["desk"] < min(s["plastic"], s["paper"])),
        ("softness: plastic, paper (rigid-ish) < foam (soft)", max(s["plastic"], s["paper"]) < s["foam"]),
        ("softness: plastic, paper < thin_cardboard (between) < cardboard (softest)",
         max(s["plastic"], s["paper"]) < s["thin_cardboard"] < s["cardboard"]),
        ("softness: cardboard is the softest", s["cardboard"] == max(s.values())),
        ("texture: cardboard (wavy) > thin_cardboard (slightly wavy) > desk, foam, plastic, paper (flat)",
         t["cardboard"] > t["thin_cardboard"] > max(t[k] for k in flat)),
    ]

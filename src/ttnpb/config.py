"""Typed configuration with the paper's defaults, loaded from YAML and validated.

Each part of the system has one dataclass. Numbers carry their unit in the field comment. A config file
is YAML whose top-level keys are the field names of the dataclass it configures (a subset is enough; e.g.
:class:`WipeConfig` for ``--wipe-config``, nested by part); an unknown key, a value of the wrong type or
out of range raises :class:`ConfigError`, which names the field path and the bad value. A config built in
Python is checked the same way (:func:`check_field_types` first in each ``__post_init__``). ``eval`` is
never used. ``docs/method.md`` gives the reason for each default.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from ttnpb.errors import TTNPBError


class ConfigError(TTNPBError, ValueError):
    """A config value or file is wrong; the message names the field path and the value."""


T = TypeVar("T")


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading ``1e-6`` as a number as YAML 1.2 does (YAML 1.1, PyYAML's, wants
    ``1.0e-6``; written the short way a tolerance or learning rate would otherwise be a string)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def check_value(condition: bool, where: str, value: Any, expected: str) -> None:
    """Raise :class:`ConfigError` "``where`` = ``value``: expected ``expected``" unless ``condition``: the
    one message every config check gives."""
    if not condition:
        raise ConfigError(f"{where} = {value!r}: expected {expected}")


def convert_value(tp: Any, value: Any, where: str) -> Any:
    """Convert ``value`` to the annotated type ``tp`` or raise ConfigError naming ``where``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return convert_value(arg, value, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where} = {value!r}: unexpected value")
    if origin is tuple:
        check_value(isinstance(value, (list, tuple)), where, value, "a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        check_value(len(value) == len(args), where, value, f"a list of {len(args)} values")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(convert_value(a, v, f"{where}[{i}]") for i, (a, v) in pairs)
    if origin is list:
        check_value(isinstance(value, (list, tuple)), where, value, "a list")
        return [convert_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        check_value(isinstance(value, dict), where, value, "a mapping")
        return {str(k): convert_value(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        check_value(isinstance(value, (int, float)) and not isinstance(value, bool), where, value, "a number")
        try:
            number = float(value)
        except OverflowError:  # an integer beyond a float's range (10**400)
            number = math.inf
        check_value(math.isfinite(number), where, value, "a finite number")
        return number
    if tp is int:
        check_value(isinstance(value, int) and not isinstance(value, bool), where, value, "an integer")
        return int(value)
    if tp is bool:
        check_value(isinstance(value, bool), where, value, "true or false")
        return value
    if tp is str:
        check_value(isinstance(value, str), where, value, "a string")
        return value
    if tp is Any:
        return value
    return value


_PLURALS = {"an integer": "integers", "a number": "numbers", "a finite number": "finite numbers",
            "a string": "strings",
            "true or false": "true/false values"}


def type_mismatch(tp: Any, value: Any) -> str | None:
    """None if ``value`` fits annotation ``tp``, else what was expected (for a message). Python callers
    may pass numpy scalars and lists where a tuple is annotated; types this does not know pass."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        expected = []
        for arg in (a for a in args if a is not type(None)):
            mismatch = type_mismatch(arg, value)
            if mismatch is None:
                return None
            expected.append(mismatch)
        return " or ".join(expected + (["null"] if type(None) in args else []))
    if origin is typing.Literal:
        return None if value in args else f"one of {', '.join(map(repr, args))}"
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return "a list"
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                return f"a list of {len(args)} values"
            items = list(zip(args, value, strict=True))
        else:
            items = [(args[0], v) for v in value] if args else []
        for item_type, item in items:
            mismatch = type_mismatch(item_type, item)
            if mismatch is not None:
                plural = _PLURALS.get(mismatch)
                return f"a list of {plural}" if plural else f"a list whose every item is {mismatch}"
        return None
    if origin is dict:
        return None if isinstance(value, dict) else "a mapping"
    if tp is bool:
        return None if isinstance(value, bool) else "true or false"
    if tp is int:
        return None if is_integer(value) else "an integer"
    if tp is float:
        if not isinstance(value, numbers.Real) or isinstance(value, bool):
            return "a number"
        try:
            finite = math.isfinite(value)
        except OverflowError:  # an integer beyond a float's range
            finite = False
        return None if finite else "a finite number"  # as from_dict refuses NaN and inf
    if tp is str:
        return None if isinstance(value, str) else "a string"
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return None if isinstance(value, tp) else f"a {tp.__name__}"
    return None


@functools.cache
def _field_types(cls: type) -> tuple[tuple[str, Any], ...]:
    """(name, annotation) of each init field of dataclass ``cls``, the string annotations resolved."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls) if f.init)


def check_field_types(obj: Any, section: str) -> None:
    """Raise :class:`ConfigError` naming ``section.field`` (``section`` "": the field alone) and the value
    for the first field of dataclass ``obj`` whose value does not fit its annotation. A config read from
    YAML is converted field by field (:func:`from_dict`); one built in Python is not, so each config's
    ``__post_init__`` calls this first, and ``TrainConfig(batch="32")`` fails with that line rather than
    where the value is first used."""
    for name, tp in _field_types(type(obj)):
        value = getattr(obj, name)
        expected = type_mismatch(tp, value)
        if expected is not None:
            raise ConfigError(f"{section}.{name} = {value!r}: expected {expected}" if section
                              else f"{name} = {value!r}: expected {expected}")


def from_dict(cls: type[T], data: Any, where: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping, failing on unknown keys and bad values."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} = {data!r}: expected a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields), key=str)  # key=str: a YAML key may be a number (``1: 2``)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys are {sorted(fields)}")
    missing = sorted(name for name, f in fields.items() if f.init and name not in data
                     and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
    if missing:
        raise ConfigError(f"{where}: missing required key(s) {missing}")
    kwargs = {name: convert_value(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None


def to_dict(obj: Any) -> Any:
    """A dataclass as plain YAML/JSON-serialisable data (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file, turning syntax errors into a ConfigError that names the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not a YAML text file (byte {err.start} is not UTF-8 text)") from None
    try:
        data = yaml.load(text, Loader=_Loader)  # the safe loader above
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{at}: {getattr(err, 'problem', err)}") from None
    # An empty file (or a bare ``null``) means the defaults; ``0``, ``false`` or ``[]`` is not a config
    # and is left for the caller's mapping check to refuse (``or {}`` took them for the defaults).
    return {} if data is None else data


def check_positive(where: str, value: float) -> None:
    """:func:`check_value` of ``value > 0`` (a NaN fails it too)."""
    check_value(value > 0, where, value, "a positive number")


def is_integer(value: Any) -> bool:
    """Whether ``value`` is an integer (Python's or numpy's) and not a bool: what a count, a step, an index
    or a seed must be (``True`` is an ``int`` in Python; ``2.0`` is not an integer)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


MAX_SEED = 2**32 - 1  # seeds run from 0 to this (numpy's legacy range; HDF5 stores them as int64)


def check_seed(where: str, value: Any, error: type[TTNPBError] = ConfigError) -> int:
    """``value`` if it is a seed, an integer from 0 to ``MAX_SEED``; else ``error`` naming ``where``.
    numpy's generators refuse negative seeds with a traceback, and an HDF5 attribute cannot hold one
    beyond int64, so every seed a user gives is checked here first."""
    if not is_integer(value) or not 0 <= value <= MAX_SEED:
        raise error(f"{where} = {value!r}: expected an integer from 0 to {MAX_SEED}")
    return int(value)


def config_or_default(where: str, value: Any, cls: type[T], error: type[TTNPBError] = ConfigError) -> T:
    """``value`` if it is a ``cls``, the defaults ``cls()`` if it is None; else ``error`` naming ``where``
    (a settings object given from Python: a dict, or an empty one that ``value or cls()`` would take for
    the defaults, is refused in one line rather than failing at its first attribute deep inside a run)."""
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise error(f"{where}: expected a {cls.__name__} (or None for the defaults), got "
                    f"{type(value).__name__}")
    return value


def check_count(where: str, value: Any, error: type[TTNPBError] = ConfigError) -> int:
    """``value`` if it is a positive integer (a number of seeds, runs, steps); else ``error`` naming
    ``where``."""
    if not is_integer(value) or value < 1:
        raise error(f"{where} = {value!r}: expected a positive integer")
    return int(value)


# --------------------------------------------------------------------------------------------------
# The paper's parts
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControllerConfig:
    """The paper's clipped proportional controller (runs every control step)."""

    k_theta: float = 0.01  # [deg / (sensor unit * cm)] tilt gain on the moment error
    k_z: float = 0.03  # [mm / sensor unit] press gain on the mean normal force error
    dtheta_max: float = 3.0  # [deg] |Δθ| per step
    theta_max: float = 5.0  # [deg] |θ_ref| for roll and pitch
    dz_max: float = 5.0  # [mm] |Δx_z| per step

    def __post_init__(self) -> None:
        check_field_types(self, "controller")
        for name in ("k_theta", "k_z", "dtheta_max", "theta_max", "dz_max"):
            check_positive(f"controller.{name}", getattr(self, name))


@dataclass(frozen=True)
class InputRange:
    """Range of the control input u = (τ_ref_roll, τ_ref_pitch, f_ref_z) used in data collection."""

    tau_max: float = 50.0  # [sensor unit * cm] |τ_ref|
    f_min: float = 50.0  # [sensor unit] f_ref_z lower bound
    f_max: float = 300.0  # [sensor unit] f_ref_z upper bound

    def __post_init__(self) -> None:
        check_field_types(self, "input_range")
        check_positive("input_range.tau_max", self.tau_max)
        check_value(0 <= self.f_min < self.f_max, "input_range.f_min", self.f_min, "0 <= f_min < f_max")

    @property
    def low(self) -> tuple[float, float, float]:
        return (-self.tau_max, -self.tau_max, self.f_min)

    @property
    def high(self) -> tuple[float, float, float]:
        return (self.tau_max, self.tau_max, self.f_max)


BASIC_INPUT = (0.0, 0.0, 200.0)  # u of the Basic controller: τ_ref = 0, f_ref_z = 200


@dataclass(frozen=True)
class PathConfig:
    """The back-and-forth wiping path along the world y axis (the paper's x_ref_x, x_ref_y).

    The pad centre moves as a triangle wave in y around (center_x, center_y), starting at the centre
    and heading towards +y. Each trial starts with the pad at height ``start_z``, a few millimetres above
    the surface (no contact), where the sensor offset is removed; the P-controller then presses down.
    """

    center_x: float = 190.0  # [mm] in the robot base frame
    center_y: float = -63.4  # [mm] where joint 1 is at 0 on the myCobot 280 (its wrist is offset by
    # d4 = 63.4 mm), so the stroke runs across the arm's plane and sideways friction barely moves z
    amplitude: float = 40.0  # [mm] half stroke along y
    speed: float = 20.0  # [mm/s] along y
    start_z: float = 20.0  # [mm] pad centre height at the start of a trial, above the surface (the
    # simulated desk top is at z = 0, the thickest preset's top at 5 mm)

    def __post_init__(self) -> None:
        check_field_types(self, "path")
        for name in ("amplitude", "speed"):
            check_positive(f"path.{name}", getattr(self, name))

    def xy(self, time_s: float) -> tuple[float, float]:
        """Path point [mm] at ``time_s`` seconds after the start of the trial."""
        period = 4.0 * self.amplitude / self.speed  # [s] one full back and forth
        phase = (time_s % period) / period  # in [0, 1)
        # triangle wave: 0 -> +A -> 0 -> -A -> 0
        if phase < 0.25:
            offset = 4.0 * phase
        elif phase < 0.75:
            offset = 2.0 - 4.0 * phase
        else:
            offset = 4.0 * phase - 4.0
        return self.center_x, self.center_y + self.amplitude * offset


@dataclass(frozen=True)
class SafetyConfig:
    """Limits that make the arm lift off and stop."""

    max_taxel_force: float = 2400.0  # [sensor unit] any taxel's |Fz| (2.5 N at the simulator's 960 units/N;
    # the vendor's limit is about 3 N per taxel)
    max_total_force: float = 9000.0  # [sensor unit] sum of Fz over the 24 taxels
    max_depth_below_contact: float = 25.0  # [mm] how far x_ref_z may go below the first contact
    contact_threshold: float = 20.0  # [sensor unit] mean Fz above which the pad is in contact
    workspace_min: tuple[float, float, float] = (60.0, -200.0, -40.0)  # [mm] x, y, z of the pose target
    workspace_max: tuple[float, float, float] = (280.0, 200.0, 250.0)  # [mm]
    lift_off_distance: float = 20.0  # [mm] along the pad normal
    max_sensor_age: float = 0.1  # [s] a sensor frame older than this is stale (hardware)
    max_step_overrun: float = 0.1  # [s] a control step later than its period by more than this

    def __post_init__(self) -> None:
        check_field_types(self, "safety")
        for name in ("max_taxel_force", "max_total_force", "max_depth_below_contact", "lift_off_distance",
                     "max_sensor_age", "max_step_overrun", "contact_threshold"):
            check_positive(f"safety.{name}", getattr(self, name))
        for i in range(3):
            check_value(self.workspace_min[i] < self.workspace_max[i], f"safety.workspace_min[{i}]",
                        self.workspace_min[i], "below workspace_max")


@dataclass(frozen=True)
class ExplorationConfig:
    """The clipped Gaussian random walk of u used for data collection (``docs/method.md``)."""

    sigma_theta: float = 10.0  # [sensor unit * cm] step std of τ_ref_roll and τ_ref_pitch
    sigma_z: float = 30.0  # [sensor unit] step std of f_ref_z
    start: tuple[float, float, float] = BASIC_INPUT  # u at the first step

    def __post_init__(self) -> None:
        check_field_types(self, "exploration")
        check_value(self.sigma_theta >= 0, "exploration.sigma_theta", self.sigma_theta, ">= 0")
        check_value(self.sigma_z >= 0, "exploration.sigma_z", self.sigma_z, ">= 0")


PAPER_SIGMAS: dict[str, tuple[float, float]] = {"large": (10.0, 30.0), "small": (3.0, 10.0)}


@dataclass(frozen=True)
class WipeConfig:
    """Everything the closed wiping loop needs, whatever the backend. The control period is the
    backend's own (``Robot.control_period``, set by ``SimConfig`` or ``HardwareConfig``)."""

    controller: ControllerConfig = field(default_factory=ControllerConfig)
    input_range: InputRange = field(default_factory=InputRange)
    path: PathConfig = field(default_factory=PathConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        check_field_types(self, "wipe")

    @classmethod
    def from_yaml(cls, path: str | Path) -> WipeConfig:
        return from_dict(cls, load_yaml(path), where=str(path))

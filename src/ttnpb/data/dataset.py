"""The HDF5 dataset store: one file per collection, robomimic-like, written so that nothing is lost.

Layout (``docs/dataset.md`` documents it for other tools)::

    /                          attrs: format, format_version, ttnpb_version, created_utc, backend, split,
                                      collection_seed, steps_requested, wipe_config (YAML), sim_config (YAML),
                                      hardware_config, sensor_units, units (JSON), plan (JSON)
    /data/<trial>/             attrs: index, surface, surface_params (JSON), sigma_name, sigma_theta,
                                      sigma_z, seed, steps_requested, backend
        obs/forces             (T, 24, 3) F_t [sensor unit], offset removed, pad frame
        obs/hand_position      (T, 3)     x_t [mm], FK of the measured joint angles
        obs/joint_angles       (T, 6)     measured [deg]
        obs/joint_targets      (T, 6)     sent at the previous step [deg]
        obs/true_pad_pose      (T, 6)     [mm, deg]; NaN on hardware
        actions                (T, 3)     u_t = (τ_ref_roll, τ_ref_pitch, f_ref_z)
        pose_targets           (T, 5)     x, y, z [mm], roll, pitch [deg] sent at step t
        time                   (T,)       [s]
        step                   (T,)       0 .. T-1; written last: its length is the committed length
        sensor_offsets         (S, 24, 3) no-contact reading removed at the start of each segment [raw unit]
        segment_starts         (S,)       first step of each segment (0, then one per hardware resume)
        status                 ()         "pending" | "recording" | "complete" | "interrupted" | "stopped: …"
    /mask/<name>               (N,) trial names: one mask per surface, per sigma ("sigma_large") and the split

Nothing lost: the writer creates every group, dataset and attribute first, then switches the file to
HDF5's single-writer/multiple-reader (SWMR) mode, in which the file on disk is consistent at every moment
(metadata writes are ordered and checksummed), so a SIGKILL leaves a file that opens. Steps are appended
in batches (the collector sends one at least every ``flush_interval`` seconds): the arrays are written and
flushed first, then ``step`` is extended and flushed, so ``len(step)`` counts only steps whose every field
is on disk. Readers truncate the other arrays to that length. A file whose writer died still carries
HDF5's "open for writing" flag; :func:`open_dataset` then opens it in SWMR read mode, and
:meth:`DatasetWriter.resume` copies it into a clean file before continuing. All arrays carry Fletcher-32
checksums, so a corrupt chunk is an error, never silent garbage.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ttnpb.config import is_integer
from ttnpb.data.trial import Trial
from ttnpb.errors import TTNPBError
from ttnpb.sensor.layout import N_AXES, N_TAXELS
from ttnpb.version import __version__

FORMAT_NAME = "ttnpb-dataset"
FORMAT_VERSION = 1
SENSOR_UNITS = "uSkin counts (dimensionless), no-contact offset removed, pad frame (x forward, y left, z out)"
_CHUNK_STEPS = 256  # [steps] per HDF5 chunk along time
_STATUS_DTYPE = "S256"
STATUS_PENDING = "pending"
STATUS_RECORDING = "recording"
STATUS_COMPLETE = "complete"
STATUS_INTERRUPTED = "interrupted"
STATUS_STOPPED = "stopped"  # prefix: "stopped: <safety violation>"


class DatasetError(TTNPBError, ValueError):
    """A dataset file is missing, unreadable, corrupt or inconsistent; the message names the file, the
    trial and the field."""


@dataclass(frozen=True)
class StepField:
    """One per-step array of a trial group."""

    path: str  # inside the trial group
    shape: tuple[int, ...]  # per step
    dtype: str
    unit: str
    nan_allowed: bool = False
    trial_attr: str | None = None  # the Trial field it fills


STEP_FIELDS: tuple[StepField, ...] = (
    StepField("obs/forces", (N_TAXELS, N_AXES), "f8", "sensor unit", trial_attr="forces"),
    StepField("obs/hand_position", (3,), "f8", "mm", trial_attr="position"),
    StepField("obs/joint_angles", (6,), "f8", "deg", trial_attr="joint_angles"),
    StepField("obs/joint_targets", (6,), "f8", "deg", trial_attr="joint_targets"),
    StepField("obs/true_pad_pose", (6,), "f8", "mm, deg", nan_allowed=True, trial_attr="true_pad_pose"),
    StepField("actions", (3,), "f8", "sensor unit * cm, sensor unit * cm, sensor unit", trial_attr="inputs"),
    StepField("pose_targets", (5,), "f8", "mm, mm, mm, deg, deg", trial_attr="pose_targets"),
    StepField("time", (), "f8", "s", trial_attr="time"),
)
COMMIT_FIELD = StepField("step", (), "i8", "step index")  # written last
_ALL_STEP_FIELDS = (*STEP_FIELDS, COMMIT_FIELD)
TRIAL_ATTRS: dict[str, type] = {
    "index": int, "surface": str, "surface_params": str, "sigma_name": str, "sigma_theta": float,
    "sigma_z": float, "seed": int, "steps_requested": int, "backend": str,
}
#: per-step fields a trial recorded elsewhere may lack (``ttnpb data import`` of a foreign LeRobot dataset):
#: listed in the trial's optional ``unrecorded`` attribute (JSON), they hold NaN, which validation accepts
UNRECORDABLE = ("obs/joint_angles", "obs/joint_targets", "obs/true_pad_pose", "pose_targets")
ROOT_ATTRS = ("format", "format_version", "ttnpb_version", "backend", "split", "collection_seed",
              "steps_requested", "wipe_config")

StepBatch = dict[str, np.ndarray]  # field path -> (n, *shape), plus "step" (n,)


def batch_from_records(records: Sequence[Any]) -> StepBatch:
    """Stack :class:`ttnpb.control.loop.StepRecord` objects into a batch for :meth:`DatasetWriter.append`."""
    if not records:
        raise ValueError("batch_from_records needs at least one record")
    return {
        "obs/forces": np.stack([r.forces for r in records]),  # (n, 24, 3)
        "obs/hand_position": np.stack([r.hand_position for r in records]),  # (n, 3)
        "obs/joint_angles": np.stack([r.joint_angles for r in records]),  # (n, 6)
        "obs/joint_targets": np.stack([r.joint_targets for r in records]),  # (n, 6)
        "obs/true_pad_pose": np.stack([r.true_pad_pose for r in records]),  # (n, 6)
        "actions": np.stack([r.u for r in records]),  # (n, 3)
        "pose_targets": np.stack([r.pose_target for r in records]),  # (n, 5)
        "time": np.array([r.time for r in records], dtype=np.float64),  # (n,)
        "step": np.array([r.step for r in records], dtype=np.int64),  # (n,)
    }


@dataclass(frozen=True)
class TrialHeader:
    """What is known about a trial before it is recorded (the group's attributes)."""

    name: str  # "trial_003"
    index: int
    surface: str
    surface_params: dict[str, Any]
    sigma_name: str  # "large", "small" or a user's name
    sigma: tuple[float, float]  # (σ_θ, σ_z)
    seed: int
    steps_requested: int
    backend: str

    def attrs(self) -> dict[str, Any]:
        return {"index": self.index, "surface": self.surface,
                "surface_params": json.dumps(self.surface_params, sort_keys=True),
                "sigma_name": self.sigma_name, "sigma_theta": float(self.sigma[0]),
                "sigma_z": float(self.sigma[1]), "seed": self.seed, "steps_requested": self.steps_requested,
                "backend": self.backend}


def trial_name(index: int) -> str:
    return f"trial_{index:03d}"


# --------------------------------------------------------------------------------------------------
# Opening
# --------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def open_dataset(path: str | Path) -> Iterator[h5py.File]:
    """Open a dataset file read-only, also one whose writer is still running or was killed (SWMR read)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such file")
    if path.is_dir():
        raise DatasetError(f"{path}: is a folder, not a dataset file")
    try:
        file = h5py.File(path, "r")
    except OSError as err:
        if "already open for write" not in str(err):
            raise DatasetError(f"{path}: not a readable HDF5 file ({_short(err)})") from None
        try:  # written now, or its writer was killed: the SWMR layout is consistent on disk
            file = h5py.File(path, "r", swmr=True)
        except OSError as err2:
            raise DatasetError(f"{path}: left open by a writer and cannot be read ({_short(err2)})") from None
    try:
        yield file
    finally:
        file.close()


def _short(err: BaseException) -> str:
    return str(err).split("\n")[0]


# --------------------------------------------------------------------------------------------------
# Checking
# --------------------------------------------------------------------------------------------------


def _check_root(file: h5py.File, where: str) -> list[str]:
    problems = []
    fmt = file.attrs.get("format")
    if fmt is None:  # another program's HDF5 file: the attributes it lacks would only repeat this
        return [f"{where}: missing attribute 'format' (not a ttnpb dataset?)"]
    if _text(fmt) != FORMAT_NAME:
        problems.append(f"{where}: attribute 'format' is {_text(fmt)!r}, expected {FORMAT_NAME!r}")
    version = file.attrs.get("format_version")
    if version is not None and not is_integer(version):
        problems.append(f"{where}: attribute 'format_version' = {_plain(version)!r} is not an integer")
    elif version is not None and int(version) > FORMAT_VERSION:
        problems.append(f"{where}: format_version {int(version)} is newer than this ttnpb reads "
                        f"({FORMAT_VERSION}); upgrade ttnpb")
    for name in ROOT_ATTRS:
        if name not in file.attrs:
            problems.append(f"{where}: missing attribute '{name}'")
    for group in ("data", "mask"):  # the writer creates both before the first trial
        if group not in file or not isinstance(file[group], h5py.Group):
            problems.append(f"{where}: missing group '{group}'")
    return problems


def _shape_text(leading: str, shape: tuple[int, ...]) -> str:
    """("T", (24, 3)) -> "(T, 24, 3)"; ("T", ()) -> "(T,)"."""
    return f"({', '.join([leading, *map(str, shape)])})" if shape else f"({leading},)"


def _first_different_row(a: np.ndarray, b: np.ndarray) -> int | None:
    """Index of the first row where a and b differ (NaN equals NaN), or None."""
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    rows = np.flatnonzero(~same.reshape(len(a), -1).all(axis=1))
    return int(rows[0]) if len(rows) else None


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value[()])
    return str(value)


def _committed_length(group: h5py.Group, where: str, problems: list[str]) -> int:
    step = group.get(COMMIT_FIELD.path)
    if not isinstance(step, h5py.Dataset):
        problems.append(f"{where}/{COMMIT_FIELD.path}: missing dataset")
        return 0
    if step.ndim != 1:
        problems.append(f"{where}/step: shape {step.shape}, expected (T,)")
        return 0
    return step.shape[0]


def _parse_unrecorded(attrs: Mapping[str, Any]) -> set[str] | None:
    """The fields listed in a trial's ``unrecorded`` attribute (empty if there is none), or None when
    it is not a JSON list of field names."""
    if "unrecorded" not in attrs:
        return set()
    try:
        names = json.loads(_text(attrs["unrecorded"]))
    except (json.JSONDecodeError, TypeError):
        return None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        return None
    return set(names)


def trial_attr_problems(attrs: Mapping[str, Any], where: str) -> list[str]:
    """What is wrong with a trial's attributes (a group's, a header's or imported ones): a missing or
    mistyped one of :data:`TRIAL_ATTRS`, a negative index, seed or steps_requested, a surface_params
    that is not JSON, an ``unrecorded`` that names fields other than :data:`UNRECORDABLE`."""
    problems = []
    for name, kind in TRIAL_ATTRS.items():
        if name not in attrs:
            problems.append(f"{where}: missing attribute '{name}'")
            continue
        value = attrs[name]
        ok = (isinstance(value, (str, bytes)) if kind is str
              else is_integer(value) if kind is int
              else isinstance(value, (np.floating, float)) or is_integer(value))
        if not ok:
            problems.append(f"{where}: attribute '{name}' = {value!r} is not a {kind.__name__}")
        elif kind is int and value < 0:
            problems.append(f"{where}: attribute '{name}' = {value!r} is negative")
    if "surface_params" in attrs:
        try:
            json.loads(_text(attrs["surface_params"]))
        except json.JSONDecodeError:
            problems.append(f"{where}: attribute 'surface_params' is not valid JSON")
    unrecorded = _parse_unrecorded(attrs)
    if unrecorded is None:
        problems.append(f"{where}: attribute 'unrecorded' is not a JSON list of field names")
    elif not unrecorded <= set(UNRECORDABLE):
        problems.append(f"{where}: attribute 'unrecorded' names {sorted(unrecorded - set(UNRECORDABLE))}; "
                        f"only {list(UNRECORDABLE)} may be missing")
    return problems


def segment_starts_problem(starts: Sequence[Any], length: int) -> str | None:
    """Why ``starts`` cannot be the segment starts of a trial of ``length`` committed steps, or None.

    They must be integers, begin at 0 (a trial with steps has at least one segment), ascend strictly and
    lie within the steps: a start equal to ``length`` is a resume killed before its first step, one past
    it would leave steps outside every segment (the LeRobot import would drop them).
    """
    if not all(is_integer(s) for s in starts):
        return f"{list(starts)} are not all integers"
    starts = [int(s) for s in starts]
    if length > 0 and not starts:
        return f"none for {length} steps (the first segment starts at step 0)"
    if starts and starts[0] != 0:
        return f"{starts} do not begin at step 0"
    if any(b <= a for a, b in zip(starts, starts[1:], strict=False)):
        return f"{starts} do not ascend strictly"
    if starts and starts[-1] > length:
        return f"{starts}: step {starts[-1]} is past the trial's {length} steps"
    return None


def _bad_values(values: np.ndarray, nan_allowed: bool) -> np.ndarray:
    """Where ``values`` hold inf, or NaN unless ``nan_allowed`` (a bool mask of their shape)."""
    return np.isinf(values) if nan_allowed else ~np.isfinite(values)


def _first_bad_row(values: np.ndarray, nan_allowed: bool) -> int | None:
    """The first row (along axis 0) holding inf, or NaN unless ``nan_allowed``; None if there is none."""
    rows = np.flatnonzero(_bad_values(values, nan_allowed).reshape(len(values), -1).any(axis=1))
    return int(rows[0]) if len(rows) else None


def _check_trial(group: h5py.Group, where: str, load: bool = True) -> tuple[int, list[str]]:
    """(committed length, problems) of one trial group; ``load`` also reads the arrays (NaN, checksums)."""
    problems = trial_attr_problems(group.attrs, where)
    unrecorded = _parse_unrecorded(group.attrs) or set()
    length = _committed_length(group, where, problems)
    for field in _ALL_STEP_FIELDS:
        ds = group.get(field.path)
        if not isinstance(ds, h5py.Dataset):
            if field is not COMMIT_FIELD:
                problems.append(f"{where}/{field.path}: missing dataset")
            continue
        if ds.shape[1:] != field.shape or ds.ndim != 1 + len(field.shape):
            expected = _shape_text("T", field.shape)
            problems.append(f"{where}/{field.path}: shape {ds.shape}, expected {expected}")
            continue
        if ds.dtype.kind not in "fiu":
            problems.append(f"{where}/{field.path}: dtype {ds.dtype}, expected numbers")
            continue
        if ds.shape[0] < length:
            problems.append(f"{where}/{field.path}: {ds.shape[0]} steps, but 'step' commits {length}")
            continue
        if not load or length == 0:
            continue
        try:
            values = ds[:length]
        except OSError as err:
            problems.append(f"{where}/{field.path}: cannot read the data ({_short(err)}): "
                            "the file is corrupt")
            continue
        if field is COMMIT_FIELD:
            if not np.array_equal(values, np.arange(length)):
                first = int(np.flatnonzero(values != np.arange(length))[0])
                problems.append(f"{where}/step: not 0..T-1 (step[{first}] = {values[first]})")
            continue
        nan_allowed = field.nan_allowed or field.path in unrecorded
        row = _first_bad_row(values, nan_allowed)
        if row is not None:
            what = "NaN or inf" if not nan_allowed else "inf"
            problems.append(f"{where}/{field.path}: {what} at step {row} "
                            f"({int(_bad_values(values, nan_allowed).sum())} values in all)")
    problems += _segment_problems(group, where, length, load)
    status = group.get("status")
    if not isinstance(status, h5py.Dataset) or status.shape != ():
        problems.append(f"{where}/status: missing scalar dataset")
    else:
        problem = status_problem(status)
        if problem:
            problems.append(f"{where}/status: {problem}")
    return length, problems


TRIAL_STATUSES = (STATUS_PENDING, STATUS_RECORDING, STATUS_COMPLETE, STATUS_INTERRUPTED)


def status_problem(status: h5py.Dataset) -> str | None:
    """What is wrong with a trial's ``status`` dataset (None: one of the format's values, ``docs/dataset.md``:
    ``TRIAL_STATUSES`` or ``"stopped: <why>"``)."""
    if status.dtype.kind not in "OSU":
        return f"dtype {status.dtype}, expected text"
    try:
        value = _text(status[()])
    except (OSError, UnicodeDecodeError, ValueError) as err:
        return f"cannot read the status ({_short(err)})"
    if value in TRIAL_STATUSES or value.startswith(f"{STATUS_STOPPED}: "):
        return None
    return (f"{value!r}: expected one of {', '.join(map(repr, TRIAL_STATUSES))} or "
            f"'{STATUS_STOPPED}: <why>'")


def landed_segment_starts(starts: h5py.Dataset) -> np.ndarray:
    """(S,) the segment starts of a trial that were written: all of them, but a last one that reads 0
    after others, HDF5's fill value. :meth:`DatasetWriter.begin_segment` grows the array, then writes the
    start; a kill between the two leaves that 0, and no step after it (a segment's steps are recorded only
    once begin_segment has returned), so that segment never began. The writer drops it when it opens the
    file; readers skip it."""
    values = np.asarray(starts[:], dtype=np.int64)
    return values[:-1] if len(values) >= 2 and values[-1] == 0 else values


def _segment_problems(group: h5py.Group, where: str, length: int, load: bool) -> list[str]:
    """Problems of a trial's ``segment_starts`` (S,) and ``sensor_offsets`` (S, 24, 3): shapes, types,
    an offset for every segment (the writer stores the offset first, so it may hold one more), and with
    ``load`` the starts themselves (:func:`segment_starts_problem`)."""
    problems = []
    datasets = {}
    for name, shape, kinds in (("sensor_offsets", (N_TAXELS, N_AXES), "fiu"), ("segment_starts", (), "iu")):
        ds = group.get(name)
        if not isinstance(ds, h5py.Dataset):
            problems.append(f"{where}/{name}: missing dataset")
        elif ds.shape[1:] != shape or ds.ndim != 1 + len(shape):
            problems.append(f"{where}/{name}: shape {ds.shape}, expected {_shape_text('S', shape)}")
        elif ds.dtype.kind not in kinds:
            problems.append(f"{where}/{name}: dtype {ds.dtype}, expected "
                            f"{'integers' if kinds == 'iu' else 'numbers'}")
        else:
            datasets[name] = ds
    if len(datasets) < 2:
        return problems
    starts = landed_segment_starts(datasets["segment_starts"])
    if datasets["sensor_offsets"].shape[0] < len(starts):
        problems.append(f"{where}/sensor_offsets: {datasets['sensor_offsets'].shape[0]} offsets for "
                        f"{len(starts)} segments in segment_starts")
    if load:
        problem = segment_starts_problem(starts.tolist(), length)
        if problem:
            problems.append(f"{where}/segment_starts: {problem}")
    return problems


def validate(path: str | Path) -> list[str]:
    """Every problem found in a dataset file (empty when the file is sound). Never raises for bad files."""
    path = Path(path)
    try:
        with open_dataset(path) as file:
            problems = _check_root(file, str(path))
            data = file.get("data")
            names = set()
            if isinstance(data, h5py.Group):
                for name in sorted(data):
                    names.add(name)
                    if not isinstance(data[name], h5py.Group):
                        problems.append(f"{path}: data/{name}: expected a trial group")
                        continue
                    problems += _check_trial(data[name], f"{path}: {name}")[1]
            masks = file.get("mask")
            if isinstance(masks, h5py.Group):
                for mask in sorted(masks):
                    try:
                        unknown = sorted(set(_mask_names(masks[mask], f"{path}: mask/{mask}")) - names)
                    except DatasetError as err:
                        problems.append(str(err))
                        continue
                    if unknown:
                        problems.append(f"{path}: mask/{mask}: names trials that do not exist: {unknown}")
    except DatasetError as err:
        return [str(err)]
    return problems


def _mask_names(obj: h5py.HLObject, where: str) -> list[str]:
    """The trial names of a mask dataset; :class:`DatasetError` naming ``where`` if it is not one."""
    if not isinstance(obj, h5py.Dataset) or obj.dtype.kind not in "OSU":
        raise DatasetError(f"{where}: expected a dataset of trial names")
    return [_text(v) for v in np.asarray(obj[()]).reshape(-1)]


def _trial_group(data: h5py.Group, name: str, path: Path) -> h5py.Group:
    """``data/<name>``, which must be a group (a dataset there is an error, not a trial)."""
    group = data[name]
    if not isinstance(group, h5py.Group):
        raise DatasetError(f"{path}: data/{name}: expected a trial group")
    return group


# --------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialSummary:
    """One row of ``ttnpb data info``."""

    name: str
    surface: str
    sigma: tuple[float, float]
    seed: int
    steps: int  # committed
    steps_requested: int
    status: str
    backend: str
    duration: float  # [s] of recorded time


def _status(group: h5py.Group) -> str:
    ds = group.get("status")
    return _text(ds[()]) if isinstance(ds, h5py.Dataset) else "unknown"


def summarize(path: str | Path) -> list[TrialSummary]:
    """One summary per trial (attributes and committed length only; does not check the arrays)."""
    path = Path(path)
    rows = []
    with open_dataset(path) as file:
        problems = _check_root(file, str(path))
        if problems:
            raise DatasetError("; ".join(problems))
        for name in sorted(file["data"]):
            group = _trial_group(file["data"], name, path)
            length, problems = _check_trial(group, f"{path}: {name}", load=False)
            if problems:
                raise DatasetError("; ".join(problems))
            time = group["time"][:length] if length else np.zeros(1)
            rows.append(TrialSummary(
                name=name, surface=_text(group.attrs["surface"]),
                sigma=(float(group.attrs["sigma_theta"]), float(group.attrs["sigma_z"])),
                seed=int(group.attrs["seed"]), steps=length,
                steps_requested=int(group.attrs["steps_requested"]), status=_status(group),
                backend=_text(group.attrs["backend"]), duration=float(time[-1] - time[0]) if length else 0.0))
    return rows


def read_root_attrs(path: str | Path) -> dict[str, Any]:
    """The file's root attributes (config texts, version, plan) as plain Python values."""
    with open_dataset(path) as file:
        return {k: _plain(v) for k, v in file.attrs.items()}


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def read_trials(path: str | Path, split: str | None = None,
                surfaces: Iterable[str] | None = None) -> list[Trial]:
    """The trials of a dataset file, in index order, each checked (shapes, NaN/inf, checksums).

    ``split`` keeps the trials of ``mask/<split>`` (e.g. "train"); ``surfaces`` keeps those recorded on
    the named surfaces. A trial whose collection was killed is returned with its committed steps (its
    ``attrs["status"]`` says so); a trial with no steps is left out. ``Trial.attrs`` holds the group's
    attributes (``surface_params`` parsed), ``status``, ``segment_starts`` (S,), ``sensor_offsets``
    (S, 24, 3), and the file's ``wipe_config``/``sim_config`` texts, ``ttnpb_version`` and ``file``.
    Raises :class:`DatasetError` naming the file, the trial and the field of the first problem.
    """
    path = Path(path)
    wanted_surfaces = None if surfaces is None else list(surfaces)
    trials = []
    with open_dataset(path) as file:
        problems = _check_root(file, str(path))
        if problems:
            raise DatasetError("; ".join(problems))
        data = file["data"]
        names = sorted(data)
        if split is not None:
            names = [n for n in names if n in _split_names(file, split, path)]
        if wanted_surfaces is not None:
            present = sorted({_text(data[n].attrs.get("surface", "")) for n in data})
            unknown = [s for s in wanted_surfaces if s not in present]
            if unknown:
                raise DatasetError(f"{path}: no trials on surface(s) {unknown}; "
                                   f"surfaces in the file: {present}")
            names = [n for n in names if _text(data[n].attrs.get("surface", "")) in wanted_surfaces]
        root = {k: _plain(v) for k, v in file.attrs.items()}
        for name in names:
            group = _trial_group(data, name, path)
            length, problems = _check_trial(group, f"{path}: {name}")
            if problems:
                raise DatasetError("; ".join(problems))
            if length == 0:
                continue
            arrays = {f.trial_attr: np.asarray(group[f.path][:length], dtype=np.float64)
                      for f in STEP_FIELDS if f.trial_attr}
            attrs = {k: _plain(v) for k, v in group.attrs.items()}
            attrs["surface_params"] = json.loads(attrs["surface_params"])
            starts = landed_segment_starts(group["segment_starts"])
            attrs.update(
                status=_status(group),
                segment_starts=starts,
                sensor_offsets=np.asarray(group["sensor_offsets"][:len(starts)], dtype=np.float64),
                wipe_config=root.get("wipe_config", ""), sim_config=root.get("sim_config", ""),
                ttnpb_version=root.get("ttnpb_version", ""), file=str(path),
            )
            trials.append(Trial(name=name, surface=attrs["surface"],
                                sigma=(attrs["sigma_theta"], attrs["sigma_z"]), attrs=attrs, **arrays))
    trials.sort(key=lambda t: t.attrs["index"])
    return trials


def _split_names(file: h5py.File, split: Any, path: Path) -> set[str]:
    """The trial names of ``mask/<split>``; :class:`DatasetError` if there is no such mask."""
    if not isinstance(split, str):
        raise DatasetError(f"{path}: split = {split!r}: expected the name of a mask (text)")
    masks = file.get("mask")
    if not isinstance(masks, h5py.Group) or split not in masks:
        have = sorted(masks) if isinstance(masks, h5py.Group) else []
        raise DatasetError(f"{path}: no split {split!r}; masks in the file: {have}")
    return set(_mask_names(masks[split], f"{path}: mask/{split}"))


def write_mask(path: str | Path, name: str, trial_names: Sequence[str]) -> None:
    """Add or replace ``mask/<name>`` (e.g. a validation split) in a finished dataset file."""
    path = Path(path)
    lock = _WriterLock(path)
    try:
        _write_mask(path, name, trial_names)
    finally:
        lock.release()


def _write_mask(path: Path, name: str, trial_names: Sequence[str]) -> None:
    with _open_for_update(path) as file:
        problems = _check_root(file, str(path))
        if problems:
            raise DatasetError("; ".join(problems))
        unknown = sorted(set(trial_names) - set(file["data"]))
        if unknown:
            raise DatasetError(f"{path}: mask/{name}: no such trials {unknown}")
        masks = file.require_group("mask")
        if name in masks:
            del masks[name]
        masks.create_dataset(name, data=np.array(list(trial_names), dtype=h5py.string_dtype()))


@contextlib.contextmanager
def _open_for_update(path: Path) -> Iterator[h5py.File]:
    try:
        file = h5py.File(path, "r+", libver="latest")
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file") from None
    except OSError as err:
        if "already open for write" in str(err):
            raise DatasetError(f"{path}: its writer did not finish; run the collection again with --resume "
                               "first") from None
        raise DatasetError(f"{path}: not a readable HDF5 file ({_short(err)})") from None
    try:
        yield file
    finally:
        file.close()


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


def check_headers(headers: Sequence[TrialHeader], where: str) -> None:
    """Refuse trials the store cannot hold before anything is written: a name that is not one HDF5 name
    (empty, or with "/": a nested group), a name used twice, attributes :func:`validate` would reject."""
    seen: set[str] = set()
    for header in headers:
        name = header.name
        if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
            raise DatasetError(f"{where}: trial name {name!r}: expected a name without '/'")
        if name in seen:
            raise DatasetError(f"{where}: trial name {name!r} is used twice")
        seen.add(name)
        try:
            attrs = header.attrs()
        except (TypeError, ValueError) as err:
            raise DatasetError(f"{where}: {name}: {_short(err)}") from None
        problems = trial_attr_problems(attrs, f"{where}: {name}")
        if problems:
            raise DatasetError(problems[0])


class DatasetWriter:
    """The one writer of a dataset file (see the module docstring for why a kill loses nothing).

    Use :meth:`create` for a new file or :meth:`resume` for one that exists, then :meth:`start_recording`
    (switches to SWMR), then :meth:`begin_segment` / :meth:`append` / :meth:`set_status` per trial, then
    :meth:`close`. :meth:`append` also accepts steps that are already stored (a deterministic backend
    replaying the start of a trial): it checks they are bit-identical and writes only the new ones.
    """

    def __init__(self, path: Path, file: h5py.File, lock: _WriterLock) -> None:
        self.path = path
        self._file = file
        self._lock = lock
        self._recording = False

    # -- opening -----------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, trials: Sequence[TrialHeader], root_attrs: dict[str, Any],
               masks: Mapping[str, Sequence[str]], *, overwrite: bool = False) -> DatasetWriter:
        """A new file with every trial group and mask in place. An existing file is an error unless
        ``overwrite``: then it is deleted, once this writer holds the lock (never under another writer)."""
        path = Path(path)
        if path.is_dir():
            raise DatasetError(f"{path}: is a folder, where the dataset file is to be written; choose "
                               "another --out")
        if path.exists() and not overwrite:
            raise DatasetError(f"{path}: already exists; use --resume (resume=True) to continue it, "
                               "--overwrite (overwrite=True) to record it afresh, or choose another --out")
        check_headers(trials, str(path))
        unknown = sorted({m for members in masks.values() for m in members} - {h.name for h in trials})
        if unknown:
            raise DatasetError(f"{path}: masks name trials that are not in the file: {unknown}")
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = _WriterLock(path)
        try:
            if overwrite:
                path.unlink(missing_ok=True)
            file = h5py.File(path, "w-", libver="latest")
        except BaseException:
            lock.release()
            raise
        try:
            created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
            file.attrs.update({"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
                               "ttnpb_version": __version__, "sensor_units": SENSOR_UNITS,
                               "units": json.dumps({f.path: f.unit for f in _ALL_STEP_FIELDS}),
                               "created_utc": created})
            file.attrs.update(root_attrs)
            data = file.create_group("data")
            for header in trials:
                group = data.create_group(header.name)
                group.attrs.update(header.attrs())
                for field in _ALL_STEP_FIELDS:
                    group.create_dataset(field.path, shape=(0, *field.shape), maxshape=(None, *field.shape),
                                         chunks=(_CHUNK_STEPS, *field.shape), dtype=field.dtype,
                                         fletcher32=True)
                group.create_dataset("sensor_offsets", shape=(0, N_TAXELS, N_AXES),
                                     maxshape=(None, N_TAXELS, N_AXES), chunks=(4, N_TAXELS, N_AXES),
                                     dtype="f8", fletcher32=True)
                group.create_dataset("segment_starts", shape=(0,), maxshape=(None,), chunks=(16,), dtype="i8")
                group.create_dataset("status", shape=(), dtype=_STATUS_DTYPE, data=STATUS_PENDING.encode())
            mask_group = file.create_group("mask")
            for name, members in masks.items():
                mask_group.create_dataset(name, data=np.array(list(members), dtype=h5py.string_dtype()))
            file.flush()
        except BaseException:
            cls(path, file, lock).discard()
            raise
        return cls(path, file, lock)

    @classmethod
    def resume(cls, path: str | Path) -> DatasetWriter:
        """Open an existing file to continue it. A file left by a killed writer is first copied into a
        clean file (its committed steps only), which then replaces it atomically."""
        path = Path(path)
        lock = _WriterLock(path)  # no other writer is alive, so a file left open was left by a dead one
        try:
            problems = validate(path)
            if problems:
                raise DatasetError(f"{path}: cannot resume a file with problems: " + "; ".join(problems))
            try:
                file = h5py.File(path, "r+", libver="latest")
            except OSError as err:
                if "already open for write" not in str(err):
                    raise DatasetError(f"{path}: cannot open for writing ({_short(err)})") from None
                _recover(path)
                file = h5py.File(path, "r+", libver="latest")
        except BaseException:
            lock.release()
            raise
        writer = cls(path, file, lock)
        for name in file["data"]:
            writer._truncate_to_committed(file["data"][name])
        return writer

    def _truncate_to_committed(self, group: h5py.Group) -> None:
        length = group[COMMIT_FIELD.path].shape[0]
        for field in STEP_FIELDS:
            if group[field.path].shape[0] != length:
                group[field.path].resize(length, axis=0)
        n_segments = len(landed_segment_starts(group["segment_starts"]))
        if group["segment_starts"].shape[0] != n_segments:
            group["segment_starts"].resize(n_segments, axis=0)
        if group["sensor_offsets"].shape[0] != n_segments:
            group["sensor_offsets"].resize(n_segments, axis=0)

    # -- state -------------------------------------------------------------------------------------
    def trial_names(self) -> list[str]:
        return sorted(self._file["data"])

    def committed_steps(self, name: str) -> int:
        return int(self._group(name)[COMMIT_FIELD.path].shape[0])

    def status(self, name: str) -> str:
        return _status(self._group(name))

    def header_attrs(self, name: str) -> dict[str, Any]:
        return {k: _plain(v) for k, v in self._group(name).attrs.items()}

    def root_attrs(self) -> dict[str, Any]:
        return {k: _plain(v) for k, v in self._file.attrs.items()}

    def update_attrs(self, root: dict[str, Any], trials: dict[str, dict[str, Any]]) -> None:
        """Change attributes before recording starts (a resume asking for more steps)."""
        if self._recording:
            raise RuntimeError("attributes cannot change once recording (SWMR) has started")
        self._file.attrs.update(root)
        for name, attrs in trials.items():
            self._group(name).attrs.update(attrs)
        self._file.flush()

    def _group(self, name: str) -> h5py.Group:
        try:
            return self._file["data"][name]
        except KeyError:
            raise DatasetError(f"{self.path}: no trial {name!r}") from None

    # -- recording ---------------------------------------------------------------------------------
    def start_recording(self) -> None:
        """Switch to SWMR: from here on the file on disk is consistent at every moment."""
        self._file.flush()
        self._file.swmr_mode = True
        self._recording = True

    def begin_segment(self, name: str, first_step: int, sensor_offset: np.ndarray | None) -> None:
        """Record the start of a (re)started recording of trial ``name`` at ``first_step`` with the
        sensor offset (24, 3) the backend removed (None: unknown, stored as NaN). A segment that is already
        stored (a deterministic replay) is checked instead of added."""
        group = self._group(name)
        if not is_integer(first_step) or first_step < 0:
            raise DatasetError(f"{self.path}: {name}: segment at step {first_step!r}: expected a step >= 0")
        if sensor_offset is not None and np.size(sensor_offset) != N_TAXELS * N_AXES:
            raise DatasetError(f"{self.path}: {name}/sensor_offsets: offset of shape "
                               f"{np.shape(sensor_offset)}, expected ({N_TAXELS}, {N_AXES})")
        offset = (np.full((N_TAXELS, N_AXES), np.nan) if sensor_offset is None
                  else np.asarray(sensor_offset, dtype=np.float64).reshape(N_TAXELS, N_AXES))
        starts = group["segment_starts"]
        stored = list(starts[:])
        if first_step in stored:
            index = stored.index(first_step)
            if not np.array_equal(group["sensor_offsets"][index], offset, equal_nan=True):
                raise DatasetError(f"{self.path}: {name}/sensor_offsets: the replayed trial removed a "
                                   "different sensor offset than the stored one; the simulator or its "
                                   "config changed")
            return
        if stored and first_step < stored[-1]:
            raise DatasetError(f"{self.path}: {name}: segment at step {first_step} before the last one "
                               f"({stored[-1]})")
        n = len(stored)
        group["sensor_offsets"].resize(n + 1, axis=0)
        group["sensor_offsets"][n] = offset
        self._file.flush()
        starts.resize(n + 1, axis=0)
        starts[n] = first_step
        self._file.flush()

    def append(self, name: str, batch: StepBatch) -> int:
        """Write a batch of consecutive steps of trial ``name`` and flush; returns the committed length.

        Steps below the committed length must equal the stored ones bit for bit (a replay); the rest must
        continue it without a gap.
        """
        group = self._group(name)
        missing = [f.path for f in _ALL_STEP_FIELDS if f.path not in batch]
        if missing:
            raise DatasetError(f"{self.path}: {name}: the batch has no {missing}; nothing was stored")
        steps = np.asarray(batch["step"], dtype=np.int64)  # (n,)
        n = len(steps)
        if n == 0:
            return self.committed_steps(name)
        if not np.array_equal(steps, np.arange(steps[0], steps[0] + n)):
            raise DatasetError(f"{self.path}: {name}: batch steps are not consecutive: {steps.tolist()}")
        unrecorded = _parse_unrecorded(group.attrs) or set()
        for field in STEP_FIELDS:
            values = np.asarray(batch[field.path])
            if values.shape != (n, *field.shape) or values.dtype.kind not in "fiu":
                raise DatasetError(f"{self.path}: {name}/{field.path}: batch of shape {values.shape} and "
                                   f"dtype {values.dtype}, expected numbers of shape {(n, *field.shape)}")
            row = _first_bad_row(values, field.nan_allowed or field.path in unrecorded)
            if row is not None:
                raise DatasetError(f"{self.path}: {name}/{field.path}: the backend returned NaN or inf at "
                                   f"step {int(steps[row])}; nothing of this step was stored")
        committed = self.committed_steps(name)
        first = int(steps[0])
        if first < 0:
            raise DatasetError(f"{self.path}: {name}: batch starts at step {first}; steps count from 0")
        if first > committed:
            raise DatasetError(f"{self.path}: {name}: batch starts at step {first}, but only {committed} "
                               "steps are stored (a gap)")
        replayed = min(committed - first, n)
        if replayed > 0:
            for field in STEP_FIELDS:
                differs = _first_different_row(group[field.path][first:first + replayed],
                                               batch[field.path][:replayed])
                if differs is not None:
                    raise DatasetError(
                        f"{self.path}: {name}/{field.path}: replayed step {first + differs} differs from "
                        "the stored one; the file was collected with other settings or another build, so it "
                        "cannot be resumed by replay")
        new = n - replayed
        if new == 0:
            return committed
        end = committed + new
        for field in STEP_FIELDS:
            ds = group[field.path]
            ds.resize(end, axis=0)
            ds[committed:end] = batch[field.path][replayed:]
        self._file.flush()  # every field of the new steps is on disk ...
        ds = group[COMMIT_FIELD.path]
        ds.resize(end, axis=0)
        ds[committed:end] = steps[replayed:]
        self._file.flush()  # ... before 'step' commits them
        return end

    def set_status(self, name: str, status: str) -> None:
        if not isinstance(status, str):
            raise DatasetError(f"{self.path}: {name}/status: {status!r}: expected text such as "
                               f"{STATUS_COMPLETE!r}")
        encoded = status.encode()[: int(_STATUS_DTYPE[1:])]
        self._group(name)["status"][()] = encoded
        self._file.flush()

    def close(self) -> None:
        if self._file.id.valid:
            self._file.close()
        self._lock.release()

    def discard(self) -> None:
        """Close and delete the file: a create or an import that fails leaves nothing half-written."""
        if self._file.id.valid:
            self._file.close()
        self.path.unlink(missing_ok=True)
        self._lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _WriterLock:
    """An exclusive lock on ``<file>.lock`` held while a writer has the file open.

    HDF5 drops its own file lock in SWMR mode, and a file left open by a killed writer looks the same as
    one being written, so this lock is what tells them apart: the kernel releases it when its process
    dies, even by SIGKILL.
    """

    def __init__(self, path: Path) -> None:
        self.path = path.with_name(path.name + ".lock")
        try:
            self._fd: int | None = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise DatasetError(f"{path}: cannot create the writer's lock file ({err.strerror})") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            raise DatasetError(f"{path}: another process is writing this file (it holds {self.path.name})"
                               ) from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"{os.getpid()}\n".encode())

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self._fd)  # closing releases the lock
            self._fd = None


def _recover(path: Path) -> None:
    """Copy a file whose writer was killed (readable in SWMR mode) into a clean file holding only its
    committed steps, and put it in the original's place."""
    tmp = path.with_name(path.name + ".recovering")
    tmp.unlink(missing_ok=True)
    try:
        with h5py.File(path, "r", swmr=True) as src, h5py.File(tmp, "w", libver="latest") as dst:
            dst.attrs.update(dict(src.attrs))
            for name in src:
                src.copy(src[name], dst, name)
            for name in dst["data"]:
                group = dst["data"][name]
                length = group[COMMIT_FIELD.path].shape[0]
                for field in STEP_FIELDS:
                    if group[field.path].shape[0] > length:
                        group[field.path].resize(length, axis=0)
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"{path}: could not recover the file left by a killed writer "
                           f"({_short(err)})") from None

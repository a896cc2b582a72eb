"""The HDF5 store as a LeRobotDataset v3.0 folder, and back, written with pyarrow (no ``lerobot`` package).

Layout (what LeRobot v3.0 reads)::

    meta/info.json                             codebase_version "v3.0", fps, totals, paths, features
    meta/stats.json                            per feature: min, max, mean, std, count
    meta/tasks.parquet                         one task per surface ("wipe the <surface> surface")
    meta/episodes/chunk-000/file-000.parquet   one row per trial: length, where its frames are, stats
    data/chunk-000/file-000.parquet            one row per control step, every episode in order

One episode is one trial; one frame one control step (``fps`` = the control rate, 5 Hz). The features
other tools read:

- ``observation.tactile`` float32 (24, 3): F_t [sensor unit], taxel k = row * 6 + column, named
  ``r<row>c<column>``, axes x, y, z of the pad frame;
- ``observation.state`` float32 (9,): x_t [mm] (FK of the measured joint angles), then the 6 measured
  joint angles [deg];
- ``action`` float32 (3,): u_t = (τ_ref_roll, τ_ref_pitch, f_ref_z);
- LeRobot's own ``timestamp`` (s since the episode's start, frame_index / fps), ``frame_index``,
  ``episode_index``, ``index``, ``task_index``.

For an exact round trip every per-step array of the store is also written at full precision under
``ttnpb.<field>`` (float64; e.g. ``ttnpb.obs.forces``), each trial's attributes, status, segment starts and
sensor offsets under ``ttnpb/...`` columns of the episodes table, and the file's attributes and masks under
``"ttnpb"`` in info.json. :func:`import_lerobot` reads those back, so export -> import gives the same
arrays and attributes bit for bit. Multi-dimensional features are nested lists in Arrow with the Hugging
Face ``datasets`` feature types (Array2D, Sequence) in the Parquet schema's ``huggingface`` metadata, as
LeRobot writes them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ttnpb.config import is_integer
from ttnpb.data.dataset import (
    STEP_FIELDS,
    UNRECORDABLE,
    DatasetError,
    DatasetWriter,
    TrialHeader,
    _first_bad_row,
    _mask_names,
    _parse_unrecorded,
    _plain,
    _status,
    check_headers,
    landed_segment_starts,
    open_dataset,
    segment_starts_problem,
    trial_attr_problems,
    validate,
)
from ttnpb.sensor.layout import N_AXES, N_COLS, N_TAXELS

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILE_MB = 100  # a data file grows to about this size before the next starts (LeRobot's default)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
ROBOT_TYPE = "mycobot280_uskin"
TAXEL_NAMES = [f"r{k // N_COLS}c{k % N_COLS}" for k in range(N_TAXELS)]
AXIS_NAMES = ["x", "y", "z"]
STATE_NAMES = ["x_mm", "y_mm", "z_mm", *(f"joint{i}_deg" for i in range(1, 7))]
ACTION_NAMES = ["tau_ref_roll", "tau_ref_pitch", "f_ref_z"]
LOSSLESS_PREFIX = "ttnpb."
DEFAULT_FEATURES = {  # LeRobot's bookkeeping columns, present in every dataset
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
_ARROW = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64()}


class LeRobotFormatError(DatasetError):
    """A LeRobot folder is missing a file or a field, or holds values that do not fit the store."""


def task_text(surface: str) -> str:
    return f"wipe the {surface} surface"


# --------------------------------------------------------------------------------------------------
# Arrow columns of one feature
# --------------------------------------------------------------------------------------------------


def _hf_feature(dtype: str, shape: tuple[int, ...]) -> dict[str, Any]:
    """The Hugging Face ``datasets`` type LeRobot declares for a feature of this shape."""
    if shape in ((), (1,)):
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "Sequence"}
    return {"shape": list(shape), "dtype": dtype, "_type": f"Array{len(shape)}D"}


def _column(values: np.ndarray, dtype: str) -> pa.Array:
    """(n, *shape) values -> an Arrow column: scalars, fixed-size lists (1-D) or nested lists (2-D+)."""
    values = np.ascontiguousarray(values, dtype=dtype)
    flat = pa.array(values.reshape(-1), type=_ARROW[dtype])
    shape = values.shape[1:]
    if shape in ((), (1,)):
        return flat
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    array: pa.Array = flat
    for size in reversed(shape):  # variable-size lists, as the datasets library stores ArrayND
        count = len(array) // size
        array = pa.ListArray.from_arrays(pa.array(np.arange(count + 1, dtype=np.int32) * size), array)
    return array


def _values(column: pa.ChunkedArray | pa.Array, shape: tuple[int, ...], dtype: str, where: str) -> np.ndarray:
    """An Arrow column -> (n, *shape) numpy values, checking every row has that shape."""
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(array)
    for _ in shape if shape not in ((), (1,)) else ():
        if array.null_count:
            raise LeRobotFormatError(f"{where}: missing values")
        array = array.flatten()
    flat = array.to_numpy(zero_copy_only=False)
    expected = n * int(np.prod(shape)) if shape else n
    if flat.size != expected:
        raise LeRobotFormatError(f"{where}: expected shape {list(shape)} per frame, got {flat.size} values "
                                 f"for {n} frames")
    return np.asarray(flat, dtype=dtype).reshape(n, *shape) if shape not in ((), (1,)) else \
        np.asarray(flat, dtype=dtype)


def _stats(values: np.ndarray) -> dict[str, Any]:
    """LeRobot's per-feature statistics over frames (axis 0), NaN-aware; all-NaN entries become null."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]

    def plain(a: np.ndarray) -> Any:
        return np.where(np.isfinite(a), a, np.nan).tolist() if a.ndim else float(a)

    with np.errstate(all="ignore"), _quiet_nan_warnings():
        result = {"min": np.nanmin(values, axis=0), "max": np.nanmax(values, axis=0),
                  "mean": np.nanmean(values, axis=0), "std": np.nanstd(values, axis=0)}
    out = {k: _null_nan(plain(v)) for k, v in result.items()}
    out["count"] = [int(len(values))]
    return out


def _null_nan(value: Any) -> Any:
    if isinstance(value, list):
        return [_null_nan(v) for v in value]
    return None if isinstance(value, float) and math.isnan(value) else value


class _quiet_nan_warnings:
    def __enter__(self) -> None:
        import warnings

        self._catcher = warnings.catch_warnings()
        self._catcher.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc: object) -> None:
        self._catcher.__exit__(*exc)


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------


def _features() -> dict[str, dict[str, Any]]:
    features: dict[str, dict[str, Any]] = {
        "observation.tactile": {"dtype": "float32", "shape": [N_TAXELS, N_AXES],
                                "names": {"taxels": TAXEL_NAMES, "axes": AXIS_NAMES}},
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": ACTION_NAMES},
    }
    for field in STEP_FIELDS:
        features[LOSSLESS_PREFIX + field.path.replace("/", ".")] = {
            "dtype": "float64", "shape": list(field.shape) or [1], "names": None, "unit": field.unit}
    features.update(DEFAULT_FEATURES)
    return features


def _read_store(path: Path) -> tuple[dict[str, Any], dict[str, list[str]], list[dict[str, Any]]]:
    """(root attributes, masks, trials with their raw arrays) of a store file, every trial checked."""
    problems = validate(path)
    if problems:
        raise DatasetError(f"{path}: cannot export a file that fails validation: {problems[0]}")
    with open_dataset(path) as file:
        root = {k: _plain(v) for k, v in file.attrs.items()}
        masks = {name: _mask_names(ds, f"{path}: mask/{name}") for name, ds in file.get("mask", {}).items()}
        trials = []
        for name in sorted(file["data"]):
            group = file["data"][name]
            length = int(group["step"].shape[0])
            starts = landed_segment_starts(group["segment_starts"])
            trials.append({
                "name": name, "length": length,
                "attrs": {k: _plain(v) for k, v in group.attrs.items()},
                "status": _status(group),
                "arrays": {f.path: np.asarray(group[f.path][:length]) for f in (*STEP_FIELDS,)},
                "step": np.asarray(group["step"][:length]),
                "segment_starts": starts,
                "sensor_offsets": np.asarray(group["sensor_offsets"][:len(starts)]),
            })
    trials.sort(key=lambda t: t["attrs"]["index"])
    return root, masks, trials


def _fps(trials: list[dict[str, Any]]) -> int:
    """The control rate [Hz] from the recorded step times (5 when no trial has two steps)."""
    for trial in trials:
        times = trial["arrays"]["time"]
        if len(times) >= 2:
            return max(1, round(1.0 / float(np.median(np.diff(times)))))
    return 5


def export_lerobot(store: str | Path, out: str | Path) -> dict[str, Any]:
    """Write the store file ``store`` as a LeRobotDataset v3.0 folder ``out`` (which must not exist or
    be empty); returns info.json's content. Trials with no steps are left out (LeRobot has no empty
    episodes); their names are listed under ``info["ttnpb"]["empty_trials"]``."""
    store, out = Path(store), Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise LeRobotFormatError(f"{out}: already exists and is not an empty folder; choose another --out")
    root, masks, all_trials = _read_store(store)
    trials = [t for t in all_trials if t["length"] > 0]
    if not trials:
        raise LeRobotFormatError(f"{store}: no trial has any steps; nothing to export")
    fps = _fps(trials)
    features = _features()
    surfaces = sorted({t["attrs"]["surface"] for t in trials})
    task_index = {surface: i for i, surface in enumerate(surfaces)}

    # frames, one data file after another (an episode never spans two files)
    bytes_per_frame = 4 * (N_TAXELS * N_AXES + 12) + 8 * sum(
        int(np.prod(f.shape or (1,))) for f in STEP_FIELDS) + 40
    frames_per_file = max(1, DATA_FILE_MB * 1_000_000 // bytes_per_frame)
    files: list[list[int]] = [[]]  # episode indices per data file
    in_file = 0
    for episode, trial in enumerate(trials):
        if files[-1] and in_file + trial["length"] > frames_per_file:
            files.append([])
            in_file = 0
        files[-1].append(episode)
        in_file += trial["length"]

    schema_metadata = {b"huggingface": json.dumps({"info": {"features": {
        key: _hf_feature(spec["dtype"], tuple(spec["shape"])) for key, spec in features.items()}}}).encode()}
    episode_rows: list[dict[str, Any]] = []
    all_values: dict[str, list[np.ndarray]] = {key: [] for key in features}
    index = 0
    for file_number, episodes in enumerate(files):
        chunk_index, file_index = divmod(file_number, CHUNKS_SIZE)
        columns: dict[str, list[np.ndarray]] = {key: [] for key in features}
        for episode in episodes:
            trial = trials[episode]
            n, arrays = trial["length"], trial["arrays"]
            values = {
                "observation.tactile": arrays["obs/forces"],
                "observation.state": np.concatenate([arrays["obs/hand_position"], arrays["obs/joint_angles"]],
                                                    axis=1),
                "action": arrays["actions"],
                "timestamp": np.arange(n) / fps,
                "frame_index": np.arange(n), "episode_index": np.full(n, episode),
                "index": np.arange(index, index + n),
                "task_index": np.full(n, task_index[trial["attrs"]["surface"]]),
            }
            for field in STEP_FIELDS:
                values[LOSSLESS_PREFIX + field.path.replace("/", ".")] = arrays[field.path]
            for key, value in values.items():
                columns[key].append(value)
                all_values[key].append(value)
            row = {
                "episode_index": episode, "tasks": [task_text(trial["attrs"]["surface"])], "length": n,
                "data/chunk_index": chunk_index, "data/file_index": file_index,
                "dataset_from_index": index, "dataset_to_index": index + n,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                "ttnpb/trial": trial["name"], "ttnpb/attrs": json.dumps(trial["attrs"], sort_keys=True),
                "ttnpb/status": trial["status"],
                "ttnpb/segment_starts": trial["segment_starts"].astype(np.int64).tolist(),
                "ttnpb/sensor_offsets": np.asarray(trial["sensor_offsets"], np.float64).reshape(-1).tolist(),
            }
            for key in ("observation.tactile", "observation.state", "action"):
                for stat, value in _stats(values[key]).items():
                    row[f"stats/{key}/{stat}"] = json.dumps(value)
            episode_rows.append(row)
            index += n
        table = pa.table({key: _column(np.concatenate(parts), features[key]["dtype"])
                          for key, parts in columns.items()}).replace_schema_metadata(schema_metadata)
        path = out / DATA_PATH.format(chunk_index=chunk_index, file_index=file_index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    episodes_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), episodes_path)
    # LeRobot reads the tasks with pandas: the task text is the index, task_index the one column
    tasks = pd.DataFrame({"task_index": np.arange(len(surfaces), dtype=np.int64)},
                         index=pd.Index([task_text(s) for s in surfaces], name="task"))
    tasks.to_parquet(out / "meta" / "tasks.parquet")
    stats = {key: _stats(np.concatenate(parts)) for key, parts in all_values.items()}
    (out / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))

    total_frames = sum(t["length"] for t in trials)
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
        "total_episodes": len(trials), "total_frames": total_frames, "total_tasks": len(surfaces),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": 200,
        "fps": fps, "splits": {str(root.get("split") or "train"): f"0:{len(trials)}"},
        "data_path": DATA_PATH, "video_path": None, "features": features,
        "ttnpb": {"source": store.name, "root_attrs": root, "masks": masks,
                  "empty_trials": {t["name"]: {"attrs": t["attrs"], "status": t["status"]}
                                   for t in all_trials if t["length"] == 0}},
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return info


# --------------------------------------------------------------------------------------------------
# Import
# --------------------------------------------------------------------------------------------------


def read_info(folder: str | Path) -> dict[str, Any]:
    """meta/info.json of a LeRobot v3.0 folder, with its required fields checked."""
    path = Path(folder) / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise LeRobotFormatError(f"{folder}: no meta/info.json; not a LeRobot dataset folder") from None
    except (OSError, json.JSONDecodeError) as err:
        raise LeRobotFormatError(f"{path}: unreadable ({err})") from None
    if not isinstance(info, dict):
        raise LeRobotFormatError(f"{path}: expected a JSON object")
    for key in ("codebase_version", "fps", "total_episodes", "total_frames", "data_path", "features"):
        if key not in info:
            raise LeRobotFormatError(f"{path}: missing field {key!r}")
    if not str(info["codebase_version"]).startswith("v3"):
        raise LeRobotFormatError(f"{path}: codebase_version {info['codebase_version']!r}; only v3.x is read")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < float("inf"):
        raise LeRobotFormatError(f"{path}: fps = {fps!r}: expected a positive number of frames per second")
    if not isinstance(info["features"], dict):
        raise LeRobotFormatError(f"{path}: features = {_brief(info['features'])}: expected an object mapping "
                                 "each feature's name to its dtype, shape and names")
    try:
        info["data_path"].format(chunk_index=0, file_index=0)
    except (AttributeError, KeyError, IndexError, ValueError):
        raise LeRobotFormatError(f"{path}: data_path = {_brief(info['data_path'])}: expected a pattern with "
                                 f"{{chunk_index}} and {{file_index}}, such as {DATA_PATH!r}") from None
    return info


def _brief(value: Any) -> str:
    """repr of a value read from a file, cut short for a one-line message."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def import_lerobot(folder: str | Path, out: str | Path) -> Path:
    """Write the LeRobot v3.0 folder ``folder`` into the new store file ``out``; returns its path.

    A folder written by :func:`export_lerobot` comes back exactly (its full-precision ``ttnpb.*``
    features and ``ttnpb/*`` episode columns). Any other v3.0 dataset needs ``observation.tactile``
    (24, 3), ``action`` (3,) = u and ``observation.state`` naming x, y, z [mm] of the pad (``x_mm``... or
    ``x``...); its joint angles are taken where the state names ``joint1_deg``..``joint6_deg``. The store's
    fields it does not carry (joint targets, pose targets, the true pad pose) are stored as NaN and listed
    in the trial's ``unrecorded`` attribute; each episode's surface is its task's ("wipe the foam
    surface" -> foam). Enough to train on: training reads F, x and u only.

    Everything is read and checked before ``out`` is created, and a store that would fail
    :func:`validate` is removed again: a refused import raises :class:`LeRobotFormatError` (naming the
    file, the episode or trial and the field) and leaves no file behind.
    """
    folder, out = Path(folder), Path(out)
    if out.exists():
        raise LeRobotFormatError(f"{out}: already exists; choose another --out")
    info = read_info(folder)
    episodes = _read_episodes(folder, info)
    frames = _FrameReader(folder, info)
    extra = info.get("ttnpb")
    lossless = [LOSSLESS_PREFIX + f.path.replace("/", ".") for f in STEP_FIELDS]
    if isinstance(extra, dict) and all(key in info["features"] for key in lossless):
        trials, root, masks = _exported_trials(folder, extra, episodes, frames)
    else:
        trials, root, masks = _foreign_trials(folder, info, episodes, frames)
    check_headers([t["header"] for t in trials], str(folder))
    _check_masks(masks, {t["header"].name for t in trials}, f"{folder / 'meta' / 'info.json'}: ttnpb.masks")
    _write_store(folder, out, trials, root, masks)
    return out


# (trials, root attributes, masks) to write
_Imported = tuple[list[dict[str, Any]], dict[str, Any], dict[str, list[str]]]


def _write_store(folder: Path, out: Path, trials: list[dict[str, Any]], root: dict[str, Any],
                 masks: dict[str, list[str]]) -> None:
    """Write the checked trials into the new store ``out``, then validate it. Any failure removes the
    file (:meth:`DatasetWriter.discard`): a refused import leaves nothing half-written."""
    writer = DatasetWriter.create(out, [t["header"] for t in trials], {}, masks)
    try:
        writer.update_attrs(root, {t["header"].name: t["attrs"] for t in trials})
        writer.start_recording()
        for trial in trials:
            _write_trial(writer, trial)
    except BaseException:
        writer.discard()
        raise
    writer.close()
    problems = validate(out)
    if problems:
        out.unlink(missing_ok=True)
        raise LeRobotFormatError(f"{folder}: refused, the imported store would fail validation: "
                                 f"{problems[0]}")


def _write_trial(writer: DatasetWriter, trial: dict[str, Any]) -> None:
    """One trial's segments (each with its sensor offset), steps and status."""
    name, batch = trial["header"].name, trial["batch"]
    if batch is not None:
        starts = trial["starts"]
        bounds = [*starts, len(batch["step"])]
        for segment, first in enumerate(starts):
            writer.begin_segment(name, first, trial["offsets"][segment])
            part = {k: v[first:bounds[segment + 1]] for k, v in batch.items()}
            if len(part["step"]):
                writer.append(name, part)
    writer.set_status(name, trial["status"])


_EPISODE_KEYS = ("episode_index", "length", "data/chunk_index", "data/file_index")  # where the frames are


def _read_episodes(folder: Path, info: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of meta/episodes in episode order, each with the keys that locate its frames checked and
    ``"_file"``, the episodes file it came from (for messages)."""
    episode_files = sorted((folder / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not episode_files:
        raise LeRobotFormatError(f"{folder}: no meta/episodes/chunk-*/file-*.parquet")
    rows: list[dict[str, Any]] = []
    for path in episode_files:
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowInvalid) as err:
            raise LeRobotFormatError(f"{folder}: cannot read meta/episodes ({err})") from None
        for key in _EPISODE_KEYS:
            if key not in table.column_names:
                raise LeRobotFormatError(f"{path}: no {key!r} column")
        for row in table.to_pylist():
            for key in _EPISODE_KEYS:
                if not is_integer(row[key]) or row[key] < 0:
                    raise LeRobotFormatError(f"{path}: episode {row['episode_index']!r}: {key} = "
                                             f"{row[key]!r}: expected an integer >= 0")
            rows.append({**row, "_file": path})
    rows.sort(key=lambda row: row["episode_index"])
    for before, row in zip(rows, rows[1:], strict=False):
        if row["episode_index"] == before["episode_index"]:
            raise LeRobotFormatError(f"{row['_file']}: episode_index {row['episode_index']} appears twice")
    if len(rows) != info["total_episodes"]:
        raise LeRobotFormatError(f"{folder}: {len(rows)} episodes in meta/episodes, info.json says "
                                 f"{info['total_episodes']}")
    return rows


class _FrameReader:
    """The frames of one episode, read from its data file (each file read once), in frame order."""

    def __init__(self, folder: Path, info: dict[str, Any]) -> None:
        self.folder, self.info = folder, info
        self._tables: dict[tuple[int, int], pa.Table] = {}

    def path(self, row: dict[str, Any]) -> Path:
        """The data file that holds the frames of episode ``row``."""
        return self.folder / self.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                           file_index=row["data/file_index"])

    def __call__(self, row: dict[str, Any]) -> pa.Table:
        key = (row["data/chunk_index"], row["data/file_index"])
        path = self.path(row)
        if key not in self._tables:
            try:
                table = pq.read_table(path)
            except (OSError, pa.ArrowInvalid) as err:
                raise LeRobotFormatError(f"{path}: cannot read ({err})") from None
            for column in ("episode_index", "frame_index"):
                if column not in table.column_names:
                    raise LeRobotFormatError(f"{path}: no {column!r} column")
            self._tables[key] = table
        table = self._tables[key]
        table = table.filter(pc.equal(table["episode_index"], row["episode_index"]))
        if table.num_rows != row["length"]:
            episode = row["episode_index"]
            raise LeRobotFormatError(f"{self.folder}: episode {episode}: {table.num_rows} frames "
                                     f"in its data file, but length {row['length']} in meta/episodes")
        return table.take(pa.array(np.argsort(table["frame_index"].to_numpy(), kind="stable")))


def _feature_values(table: pa.Table, key: str, shape: tuple[int, ...], where: str,
                    nan_allowed: bool | None = False) -> np.ndarray:
    """Column ``key`` of a data file as (n, *shape) float64 values, checked for NaN and inf unless
    ``nan_allowed`` is None (inf only, where it is True)."""
    if key not in table.column_names:
        raise LeRobotFormatError(f"{where}: no {key!r} column")
    values = _values(table[key], shape, "float64", f"{where}: {key}")
    row = None if nan_allowed is None else _first_bad_row(values, nan_allowed)
    if row is not None:
        raise LeRobotFormatError(f"{where}: {key}: {'inf' if nan_allowed else 'NaN or inf'} at frame {row}")
    return values


def _exported_trials(folder: Path, extra: dict[str, Any], episodes: list[dict[str, Any]],
                     frames: _FrameReader) -> _Imported:
    """The trials of a ttnpb export, exactly as they were stored."""
    trials = [_exported_trial(row, frames) for row in episodes]
    info_path = folder / "meta" / "info.json"
    empty = _mapping(extra.get("empty_trials", {}), f"{info_path}: ttnpb.empty_trials")
    for name, spec in empty.items():
        where = f"{info_path}: ttnpb.empty_trials.{name}"
        spec = _mapping(spec, where)
        attrs = _trial_attrs(spec.get("attrs"), f"{where}.attrs")
        trials.append({"header": _header(name, attrs, where), "attrs": attrs, "batch": None,
                       "status": _text_value(spec.get("status"), f"{where}.status")})
    root = _mapping(extra.get("root_attrs", {}), f"{info_path}: ttnpb.root_attrs")
    _check_storable(root, f"{info_path}: ttnpb.root_attrs")
    masks = _mapping(extra.get("masks", {}), f"{info_path}: ttnpb.masks")
    return trials, root, masks


def _exported_trial(row: dict[str, Any], frames: _FrameReader) -> dict[str, Any]:
    """One episode of a ttnpb export: its arrays from the data file, the rest from its ttnpb/ columns."""
    where = f"{row['_file']}: episode {row['episode_index']}"
    name = _text_value(row.get("ttnpb/trial"), f"{where}: ttnpb/trial")
    where = f"{where} ({name})"
    attrs = _trial_attrs(_json_column(row, "ttnpb/attrs", where), f"{where}: ttnpb/attrs")
    unrecorded = _parse_unrecorded(attrs) or set()
    table = frames(row)
    data_where = f"{frames.path(row)}: episode {row['episode_index']} ({name})"
    batch = {f.path: _feature_values(table, LOSSLESS_PREFIX + f.path.replace("/", "."), f.shape, data_where,
                                     nan_allowed=f.nan_allowed or f.path in unrecorded) for f in STEP_FIELDS}
    batch["step"] = np.arange(table.num_rows, dtype=np.int64)
    starts = row.get("ttnpb/segment_starts")
    problem = ("is not a list of steps" if not isinstance(starts, list)
               else segment_starts_problem(starts, table.num_rows))
    if problem:
        raise LeRobotFormatError(f"{where}: ttnpb/segment_starts: {problem}")
    return {"header": _header(name, attrs, where), "attrs": attrs, "batch": batch, "starts": starts,
            "offsets": _sensor_offsets(row.get("ttnpb/sensor_offsets"), len(starts), where),
            "status": _text_value(row.get("ttnpb/status"), f"{where}: ttnpb/status")}


def _sensor_offsets(values: Any, n_segments: int, where: str) -> np.ndarray:
    """The flat ttnpb/sensor_offsets column as (S, 24, 3), one offset per segment."""
    expected = n_segments * N_TAXELS * N_AXES
    if not isinstance(values, list) or not all(isinstance(v, (int, float)) for v in values):
        raise LeRobotFormatError(f"{where}: ttnpb/sensor_offsets = {_brief(values)}: expected a list of "
                                 "numbers")
    if len(values) != expected:
        raise LeRobotFormatError(f"{where}: ttnpb/sensor_offsets: {len(values)} values, expected "
                                 f"{n_segments} segment(s) x {N_TAXELS} x {N_AXES} = {expected}")
    return np.asarray(values, dtype=np.float64).reshape(n_segments, N_TAXELS, N_AXES)


def _json_column(row: dict[str, Any], key: str, where: str) -> Any:
    """The JSON text in column ``key`` of an episode row, parsed."""
    text = row.get(key)
    if text is None:
        raise LeRobotFormatError(f"{where}: no {key} column in meta/episodes")
    try:
        return json.loads(text)
    except (TypeError, json.JSONDecodeError) as err:
        raise LeRobotFormatError(f"{where}: {key} is not valid JSON ({err})") from None


def _mapping(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise LeRobotFormatError(f"{where} = {_brief(value)}: expected a JSON object")
    return value


def _text_value(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise LeRobotFormatError(f"{where} = {_brief(value)}: expected text")
    return value


def _trial_attrs(value: Any, where: str) -> dict[str, Any]:
    """Exported trial attributes, checked as :func:`validate` checks a trial group's."""
    attrs = _mapping(value, where)
    problems = trial_attr_problems(attrs, where)
    if problems:
        raise LeRobotFormatError(problems[0])
    _check_storable(attrs, where)
    return attrs


def _check_storable(attrs: dict[str, Any], where: str) -> None:
    """Each value must be one an HDF5 attribute holds: text, a number, or a flat list of either."""
    for key, value in attrs.items():
        items = value if isinstance(value, list) else [value]
        kinds = {isinstance(v, str) for v in items}
        if not all(isinstance(v, (str, int, float)) for v in items) or len(kinds) > 1:
            raise LeRobotFormatError(f"{where}: {key} = {_brief(value)}: expected text, a number or a list "
                                     "of either")


def _check_masks(masks: dict[str, Any], names: set[str], where: str) -> None:
    """Every mask is a list of the names of imported trials (validate rejects a store where not)."""
    for mask, members in masks.items():
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            raise LeRobotFormatError(f"{where}.{mask} = {_brief(members)}: expected a list of trial names")
        unknown = sorted(set(members) - names)
        if unknown:
            raise LeRobotFormatError(f"{where}.{mask}: names trials that are not in the folder: {unknown}")


def _feature_shape(info: dict[str, Any], key: str, folder: Path) -> list[int]:
    spec = info["features"].get(key)
    if not isinstance(spec, dict) or "shape" not in spec:
        raise LeRobotFormatError(f"{folder}: meta/info.json has no feature {key!r}, which the store needs")
    shape = spec["shape"]
    if not isinstance(shape, list) or not all(is_integer(v) and v > 0 for v in shape):
        raise LeRobotFormatError(f"{folder}: meta/info.json: {key}.shape = {_brief(shape)}: expected a list "
                                 "of positive integers")
    return shape


def _state_indices(info: dict[str, Any], folder: Path) -> tuple[list[int], list[int] | None]:
    """(indices of x, y, z [mm], indices of the 6 joint angles [deg] or None) in observation.state."""
    names = info["features"]["observation.state"].get("names")
    if isinstance(names, dict) and len(names) == 1:  # {"axes": [...]}, an older style
        names = next(iter(names.values()))
    names = [str(n) for n in names] if isinstance(names, list) else []
    for triple in (["x_mm", "y_mm", "z_mm"], ["x", "y", "z"]):
        if all(n in names for n in triple):
            joints = [f"joint{i}_deg" for i in range(1, 7)]
            return [names.index(n) for n in triple], \
                ([names.index(n) for n in joints] if all(n in names for n in joints) else None)
    raise LeRobotFormatError(f"{folder}: observation.state names {names or 'nothing'}; the store needs the "
                             "pad position x_t [mm] named x_mm, y_mm, z_mm (or x, y, z)")


def _surface_of(row: dict[str, Any]) -> str:
    tasks = row.get("tasks") or []
    tasks = [tasks] if isinstance(tasks, str) else tasks
    text = str(tasks[0]) if tasks else "unknown"
    if text.startswith("wipe the ") and text.endswith(" surface"):
        return text[len("wipe the "):-len(" surface")]
    return text


def _foreign_trials(folder: Path, info: dict[str, Any], episodes: list[dict[str, Any]],
                    frames: _FrameReader) -> _Imported:
    """Trials from another tool's LeRobot v3.0 dataset: F, x, u (and joint angles where named)."""
    if _feature_shape(info, "observation.tactile", folder) != [N_TAXELS, N_AXES]:
        raise LeRobotFormatError(f"{folder}: observation.tactile has shape "
                                 f"{info['features']['observation.tactile']['shape']}, expected [24, 3] "
                                 "(a 4 x 6 uSkin, 3 axes)")
    if _feature_shape(info, "action", folder) != [3]:
        shape = info["features"]["action"]["shape"]
        raise LeRobotFormatError(f"{folder}: action has shape {shape}, expected [3]: "
                                 "u = (tau_ref_roll, tau_ref_pitch, f_ref_z)")
    state_shape = _feature_shape(info, "observation.state", folder)
    if len(state_shape) != 1:
        raise LeRobotFormatError(f"{folder}: observation.state has shape {state_shape}, expected [n]: "
                                 "one value per name")
    n_state = state_shape[0]
    xyz, joints = _state_indices(info, folder)
    unrecorded = [p for p in UNRECORDABLE if not (joints is not None and p == "obs/joint_angles")]
    trials = []
    for row in episodes:
        where = f"{frames.path(row)}: episode {row['episode_index']}"
        table = frames(row)
        n = table.num_rows
        forces = _feature_values(table, "observation.tactile", (N_TAXELS, N_AXES), where)
        state = _feature_values(table, "observation.state", (n_state,), where, nan_allowed=None)
        position = state[:, xyz]
        row_bad = _first_bad_row(position, nan_allowed=False)
        if row_bad is not None:
            raise LeRobotFormatError(f"{where}: observation.state: NaN or inf in x, y, z at frame {row_bad}")
        action = _feature_values(table, "action", (3,), where)
        time = (_feature_values(table, "timestamp", (), where) if "timestamp" in table.column_names
                else np.arange(n) / float(info["fps"]))
        unknown6 = np.full((n, 6), np.nan)
        batch = {"obs/forces": forces, "obs/hand_position": position,
                 "obs/joint_angles": state[:, joints] if joints is not None else unknown6,
                 "obs/joint_targets": unknown6, "obs/true_pad_pose": unknown6, "actions": action,
                 "pose_targets": np.full((n, 5), np.nan), "time": time, "step": np.arange(n, dtype=np.int64)}
        index = int(row["episode_index"])
        header = TrialHeader(name=f"trial_{index:03d}", index=index, surface=_surface_of(row),
                             surface_params={}, sigma_name="unknown", sigma=(math.nan, math.nan),
                             seed=index, steps_requested=n, backend="lerobot")
        attrs = {**header.attrs(), "unrecorded": json.dumps(unrecorded)}
        trials.append({"header": header, "attrs": attrs, "batch": batch, "starts": [0],
                       "offsets": [None], "status": "complete"})
    masks: dict[str, list[str]] = {"train": [t["header"].name for t in trials]}
    for trial in trials:
        masks.setdefault(trial["header"].surface, []).append(trial["header"].name)
    root = {"backend": "lerobot", "split": "train", "collection_seed": 0,
            "steps_requested": max((t["header"].steps_requested for t in trials), default=0),
            "wipe_config": "", "sim_config": "", "hardware_config": "",
            "imported_from": f"LeRobot {info['codebase_version']} dataset {folder.name} "
                             f"(robot_type {info.get('robot_type')}, {info['fps']} fps)"}
    return trials, root, masks


def _header(name: str, attrs: dict[str, Any], where: str) -> TrialHeader:
    """The store's trial header from the exported group attributes (checked by :func:`_trial_attrs`)."""
    try:
        return TrialHeader(name=name, index=attrs["index"], surface=attrs["surface"],
                           surface_params=json.loads(attrs["surface_params"]), sigma_name=attrs["sigma_name"],
                           sigma=(attrs["sigma_theta"], attrs["sigma_z"]), seed=attrs["seed"],
                           steps_requested=attrs["steps_requested"], backend=attrs["backend"])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise LeRobotFormatError(f"{where}: ttnpb/attrs incomplete ({type(err).__name__}: {err})") from None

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

from ttnpb.data.dataset import (
    STEP_FIELDS,
    DatasetError,
    DatasetWriter,
    TrialHeader,
    _mask_names,
    _plain,
    _status,
    open_dataset,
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
        masks = {name: _mask_names(ds) for name, ds in file["mask"].items()}
        trials = []
        for name in sorted(file["data"]):
            group = file["data"][name]
            length = int(group["step"].shape[0])
            n_segments = int(group["segment_starts"].shape[0])
            trials.append({
                "name": name, "length": length,
                "attrs": {k: _plain(v) for k, v in group.attrs.items()},
                "status": _status(group),
                "arrays": {f.path: np.asarray(group[f.path][:length]) for f in (*STEP_FIELDS,)},
                "step": np.asarray(group["step"][:length]),
                "segment_starts": np.asarray(group["segment_starts"][:n_segments]),
                "sensor_offsets": np.asarray(group["sensor_offsets"][:n_segments]),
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
    return info


def import_lerobot(folder: str | Path, out: str | Path) -> Path:
    """Write the LeRobot v3.0 folder ``folder`` (exported by :func:`export_lerobot`) into the store file
    ``out``; returns its path. Needs the ``ttnpb.*`` full-precision features and ``ttnpb/*`` episode
    columns that the export writes."""
    folder, out = Path(folder), Path(out)
    info = read_info(folder)
    extra = info.get("ttnpb")
    lossless = [LOSSLESS_PREFIX + f.path.replace("/", ".") for f in STEP_FIELDS]
    missing = [key for key in lossless if key not in info["features"]]
    if not isinstance(extra, dict) or missing:
        what = f"feature {missing[0]!r}" if missing else "'ttnpb' section in meta/info.json"
        raise LeRobotFormatError(f"{folder}: not written by ttnpb data export (no {what}); only ttnpb "
                                 "exports are imported")
    episode_files = sorted((folder / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not episode_files:
        raise LeRobotFormatError(f"{folder}: no meta/episodes/chunk-*/file-*.parquet")
    episodes = pa.concat_tables([pq.read_table(p) for p in episode_files]).to_pylist()
    episodes.sort(key=lambda row: row["episode_index"])
    if len(episodes) != info["total_episodes"]:
        raise LeRobotFormatError(f"{folder}: {len(episodes)} episodes in meta/episodes, info.json says "
                                 f"{info['total_episodes']}")
    data_cache: dict[tuple[int, int], pa.Table] = {}

    def frames(row: dict[str, Any]) -> pa.Table:
        key = (int(row["data/chunk_index"]), int(row["data/file_index"]))
        if key not in data_cache:
            path = folder / info["data_path"].format(chunk_index=key[0], file_index=key[1])
            try:
                data_cache[key] = pq.read_table(path)
            except (OSError, pa.ArrowInvalid) as err:
                raise LeRobotFormatError(f"{path}: cannot read ({err})") from None
        table = data_cache[key]
        mask = pc.equal(table["episode_index"], row["episode_index"])
        return table.filter(mask)

    headers, contents = [], []
    for row in episodes:
        attrs = json.loads(row["ttnpb/attrs"])
        header = _header(row["ttnpb/trial"], attrs, f"{folder}: episode {row['episode_index']}")
        table = frames(row)
        where = f"{folder}: episode {row['episode_index']}"
        if table.num_rows != row["length"]:
            raise LeRobotFormatError(f"{where}: {table.num_rows} frames in the data file, but length "
                                     f"{row['length']} in meta/episodes")
        order = np.argsort(table["frame_index"].to_numpy())
        table = table.take(pa.array(order))
        batch = {f.path: _values(table[LOSSLESS_PREFIX + f.path.replace("/", ".")], f.shape, "float64",
                                 f"{where}: {LOSSLESS_PREFIX}{f.path}") for f in STEP_FIELDS}
        batch["step"] = np.arange(table.num_rows, dtype=np.int64)
        offsets = np.asarray(row["ttnpb/sensor_offsets"], dtype=np.float64).reshape(-1, N_TAXELS, N_AXES)
        starts = [int(s) for s in row["ttnpb/segment_starts"]]
        headers.append(header)
        contents.append((header.name, batch, starts, offsets, row["ttnpb/status"], attrs))
    for name, empty in extra.get("empty_trials", {}).items():
        attrs = empty["attrs"]
        headers.append(_header(name, attrs, f"{folder}: empty trial {name}"))
        contents.append((name, None, [], None, empty["status"], attrs))
    with DatasetWriter.create(out, headers, {}, extra.get("masks", {})) as writer:
        # the source's attributes exactly (its creation time and version included)
        writer.update_attrs(dict(extra.get("root_attrs", {})),
                            {name: attrs for name, _, _, _, _, attrs in contents})
        writer.start_recording()
        for name, batch, starts, offsets, status, _ in contents:
            if batch is not None:
                bounds = [*starts, len(batch["step"])]
                for segment, first in enumerate(starts):
                    writer.begin_segment(name, first, offsets[segment])
                    part = {k: v[first:bounds[segment + 1]] for k, v in batch.items()}
                    if len(part["step"]):
                        writer.append(name, part)
            writer.set_status(name, status)
    return out



def _header(name: str, attrs: dict[str, Any], where: str) -> TrialHeader:
    """The store's trial header from the exported group attributes."""
    try:
        return TrialHeader(name=name, index=attrs["index"], surface=attrs["surface"],
                           surface_params=json.loads(attrs["surface_params"]), sigma_name=attrs["sigma_name"],
                           sigma=(attrs["sigma_theta"], attrs["sigma_z"]), seed=attrs["seed"],
                           steps_requested=attrs["steps_requested"], backend=attrs["backend"])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise LeRobotFormatError(f"{where}: ttnpb/attrs incomplete ({type(err).__name__}: {err})") from None

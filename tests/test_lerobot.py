"""``ttnpb data export --format lerobot`` and ``ttnpb data import``: the LeRobotDataset v3.0 layout read
back with pyarrow and checked against the format's documented schema, and export -> import bit for bit."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ttnpb import cli
from ttnpb.data.dataset import DatasetError, DatasetWriter, TrialHeader, read_trials, validate
from ttnpb.data.lerobot import LeRobotFormatError, export_lerobot, import_lerobot
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import train_on_trials
from ttnpb.sensor.layout import N_TAXELS

STEPS = (30, 20)  # steps of the two recorded trials; a third is left empty (never recorded)


def _batch(rng, first: int, n: int, hardware: bool) -> dict[str, np.ndarray]:
    return {
        "obs/forces": rng.normal(100.0, 30.0, (n, N_TAXELS, 3)),
        "obs/hand_position": rng.normal(0.0, 50.0, (n, 3)),
        "obs/joint_angles": rng.uniform(-90, 90, (n, 6)),
        "obs/joint_targets": rng.uniform(-90, 90, (n, 6)),
        "obs/true_pad_pose": np.full((n, 6), np.nan) if hardware else rng.normal(0.0, 10.0, (n, 6)),
        "actions": rng.uniform(-50, 300, (n, 3)),
        "pose_targets": rng.normal(0.0, 10.0, (n, 5)),
        "time": 0.2 * np.arange(first, first + n) + 3.0,
        "step": np.arange(first, first + n),
    }


@pytest.fixture
def store(tmp_path) -> Path:
    """A sim trial, a hardware trial resumed once (two segments, NaN true pose), an empty trial."""
    rng = np.random.default_rng(4)
    specs = [("desk", "large", (10.0, 30.0), "sim"), ("foam", "small", (3.0, 10.0), "mycobot"),
             ("foam", "large", (10.0, 30.0), "mycobot")]
    headers = [TrialHeader(f"trial_{i:03d}", i, surface, {"friction": 0.4 + 0.1 * i}, sigma_name, sigma,
                           1000 + i, 30, backend)
               for i, (surface, sigma_name, sigma, backend) in enumerate(specs)]
    root = {"backend": "mycobot", "split": "train", "collection_seed": 7, "steps_requested": 30,
            "wipe_config": "controller: {}\n", "sim_config": "", "hardware_config": "hw.yaml", "plan": "{}"}
    masks = {"train": [h.name for h in headers], "desk": ["trial_000"], "foam": ["trial_001", "trial_002"]}
    path = tmp_path / "store.h5"
    with DatasetWriter.create(path, headers, root, masks) as writer:
        writer.start_recording()
        writer.begin_segment("trial_000", 0, rng.normal(0, 5, (N_TAXELS, 3)))
        writer.append("trial_000", _batch(rng, 0, STEPS[0], hardware=False))
        writer.set_status("trial_000", "complete")
        writer.begin_segment("trial_001", 0, rng.normal(0, 5, (N_TAXELS, 3)))
        writer.append("trial_001", _batch(rng, 0, 12, hardware=True))
        writer.begin_segment("trial_001", 12, rng.normal(0, 5, (N_TAXELS, 3)))  # a hardware resume
        writer.append("trial_001", _batch(rng, 12, STEPS[1] - 12, hardware=True))
        writer.set_status("trial_001", "stopped: safety limit max_taxel_force")
    assert validate(path) == []
    return path


def _contents(path: Path) -> dict[str, tuple]:
    """Every dataset (dtype, shape, raw bytes) and attribute of an HDF5 file, keyed by its path."""
    found: dict[str, tuple] = {"/": ("attrs", sorted((k, repr(v)) for k, v in h5py.File(path).attrs.items()))}

    def visit(name: str, obj) -> None:
        attrs = sorted((k, repr(v)) for k, v in obj.attrs.items())
        if isinstance(obj, h5py.Dataset):
            value = obj[()]
            if isinstance(value, np.ndarray) and value.dtype != object:
                raw = value.tobytes()
            else:  # variable-length strings: their values (tobytes would give pointers)
                raw = repr(value.tolist() if isinstance(value, np.ndarray) else value)
            found[name] = (str(obj.dtype), obj.shape, raw, attrs)
        else:
            found[name] = ("group", attrs)

    with h5py.File(path, "r") as file:
        file.visititems(visit)
    return found


def test_export_then_import_round_trips_bit_for_bit(store, tmp_path, capsys):
    out = tmp_path / "lerobot"
    assert cli.main(["data", "export", str(store), "--format", "lerobot", "--out", str(out)]) == 0
    assert "2 episodes, 50 frames at 5 fps" in capsys.readouterr().out
    back = tmp_path / "back.h5"
    assert cli.main(["data", "import", str(out), "--out", str(back)]) == 0
    assert validate(back) == []
    original, restored = _contents(store), _contents(back)
    assert sorted(original) == sorted(restored)
    for key in original:
        assert original[key] == restored[key], key  # dtype, shape, bytes (NaN payloads too), attributes
    assert [len(t) for t in read_trials(back)] == list(STEPS)


def _check_feature_column(column: pa.ChunkedArray, spec: dict, key: str) -> None:
    """The Arrow type LeRobot (Hugging Face datasets) uses for a feature of this dtype and shape."""
    dtype = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64()}[spec["dtype"]]
    shape = spec["shape"]
    if shape == [1]:
        assert column.type == dtype, key
    elif len(shape) == 1:
        assert column.type == pa.list_(dtype, shape[0]), key  # Sequence(length=n): a fixed-size list
    else:
        assert column.type == pa.list_(pa.list_(dtype)), key  # Array2D storage: nested lists
        rows = column.combine_chunks()
        assert set(pa.compute.list_value_length(rows).to_pylist()) == {shape[0]}, key
        assert set(pa.compute.list_value_length(rows.flatten()).to_pylist()) == {shape[1]}, key


def test_the_layout_follows_lerobot_v3(store, tmp_path):
    out = tmp_path / "lerobot"
    export_lerobot(store, out)
    info = json.loads((out / "meta" / "info.json").read_text())
    # meta/info.json: the fields LeRobot v3.0 reads
    assert info["codebase_version"] == "v3.0"
    for key, kind in (("robot_type", str), ("total_episodes", int), ("total_frames", int),
                      ("total_tasks", int), ("chunks_size", int), ("data_files_size_in_mb", int),
                      ("video_files_size_in_mb", int), ("fps", int), ("splits", dict), ("data_path", str),
                      ("features", dict)):
        assert isinstance(info[key], kind), key
    assert "video_path" in info
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (2, sum(STEPS), 5)
    assert info["splits"] == {"train": "0:2"}
    features = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert features[key]["shape"] == [1]
    tactile = features["observation.tactile"]
    assert tactile["dtype"] == "float32" and tactile["shape"] == [24, 3]
    assert tactile["names"]["taxels"][:2] == ["r0c0", "r0c1"] and len(tactile["names"]["taxels"]) == 24
    assert tactile["names"]["axes"] == ["x", "y", "z"]
    assert features["action"]["shape"] == [3] and features["observation.state"]["shape"] == [9]
    for spec in features.values():
        assert set(spec) >= {"dtype", "shape", "names"}

    # data/chunk-000/file-000.parquet: one row per frame, one column per feature, typed as declared
    data = pq.read_table(out / info["data_path"].format(chunk_index=0, file_index=0))
    assert set(data.column_names) == set(features) and data.num_rows == sum(STEPS)
    for key, spec in features.items():
        _check_feature_column(data[key], spec, key)
    assert json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]["observation.tactile"] == \
        {"shape": [24, 3], "dtype": "float32", "_type": "Array2D"}
    assert data["index"].to_pylist() == list(range(sum(STEPS)))
    tactile_values = np.array(data["observation.tactile"].to_pylist(), dtype=np.float32)  # (50, 24, 3)
    source = read_trials(store)
    expected = np.concatenate([t.forces for t in source]).astype(np.float32)
    assert np.array_equal(tactile_values, expected)
    actions = np.array(data["action"].to_pylist(), dtype=np.float32)
    assert np.array_equal(actions, np.concatenate([t.inputs for t in source]).astype(np.float32))
    state = np.array(data["observation.state"].to_pylist())
    assert np.array_equal(state[:, :3], np.concatenate([t.position for t in source]).astype(np.float32))
    assert np.allclose(data["timestamp"].to_numpy()[:3], [0.0, 0.2, 0.4])

    # meta/episodes: where each episode's frames are
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == [0, 1]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, 30), (30, 50)]
    assert [e["length"] for e in episodes] == list(STEPS)
    assert all(e["data/chunk_index"] == 0 and e["data/file_index"] == 0 for e in episodes)
    assert episodes[1]["tasks"] == ["wipe the foam surface"]
    # meta/tasks.parquet: the task text is the index (LeRobot reads it with pandas)
    tasks = pd.read_parquet(out / "meta" / "tasks.parquet")
    assert tasks.index.name == "task" and tasks.loc["wipe the desk surface", "task_index"] == 0
    # meta/stats.json: min, max, mean, std, count of every feature, in the feature's shape
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(stats) == set(features)
    assert np.array(stats["observation.tactile"]["mean"]).shape == (24, 3)
    assert stats["action"]["count"] == [sum(STEPS)]
    assert np.allclose(stats["action"]["max"], np.concatenate([t.inputs for t in source]).max(axis=0))
    assert stats["ttnpb.obs.true_pad_pose"]["min"][0] is not None  # NaN-aware: the sim trial counts


def _as_foreign(exported: Path, folder: Path, state_names: list[str] | None = None) -> Path:
    """An export stripped of everything ttnpb adds: what another tool's LeRobot dataset would hold."""
    shutil.copytree(exported, folder)
    info = json.loads((folder / "meta" / "info.json").read_text())
    del info["ttnpb"]
    info["features"] = {k: v for k, v in info["features"].items() if not k.startswith("ttnpb.")}
    if state_names is not None:
        info["features"]["observation.state"]["names"] = state_names
    (folder / "meta" / "info.json").write_text(json.dumps(info))
    for path in [*folder.glob("data/*/*.parquet"), *folder.glob("meta/episodes/*/*.parquet")]:
        table = pq.read_table(path)
        pq.write_table(table.select([c for c in table.column_names if not c.startswith("ttnpb")]), path)
    return folder


def test_a_foreign_lerobot_dataset_imports_for_training(store, tmp_path):
    export_lerobot(store, tmp_path / "lerobot")
    foreign = _as_foreign(tmp_path / "lerobot", tmp_path / "foreign")
    back = import_lerobot(foreign, tmp_path / "foreign.h5")
    assert validate(back) == []
    source, imported = read_trials(store), read_trials(back)
    assert [t.surface for t in imported] == ["desk", "foam"]  # from the tasks
    for a, b in zip(source, imported, strict=True):
        assert np.array_equal(b.forces, a.forces.astype(np.float32))  # float32 in LeRobot
        assert np.array_equal(b.position, a.position.astype(np.float32))
        assert np.array_equal(b.inputs, a.inputs.astype(np.float32))
        assert np.array_equal(b.joint_angles, a.joint_angles.astype(np.float32))  # named joint1_deg...
        assert np.all(np.isnan(b.pose_targets)) and np.all(np.isnan(b.joint_targets))  # not in LeRobot
        assert json.loads(b.attrs["unrecorded"]) == ["obs/joint_targets", "obs/true_pad_pose", "pose_targets"]
    tiny = TrainConfig(network=NetworkConfig(encoder_units=(16,), lstm_units=8, decoder_units=(16,)),
                       window=4, segment=8, batch=4, epochs=1, checkpoint_interval=0.0, num_threads=1)
    model = train_on_trials(imported, tmp_path / "m.pt", tiny, progress=False)
    assert model.pbs.shape == (2, 2) and np.all(np.isfinite(model.pbs.detach().numpy()))


def test_bad_folders_give_one_line_errors(store, tmp_path, capsys):
    out = tmp_path / "lerobot"
    export_lerobot(store, out)
    with pytest.raises(LeRobotFormatError, match="already exists and is not an empty folder"):
        export_lerobot(store, out)
    with pytest.raises(LeRobotFormatError, match="no meta/info.json; not a LeRobot dataset folder"):
        import_lerobot(tmp_path, tmp_path / "x.h5")
    unnamed = _as_foreign(out, tmp_path / "unnamed", state_names=list("abcdefghi"))
    code = cli.main(["data", "import", str(unnamed), "--out", str(tmp_path / "y.h5")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert "observation.state names ['a', 'b'," in err and "named x_mm, y_mm, z_mm (or x, y, z)" in err
    assert not (tmp_path / "y.h5").exists()
    info = json.loads((unnamed / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (unnamed / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(LeRobotFormatError, match="codebase_version 'v2.1'; only v3.x is read"):
        import_lerobot(unnamed, tmp_path / "z.h5")
    for fps in ("5", 0, None):  # before, a frame rate that is not a number was taken in as it was
        info.update(codebase_version="v3.0", fps=fps)
        (unnamed / "meta" / "info.json").write_text(json.dumps(info))
        with pytest.raises(LeRobotFormatError, match=rf"fps = {fps!r}: expected a positive number of frames"):
            import_lerobot(unnamed, tmp_path / "z.h5")
    assert not (tmp_path / "z.h5").exists()
    with pytest.raises(LeRobotFormatError, match="already exists; choose another --out"):
        import_lerobot(out, store)


# -- bad folders: each refused with one line naming the file, the episode or trial and the field, and
# -- leaving no output file behind ------------------------------------------------------------------------

EPISODES = "meta/episodes/chunk-000/file-000.parquet"
DATA = "data/chunk-000/file-000.parquet"


def _set_column(table: pa.Table, name: str, values: list, type_: pa.DataType) -> pa.Table:
    return table.set_column(table.column_names.index(name), name, pa.array(values, type=type_))


def _broken(exported: Path, folder: Path, info=None, episodes=None, data=None, foreign=False) -> Path:
    """A copy of an export with info.json's dict edited in place by ``info`` and the episodes or data
    table replaced by ``episodes(table)`` / ``data(table)``; ``foreign`` strips what ttnpb adds first."""
    if foreign:
        _as_foreign(exported, folder)
    else:
        shutil.copytree(exported, folder)
    if info is not None:
        content = json.loads((folder / "meta" / "info.json").read_text())
        info(content)
        (folder / "meta" / "info.json").write_text(json.dumps(content))
    for edit, name in ((episodes, EPISODES), (data, DATA)):
        if edit is not None:
            pq.write_table(edit(pq.read_table(folder / name)), folder / name)
    return folder


def _starts(table: pa.Table, starts: list[list[int]]) -> pa.Table:
    return _set_column(table, "ttnpb/segment_starts", starts, pa.list_(pa.int64()))


@pytest.mark.parametrize(("starts", "problem"), [
    ([[50000], [50000]], r"episode 0 \(trial_000\): ttnpb/segment_starts: \[50000\] do not begin at step 0"),
    ([[0, 50000], [0, 12]], r"episode 0 \(trial_000\): ttnpb/segment_starts: \[0, 50000\]: step 50000 is "
                            "past the trial's 30 steps"),
    ([[0], [12, 0]], r"episode 1 \(trial_001\): ttnpb/segment_starts: \[12, 0\] do not begin at step 0"),
    ([[0], [0, 12, 12]], r"episode 1 \(trial_001\): ttnpb/segment_starts: \[0, 12, 12\] do not ascend"),
    ([[0], []], r"episode 1 \(trial_001\): ttnpb/segment_starts: none for 20 steps"),
])
def test_segment_starts_that_would_drop_frames_are_refused(store, tmp_path, starts, problem):
    """Before, starts of [50000] imported every trial with 0 of its steps, "complete" and valid."""
    export_lerobot(store, tmp_path / "lerobot")
    folder = _broken(tmp_path / "lerobot", tmp_path / "broken", episodes=lambda t: _starts(t, starts))
    out = tmp_path / "out.h5"
    with pytest.raises(LeRobotFormatError, match=rf"broken/{EPISODES}: {problem}"):
        import_lerobot(folder, out)
    assert not out.exists() and not (tmp_path / "out.h5.lock").exists()


def _nan_time(table: pa.Table) -> pa.Table:
    return _set_column(table, "ttnpb.time", [float("nan")] * table.num_rows, pa.float64())


def test_a_refused_import_leaves_no_file(store, tmp_path, monkeypatch):
    export_lerobot(store, tmp_path / "lerobot")
    out = tmp_path / "out.h5"
    nan = _broken(tmp_path / "lerobot", tmp_path / "nan", data=_nan_time)
    with pytest.raises(LeRobotFormatError,
                       match=rf"nan/{DATA}: episode 0 \(trial_000\): ttnpb\.time: NaN or inf at frame 0"):
        import_lerobot(nan, out)  # before, refused with the store half written: 0 steps per trial
    assert not out.exists()
    # root attributes the store's validation rejects: written, validated, removed
    bad_root = _broken(tmp_path / "lerobot", tmp_path / "root",
                       info=lambda i: i["ttnpb"]["root_attrs"].update(format_version="abc"))
    with pytest.raises(LeRobotFormatError, match=r"refused, the imported store would fail validation: "
                                                 r".*out\.h5: attribute 'format_version' = 'abc' is not an"):
        import_lerobot(bad_root, out)
    assert not out.exists()

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(DatasetWriter, "append", full_disk)  # a failure while writing
    with pytest.raises(OSError, match="No space left on device"):
        import_lerobot(tmp_path / "lerobot", out)
    assert not out.exists() and not (tmp_path / "out.h5.lock").exists()


def _drop(*columns: str):
    return lambda table: table.drop_columns(list(columns))


@pytest.mark.parametrize(("edit", "message"), [
    ({"info": lambda i: i.update(features=[1, 2])},
     r"meta/info\.json: features = \[1, 2\]: expected an object mapping each feature's name"),
    ({"info": lambda i: i.update(data_path=5)},
     r"meta/info\.json: data_path = 5: expected a pattern with \{chunk_index\} and \{file_index\}"),
    ({"info": lambda i: i.update(data_path="data/{bogus}.parquet")},
     r"meta/info\.json: data_path = 'data/\{bogus\}\.parquet': expected a pattern"),
    ({"info": lambda i: i["ttnpb"].update(empty_trials={"trial_099": {}})},
     r"meta/info\.json: ttnpb\.empty_trials\.trial_099\.attrs = None: expected a JSON object"),
    ({"info": lambda i: i["ttnpb"].update(root_attrs=[1, 2, 3])},
     r"meta/info\.json: ttnpb\.root_attrs = \[1, 2, 3\]: expected a JSON object"),
    ({"info": lambda i: i["ttnpb"].update(masks={"train": ["trial_777"]})},
     r"meta/info\.json: ttnpb\.masks\.train: names trials that are not in the folder: \['trial_777'\]"),
    ({"episodes": lambda t: _set_column(t, "ttnpb/attrs", ["{bad"] * t.num_rows, pa.string())},
     rf"{EPISODES}: episode 0 \(trial_000\): ttnpb/attrs is not valid JSON"),
    ({"episodes": lambda t: _set_column(t, "ttnpb/attrs", ['{"index": 0}'] * t.num_rows, pa.string())},
     rf"{EPISODES}: episode 0 \(trial_000\): ttnpb/attrs: missing attribute 'surface'"),
    ({"episodes": _drop("episode_index")}, rf"{EPISODES}: no 'episode_index' column"),
    ({"episodes": lambda t: _set_column(t, "ttnpb/sensor_offsets", [[1.0, 2.0]] * t.num_rows,
                                        pa.list_(pa.float64()))},
     rf"{EPISODES}: episode 0 \(trial_000\): ttnpb/sensor_offsets: 2 values, expected 1 segment\(s\) x 24"),
    ({"data": _drop("ttnpb.obs.forces")},
     rf"{DATA}: episode 0 \(trial_000\): no 'ttnpb\.obs\.forces' column"),
    ({"foreign": True, "info": lambda i: i["features"]["observation.state"].update(shape=[])},
     r"observation\.state has shape \[\], expected \[n\]: one value per name"),
    ({"foreign": True, "info": lambda i: i["features"]["observation.tactile"].update(shape="24x3")},
     r"meta/info\.json: observation\.tactile\.shape = '24x3': expected a list of positive integers"),
    ({"foreign": True, "data": _drop("frame_index")}, rf"{DATA}: no 'frame_index' column"),
    ({"foreign": True, "data": lambda t: _set_column(t, "action", [[0.0, float("nan"), 0.0]] * t.num_rows,
                                                     pa.list_(pa.float32(), 3))},
     rf"{DATA}: episode 0: action: NaN or inf at frame 0"),
], ids=["features-list", "data_path-int", "data_path-placeholder", "empty_trial-no-attrs", "root_attrs-list",
        "mask-unknown-trial", "attrs-bad-json", "attrs-incomplete", "no-episode_index", "sensor_offsets-size",
        "no-lossless-column", "foreign-state-shape", "foreign-tactile-shape", "foreign-no-frame_index",
        "foreign-nan-action"])
def test_malformed_folders_give_one_line_errors(store, tmp_path, edit, message):
    """Before, each of these raised a raw AttributeError, KeyError, ValueError, TypeError or
    JSONDecodeError, or (the mask) imported a store that validate rejects."""
    export_lerobot(store, tmp_path / "lerobot")
    folder = _broken(tmp_path / "lerobot", tmp_path / "broken", **edit)
    out = tmp_path / "out.h5"
    with pytest.raises(LeRobotFormatError, match=message) as caught:
        import_lerobot(folder, out)
    assert str(caught.value).startswith(str(folder)) and "\n" not in str(caught.value)
    assert not out.exists()


def test_export_refuses_a_store_with_a_bad_format_version(store, tmp_path):
    with h5py.File(store, "r+") as file:
        file.attrs["format_version"] = "abc"
    with pytest.raises(DatasetError, match="cannot export a file that fails validation: .*attribute "
                                           "'format_version' = 'abc' is not an integer"):
        export_lerobot(store, tmp_path / "lerobot")  # before, a raw ValueError from int()

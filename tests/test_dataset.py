"""The HDF5 store: round trip, masks, replay checks, a writer killed for real, and every kind of bad file."""

import dataclasses
import re
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from ttnpb.data.dataset import (
    STATUS_COMPLETE,
    DatasetError,
    DatasetWriter,
    TrialHeader,
    open_dataset,
    read_root_attrs,
    read_trials,
    summarize,
    validate,
    write_mask,
)

ROOT = {"backend": "sim", "split": "train", "collection_seed": 0, "steps_requested": 40,
        "wipe_config": "controller: {}\n", "sim_config": "", "plan": "{}"}


def header(index, surface="foam", sigma_name="large"):
    return TrialHeader(name=f"trial_{index:03d}", index=index, surface=surface,
                       surface_params={"friction": 0.9}, sigma_name=sigma_name,
                       sigma=(10.0, 30.0) if sigma_name == "large" else (3.0, 10.0), seed=100 + index,
                       steps_requested=40, backend="sim")


def steps_batch(first, n, seed=0):
    """A batch of n consecutive steps with distinct values in every field."""
    rng = np.random.default_rng([seed, first])
    return {
        "obs/forces": rng.normal(100, 30, (n, 24, 3)),
        "obs/hand_position": rng.normal(0, 50, (n, 3)),
        "obs/joint_angles": rng.normal(0, 30, (n, 6)),
        "obs/joint_targets": rng.normal(0, 30, (n, 6)),
        "obs/true_pad_pose": np.full((n, 6), np.nan),  # as on hardware: NaN is allowed here
        "actions": rng.uniform(-50, 50, (n, 3)),
        "pose_targets": rng.normal(0, 50, (n, 5)),
        "time": 0.2 * np.arange(first, first + n),
        "step": np.arange(first, first + n),
    }


def write_file(path, lengths=(40, 25), surfaces=("foam", "desk")):
    headers = [header(i, s, "large" if i % 2 == 0 else "small") for i, s in enumerate(surfaces)]
    masks = {"train": [h.name for h in headers]}
    for h in headers:
        masks.setdefault(h.surface, []).append(h.name)
    writer = DatasetWriter.create(path, headers, ROOT, masks)
    writer.start_recording()
    for h, length in zip(headers, lengths, strict=True):
        writer.begin_segment(h.name, 0, np.full((24, 3), 32768.0))
        for first in range(0, length, 16):
            writer.append(h.name, steps_batch(first, min(16, length - first), seed=h.index))
        writer.set_status(h.name, STATUS_COMPLETE)
    writer.close()
    return headers


@pytest.fixture
def good_file(tmp_path):
    path = tmp_path / "good.h5"
    write_file(path)
    return path


def test_round_trip_returns_typed_trials_with_their_attributes(good_file):
    trials = read_trials(good_file)
    assert [t.name for t in trials] == ["trial_000", "trial_001"]
    first = trials[0]
    expected = {k: np.concatenate([steps_batch(f, min(16, 40 - f))[k] for f in range(0, 40, 16)])
                for k in steps_batch(0, 1)}
    np.testing.assert_array_equal(first.forces, expected["obs/forces"])
    np.testing.assert_array_equal(first.position, expected["obs/hand_position"])
    np.testing.assert_array_equal(first.inputs, expected["actions"])
    np.testing.assert_array_equal(first.joint_targets, expected["obs/joint_targets"])
    np.testing.assert_array_equal(first.pose_targets, expected["pose_targets"])
    np.testing.assert_array_equal(first.time, expected["time"])
    assert np.isnan(first.true_pad_pose).all()
    assert first.surface == "foam" and first.sigma == (10.0, 30.0) and len(first) == 40
    assert first.attrs["seed"] == 100 and first.attrs["backend"] == "sim"
    assert first.attrs["surface_params"] == {"friction": 0.9}
    assert first.attrs["status"] == STATUS_COMPLETE
    np.testing.assert_array_equal(first.attrs["segment_starts"], [0])
    assert first.attrs["sensor_offsets"].shape == (1, 24, 3)
    assert first.attrs["wipe_config"] == "controller: {}\n"
    root = read_root_attrs(good_file)
    assert root["format"] == "ttnpb-dataset" and root["ttnpb_version"]
    assert validate(good_file) == []


def test_masks_select_by_split_and_surface(good_file):
    assert [t.name for t in read_trials(good_file, split="train")] == ["trial_000", "trial_001"]
    assert [t.surface for t in read_trials(good_file, surfaces=["desk"])] == ["desk"]
    write_mask(good_file, "valid", ["trial_001"])
    assert [t.name for t in read_trials(good_file, split="valid")] == ["trial_001"]
    with pytest.raises(DatasetError,
                       match=r"no split 'test'; masks in the file: \['desk', 'foam', 'train', 'valid'\]"):
        read_trials(good_file, split="test")
    with pytest.raises(DatasetError, match=r"no trials on surface\(s\) \['marble'\]; surfaces in the file"):
        read_trials(good_file, surfaces=["marble"])
    with pytest.raises(DatasetError, match="no such trials"):
        write_mask(good_file, "bad", ["trial_009"])


def test_summary_counts_committed_steps(good_file):
    rows = summarize(good_file)
    assert [(r.name, r.surface, r.steps, r.status) for r in rows] == [
        ("trial_000", "foam", 40, "complete"), ("trial_001", "desk", 25, "complete")]
    assert rows[0].duration == pytest.approx(0.2 * 39)


def test_replayed_steps_are_checked_and_only_new_ones_written(tmp_path):
    path = tmp_path / "replay.h5"
    headers = [header(0)]
    writer = DatasetWriter.create(path, headers, ROOT, {"train": ["trial_000"]})
    writer.start_recording()
    writer.begin_segment("trial_000", 0, None)
    assert writer.append("trial_000", steps_batch(0, 10)) == 10
    writer.begin_segment("trial_000", 0, None)  # the same segment again: checked, not added
    assert writer.append("trial_000", steps_batch(0, 10)) == 10  # an identical replay adds nothing
    both = {k: np.concatenate([steps_batch(0, 10)[k], steps_batch(10, 5)[k]]) for k in steps_batch(0, 1)}
    assert writer.append("trial_000", {k: v[5:] for k, v in both.items()}) == 15  # 5 replayed + 5 new
    changed = steps_batch(0, 10)
    changed["obs/forces"][7, 3, 2] += 1e-9
    with pytest.raises(DatasetError, match=r"trial_000/obs/forces: replayed step 7 differs"):
        writer.append("trial_000", changed)
    with pytest.raises(DatasetError, match="batch starts at step 20, but only 15 steps are stored"):
        writer.append("trial_000", steps_batch(20, 3))
    bad = steps_batch(15, 3)
    bad["actions"][1, 0] = np.nan
    with pytest.raises(DatasetError, match=r"trial_000/actions: the backend returned NaN or inf at step 16"):
        writer.append("trial_000", bad)
    writer.close()
    assert len(read_trials(path)[0]) == 15
    assert read_trials(path)[0].attrs["segment_starts"].tolist() == [0]


def test_only_one_writer_at_a_time(tmp_path):
    path = tmp_path / "locked.h5"
    writer = DatasetWriter.create(path, [header(0)], ROOT, {"train": ["trial_000"]})
    writer.start_recording()
    with pytest.raises(DatasetError, match="another process is writing this file"):
        DatasetWriter.resume(path)  # a live writer is not mistaken for a killed one
    with pytest.raises(DatasetError, match="another process is writing this file"):
        write_mask(path, "valid", ["trial_000"])
    writer.close()
    assert not (tmp_path / "locked.h5.lock").exists()
    DatasetWriter.resume(path).close()


def test_creating_over_an_existing_file_is_refused(good_file):
    with pytest.raises(DatasetError, match="already exists; use --resume"):
        DatasetWriter.create(good_file, [header(0)], ROOT, {})


def test_a_writer_killed_with_sigkill_leaves_every_flushed_step(tmp_path):
    """A real process writes through DatasetWriter and is killed with SIGKILL between two batches."""
    path = tmp_path / "killed.h5"
    script = textwrap.dedent(f"""
        import os, signal, sys
        import numpy as np
        from ttnpb.data.dataset import DatasetWriter, TrialHeader
        header = TrialHeader(name="trial_000", index=0, surface="foam", surface_params={{}},
                             sigma_name="large", sigma=(10.0, 30.0), seed=1, steps_requested=100,
                             backend="sim")
        root = {ROOT!r}
        writer = DatasetWriter.create({str(path)!r}, [header], root, {{"train": ["trial_000"]}})
        writer.start_recording()
        writer.begin_segment("trial_000", 0, None)
        for first in range(0, 30, 10):
            batch = {{"obs/forces": np.full((10, 24, 3), float(first)),
                     "obs/hand_position": np.zeros((10, 3)),
                     "obs/joint_angles": np.zeros((10, 6)), "obs/joint_targets": np.zeros((10, 6)),
                     "obs/true_pad_pose": np.zeros((10, 6)), "actions": np.zeros((10, 3)),
                     "pose_targets": np.zeros((10, 5)), "time": np.arange(first, first + 10) * 0.2,
                     "step": np.arange(first, first + 10)}}
            writer.append("trial_000", batch)
        print("flushed", flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert "flushed" in result.stdout
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(path, "r")  # HDF5 itself marks the file as left open ...
    trial = read_trials(path)[0]  # ... and the reader still opens it with every flushed step
    assert len(trial) == 30 and trial.attrs["status"] == "pending"
    np.testing.assert_array_equal(trial.forces[::10, 0, 0], [0.0, 10.0, 20.0])
    assert validate(path) == []
    writer = DatasetWriter.resume(path)  # recovers into a clean file and continues
    writer.start_recording()
    writer.append("trial_000", steps_batch(30, 5))
    writer.close()
    with h5py.File(path, "r") as file:  # a normal open works again
        assert file["data/trial_000/step"].shape == (35,)
    assert not (tmp_path / "killed.h5.recovering").exists()


def test_steps_beyond_the_committed_length_are_ignored(good_file):
    """A kill between writing the arrays and committing 'step' leaves longer arrays: they do not count."""
    with h5py.File(good_file, "r+") as file:
        forces = file["data/trial_001/obs/forces"]
        forces.resize(30, axis=0)
        forces[25:] = np.nan
    assert len(read_trials(good_file)[1]) == 25
    assert validate(good_file) == []


def test_a_resume_killed_while_writing_its_segment_start_loses_nothing(good_file):
    """begin_segment grows segment_starts, then writes the start: a kill between the two leaves HDF5's fill
    value 0 as the last start, with no step after it. Readers skip it; a resume drops it and goes on."""
    with h5py.File(good_file, "r+") as file:
        group = file["data/trial_000"]
        group["sensor_offsets"].resize(2, axis=0)  # the offset is written first
        group["sensor_offsets"][1] = 1.5
        group["segment_starts"].resize(2, axis=0)  # ... then the array grows; the start never lands
        assert group["segment_starts"][:].tolist() == [0, 0]
    assert validate(good_file) == []  # before, "[0, 0] do not ascend strictly": nothing could read it
    trial = read_trials(good_file)[0]
    assert len(trial) == 40 and trial.attrs["segment_starts"].tolist() == [0]
    assert trial.attrs["sensor_offsets"].shape == (1, 24, 3)
    writer = DatasetWriter.resume(good_file)
    writer.start_recording()
    writer.begin_segment("trial_000", 40, np.full((24, 3), 2.0))
    writer.append("trial_000", steps_batch(40, 5))
    writer.close()
    assert validate(good_file) == []
    trial = read_trials(good_file)[0]
    assert len(trial) == 45 and trial.attrs["segment_starts"].tolist() == [0, 40]
    np.testing.assert_array_equal(trial.attrs["sensor_offsets"][1], np.full((24, 3), 2.0))


# -- bad input: each names the file, the trial and the field ------------------------------------------


def test_missing_file_and_non_hdf5_file(tmp_path):
    with pytest.raises(DatasetError, match=r"nope\.h5: no such file"):
        read_trials(tmp_path / "nope.h5")
    text = tmp_path / "notes.h5"
    text.write_text("not an HDF5 file\n")
    with pytest.raises(DatasetError, match=r"notes\.h5: not a readable HDF5 file"):
        read_trials(text)
    assert "not a readable HDF5 file" in validate(text)[0]


def test_truncated_file(good_file):
    size = good_file.stat().st_size
    with open(good_file, "r+b") as f:
        f.truncate(size // 2)
    with pytest.raises(DatasetError, match=r"good\.h5: not a readable HDF5 file"):
        read_trials(good_file)
    assert len(validate(good_file)) == 1


def test_corrupt_data_is_caught_by_the_checksums(good_file):
    with h5py.File(good_file, "r") as file:
        chunk = file["data/trial_000/obs/forces"].id.get_chunk_info(0)
    with open(good_file, "r+b") as f:
        f.seek(chunk.byte_offset + 100)
        f.write(b"\xff" * 16)
    with pytest.raises(DatasetError, match=r"good\.h5: trial_000/obs/forces: cannot read the data .*corrupt"):
        read_trials(good_file)
    assert read_trials(good_file, surfaces=["desk"])[0].name == "trial_001"  # the other trial still reads
    assert any("trial_000/obs/forces" in p for p in validate(good_file))


def test_missing_attribute(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["data/trial_001"].attrs["seed"]
        del file.attrs["format"]
    problems = validate(good_file)
    assert any("missing attribute 'format'" in p for p in problems)
    assert any("trial_001: missing attribute 'seed'" in p for p in problems)
    with pytest.raises(DatasetError, match="missing attribute 'format'"):
        read_trials(good_file)


def test_a_status_the_format_does_not_have_is_reported(good_file):
    with h5py.File(good_file, "r+") as file:
        file["data/trial_000/status"][()] = b"garbage"
        file["data/trial_001/status"][()] = b"stopped: workspace limit"  # a safety stop: a valid status
    assert validate(good_file) == [
        f"{good_file}: trial_000/status: 'garbage': expected one of 'pending', 'recording', 'complete', "
        "'interrupted' or 'stopped: <why>'"]
    with pytest.raises(DatasetError, match=r"trial_000/status: 'garbage': expected one of"):
        read_trials(good_file)


def test_a_file_without_the_mask_group_is_reported(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["mask"]
    assert validate(good_file) == [f"{good_file}: missing group 'mask'"]


def test_wrong_shape(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["data/trial_000/obs/forces"]
        file["data/trial_000/obs"].create_dataset("forces", data=np.zeros((40, 72)))
    with pytest.raises(DatasetError, match=r"trial_000/obs/forces: shape \(40, 72\), expected \(T, 24, 3\)"):
        read_trials(good_file)
    assert [p for p in validate(good_file) if "shape" in p]


def test_missing_dataset_and_short_array(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["data/trial_000/actions"]
        file["data/trial_001/time"].resize(20, axis=0)
    problems = validate(good_file)
    assert any("trial_000/actions: missing dataset" in p for p in problems)
    assert any("trial_001/time: 20 steps, but 'step' commits 25" in p for p in problems)


@pytest.mark.parametrize(("field", "value", "kind"), [("obs/forces", np.nan, "NaN or inf"),
                                                      ("obs/hand_position", np.inf, "NaN or inf"),
                                                      ("obs/true_pad_pose", np.inf, "inf")])
def test_nan_or_inf_in_a_trial(good_file, field, value, kind):
    with h5py.File(good_file, "r+") as file:
        ds = file[f"data/trial_001/{field}"]
        row = ds[12]
        row.flat[0] = value
        ds[12] = row
    with pytest.raises(DatasetError, match=rf"good\.h5: trial_001/{field}: {kind} at step 12"):
        read_trials(good_file)
    assert len(validate(good_file)) == 1


def test_mask_naming_a_missing_trial(good_file):
    with h5py.File(good_file, "r+") as file:
        file["mask"].create_dataset("broken", data=np.array(["trial_007"], dtype=h5py.string_dtype()))
    assert validate(good_file) == [f"{good_file}: mask/broken: names trials that do not exist: ['trial_007']"]


def test_open_dataset_reads_a_file_while_it_is_written(tmp_path):
    path = tmp_path / "live.h5"
    writer = DatasetWriter.create(path, [header(0)], ROOT, {"train": ["trial_000"]})
    writer.start_recording()
    writer.begin_segment("trial_000", 0, None)
    writer.append("trial_000", steps_batch(0, 7))
    with open_dataset(path) as file:
        assert file["data/trial_000/step"].shape == (7,)
    assert len(read_trials(path)[0]) == 7
    writer.close()



def test_a_format_version_that_is_not_a_number_is_reported(good_file):
    with h5py.File(good_file, "r+") as file:
        file.attrs["format_version"] = "abc"
    message = f"{good_file}: attribute 'format_version' = 'abc' is not an integer"
    assert validate(good_file) == [message]  # before, validate raised ValueError from int()
    with pytest.raises(DatasetError, match="attribute 'format_version' = 'abc' is not an integer"):
        read_trials(good_file)


def test_a_trial_that_is_not_a_group(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["data/trial_000"]
        file["data/trial_000"] = np.zeros(3)
    with pytest.raises(DatasetError, match=r"good\.h5: data/trial_000: expected a trial group"):
        summarize(good_file)  # before, AttributeError
    assert f"{good_file}: data/trial_000: expected a trial group" in validate(good_file)


def _replace(file, path, data):
    del file[path]
    file[path] = data


@pytest.mark.parametrize(("dataset", "data", "problem"), [
    ("segment_starts", np.array([b"abc"]), r"trial_000/segment_starts: dtype \|S3, expected integers"),
    ("sensor_offsets", np.zeros((0, 24, 3)), "trial_000/sensor_offsets: 0 offsets for 1 segments"),
    ("segment_starts", np.array([3]), r"trial_000/segment_starts: \[3\] do not begin at step 0"),
    ("segment_starts", np.array([0, 41]), r"trial_000/segment_starts: \[0, 41\]: step 41 is past the "
                                          "trial's 40 steps"),
], ids=["starts-text", "offsets-missing", "starts-not-from-0", "starts-past-the-end"])
def test_bad_segments(good_file, dataset, data, problem):
    """Segment starts and offsets that do not fit the steps: validate reports them, read_trials refuses."""
    with h5py.File(good_file, "r+") as file:
        _replace(file, f"data/trial_000/{dataset}", data)
        if dataset == "segment_starts":
            _replace(file, "data/trial_000/sensor_offsets", np.zeros((len(data), 24, 3)))
    problems = validate(good_file)
    assert len(problems) == 1 and problems[0].startswith(f"{good_file}: ")
    assert re.search(problem, problems[0])
    with pytest.raises(DatasetError, match=problem):
        read_trials(good_file)


def test_a_mask_that_is_a_group_and_a_split_that_is_not_text(good_file):
    with h5py.File(good_file, "r+") as file:
        del file["mask/foam"]
        file.create_group("mask/foam")
    assert validate(good_file) == [f"{good_file}: mask/foam: expected a dataset of trial names"]
    with pytest.raises(DatasetError, match=r"good\.h5: mask/foam: expected a dataset of trial names"):
        read_trials(good_file, split="foam")
    with pytest.raises(DatasetError, match=r"good\.h5: split = 5: expected the name of a mask \(text\)"):
        read_trials(good_file, split=5)


def test_write_mask_refuses_a_file_that_is_not_a_dataset(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as file:
        file.attrs["x"] = 1
    with pytest.raises(DatasetError, match=r"other\.h5: missing attribute 'format' \(not a ttnpb dataset"):
        write_mask(path, "valid", ["trial_000"])  # before, KeyError for the missing 'data' group


@pytest.mark.parametrize(("headers", "masks", "message"), [
    ([header(0), header(0)], {}, "trial name 'trial_000' is used twice"),
    ([dataclasses.replace(header(0), name="a/b")], {}, "trial name 'a/b': expected a name without '/'"),
    ([dataclasses.replace(header(0), index=-3)], {}, "trial_000: attribute 'index' = -3 is negative"),
    ([dataclasses.replace(header(0), seed=-1)], {}, "trial_000: attribute 'seed' = -1 is negative"),
    ([header(0)], {"train": ["trial_999"]}, r"masks name trials that are not in the file: \['trial_999'\]"),
], ids=["duplicate", "slash", "negative-index", "negative-seed", "mask-unknown-trial"])
def test_the_writer_refuses_headers_the_store_cannot_hold(tmp_path, headers, masks, message):
    path = tmp_path / "new.h5"
    with pytest.raises(DatasetError, match=message):
        DatasetWriter.create(path, headers, ROOT, masks)
    assert not path.exists() and not (tmp_path / "new.h5.lock").exists()


def test_the_writer_refuses_malformed_calls(tmp_path):
    path = tmp_path / "calls.h5"
    writer = DatasetWriter.create(path, [header(0)], ROOT, {"train": ["trial_000"]})
    writer.start_recording()
    with pytest.raises(DatasetError, match=r"trial_000/sensor_offsets: offset of shape \(5,\), expected"):
        writer.begin_segment("trial_000", 0, np.zeros(5))
    writer.begin_segment("trial_000", 0, None)
    batch = steps_batch(0, 4)
    del batch["actions"]
    with pytest.raises(DatasetError, match=r"trial_000: the batch has no \['actions'\]; nothing was stored"):
        writer.append("trial_000", batch)
    with pytest.raises(DatasetError, match=r"trial_000/status: 5: expected text such as 'complete'"):
        writer.set_status("trial_000", 5)
    writer.close()
    assert validate(path) == [] and read_trials(path) == []


def test_a_folder_is_refused_as_a_dataset_to_read_or_to_write(tmp_path):
    folder = tmp_path / "data.h5"
    folder.mkdir()
    with pytest.raises(DatasetError, match=r"data\.h5: is a folder, not a dataset file$"):
        read_trials(folder)
    with pytest.raises(DatasetError, match=r"data\.h5: is a folder, where the dataset file is to be written"):
        DatasetWriter.create(folder, [header(0)], ROOT, {"train": ["trial_000"]}, overwrite=True)
    assert folder.is_dir() and not any(folder.iterdir())  # --overwrite did not delete it either


def test_another_programs_hdf5_file_is_one_problem_not_a_list_of_missing_attributes(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as file:
        file["x"] = 1
    assert validate(path) == [f"{path}: missing attribute 'format' (not a ttnpb dataset?)"]

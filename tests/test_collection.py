"""Data collection on the real simulator: the random walk through the loop, seeds, serial vs parallel,
a collection killed with SIGKILL and resumed, Ctrl-C, and bad settings.

The safety layer's force limits are raised here (``RELAXED``) so that every trial runs its full length
whatever the simulator's contact tuning: these tests are about the store, not about the contact. One test
uses a strict limit to check what a safety stop does to a collection.
"""

import os
import shlex
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import yaml

from ttnpb.cli import main
from ttnpb.config import ExplorationConfig, SafetyConfig, WipeConfig, to_dict
from ttnpb.data.collection import CollectionError, collect_dataset, resolve_sigmas
from ttnpb.data.dataset import STEP_FIELDS, DatasetError, open_dataset, read_trials, validate
from ttnpb.data.exploration import random_walk, trial_seed
from ttnpb.sim.materials import UnknownSurfaceError

RELAXED = WipeConfig(safety=SafetyConfig(max_taxel_force=5000.0, max_total_force=50000.0))
SURFACES = ["foam", "cardboard"]
STEPS = 40
SEED = 3
CLI = [sys.executable, "-m", "ttnpb.cli"]


def cli_args(out, wipe_yaml, steps=STEPS, *extra):
    return ["collect", "--surfaces", ",".join(SURFACES), "--sigmas", "large", "--steps", str(steps),
            "--seed", str(SEED), "--out", str(out), "--wipe-config", str(wipe_yaml), "--no-progress",
            "--flush-interval", "0.05", *extra]


@pytest.fixture(scope="module")
def wipe_yaml(tmp_path_factory):
    path = tmp_path_factory.mktemp("config") / "wipe.yaml"
    path.write_text(yaml.safe_dump(to_dict(RELAXED)))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The plan collected serially in this process: 2 trials of STEPS steps."""
    out = tmp_path_factory.mktemp("reference") / "reference.h5"
    collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED, progress=False)
    return read_trials(out)


def assert_same_trials(actual, expected):
    assert [t.name for t in actual] == [t.name for t in expected]
    for a, e in zip(actual, expected, strict=True):
        assert len(a) == len(e), a.name
        for field in STEP_FIELDS:
            np.testing.assert_array_equal(getattr(a, field.trial_attr), getattr(e, field.trial_attr),
                                          err_msg=f"{a.name}/{field.path}")
        np.testing.assert_array_equal(a.attrs["sensor_offsets"], e.attrs["sensor_offsets"])


def wait_for_steps(path, trial, at_least, process, timeout=60.0):
    """Poll the file (SWMR read, as any reader may while it is written) until ``trial`` commits steps."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, f"collection ended before the test stopped it: {process.communicate()}"
        if path.exists():
            try:
                with open_dataset(path) as file:
                    if file[f"data/{trial}/step"].shape[0] >= at_least:
                        return
            except (DatasetError, KeyError, OSError):
                pass  # the file is being created
        time.sleep(0.05)
    raise AssertionError(f"{trial} never reached {at_least} steps")


def test_trials_record_the_random_walk_through_the_loop(reference):
    assert [(t.surface, t.attrs["sigma_name"]) for t in reference] == [("foam", "large"),
                                                                        ("cardboard", "large")]
    for index, trial in enumerate(reference):
        assert len(trial) == STEPS and trial.attrs["status"] == "complete"
        assert trial.attrs["seed"] == trial_seed(SEED, index) and trial.attrs["backend"] == "sim"
        assert trial.sigma == (10.0, 30.0)
        walk = ExplorationConfig(10.0, 30.0)
        expected_u = random_walk(STEPS, walk, RELAXED.input_range, trial.attrs["seed"])
        np.testing.assert_array_equal(trial.inputs, expected_u)
        assert trial.attrs["surface_params"]["name"] == trial.surface
        assert trial.attrs["sensor_offsets"].shape == (1, 24, 3)
        np.testing.assert_allclose(np.diff(trial.time), 0.2, rtol=1e-9)  # one row per 5 Hz control step
        assert trial.forces[-10:, :, 2].mean() > 20  # the P-controller pressed the pad onto the surface
    assert yaml.safe_load(reference[0].attrs["wipe_config"]) == to_dict(RELAXED)


def test_parallel_workers_give_the_same_arrays_as_a_serial_run(reference, tmp_path):
    out = tmp_path / "parallel.h5"
    collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, workers=2, wipe_config=RELAXED, progress=False)
    assert_same_trials(read_trials(out), reference)
    assert validate(out) == []


def test_another_seed_gives_other_trials(reference, tmp_path):
    out = tmp_path / "other.h5"
    collect_dataset(out, SURFACES[:1], "large", 5, seed=SEED + 1, wipe_config=RELAXED, progress=False)
    other = read_trials(out)[0]
    assert not np.array_equal(other.inputs, reference[0].inputs[:5])
    assert not np.array_equal(other.forces, reference[0].forces[:5])  # the sensor noise is seeded too


def child_processes(pid):
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    children = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                children.append(int(entry))
    return children


def test_a_collection_killed_with_sigkill_keeps_its_steps_and_resumes_to_the_longer_length(
        reference, wipe_yaml, tmp_path):
    out = tmp_path / "killed.h5"
    process = subprocess.Popen([*CLI, *cli_args(out, wipe_yaml, 25)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_steps(out, "trial_000", 8, process)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        process.kill()
    assert process.returncode == -signal.SIGKILL
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(out, "r")  # the kill really left the file open in HDF5's eyes ...
    partial = read_trials(out)  # ... and it opens with every flushed step
    assert 8 <= len(partial[0]) <= 25
    assert any(t.attrs["status"] == "recording" for t in partial)
    for trial, expected in zip(partial, reference, strict=False):
        np.testing.assert_array_equal(trial.forces, expected.forces[:len(trial)])
    assert validate(out) == []
    # resume to the full length: the simulator replays the stored steps bit for bit and adds the rest
    collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, resume=True, wipe_config=RELAXED,
                    progress=False)
    assert_same_trials(read_trials(out), reference)
    with h5py.File(out, "r") as file:  # the file is clean again
        assert file.attrs["steps_requested"] == STEPS


def test_workers_stop_when_the_collection_process_is_killed(wipe_yaml, tmp_path):
    out = tmp_path / "orphans.h5"
    process = subprocess.Popen([*CLI, *cli_args(out, wipe_yaml, 5000, "--workers", "2")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for trial in ("trial_000", "trial_001"):  # both workers are simulating, each with steps committed
            wait_for_steps(out, trial, 3, process)
        workers = [pid for pid in child_processes(process.pid) if "spawn_main" in cmdline(pid)]
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        process.kill()
    assert len(workers) == 2
    deadline = time.monotonic() + 5.0  # far less than the 5000 steps left to simulate
    while any(os.path.exists(f"/proc/{pid}") for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(os.path.exists(f"/proc/{pid}") for pid in workers), "orphaned workers kept simulating"
    assert [len(t) >= 3 for t in read_trials(out)] == [True, True]  # the parallel writer's file opens
    assert validate(out) == []


def cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_ctrl_c_ends_the_trial_cleanly_and_prints_the_command_that_resumes(reference, wipe_yaml, tmp_path):
    out = tmp_path / "interrupted.h5"
    args = cli_args(out, wipe_yaml)
    process = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_steps(out, "trial_000", 5, process)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 130, stderr
    assert "interrupted:" in stderr and "steps are stored in" in stderr
    lines = stderr.splitlines()
    command = lines[lines.index("to continue, run:") + 1].strip()
    assert command.startswith("ttnpb collect") and command.endswith("--resume")
    trials = read_trials(out)
    assert trials[0].attrs["status"] == "interrupted" and len(trials[0]) < STEPS
    with h5py.File(out, "r") as file:  # closed properly, not left open
        assert "data" in file
    assert main(shlex.split(command)[1:]) == 0  # the printed command, run as printed, finishes the job
    assert_same_trials(read_trials(out), reference)


def test_a_second_ctrl_c_during_the_lift_off_keeps_the_steps_recorded_before_it(reference, tmp_path,
                                                                               monkeypatch):
    from ttnpb.data import collection
    from ttnpb.data.collection import CollectionInterrupted

    real_run_wipe = collection.run_wipe

    def second_ctrl_c_in_the_lift_off(robot, policy, steps, *args, **kwargs):
        real_run_wipe(robot, policy, 7, *args, **kwargs)  # 7 steps, held back by the flush interval
        raise KeyboardInterrupt

    monkeypatch.setattr(collection, "run_wipe", second_ctrl_c_in_the_lift_off)
    out = tmp_path / "twice.h5"
    with pytest.raises(CollectionInterrupted):
        collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED, progress=False,
                        flush_interval=1e9)
    trials = read_trials(out)
    # every step recorded is kept; the collection stopped at once: the next trial never started
    assert [len(t) for t in trials] == [7] and trials[0].attrs["status"] == "interrupted"
    monkeypatch.undo()
    collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED, resume=True,
                    progress=False)
    assert_same_trials(read_trials(out), reference)


def test_resume_without_replay_continues_the_trial_as_a_new_segment(reference, tmp_path):
    """How a hardware collection resumes (a replay is impossible there): the missing steps are a new
    segment that starts again from the start pose with a fresh offset, and u goes on along the same walk."""
    out = tmp_path / "segments.h5"
    collect_dataset(out, SURFACES[:1], "large", 15, seed=SEED, wipe_config=RELAXED, progress=False)
    collect_dataset(out, SURFACES[:1], "large", STEPS, seed=SEED, wipe_config=RELAXED, resume=True,
                    replay=False, progress=False)
    trial = read_trials(out)[0]
    assert len(trial) == STEPS and trial.attrs["status"] == "complete"
    assert trial.attrs["segment_starts"].tolist() == [0, 15]
    assert trial.attrs["sensor_offsets"].shape == (2, 24, 3)
    np.testing.assert_array_equal(trial.inputs, reference[0].inputs)  # the same random walk throughout
    np.testing.assert_array_equal(trial.forces[:15], reference[0].forces[:15])
    # step 15 is the first of the new segment: one controller step away from the start height
    assert abs(trial.pose_targets[15, 2] - RELAXED.path.start_z) <= RELAXED.controller.dz_max + 1e-6
    assert trial.pose_targets[14, 2] < RELAXED.path.start_z - RELAXED.controller.dz_max


def test_collection_runs_on_the_hardware_backend_and_resumes_as_a_segment(tmp_path):
    """The myCobot backend's real drivers against the fake arm and skin (tests/fakes): the same collection
    code, the offsets the driver removed are stored, and a resume adds a segment (no replay on hardware)."""
    from fakes.rig import FakeRig

    out = tmp_path / "hardware.h5"
    # a step may be late by 0.5 s, not 0.1 s: the watchdog is tested in test_watchdog.py, and here a
    # loaded test machine must not stop the trial (a late step stops it, as on the real arm)
    patient = WipeConfig(safety=SafetyConfig(max_step_overrun=0.5))
    with FakeRig() as rig:
        config = rig.config()
        collect_dataset(out, ["desk"], "small", 6, backend="mycobot", hardware_config=config,
                        wipe_config=patient, progress=False)
        collect_dataset(out, ["desk"], "small", 10, backend="mycobot", hardware_config=config, resume=True,
                        wipe_config=patient, progress=False)
    trial = read_trials(out)[0]
    assert len(trial) == 10 and trial.attrs["status"] == "complete" and trial.attrs["backend"] == "mycobot"
    assert trial.attrs["segment_starts"].tolist() == [0, 6]
    offsets = trial.attrs["sensor_offsets"]  # (2, 24, 3) the fake skin idles near 32768 raw counts
    assert offsets.shape == (2, 24, 3) and np.all(np.abs(offsets - 32768) < 500)
    assert np.isnan(trial.true_pad_pose).all()  # hardware cannot know the real pad pose
    walk = random_walk(10, ExplorationConfig(3.0, 10.0), WipeConfig().input_range, trial.attrs["seed"])
    np.testing.assert_array_equal(trial.inputs, walk)
    assert trial.forces[:6, :, 2].mean(axis=1).max() > 50  # it pressed on the fake surface


def test_a_safety_stop_is_recorded_and_not_replayed(tmp_path):
    strict = WipeConfig(safety=SafetyConfig(max_taxel_force=30.0))
    out = tmp_path / "stopped.h5"
    collect_dataset(out, ["foam"], "small", 60, seed=0, wipe_config=strict, progress=False)
    trial = read_trials(out)[0]
    assert trial.attrs["status"].startswith("stopped: safety limit max_taxel_force")
    assert len(trial) < 60
    collect_dataset(out, ["foam"], "small", 60, seed=0, wipe_config=strict, resume=True, progress=False)
    assert len(read_trials(out)[0]) == len(trial)


def test_resume_refuses_a_different_plan_or_config(reference, tmp_path):
    out = tmp_path / "plan.h5"
    collect_dataset(out, SURFACES[:1], "large", 3, seed=SEED, wipe_config=RELAXED, progress=False)
    with pytest.raises(CollectionError, match="cannot resume with seed = 4"):
        collect_dataset(out, SURFACES[:1], "large", 3, seed=4, resume=True, wipe_config=RELAXED,
                        progress=False)
    with pytest.raises(CollectionError, match="cannot resume with surfaces"):
        collect_dataset(out, ["desk"], "large", 3, seed=SEED, resume=True, wipe_config=RELAXED,
                        progress=False)
    with pytest.raises(CollectionError, match="wipe_config differs"):
        collect_dataset(out, SURFACES[:1], "large", 3, seed=SEED, resume=True, progress=False)
    with pytest.raises(CollectionError, match="asks for 3 steps per trial"):
        collect_dataset(out, SURFACES[:1], "large", 2, seed=SEED, resume=True, wipe_config=RELAXED,
                        progress=False)
    with pytest.raises(DatasetError, match="already exists; use --resume"):
        collect_dataset(out, SURFACES[:1], "large", 3, seed=SEED, wipe_config=RELAXED, progress=False)


@pytest.mark.parametrize("interval", [float("inf"), float("nan"), 0, -1.0, "5", True])
def test_a_flush_interval_that_is_not_positive_and_finite_is_refused(tmp_path, interval):
    out = tmp_path / "never.h5"
    with pytest.raises(CollectionError, match=r"flush_interval = .*: expected a positive, finite number"):
        collect_dataset(out, SURFACES[:1], "large", 3, seed=SEED, wipe_config=RELAXED, progress=False,
                        flush_interval=interval)
    assert not out.exists()


def test_overwrite_records_an_existing_file_afresh(tmp_path):
    out = tmp_path / "again.h5"
    collect_dataset(out, SURFACES[:1], "large", 3, seed=SEED, wipe_config=RELAXED, progress=False)
    with pytest.raises(CollectionError, match="resume and overwrite exclude each other"):
        collect_dataset(out, ["desk"], "small", 4, seed=SEED, resume=True, overwrite=True,
                        wipe_config=RELAXED, progress=False)
    # another plan (surface, sigma, steps) than the file's: overwrite replaces it, resume could not
    collect_dataset(out, ["desk"], "small", 4, seed=SEED, overwrite=True, wipe_config=RELAXED,
                    progress=False)
    trials = read_trials(out)
    assert [(t.surface, t.sigma, len(t)) for t in trials] == [("desk", (3.0, 10.0), 4)]
    assert main(["collect", "--surfaces", "foam", "--sigmas", "large", "--steps", "2", "--out", str(out),
                 "--overwrite", "--no-progress"]) == 0
    assert [(t.surface, len(t)) for t in read_trials(out)] == [("foam", 2)]


def test_bad_settings_fail_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "bad.h5"
    with pytest.raises(UnknownSurfaceError, match=r"unknown surface 'marble'; valid names are \['cardboard'"):
        collect_dataset(out, ["foam", "marble"], "both", 10, progress=False)
    with pytest.raises(CollectionError, match="unknown sigma setting 'huge'"):
        resolve_sigmas("huge")
    with pytest.raises(CollectionError, match="steps = 0: expected a positive integer"):
        collect_dataset(out, ["foam"], "both", 0, progress=False)
    with pytest.raises(CollectionError, match="each surface may appear once"):
        collect_dataset(out, ["foam", "foam"], "both", 10, progress=False)
    with pytest.raises(CollectionError, match="split = 'foam'"):
        collect_dataset(out, ["foam"], "both", 10, split="foam", progress=False)
    with pytest.raises(CollectionError, match=r"split = 'train/a': expected a name without '/'"):
        collect_dataset(out, ["foam"], "both", 10, split="train/a", progress=False)
    assert not out.exists()
    assert main(["collect", "--surfaces", "marble", "--steps", "5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ttnpb: error: unknown surface 'marble'") and "\n" not in err


def test_data_commands_print_the_table_and_validate(reference, tmp_path, capsys):
    path = reference[0].attrs["file"]
    assert main(["data", "info", path]) == 0
    out = capsys.readouterr().out
    assert "2 trials, 80 steps" in out and "trial_001  cardboard" in out and "40/40" in out
    assert main(["data", "validate", path]) == 0
    assert "ok (2 trials, 80 steps)" in capsys.readouterr().out
    broken = tmp_path / "broken.h5"
    broken.write_bytes(open(path, "rb").read())
    with h5py.File(broken, "r+") as file:
        forces = file["data/trial_001/obs/forces"]
        row = forces[3]
        row[0, 0] = np.nan
        forces[3] = row
        del file["data/trial_000"].attrs["sigma_z"]
    assert main(["data", "validate", str(broken)]) == 1
    err = capsys.readouterr().err
    assert "trial_001/obs/forces: NaN or inf at step 3" in err
    assert "trial_000: missing attribute 'sigma_z'" in err
    assert main(["data", "info", str(tmp_path / "missing.h5")]) == 2
    assert "missing.h5: no such file" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["collect"], ["data"], ["data", "info"], ["data", "validate"]])
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert "usage: ttnpb" in capsys.readouterr().out


def test_flat_and_curved_trials_in_one_collection(tmp_path):
    from ttnpb.perception import RenderError

    out = tmp_path / "curved.h5"
    try:
        collect_dataset(out, ["foam", "foam@cylinder"], "large", 30, seed=SEED, wipe_config=RELAXED,
                        progress=False)
    except RenderError as err:
        pytest.skip(f"no offscreen OpenGL backend for the depth camera: {err}")
    flat, curved = read_trials(out)
    assert (flat.surface, curved.surface) == ("foam", "foam@cylinder")
    assert curved.attrs["surface_params"]["shape"] == {"type": "cylinder", "radius": 150.0, "axis": "x",
                                                       "name": "cylinder"}
    assert curved.attrs["status"] == "complete" and curved.forces[-10:, :, 2].mean() > 20
    # the curved trial wiped along the scanned cylinder: the roll target follows its slope (±15 deg at the
    # stroke's ends), beyond the flat path's ±5 deg tilt range
    assert np.ptp(curved.pose_targets[:, 3]) > 20.0 and np.max(np.abs(flat.pose_targets[:, 3])) <= 5.0
    with pytest.raises(Exception, match="unknown shape"):
        collect_dataset(tmp_path / "bad.h5", ["foam@saddle"], "large", 5, progress=False)

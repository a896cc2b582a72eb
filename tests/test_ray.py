"""Units of work on Ray: a local Ray instance of 2 CPUs (started once for the module, stopped at its end)
gives the same dataset, models and study tables as local processes; a worker killed in the middle of a
trial is retried and the file is complete and valid; a missing Ray gives a one-line error.

Small sizes throughout: the module's time is dominated by starting Ray and its two workers importing the
simulator and torch."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest
import torch

from ttnpb.config import SafetyConfig, WipeConfig
from ttnpb.data.collection import collect_dataset
from ttnpb.data.dataset import STEP_FIELDS, read_trials, validate
from ttnpb.execution import ExecutionError, LocalExecutor, RayExecutor, make_executor
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import no_pb_config, train_models

ray = pytest.importorskip("ray", reason="the extra 'cluster' (Ray) is not installed")

RELAXED = WipeConfig(safety=SafetyConfig(max_taxel_force=5000.0, max_total_force=50000.0))
SURFACES = ["foam", "cardboard"]
STEPS = 60  # long enough for a trial to be killed in its middle
SEED = 4
SMALL = NetworkConfig(encoder_units=(16, 8), lstm_units=8, decoder_units=(8,))


@pytest.fixture(scope="module")
def ray_executor():
    executor = RayExecutor(workers=2)
    # this module's helper functions travel by value: the Ray workers cannot import a test module
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    assert ray.cluster_resources()["CPU"] == 2
    yield executor
    executor.shutdown()
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def serial_dataset(tmp_path_factory):
    """The plan collected serially in this process."""
    out = tmp_path_factory.mktemp("serial") / "serial.h5"
    return collect_dataset(out, SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED, progress=False)


def assert_same_file_contents(actual_path, expected_path):
    actual, expected = read_trials(actual_path), read_trials(expected_path)
    assert [t.name for t in actual] == [t.name for t in expected]
    for a, e in zip(actual, expected, strict=True):
        assert len(a) == len(e) == STEPS and a.attrs["status"] == e.attrs["status"] == "complete"
        for field in STEP_FIELDS:
            np.testing.assert_array_equal(getattr(a, field.trial_attr), getattr(e, field.trial_attr),
                                          err_msg=f"{a.name}/{field.path}")
        np.testing.assert_array_equal(a.attrs["sensor_offsets"], e.attrs["sensor_offsets"])


def _square(x: int) -> int:
    return x * x


def _torch_threads_and_pid(_: int) -> tuple[int, int]:
    return torch.get_num_threads(), os.getpid()


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("unit 2 failed")
    return x


def test_ray_units_keep_their_order_run_elsewhere_on_one_torch_thread(ray_executor):
    assert ray_executor.workers == 2
    assert ray_executor.map(_square, [3, 1, 2, 5]) == [9, 1, 4, 25]
    assert sorted(ray_executor.as_completed(_square, list(range(5)))) == [(i, i * i) for i in range(5)]
    threads_and_pids = ray_executor.map(_torch_threads_and_pid, [0, 1, 2])
    assert {threads for threads, _ in threads_and_pids} == {1}
    assert os.getpid() not in {pid for _, pid in threads_and_pids}


def test_a_failing_ray_unit_raises_its_own_error(ray_executor):
    with pytest.raises(ValueError, match="unit 2 failed"):
        ray_executor.map(_fails_on_two, [0, 1, 2, 3])


def test_a_dataset_collected_on_ray_equals_the_serial_one_bit_for_bit(ray_executor, serial_dataset, tmp_path):
    out = collect_dataset(tmp_path / "ray.h5", SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED,
                          progress=False, executor=ray_executor)
    assert validate(out) == []
    assert_same_file_contents(out, serial_dataset)


def _parent_pid(_: int) -> int:
    return os.getppid()


def _running_trial_workers(raylet: int) -> list[psutil.Process]:
    """The worker processes of this Ray instance (children of its raylet, not of another instance on the
    machine) that are running a unit of work now."""
    found = []
    for process in psutil.Process(raylet).children():
        try:
            cmdline = process.cmdline()
        except psutil.NoSuchProcess:
            continue
        if cmdline and cmdline[0].startswith("ray::_run_unit"):
            found.append(process)
    return found


def test_a_worker_killed_in_the_middle_of_a_trial_is_retried_and_nothing_is_lost(
        ray_executor, serial_dataset, tmp_path):
    killed: list[int] = []
    raylet = ray_executor.map(_parent_pid, [0])[0]

    def kill_one_worker_mid_trial() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            workers = _running_trial_workers(raylet)
            if workers:
                time.sleep(0.5)  # into the trial: past the robot's setup, some steps simulated
                try:
                    workers[0].send_signal(signal.SIGKILL)
                    killed.append(workers[0].pid)
                except psutil.NoSuchProcess:  # it finished meanwhile: try the next one
                    continue
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker_mid_trial, daemon=True)
    killer.start()
    out = collect_dataset(tmp_path / "killed.h5", SURFACES, "large", STEPS, seed=SEED, wipe_config=RELAXED,
                          progress=False, executor=ray_executor)
    killer.join(timeout=60)
    assert killed, "no worker was running a trial to kill"
    assert not psutil.pid_exists(killed[0]) or psutil.Process(killed[0]).status() == psutil.STATUS_ZOMBIE
    assert validate(out) == []
    assert_same_file_contents(out, serial_dataset)


@pytest.fixture(scope="module")
def two_models_each_way(ray_executor, serial_dataset, tmp_path_factory):
    """TTNPB and its no-PB network trained on 2 local processes and on Ray (one torch thread each)."""
    config = TrainConfig(network=SMALL, window=8, segment=16, batch=4, epochs=3, patience=3, seed=2,
                         num_threads=1)
    models = {}
    for label, executor in (("local", LocalExecutor(2)), ("ray", ray_executor)):
        folder = tmp_path_factory.mktemp(label)
        jobs = {"ttnpb": (folder / "ttnpb.pt", config), "no_pb": (folder / "no_pb.pt", no_pb_config(config))}
        models[label] = (folder, train_models(serial_dataset, jobs, progress=False, executor=executor))
    return models


def test_a_model_trained_on_ray_equals_the_local_one(two_models_each_way):
    (_, local), (_, on_ray) = two_models_each_way["local"], two_models_each_way["ray"]
    for name in ("ttnpb", "no_pb"):
        expected, actual = local[name].network.state_dict(), on_ray[name].network.state_dict()
        assert expected.keys() == actual.keys()
        for key in expected:
            assert torch.equal(expected[key], actual[key]), f"{name}: {key}"
        assert torch.equal(local[name].pbs, on_ray[name].pbs)


def test_a_study_table_on_ray_is_the_one_of_a_serial_run(two_models_each_way, ray_executor, tmp_path):
    from ttnpb.experiments.control import run_control_study
    from ttnpb.experiments.recognition import run_recognition_study

    folder, _ = two_models_each_way["local"]
    model = folder / "ttnpb.pt"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the Ray units run on one thread: the serial run too
    try:
        tables = {}
        for label, executor in (("serial", None), ("ray", ray_executor)):
            recognition = run_recognition_study(
                model, tmp_path / label / "recognition", surfaces=SURFACES, seeds=2, steps=12,
                change=("foam", "cardboard"), change_steps=6, wipe_config=RELAXED, progress=False,
                executor=executor)
            control = run_control_study(
                model, tmp_path / label / "control", surface="foam", wrong_surface="cardboard", tasks=(1,),
                controllers=("basic", "correct"), seeds=2, steps=6, warmup=2, wipe_config=RELAXED,
                progress=False, executor=executor)
            tables[label] = json.dumps({"recognition": recognition, "control": control}, default=str,
                                       sort_keys=True)
    finally:
        torch.set_num_threads(threads)
    assert tables["ray"] == tables["serial"]
    assert (tmp_path / "ray" / "control" / "runs" / "task1_correct_seed1.npz").is_file()


def test_without_ray_the_option_gives_a_one_line_error(tmp_path):
    out = tmp_path / "x.h5"
    script = ("import sys; sys.modules['ray'] = None; from ttnpb.cli import main; "
              f"sys.exit(main(['collect', '--surfaces', 'foam', '--steps', '2', '--out', '{out}', "
              "'--ray', '--no-progress']))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == ["ttnpb: error: Ray is not installed: install the extra "
                                                  "with pip install 'ttnpb[cluster]' to use --ray"]
    assert not out.exists()


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_bad_worker_counts_are_refused_for_ray_too(bad):
    with pytest.raises(ExecutionError, match="workers"):
        make_executor(bad, ray=True)


def test_a_sweep_writes_its_table_and_plot_and_resumes(ray_executor, serial_dataset, tmp_path):
    import yaml

    from ttnpb.experiments.sweep import load_sweep_config, run_sweep

    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump({
        "dataset": str(serial_dataset), "objective": "e_ave", "mode": "min",
        "train": {"epochs": 2, "window": 8, "segment": 16, "batch": 4,
                  "network": {"encoder_units": [16, 8], "lstm_units": 8, "decoder_units": [8]}},
        "search": {"train.pb_lr": {"grid": [0.001, 0.01]}, "planner.gamma_max": {"choice": [0.05, 0.1]}},
        "control": {"surface": "foam", "task": 1, "controller": "correct", "steps": 4, "seed": 0}},
        sort_keys=False))
    config = load_sweep_config(path)
    table = run_sweep(config, tmp_path / "out")
    rows = table.read_text().splitlines()
    assert rows[0].split(",") == ["trial_id", "train.pb_lr", "planner.gamma_max", "nn_same_surface",
                                  "silhouette", "ttnpb_1step", "ttnpb_4step", "e_ave"]
    assert sorted(float(row.split(",")[1]) for row in rows[1:]) == [0.001, 0.01]
    metrics = [float(value) for row in rows[1:] for value in row.split(",")[5:]]  # the errors and E_ave
    assert all(np.isfinite(metrics)) and min(metrics) > 0
    assert (tmp_path / "out" / "sweep.png").stat().st_size > 0
    models = sorted(m for m in (tmp_path / "out" / "models").glob("*.pt")
                    if not m.name.endswith(".resume.pt"))  # the trained models, not their checkpoints
    assert len(models) == 2
    stamps = [m.stat().st_mtime_ns for m in models]
    assert run_sweep(config, tmp_path / "out").read_text().splitlines() == rows  # resumed: nothing reruns
    assert [m.stat().st_mtime_ns for m in models] == stamps

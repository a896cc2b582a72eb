"""Three refusals that must come at once, in one line, and leave nothing behind: a Ray address at which
nothing answers (``ray.init`` would retry it for minutes), an unknown surface in a reproduce config
(named with its key, not through a check of another key), and ``ttnpb evaluate`` refused before its run
(no empty --out left, no network of --seeds trained first)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import pytest

from model_data import make_trials, write_dataset
from ttnpb.config import ConfigError

KNOWN = "['cardboard', 'desk', 'foam', 'paper', 'plastic', 'thin_cardboard'] or a path to a surface YAML file"






@pytest.fixture
def dataset(tmp_path):
    return write_dataset(tmp_path / "train.h5", make_trials(steps=60)[:2])  # the model's trials


# --- 1. a Ray address at which nothing answers ----------------------------------------------------


@pytest.fixture
def ray():
    return pytest.importorskip("ray")


@pytest.fixture
def dead_port() -> int:
    """A port that nothing listens on, on any interface (Ray dials a loopback host at the machine's IP)."""
    with socket.socket() as probe:
        probe.bind(("", 0))
        return probe.getsockname()[1]


@pytest.fixture
def listening_port():
    """A port that accepts connections on every interface while the test runs."""
    server = socket.create_server(("", 0))
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            with contextlib.suppress(OSError):
                server.accept()[0].close()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    stop.set()
    thread.join()
    server.close()


@pytest.fixture
def ray_not_running(ray):
    if ray.is_initialized():  # an executor reuses a Ray already running in this process, unchecked
        pytest.skip("Ray already runs in this test process")


def test_a_dead_gcs_address_fails_in_seconds_from_python(ray_not_running, dead_port):
    from ttnpb.execution import ExecutionError, RayExecutor

    start = time.monotonic()
    with pytest.raises(ExecutionError) as error:
        RayExecutor(f"127.0.0.1:{dead_port}")
    elapsed = time.monotonic() - start
    message = str(error.value)
    assert elapsed < 10, f"took {elapsed:.1f} s"
    assert message.startswith(f"no Ray cluster answers at '127.0.0.1:{dead_port}' (a connection to a Ray "
                              "head node's GCS at ")
    assert f":{dead_port}: Connection refused): start one with `ray start --head --port 6379` and pass " \
           "HEAD:6379, or give no address for a local Ray instance (docs/cluster.md)" in message
    assert "\n" not in message


@pytest.mark.parametrize("form", ["ray://127.0.0.1:{port}", "auto"])
def test_a_dead_client_or_auto_address_fails_in_seconds(ray_not_running, dead_port, monkeypatch, form):
    from ttnpb.execution import ExecutionError, RayExecutor

    address = form.format(port=dead_port)
    if form == "auto":  # the cluster auto finds: RAY_ADDRESS, here one that is gone
        monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{dead_port}")
    start = time.monotonic()
    with pytest.raises(ExecutionError, match=rf"^no Ray cluster answers at '{address}' \(a connection to "):
        RayExecutor(address)
    assert time.monotonic() - start < 10


def test_the_check_lets_listening_addresses_through_and_leaves_the_rest_to_ray(ray, listening_port):
    from ttnpb.execution import _ray_dial_target, check_ray_address

    for address in (f"127.0.0.1:{listening_port}", f"localhost:{listening_port}",
                    f"ray://127.0.0.1:{listening_port}"):
        check_ray_address(address)  # something answers: nothing raised, ray.init goes on
    host, port, what = _ray_dial_target("ray://head.example:10001")
    assert (host, port, what) == ("head.example", 10001, "the Ray client server")
    assert _ray_dial_target("head.example:6379")[1:] == (6379, "a Ray head node's GCS")
    # what Ray decides itself at once: a local instance, a malformed address, another protocol
    assert _ray_dial_target("local") is None and _ray_dial_target("HEAD") is None
    assert _ray_dial_target("anyscale://cluster") is None


def test_a_dead_address_times_out_within_the_limit(ray, monkeypatch):
    from ttnpb import execution

    def never_answers(address, timeout):
        raise TimeoutError("timed out")

    monkeypatch.setattr(execution.socket, "create_connection", never_answers)
    with pytest.raises(execution.ExecutionError, match=r"head.example:6379: no answer within 3 s\)"):
        execution.check_ray_address("head.example:6379")


def test_collect_with_a_dead_ray_address_fails_in_one_line_in_seconds(ray_not_running, dead_port, run_cli,
                                                                      tmp_path):
    out = tmp_path / "train.h5"
    start = time.monotonic()
    code, err = run_cli("collect", "--surfaces", "desk", "--steps", "2", "--out", out,
                        "--no-progress", "--ray", f"127.0.0.1:{dead_port}")
    assert time.monotonic() - start < 15
    assert code == 2 and err.startswith(f"ttnpb: error: no Ray cluster answers at '127.0.0.1:{dead_port}'")
    assert "ray start --head" in err and not out.exists()


def test_evaluate_with_a_dead_ray_address_fails_in_one_line_in_seconds(ray_not_running, dead_port, run_cli,
                                                                       tmp_path, model_file, dataset):
    out = tmp_path / "eval"
    start = time.monotonic()
    code, err = run_cli("evaluate", model_file, dataset, "--out", out, "--no-progress",
                        "--ray", f"ray://127.0.0.1:{dead_port}")
    assert time.monotonic() - start < 15
    assert code == 2 and err.startswith(f"ttnpb: error: no Ray cluster answers at "
                                        f"'ray://127.0.0.1:{dead_port}' (a connection to the Ray client "
                                        "server at 127.0.0.1:")
    assert not out.exists()


# --- 2. an unknown surface in a reproduce config ---------------------------------------------------


@pytest.mark.parametrize(("yaml", "message"), [
    ("collect: {surfaces: [foam, granite]}",
     f"collect.surfaces = ['foam', 'granite']: unknown surface 'granite'; valid names are {KNOWN}"),
    ("collect: {surfaces: [foam, granite@cylinder]}",
     "collect.surfaces = ['foam', 'granite@cylinder']: unknown surface 'granite'; valid names are "
     f"{KNOWN} (in 'granite@cylinder')"),
    ("collect: {surfaces: [foam, desk@tube]}",
     "collect.surfaces = ['foam', 'desk@tube']: unknown shape 'tube'; valid names are "
     "['bowl', 'cylinder', 'tilted', 'wave'] or a path to a shape YAML file (in 'desk@tube')"),
    ("recognition: {surfaces: [desk, granite]}",
     f"recognition.surfaces = ['desk', 'granite']: unknown surface 'granite'; valid names are {KNOWN}"),
    ("recognition: {change_from: granite}",
     f"recognition.change_from = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("recognition: {change_to: granite}",
     f"recognition.change_to = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("control: {surface: granite}",
     f"control.surface = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("control: {wrong_surface: granite}",
     f"control.wrong_surface = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("pb_value: {unseen: [granite]}",
     f"pb_value.unseen = ['granite']: unknown surface 'granite'; valid names are {KNOWN}"),
    ("comparison: {change_from: granite}",
     f"comparison.change_from = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("comparison: {change_to: granite}",
     f"comparison.change_to = 'granite': unknown surface 'granite'; valid names are {KNOWN}"),
    ("comparison: {unseen: [thin_cardboard, granite]}",
     f"comparison.unseen = ['thin_cardboard', 'granite']: unknown surface 'granite'; valid names are "
     f"{KNOWN}"),
])
def test_an_unknown_surface_is_named_with_its_key(tmp_path, yaml, message):
    from ttnpb.experiments.reproduce import PRESETS, ReproduceConfig

    path = tmp_path / "bad.yaml"
    path.write_text(yaml + "\n")
    with pytest.raises(ConfigError) as error:
        ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])
    assert message in str(error.value) and "\n" not in str(error.value)


def test_a_known_surface_missing_from_the_training_set_still_says_so(tmp_path):
    from ttnpb.experiments.reproduce import PRESETS, ReproduceConfig

    path = tmp_path / "config.yaml"
    path.write_text("collect: {surfaces: [foam, paper]}\n")  # Desk, the Wrong PB, is not trained on
    with pytest.raises(ConfigError, match=r"control.wrong_surface = 'desk': the model must be trained on "
                                          r"it; collect.surfaces is \['foam', 'paper'\]"):
        ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])


def test_surface_files_and_curved_sheets_pass_the_name_check():
    from ttnpb.experiments.reproduce import CollectSettings, PBValueSettings

    collect = CollectSettings(surfaces=("foam", "desk@cylinder", "examples/surfaces/rubber_mat.yaml"))
    assert collect.surfaces[1] == "desk@cylinder"
    assert PBValueSettings(unseen=("thin_cardboard", "mat.yml")).unseen[1] == "mat.yml"


def test_reproduce_names_the_unknown_surface_in_one_line_and_creates_nothing(tmp_path, run_cli):
    config = tmp_path / "bad.yaml"
    config.write_text("collect:\n  surfaces: [foam, granite]\n")
    out = tmp_path / "run"
    code, err = run_cli("reproduce", "--out", out, "--preset", "tiny", "--config", config,
                        "--no-progress")
    assert code == 2 and err == (f"ttnpb: error: {config}.collect: collect.surfaces = ['foam', 'granite']: "
                                 f"unknown surface 'granite'; valid names are {KNOWN}")
    assert "wrong_surface" not in err and not out.exists()


def test_a_missing_surface_file_fails_before_the_first_stage(tmp_path, run_cli):
    import dataclasses

    from ttnpb.experiments.reproduce import PRESETS, PBValueSettings, reproduce

    missing = tmp_path / "no_such_mat.yaml"
    config = dataclasses.replace(PRESETS["tiny"], pb_value=PBValueSettings(steps=60, unseen=(str(missing),)))
    with pytest.raises(ConfigError, match=r"^pb_value.unseen: .*no_such_mat.yaml: cannot read"):
        reproduce(tmp_path / "run", config, log=lambda line: None)
    assert not (tmp_path / "run").exists()
    yaml = tmp_path / "config.yaml"
    yaml.write_text(f"pb_value:\n  unseen: ['{missing}']\n")
    code, err = run_cli("reproduce", "--out", tmp_path / "run", "--preset", "tiny", "--config", yaml,
                        "--no-progress")  # one line: no "finished stages are kept" before any stage
    assert code == 2 and err.startswith(f"ttnpb: error: pb_value.unseen: {missing}: cannot read")
    assert not (tmp_path / "run").exists()


# --- 3. ttnpb evaluate refused before its run -------------------------------------------------------


def test_a_baseline_with_pbs_is_refused_before_out_is_made(run_cli, tmp_path, model_file, dataset):
    out = tmp_path / "new" / "eval"
    code, err = run_cli("evaluate", model_file, dataset, "--no-pb-model", model_file, "--out", out,
                        "--no-progress")
    assert code == 2 and err == "ttnpb: error: the no-PB baseline model was trained with PBs (use_pb is true)"
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("seeds", ["1", "2"])
def test_a_dataset_of_other_trials_is_refused_before_any_training(run_cli, tmp_path, model_file, seeds):
    other = write_dataset(tmp_path / "other.h5", make_trials(steps=60)[2:4])  # trial_002, trial_003
    out = tmp_path / "eval"
    start = time.monotonic()
    code, err = run_cli("evaluate", model_file, other, "--seeds", seeds, "--workers", "1",
                        "--out", out, "--no-progress")
    assert code == 2 and err == ("ttnpb: error: dataset: the model was trained on trials ['trial_000', "
                                 "'trial_001'] that the dataset lacks")
    assert not out.exists() and time.monotonic() - start < 30  # before: both networks of seed 1 trained


@pytest.mark.parametrize(("argv", "message"), [
    (("MODEL", "MISSING"), "MISSING: no such file"),
    (("MISSING", "DATA"), "MISSING: no such model file"),
    (("MODEL", "DATA", "--no-pb-model", "MISSING"), "MISSING: no such model file"),
    (("MODEL", "DATA", "--horizon", "1000"), "horizon = 1000: longer than the longest held-out part"),
    (("MODEL", "DATA", "--short-history", "1000"), "short_history = 1000: longer than the longest trial"),
])
def test_evaluate_refusals_leave_no_folder(run_cli, tmp_path, model_file, dataset, argv, message):
    missing = tmp_path / "missing.pt"
    names = {"MODEL": model_file, "DATA": dataset, "MISSING": missing}
    out = tmp_path / "a" / "b"
    code, err = run_cli("evaluate", *[names.get(a, a) for a in argv], "--out", out, "--no-progress")
    assert code == 2 and err.startswith("ttnpb: error: " + message.replace("MISSING", str(missing)))
    assert not (tmp_path / "a").exists()


def test_an_out_that_is_a_file_is_refused_and_kept(run_cli, tmp_path, model_file, dataset):
    out = tmp_path / "eval"
    out.write_text("mine")
    code, err = run_cli("evaluate", model_file, dataset, "--out", out, "--no-progress")
    assert code == 2 and err == f"ttnpb: error: --out {out}: is a file, where a folder is needed"
    assert out.read_text() == "mine"


def test_only_the_empty_folders_a_failed_command_made_are_removed(tmp_path):
    from ttnpb.commands.model import removed_if_it_fails

    with pytest.raises(RuntimeError), removed_if_it_fails(tmp_path / "a" / "b" / "c"):
        (tmp_path / "a" / "b" / "c").mkdir(parents=True)
        raise RuntimeError("refused")
    assert not (tmp_path / "a").exists()
    with pytest.raises(RuntimeError), removed_if_it_fails(tmp_path / "a" / "b"):
        (tmp_path / "a" / "b").mkdir(parents=True)
        (tmp_path / "a" / "b" / "no_pb_model.pt").write_text("work")  # what a run wrote is kept
        raise RuntimeError("failed later")
    assert (tmp_path / "a" / "b" / "no_pb_model.pt").read_text() == "work"
    existing = tmp_path / "kept"
    existing.mkdir()
    with pytest.raises(RuntimeError), removed_if_it_fails(existing):
        raise RuntimeError("refused")
    assert existing.is_dir()  # it was there before: never removed


def test_a_change_of_surface_to_the_same_surface_is_refused(tmp_path):
    from ttnpb.experiments.reproduce import PRESETS, ReproduceConfig

    path = tmp_path / "same.yaml"
    path.write_text("recognition: {change_from: foam, change_to: foam}\n")
    with pytest.raises(ConfigError) as error:
        ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])
    assert str(error.value).endswith("recognition.change_to = 'foam': must differ from "
                                     "recognition.change_from")

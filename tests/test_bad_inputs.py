"""Bad inputs that used to end in a traceback, a misleading success or a stray file: each now gives one
clear line through the command line (exit 2, or exit 1 where a check failed) and leaves nothing behind."""

from __future__ import annotations

import json
import re
import shutil
import sys
import textwrap

import h5py
import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb import cli
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.planning.tasks import TaskError, load_task


@pytest.fixture
def partial_surface(tmp_path):
    path = tmp_path / "half.yaml"
    path.write_text("friction: 0.5\n")  # a surface needs its softness too
    return path


def test_a_surface_missing_required_fields_in_sim(run_cli, tmp_path, partial_surface):
    code, err = run_cli("sim", "--surface", partial_surface, "--steps", "2", "--out", tmp_path / "r")
    assert code == 2 and f"{partial_surface}: missing required key(s) ['compliant_depth', 'timeconst']" in err


def test_a_surface_missing_required_fields_in_surfaces_extra(run_cli, partial_surface):
    code, err = run_cli("surfaces", "--extra", partial_surface, "--steps", "2")
    assert code == 2 and "missing required key(s) ['compliant_depth', 'timeconst']" in err


def test_a_surface_missing_required_fields_in_collect(run_cli, tmp_path, partial_surface):
    out = tmp_path / "c.h5"
    code, err = run_cli("collect", "--surfaces", partial_surface, "--steps", "2", "--out", out,
                        "--no-progress")
    assert code == 2 and "missing required key(s)" in err and not out.exists()


def test_a_network_config_with_a_negative_size(run_cli, tmp_path):
    data = write_dataset(tmp_path / "train.h5", make_trials(steps=20))
    config = tmp_path / "train.yaml"
    config.write_text("network:\n  n_pb: -2\n")
    code, err = run_cli("train", data, "--out", tmp_path / "m.pt", "--config", config)
    assert code == 2 and "network: n_pb = -2: expected an integer >= 1" in err
    assert not (tmp_path / "m.pt").exists()


def test_collect_on_hardware_without_a_config_leaves_no_file(run_cli, tmp_path):
    out = tmp_path / "hw.h5"
    code, err = run_cli("collect", "--backend", "mycobot", "--surfaces", "desk", "--steps", "2",
                        "--out", out, "--yes", "--no-progress")
    assert code == 2 and "needs a hardware config (--config hw.yaml)" in err
    assert not out.exists()  # so the corrected command does not meet "already exists"
    bad = tmp_path / "hw.yaml"
    bad.write_text("robot: {speed: 500}\n")
    code, err = run_cli("collect", "--backend", "mycobot", "--surfaces", "desk", "--steps", "2",
                        "--out", out, "--yes", "--config", bad)
    assert code == 2 and "robot.speed = 500" in err and not out.exists()




def test_a_task_that_is_not_a_loss_fails_before_the_run(run_cli, tmp_path, model_file):
    out = tmp_path / "run"
    code, err = run_cli("control", "--model", model_file, "--task", "json:dumps", "--surface", "desk",
                        "--steps", "3", "--out", out, "--no-progress")
    assert code == 2 and "task 'json:dumps': a trial call loss(" in err and "dumps() takes" in err
    assert not out.exists()  # nothing ran


@pytest.fixture
def task_modules(tmp_path, monkeypatch):
    (tmp_path / "broken_syntax.py").write_text("def loss(f, u):\n    return f.sum(\n")
    (tmp_path / "raises_at_import.py").write_text(textwrap.dedent("""\
        import math
        SCALE = math.sqrt(-1)

        def loss(f, u):
            return f.sum()
        """))
    (tmp_path / "exits_at_import.py").write_text("import sys\nsys.exit(0)\n")
    (tmp_path / "bad_task.py").write_text(textwrap.dedent("""\
        from ttnpb.planning.tasks import Task

        def loss(f, u):
            return f.sum((1, 2, 3))

        TASK = Task(name="bad", loss=loss, key_input=7)
        """))
    (tmp_path / "late_task.py").write_text(textwrap.dedent("""\
        from ttnpb.planning.tasks import Task

        CALLS = {"frame": 0, "evaluate": 0}

        def loss(f, u):
            if f.shape[:2] == (1, 1):  # the loss of a measured frame, once per step
                CALLS["frame"] += 1
                if CALLS["frame"] > 4:
                    raise RuntimeError("boom in a late frame")
            return f.pow(2).mean((1, 2, 3))

        def late_nan(frame):
            CALLS["evaluate"] += 1  # the trial call, then once per step
            return float("nan") if CALLS["evaluate"] > 4 else 0.0

        RAISES = Task(name="raises", loss=lambda f, u: f.pow(2).mean((1, 2, 3)) * 0 + loss(f, u))
        NAN = Task(name="late_nan", loss=lambda f, u: f.pow(2).mean((1, 2, 3)), evaluate_fn=late_nan)
        """))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    for name in ("broken_syntax", "raises_at_import", "exits_at_import", "bad_task", "late_task"):
        sys.modules.pop(name, None)


def test_a_task_module_that_fails_to_import_names_the_module_and_the_users_line(task_modules):
    with pytest.raises(TaskError, match=r"module 'broken_syntax' has a syntax error at .*broken_syntax.py:2"):
        load_task("broken_syntax:loss")
    with pytest.raises(TaskError) as raised:
        load_task("raises_at_import:loss")
    message = str(raised.value)
    assert "importing module 'raises_at_import' failed at" in message
    assert "raises_at_import.py:2 (SCALE = math.sqrt(-1)): ValueError: math domain error" in message


def test_a_task_that_exits_or_builds_a_bad_task_is_a_task_error_at_the_users_line(task_modules):
    with pytest.raises(TaskError, match=r"task 'sys:exit': exit\(\) failed: SystemExit"):
        load_task("sys:exit")
    with pytest.raises(TaskError, match=r"importing module 'exits_at_import' failed at "
                                        r".*exits_at_import.py:2 \(sys.exit\(0\)\): SystemExit: 0"):
        load_task("exits_at_import:loss")
    with pytest.raises(TaskError, match=r"failed at .*bad_task.py:6 \(TASK = Task\(.*key_input = 7"):
        load_task("bad_task:TASK")


def test_sys_exit_as_a_task_is_refused_from_the_command_line(run_cli, tmp_path, model_file):
    code, err = run_cli("control", "--model", model_file, "--task", "sys:exit",
                        "--surface", "desk", "--steps", "3", "--out", tmp_path / "run", "--no-progress")
    assert code == 2 and err.startswith("ttnpb: error: task 'sys:exit': exit() failed: SystemExit")


@pytest.mark.parametrize(("task", "message"), [
    ("late_task:RAISES", r"task 'raises': its (?:loss|evaluation) failed at .*late_task.py:9 "
                         r"\(raise RuntimeError\(\"boom in a late frame\"\)\): "
                         r"RuntimeError: boom in a late frame \(at step (\d+)\)$"),
    ("late_task:NAN", r"task 'late_nan': its evaluation of the measured frame is nan, expected a finite "
                      r"number \(at step (\d+)\)$"),
])
def test_a_task_that_fails_during_the_run_is_one_line_naming_the_step(run_cli, tmp_path, model_file,
                                                                      task_modules, task, message):
    out = tmp_path / "run"
    code, err = run_cli("control", "--model", model_file, "--task", task, "--surface", "desk",
                        "--steps", "5", "--out", out, "--no-progress")
    match = re.match("ttnpb: error: " + message, err)
    assert code == 2 and match and int(match[1]) > 0, err  # during the run, not in the trial call
    summary = json.loads((out / "control.json").read_text())
    assert summary["stopped"].startswith("failed: ") and re.search(message, summary["stopped"])


def test_a_task_module_that_fails_to_import_from_the_command_line(run_cli, tmp_path, model_file,
                                                                  task_modules):
    code, err = run_cli("control", "--model", model_file, "--task", "raises_at_import:loss",
                        "--surface", "desk", "--steps", "3", "--out", tmp_path / "run", "--no-progress")
    assert code == 2 and "raises_at_import.py:2" in err


@pytest.fixture
def small_dataset(tmp_path):
    return write_dataset(tmp_path / "ok.h5", make_trials(steps=20)[:2])


def test_data_info_reports_a_file_that_fails_validation(capsys, tmp_path, small_dataset):
    with_nan = tmp_path / "nan.h5"
    shutil.copy(small_dataset, with_nan)
    with h5py.File(with_nan, "r+") as f:
        f["data/trial_000/obs/forces"][3, 5, 2] = np.nan
    flipped = tmp_path / "flipped.h5"
    shutil.copy(small_dataset, flipped)
    with h5py.File(flipped, "r") as f:
        chunk = f["data/trial_001/obs/forces"].id.get_chunk_info(0)
    data = bytearray(flipped.read_bytes())
    data[chunk.byte_offset + 100] ^= 0x01  # one bit of a stored force chunk
    flipped.write_bytes(bytes(data))

    assert cli.main(["data", "info", str(small_dataset)]) == 0
    capsys.readouterr()
    for path, problem in ((with_nan, "NaN or inf at step 3"), (flipped, "the file is corrupt")):
        code = cli.main(["data", "info", str(path)])
        captured = capsys.readouterr()
        assert code == 1 and "trial_000" in captured.out  # the table, then the verdict
        assert "fails validation" in captured.err and problem in captured.err
        assert f"ttnpb data validate {path}" in captured.err


def test_a_refused_model_file_never_suggests_unsafe_loading(run_cli, tmp_path):
    class Payload:
        def __reduce__(self):
            return (print, ("this would run",))

    evil = tmp_path / "evil.pt"
    torch.save({"state_dict": Payload()}, evil)
    code, err = run_cli("control", "--model", evil, "--out", tmp_path / "run", "--steps", "1")
    assert code == 2 and "holds Python objects other than tensors" in err and "names print" in err
    assert "weights_only" not in err and "trust" not in err


def test_a_scalar_config_error_has_no_index(run_cli, tmp_path):
    config = tmp_path / "sim.yaml"
    config.write_text("control_period: -0.2\n")
    code, err = run_cli("sim", "--sim-config", config, "--steps", "2", "--out", tmp_path / "r")
    assert code == 2 and "control_period = -0.2: expected a number > 0.0" in err and "[0]" not in err


# -- a config flag the chosen backend would not read --------------------------------------------------


@pytest.fixture
def hw_yaml(tmp_path):
    path = tmp_path / "hw.yaml"
    path.write_text("robot: {port: /dev/ttyUSB0}\n")
    return path


def test_a_hardware_config_with_the_simulator_is_refused_not_ignored(run_cli, tmp_path, model_file, hw_yaml):
    out = tmp_path / "c.h5"
    code, err = run_cli("collect", "--surfaces", "desk", "--steps", "2", "--out", out, "--config",
                        hw_yaml, "--no-progress")
    assert code == 2 and f"--config {hw_yaml}: a hardware config is read by --backend mycobot only" in err
    assert not out.exists()
    for command in (("control", "--task", "1"), ("recognize",)):
        run = tmp_path / command[0]
        code, err = run_cli(*command, "--model", model_file, "--surface", "desk", "--steps", "2",
                            "--out", run, "--config", hw_yaml, "--no-progress")
        assert code == 2 and "the simulator's parameters go in --sim-config" in err, command
        assert not run.exists()  # nothing ran


def test_simulator_parameters_with_the_real_arm_are_refused_before_it_moves(run_cli, tmp_path, model_file,
                                                                              hw_yaml):
    sim_yaml = tmp_path / "sim.yaml"
    sim_yaml.write_text("physics_timestep: 0.002\n")
    run = tmp_path / "run"
    code, err = run_cli("control", "--model", model_file, "--task", "1", "--surface", "desk",
                        "--steps", "2", "--out", run, "--backend", "mycobot", "--config", hw_yaml,
                        "--sim-config", sim_yaml, "--no-progress")
    assert code == 2 and f"--sim-config {sim_yaml}: simulator parameters are read by --backend sim" in err
    assert not run.exists()
    out = tmp_path / "hw.h5"
    code, err = run_cli("collect", "--backend", "mycobot", "--surfaces", "desk", "--steps", "2",
                        "--out", out, "--yes", "--config", hw_yaml, "--sim-config", sim_yaml)
    assert code == 2 and "--backend mycobot takes its hardware config from --config" in err
    assert not out.exists()


def test_a_study_on_the_real_arm_is_refused_not_run_in_simulation(run_cli, tmp_path, model_file, hw_yaml):
    for command in (("control", "--study"), ("recognize", "--study"), ("recognize", "--compare")):
        out = tmp_path / "_".join(c.strip("-") for c in command)
        code, err = run_cli(*command, "--model", model_file, "--out", out, "--backend", "mycobot",
                            "--config", hw_yaml, "--no-progress")
        assert code == 2 and f"{command[1]} runs in the simulator only" in err, command
        assert not out.exists()


def test_settings_a_study_does_not_read_are_refused(run_cli, tmp_path, model_file):
    wipe_yaml = tmp_path / "wipe.yaml"
    wipe_yaml.write_text("controller: {}\n")
    code, err = run_cli("recognize", "--compare", "--model", model_file, "--out", tmp_path / "cmp",
                        "--wipe-config", wipe_yaml, "--no-progress")
    assert code == 2 and f"--wipe-config {wipe_yaml}: --compare (it runs the simulator's default" in err
    code, err = run_cli("recognize", "--study", "--model", model_file, "--out", tmp_path / "study",
                        "--shape", "cylinder", "--no-progress")
    assert code == 2 and "--shape cylinder: --study (it runs on flat surfaces) does not read it" in err
    assert not (tmp_path / "cmp").exists() and not (tmp_path / "study").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (("control", "--task", "1", "--seeds", "2"),
     "--seeds 2: a single run (without --study) does not read it"),
    (("control", "--task", "1", "--controllers", "basic"),
     "--controllers basic: a single run (without --study)"),
    (("control", "--task", "1", "--workers", "2"), "--workers 2: a single run (without --study) runs in this "
     "process and does not read it"),
    (("control", "--task", "1", "--ray"), "--ray: a single run (without --study) runs in this process"),
    (("control", "--study", "--task", "2"), "--task 2: --study (it runs each of --tasks with each of "
     "--controllers) does not read it"),
    (("control", "--study", "--pb", "desk"), "--pb desk: --study"),
    (("control", "--task", "1", "--pb", "desk", "--estimator", "paper"), "--estimator paper: a run with the "
     "fixed PB desk (the estimator is for --pb online) does not read it"),
    (("control", "--task", "1", "--pb", "basic", "--encoder", "e.pt"), "--encoder e.pt: a run with the fixed "
     "PB basic"),
    (("control", "--task", "1", "--pb", "online", "--estimator", "paper", "--refine-center", "window"),
     "--refine-center window: a run with the paper estimator does not read it"),
    (("control", "--study", "--controllers", "adaptive", "--change-null", "center"), "--change-null center: "
     "--study with the paper estimator does not read it"),
    (("control", "--task", "1", "--pb", "online", "--estimator", "encoder", "--refine-center", "buffer"),
     "--refine-center buffer: a run with the encoder estimator does not read it"),
    (("control", "--study", "--controllers", "basic,correct", "--estimator", "paper"),
     "--estimator paper: --study with --controllers basic,correct (no adaptive"),
    (("control", "--task", "1", "--pb", "basic", "--horizon", "8"),
     "--horizon 8: a Basic run (--pb basic runs no MPC) does not read it"),
    (("control", "--study", "--controllers", "basic", "--gamma-max", "0.5"),
     "--gamma-max 0.5: --study with --controllers basic (Basic runs no MPC) does not read it"),
    (("recognize", "--seeds", "3"),
     "--seeds 3: a single run (without --study or --compare) does not read it"),
    (("recognize", "--change", "desk:foam"),
     "--change desk:foam: a single run (without --study or --compare)"),
    (("recognize", "--unseen", "cork_board"), "--unseen cork_board: a single run"),
    (("recognize", "--workers", "2"), "--workers 2: a single run (without --study or --compare) runs in this "
     "process"),
    (("recognize", "--estimator", "paper", "--confirm-change", "none"), "--confirm-change none: a run with "
     "the paper estimator does not read it"),
    (("recognize", "--estimator", "encoder", "--lr", "0.01"), "--lr 0.01: a run with the encoder estimator "
     "does not read it"),
    (("recognize", "--compare", "--estimators", "encoder", "--momentum", "0.5"), "--momentum 0.5: --compare "
     "of encoder does not read it"),
    (("recognize", "--compare", "--surface", "desk"), "--surface desk: --compare (it runs the estimators of "
     "--estimators on the same runs) does not read it"),
    (("recognize", "--compare", "--estimator", "hybrid"), "--estimator hybrid: --compare"),
    (("recognize", "--compare", "--sigma", "small"), "--sigma small: --compare"),
    (("recognize", "--compare", "--estimators", "paper", "--change-null", "center"), "--change-null center: "
     "--compare of paper does not read it"),
    (("recognize", "--compare", "--ray"), "--ray: --compare runs its runs in --workers local processes"),
    (("recognize", "--study", "--surface", "desk"), "--surface desk: --study (it runs each of --surfaces"),
    (("recognize", "--study", "--constant-steps", "50"), "--constant-steps 50: --study"),
    (("recognize", "--study", "--change-to", "foam"), "--change-to foam: --study"),
    (("recognize", "--study", "--refine-radius-from", "scatter"), "--refine-radius-from scatter: --study "
     "with the paper estimator"),
])
def test_a_flag_the_mode_does_not_read_is_refused_not_left_unread(run_cli, tmp_path, model_file, argv,
                                                                  message):
    out = tmp_path / "out"
    code, err = run_cli(*argv, "--model", model_file, "--out", out, "--steps", "2", "--no-progress")
    assert code == 2 and message in err and "drop it" in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv", [("control", "--task", "1", "--pb", "online"), ("recognize",),
                                  ("recognize", "--estimator", "hybrid"),
                                  ("control", "--study", "--controllers", "adaptive")])
def test_an_encoder_file_that_does_not_exist_is_refused(run_cli, tmp_path, model_file, argv):
    out = tmp_path / "out"
    code, err = run_cli(*argv, "--encoder", tmp_path / "nope.pt", "--model", model_file, "--out", out,
                        "--steps", "2", "--no-progress")
    assert code == 2 and err == f"ttnpb: error: --encoder {tmp_path / 'nope.pt'}: no such file (an encoder " \
                                "from ttnpb train-encoder)"
    assert not out.exists()


@pytest.mark.parametrize("argv", [("recognize", "--estimator", "paper"),
                                  ("control", "--task", "1", "--pb", "online", "--estimator", "paper"),
                                  ("recognize", "--study")])
def test_an_encoder_the_paper_estimator_does_not_read_is_refused(run_cli, tmp_path, model_file, argv):
    out = tmp_path / "out"
    code, err = run_cli(*argv, "--encoder", model_file, "--model", model_file, "--out", out,
                        "--steps", "2", "--no-progress")
    assert code == 2 and f"--encoder {model_file}: " in err and "paper estimator does not read it" in err, err
    assert not out.exists()


@pytest.mark.parametrize(("flags", "message"), [
    (("--horizon", "0"), "--horizon = 0: expected a positive integer"),
    (("--iterations", "-2"), "--iterations = -2: expected a positive integer"),
    (("--gamma-max", "-1"), "planner.gamma_max = -1.0: expected a positive number"),
])
def test_bad_planner_settings_are_refused_before_the_run(run_cli, tmp_path, model_file, flags, message):
    code, err = run_cli("control", "--model", model_file, "--surface", "desk", "--steps", "2",
                        *flags, "--out", tmp_path / "c", "--no-progress")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "c").exists()


def test_the_planner_settings_a_run_used_are_recorded(tmp_path, model_file):
    code = cli.main(["control", "--model", str(model_file), "--surface", "desk", "--steps", "2",
                     "--horizon", "2", "--iterations", "1", "--out", str(tmp_path / "c"), "--no-progress"])
    summary = json.loads((tmp_path / "c" / "control.json").read_text())
    assert code == 0 and summary["planner"]["horizon"] == 2 and summary["planner"]["iterations"] == 1
    assert summary["planner"]["gamma_max"] == 0.1  # the rest stay the paper's
    code = cli.main(["control", "--model", str(model_file), "--surface", "desk", "--steps", "2",
                     "--pb", "basic", "--out", str(tmp_path / "b"), "--no-progress"])
    assert code == 0 and json.loads((tmp_path / "b" / "control.json").read_text())["planner"] is None


def test_each_mode_still_runs_with_the_flags_it_reads_left_out(capsys, tmp_path, model_file):
    """The defaults the parser leaves to the mode are filled in: a plain single run of each command runs."""
    code = cli.main(["control", "--model", str(model_file), "--surface", "desk", "--steps", "2",
                     "--out", str(tmp_path / "c"), "--no-progress"])
    assert code == 0 and '"task": "task1"' in (tmp_path / "c" / "control.json").read_text()
    code = cli.main(["recognize", "--model", str(model_file), "--steps", "2", "--out", str(tmp_path / "r"),
                     "--no-progress"])
    summary = (tmp_path / "r" / "recognition.json").read_text()
    assert code == 0 and '"surface": "thin_cardboard"' in summary and '"seed": 0' in summary


def test_an_out_path_that_cannot_be_made_is_one_line_naming_it(run_cli, tmp_path, model_file):
    in_the_way = tmp_path / "a_file"
    in_the_way.write_text("")
    data = write_dataset(tmp_path / "train.h5", make_trials(steps=60)[:2])
    code, err = run_cli("train", data, "--out", in_the_way / "m.pt", "--epochs", "1")
    assert code == 2 and err.startswith(f"ttnpb: error: {in_the_way}") and "Not a directory" in err
    code, err = run_cli("control", "--model", model_file, "--surface", "desk", "--task", "1",
                        "--steps", "2", "--out", in_the_way / "run", "--no-progress")
    assert code == 2 and f"{in_the_way / 'run'}: Not a directory" in err
    code, err = run_cli("control", "--model", model_file, "--surface", "desk", "--task", "1",
                        "--steps", "2", "--out", in_the_way, "--no-progress")
    assert code == 2 and err == f"ttnpb: error: {in_the_way}: is a file, where a folder is needed"


@pytest.mark.parametrize("command", [
    ("train", "DATA", "--epochs", "1"),
    ("train-encoder", "MODEL", "DATA", "--iterations", "1", "--no-progress"),
    ("fit-pb", "DATA", "--model", "MODEL"),
])
def test_an_output_file_over_an_input_or_a_folder_is_refused_before_any_work(run_cli, tmp_path, model_file,
                                                                             command):
    """Written at the end, the output would destroy the file the command read, or fail on a folder after the
    whole training; each is refused first, and the inputs are left as they were."""
    data = write_dataset(tmp_path / "train.h5", make_trials(steps=60)[:2])
    inputs = {"DATA": data, "MODEL": model_file}
    argv = [inputs.get(a, a) for a in command]
    before = {path: path.read_bytes() for path in inputs.values()}
    for name, path in inputs.items():
        if name in command:
            code, err = run_cli(*argv, "--out", path)
            assert code == 2 and err == (f"ttnpb: error: --out {path}: is the input file {path}, which "
                                         "writing it would destroy; choose another --out")
    folder = tmp_path / "a_folder"
    folder.mkdir()
    code, err = run_cli(*argv, "--out", folder)
    assert code == 2 and err == f"ttnpb: error: --out {folder}: is a folder, where a file is needed"
    assert {path: path.read_bytes() for path in inputs.values()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_folder", "train.h5", "ttnpb.pt"]


def test_a_run_no_longer_than_its_warmup_says_which_steps_e_ave_averages(capsys, tmp_path, model_file):
    code = cli.main(["control", "--model", str(model_file), "--surface", "desk", "--task", "1",
                     "--steps", "3", "--warmup", "10", "--out", str(tmp_path / "run"), "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0
    assert "(mean of E over all 3 steps: the run is not longer than the warm-up of 10)" in printed
    assert "steps 10..2" not in printed


SEEDED_COMMANDS = [
    ("sim", "--surface", "desk", "--steps", "2"),
    ("collect", "--surfaces", "desk", "--steps", "2", "--no-progress"),
    ("train", "DATA", "--epochs", "1"),
    ("train-encoder", "MODEL", "DATA"),
    ("recognize", "--model", "MODEL", "--steps", "2", "--no-progress"),
    ("control", "--model", "MODEL", "--task", "1", "--steps", "2", "--no-progress"),
    ("control", "--model", "MODEL", "--study", "--seeds", "1", "--steps", "2", "--no-progress"),
    ("scan", "--points", "POINTS"),
    ("hw", "twin"),
]


# the twin runs until it is stopped: it gets the negative seed only, which numpy itself refuses, so that a
# missing check fails this test rather than hanging it
@pytest.mark.parametrize(("command", "seed"), [
    (command, seed) for command in SEEDED_COMMANDS for seed in ("-1", str(2**32))
    if command[0] != "hw" or seed == "-1"])
def test_a_seed_outside_its_range_is_one_line_before_anything_runs(run_cli, tmp_path, model_file, command,
                                                                   seed):
    """numpy refuses a negative seed only once a run has begun (a traceback), and an HDF5 attribute cannot
    hold one beyond int64: every command's --seed is checked first, nothing is written."""
    data = write_dataset(tmp_path / "train.h5", make_trials(steps=60)[:2])
    points = tmp_path / "points.npy"
    np.save(points, np.random.default_rng(0).uniform(0, 100, size=(200, 3)))
    names = {"MODEL": model_file, "DATA": data, "POINTS": points}
    out = tmp_path / ("out.h5" if command[0] == "collect" else "out.pt" if command[0] == "train" else "out")
    argv = [names.get(a, a) for a in command]
    code, err = run_cli(*argv, "--seed", seed, "--out", out)
    assert code == 2 and err == f"ttnpb: error: --seed = {seed}: expected an integer from 0 to {2**32 - 1}"
    assert not out.exists()


@pytest.mark.parametrize("command", [
    ("control", "--model", "MODEL", "--study", "--steps", "2", "--no-progress"),
    ("recognize", "--model", "MODEL", "--study", "--steps", "2", "--no-progress"),
    ("recognize", "--model", "MODEL", "--compare", "--steps", "2", "--no-progress"),
    ("evaluate", "MODEL", "DATA"),
])
def test_a_study_of_no_seeds_is_refused_not_run_into_an_empty_table(run_cli, tmp_path, model_file, command):
    data = write_dataset(tmp_path / "train.h5", make_trials(steps=60)[:2])
    out = tmp_path / "out"
    argv = [{"MODEL": model_file, "DATA": data}.get(a, a) for a in command]
    code, err = run_cli(*argv, "--seeds", "0", "--out", out)
    assert code == 2 and err == "ttnpb: error: --seeds = 0: expected a positive integer"
    assert not out.exists()


def test_the_studies_refuse_no_seeds_from_python_too(model_file, tmp_path):
    from ttnpb.experiments.control import run_control_study
    from ttnpb.experiments.recognition import RecognitionError, run_recognition_study
    from ttnpb.planning.policies import ControllerError

    with pytest.raises(ControllerError, match=r"seeds = 0: expected a positive integer"):
        run_control_study(model_file, "foam", tmp_path / "c", seeds=0)
    with pytest.raises(RecognitionError, match=r"first_seed = -2: expected an integer from 0"):
        run_recognition_study(model_file, tmp_path / "r", first_seed=-2)
    assert not (tmp_path / "c").exists() and not (tmp_path / "r").exists()


@pytest.mark.parametrize(("flags", "message"), [
    (("--change-at", "1"), "--change-at 1: a run without --change-to (no surface to change to) does not read "
     "it; drop it"),
    (("--change-to", "foam", "--change-at", "4"), "--change-at = 4: expected a step from 1 to 3, inside the "
     "run of 4 steps"),
    (("--change-to", "foam", "--change-at", "0"), "--change-at = 0: expected a step from 1 to 3"),
    (("--change-to", "foam", "--steps", "1"), "--change-at (by default half of --steps) = 0: a change of "
     "surface needs a run of at least 2 steps (this one has 1)"),
])
def test_a_change_of_surface_outside_the_run_is_refused_not_recorded(run_cli, tmp_path, model_file, flags,
                                                                     message):
    """Before, a change after the run's end (or with no surface to change to) ran and recorded a change of
    surface that never happened."""
    out = tmp_path / "out"
    steps = () if "--steps" in flags else ("--steps", "4")
    code, err = run_cli("recognize", "--model", model_file, "--surface", "desk", *steps, *flags,
                        "--out", out, "--no-progress")
    assert code == 2 and message in err, err
    assert not out.exists()


def test_a_change_of_surface_is_checked_against_the_run_in_python(model_file):
    from ttnpb.experiments.recognition import RecognitionError, run_recognitions
    from ttnpb.model.checkpoint import load_model

    model = load_model(model_file)
    with pytest.raises(RecognitionError, match=r"change_at = 5: expected a step from 1 to 4"):
        run_recognitions(model, "desk", 5, change_to="foam", change_at=5)
    with pytest.raises(RecognitionError, match=r"change_at = None: expected a step"):
        run_recognitions(model, "desk", 5, change_to="foam")  # before: ran on desk, recorded a change at 0
    with pytest.raises(RecognitionError, match=r"change_at = 2: no change_to surface"):
        run_recognitions(model, "desk", 5, change_at=2)
    run, = run_recognitions(model, "desk", 3, change_to="foam", change_at=2)
    assert run.change == {"to": "foam", "at": 2}


def test_seeds_in_config_files_are_checked_as_on_the_command_line():
    from ttnpb.config import ConfigError, from_dict
    from ttnpb.model.encoder import EncoderConfig

    with pytest.raises(ConfigError, match=r"training.seed = -3: expected an integer from 0 to 4294967295"):
        from_dict(TrainConfig, {"seed": -3})
    with pytest.raises(ConfigError, match=r"encoder.seed = 4294967296: expected an integer from 0"):
        EncoderConfig(seed=2**32)
    assert TrainConfig(seed=np.int64(7)).seed == 7 and from_dict(TrainConfig, {"seed": 7}).seed == 7


@pytest.mark.parametrize(("make", "message"), [
    (lambda: TrainConfig(batch="32"), "training.batch = '32': expected an integer"),
    (lambda: TrainConfig(window=2.5), "training.window = 2.5: expected an integer"),
    (lambda: TrainConfig(use_pb="no"), "training.use_pb = 'no': expected true or false"),
    (lambda: TrainConfig(lr="1e-3"), "training.lr = '1e-3': expected a number"),
    (lambda: TrainConfig(pb_lr="fast"), "training.pb_lr = 'fast': expected a number or null"),
    (lambda: NetworkConfig(encoder_units=(100, "x", 20)),
     "network.encoder_units = (100, 'x', 20): expected a list of integers"),
    # NaN and inf, which a config file's `.nan` / `.inf` cannot pass either
    (lambda: TrainConfig(lr=float("nan")), "training.lr = nan: expected a finite number"),
    (lambda: TrainConfig(pb_lr=float("inf")), "training.pb_lr = inf: expected a finite number or null"),
])
def test_a_config_built_in_python_checks_its_field_types_as_a_file_does(make, message):
    """Before, TrainConfig(batch="32") failed inside its own range check with "'>' not supported between
    instances of 'str' and 'int'", and TrainConfig(window=2.5) was accepted and failed in training."""
    from ttnpb.config import ConfigError

    with pytest.raises(ConfigError) as err:
        make()
    assert str(err.value) == message


def test_every_config_checks_its_field_types():
    """Each config a user can build (or read from a file) refuses a value of the wrong type by name."""
    import dataclasses

    from ttnpb.config import ConfigError, WipeConfig
    from ttnpb.experiments.reproduce import ReproduceConfig
    from ttnpb.model.change import ChangeDetectorConfig
    from ttnpb.model.encoder import EncoderConfig
    from ttnpb.model.recognition import RecognitionConfig
    from ttnpb.planning.mpc import PlannerConfig
    from ttnpb.robot.mycobot.config import XelaConfig
    from ttnpb.sim.config import SimConfig

    configs = [TrainConfig(), NetworkConfig(), RecognitionConfig(), EncoderConfig(), ChangeDetectorConfig(),
               PlannerConfig(), XelaConfig(), SimConfig(), *(getattr(WipeConfig(), f.name)
                                                            for f in dataclasses.fields(WipeConfig)),
               *(getattr(ReproduceConfig(), name) for name in ("collect", "recognition", "control"))]
    checked_floats = 0
    for config in configs:
        field = next(f for f in dataclasses.fields(config) if f.type in ("int", "float"))
        with pytest.raises(ConfigError, match=rf"{field.name} = 'x': expected an? (integer|number)"):
            dataclasses.replace(config, **{field.name: "x"})
        if field.type == "float":  # and NaN or inf, which a file's `.nan` / `.inf` cannot pass either
            with pytest.raises(ConfigError, match=rf"{field.name} = inf: expected a finite number"):
                dataclasses.replace(config, **{field.name: float("inf")})
            checked_floats += 1
    assert checked_floats >= 3
    # numpy scalars and lists where a tuple is annotated are what Python callers pass: accepted
    assert PlannerConfig(horizon=np.int64(4), gamma_max=np.float32(0.1)).horizon == 4
    assert NetworkConfig(encoder_units=[100, 50, 20]).encoder_units == [100, 50, 20]


def test_a_run_refuses_steps_seeds_and_a_warmup_that_are_not_counts_before_the_arm_moves(model_file):
    from ttnpb.config import ConfigError
    from ttnpb.control.loop import ConstantInput, run_wipe
    from ttnpb.experiments.control import run_control
    from ttnpb.model.checkpoint import load_model
    from ttnpb.planning.policies import ControllerError
    from ttnpb.robot.factory import create_robot

    model = load_model(model_file)
    for kwargs, message in [({"steps": 0}, r"steps = 0: expected a positive integer"),
                            ({"steps": 2, "seed": -1}, r"seed = -1: expected an integer from 0"),
                            ({"steps": 2, "warmup": -1}, r"warmup = -1: expected an integer >= 0")]:
        with pytest.raises(ControllerError, match=message):  # before: "recorded no step" or numpy's error
            run_control(model, "foam", 1, **kwargs)
    with pytest.raises(ControllerError, match=r"^controller 'x': expected basic, correct"):  # not "--pb"
        run_control(model, "foam", 1, controller="x", steps=2)
    class Watched(ConstantInput):
        calls = 0

        def reset(self, obs):
            Watched.calls += 1
            super().reset(obs)

    with create_robot("sim", surface="desk") as robot:
        for steps in (0, -1, 2.5):  # before: 0 and -1 returned an empty run, 2.5 failed in range()
            with pytest.raises(ConfigError, match=rf"steps = {steps}: expected a positive integer"):
                run_wipe(robot, Watched(), steps)
    assert Watched.calls == 0  # refused before the trial started
    # the path of a model file is taken as the model it holds (before: AttributeError on a str)
    assert len(run_control(str(model_file), "foam", 1, steps=2, warmup=0).errors) == 2


def test_settings_objects_of_the_wrong_type_are_one_line_before_the_arm_moves(model_file):
    from ttnpb.config import ConfigError
    from ttnpb.experiments.control import run_control
    from ttnpb.planning.policies import ControllerError
    from ttnpb.robot.factory import create_robot

    for kwargs, error, message in [
            # {} was taken for the defaults, a dict with fields failed at its first attribute deep in the run
            ({"wipe_config": {}}, ControllerError, "wipe_config: expected a WipeConfig .*got dict"),
            ({"planner": {"horizon": 4}}, ConfigError, "planner config: expected a PlannerConfig .*got dict"),
            ({"controller": "online", "recognition": {"buffer_size": 4}}, ConfigError,
             "recognition config: expected a RecognitionConfig .*got dict"),
            ({"sim_config": {"arm": 1}}, ConfigError, "SimRobot config: expected a SimConfig .*got dict")]:
        with pytest.raises(error, match=f"^{message}"):
            run_control(model_file, "foam", 1, steps=2, **kwargs)
    with pytest.raises(ConfigError, match="SimRobot config: expected a SimConfig"):
        create_robot("sim", surface="foam", sim_config=5)
    # a bare loss function is a task, as docs/tasks.md says (before: "cannot import module '<function ...'")
    run = run_control(model_file, "foam", lambda forces, u: forces[..., 2].mean(dim=(1, 2)), steps=2,
                      warmup=0)
    assert run.task == "<lambda>" and len(run.errors) == 2


@pytest.mark.parametrize("action", ["twin", "check"])
@pytest.mark.parametrize("duration", ["nan", "inf", "-1"])
def test_a_hardware_duration_that_is_not_finite_seconds_is_refused(run_cli, tmp_path, action, duration):
    extra = ("--config", tmp_path / "hw.yaml") if action == "check" else ()
    code, err = run_cli("hw", action, "--duration", duration, *extra)
    assert code == 2 and err == (f"ttnpb: error: --duration = {float(duration)}: expected seconds >= 0 "
                                 "(0: until Ctrl-C)")


def test_a_named_encoder_that_does_not_exist_fails_where_it_loads_never_falls_back_to_paper(tmp_path,
                                                                                               model_file):
    from ttnpb.experiments.control import estimator_name, resolve_estimator
    from ttnpb.model.checkpoint import ModelFileError, load_model

    missing = tmp_path / "nope.pt"
    assert estimator_name(model_file, None, missing) == "hybrid"
    with pytest.raises(ModelFileError, match="nope.pt: no encoder for"):
        resolve_estimator(model_file, load_model(model_file), None, missing)

"""Command-line messages that say what is wrong: --compare's bad settings in one readable line, fit-pb on a
pending trial, hw twin --out given a folder, and the command an interrupted collect prints to resume,
which now parses to the settings of the run it continues."""

from __future__ import annotations

import argparse
import io
import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from model_data import make_trials
from ttnpb import cli
from ttnpb.data.collection import DEFAULT_FLUSH_INTERVAL, CollectionInterrupted
from ttnpb.data.dataset import DatasetWriter, TrialHeader
from ttnpb.sensor.layout import N_TAXELS

# --- recognize --compare: every bad setting named, each with its flag ------------------------------------

@pytest.mark.parametrize(("flags", "message"), [
    (("--estimators", "x,y"),
     "--compare: 'x' is not an estimator (paper, encoder, hybrid); 'y' is not an estimator (paper, encoder, "
     "hybrid)"),
    (("--estimators", "paper,bogus", "--constant-steps", "5", "--unseen-steps", "3"),
     "--compare: 'bogus' is not an estimator (paper, encoder, hybrid); --constant-steps 5: expected more "
     "than 20 (a run's first 20 steps, the approach, count no alarms); --unseen-steps 3: expected more than "
     "20 (a run's first 20 steps, the approach, count no alarms)"),
    (("--estimators", "paper", "--steps", "0", "--workers", "0", "--change", "desk"),
     "--compare: --steps 0: expected at least 1; --workers 0: expected at least 1; --change 'desk': "
     "expected FROM:TO, e.g. desk:foam"),
    (("--estimators", ","), "--compare: --estimators ',' names no estimator (paper, encoder, hybrid)"),
    (("--estimators", "paper,hybrid,paper"),
     "--compare: 'paper' is named 2 times (each estimator runs once)"),
    # a bad name is named before a flag that only some estimators read
    (("--estimators", "x", "--lr", "0.1"), "--compare: 'x' is not an estimator (paper, encoder, hybrid)"),
])
def test_compare_names_each_bad_setting_in_one_line(run_cli, tmp_path, model_file, flags, message):
    out = tmp_path / "cmp"
    code, err = run_cli("recognize", "--compare", "--model", model_file, "--out", out,
                        "--no-progress", *flags)
    assert code == 2 and err == f"ttnpb: error: {message}"
    assert not out.exists()


def test_compare_reads_the_estimator_names_of_the_model_package():
    from ttnpb.commands.recognize import add_estimator_arguments
    from ttnpb.model.recognition import ESTIMATORS

    parser = argparse.ArgumentParser()
    add_estimator_arguments(parser)
    choices = next(a.choices for a in parser._actions if a.dest == "estimator")
    assert tuple(choices) == ESTIMATORS


# --- fit-pb --trial on a trial the collection has not recorded yet ---------------------------------------

def dataset_with_unrecorded_trials(path, statuses: dict[str, tuple[int, str]]):
    """A dataset of generated trials, trial_<i> recorded for ``statuses[name][0]`` of its 30 steps and
    left with ``statuses[name][1]`` as its status."""
    trials = make_trials(steps=30)[:len(statuses)]
    headers = [TrialHeader(name=t.name, index=i, surface=t.surface, surface_params={}, sigma_name=f"s{i % 2}",
                           sigma=t.sigma, seed=i, steps_requested=30, backend="generated")
               for i, t in enumerate(trials)]
    root = {"backend": "generated", "split": "train", "collection_seed": 0, "steps_requested": 30,
            "wipe_config": ""}
    with DatasetWriter.create(path, headers, root, masks={"train": [t.name for t in trials]}) as writer:
        writer.start_recording()
        for trial in trials:
            n, status = statuses[trial.name]
            if n:
                writer.begin_segment(trial.name, 0, np.zeros((N_TAXELS, 3)))
                writer.append(trial.name, {
                    "obs/forces": trial.forces[:n], "obs/hand_position": trial.position[:n],
                    "obs/joint_angles": np.zeros((n, 6)), "obs/joint_targets": np.zeros((n, 6)),
                    "obs/true_pad_pose": np.full((n, 6), np.nan), "actions": trial.inputs[:n],
                    "pose_targets": np.zeros((n, 5)), "time": 0.2 * np.arange(n), "step": np.arange(n)})
            writer.set_status(trial.name, status)
    return path


def test_fit_pb_says_a_pending_trial_is_pending_not_missing(run_cli, tmp_path, model_file):
    data = dataset_with_unrecorded_trials(tmp_path / "d.h5", {
        "trial_000": (30, "complete"), "trial_001": (30, "complete"), "trial_002": (0, "pending")})
    code, err = run_cli("fit-pb", data, "--model", model_file, "--trial", "trial_002")
    assert code == 2 and err == (
        f"ttnpb: error: {data}: trial trial_002 is pending: its collection has not recorded it yet; resume "
        "the collection (ttnpb collect --resume, with the options it was collected with) to record it, or "
        "pick a finished trial: trial_000, trial_001")
    # a name that is not in the file is still "no trial", beside the pending one
    code, err = run_cli("fit-pb", data, "--model", model_file, "--trial", "trial_002", "--trial",
                        "trial_009")
    assert code == 2 and err.startswith(
        f"ttnpb: error: {data}: no trial trial_009; trial trial_002 is pending: its collection has not "
        "recorded it yet; resume the collection")
    code, err = run_cli("fit-pb", data, "--model", model_file, "--trial", "trial_009")
    assert code == 2 and err == f"ttnpb: error: {data}: no trial trial_009; it has trial_000, trial_001"


def test_fit_pb_names_the_status_of_an_unrecorded_trial_and_the_ones_recorded_in_part(run_cli, tmp_path,
                                                                                       model_file):
    data = dataset_with_unrecorded_trials(tmp_path / "d.h5", {
        "trial_000": (30, "complete"), "trial_001": (12, "interrupted"), "trial_002": (0, "interrupted"),
        "trial_003": (0, "pending")})
    code, err = run_cli("fit-pb", data, "--model", model_file, "--trial", "trial_002", "--trial",
                        "trial_003")
    assert code == 2 and err == (
        f"ttnpb: error: {data}: trial trial_002 has no recorded step (status interrupted); trial trial_003 "
        "is pending: its collection has not recorded it yet; resume the collection (ttnpb collect --resume, "
        "with the options it was collected with) to record them, or pick a finished trial: trial_000 "
        "(recorded in part: trial_001)")


def test_fit_pb_does_not_offer_a_resume_for_a_trial_the_safety_layer_ended(run_cli, tmp_path, model_file):
    data = dataset_with_unrecorded_trials(tmp_path / "d.h5", {
        "trial_000": (30, "complete"), "trial_001": (0, "stopped: max_total_force")})
    code, err = run_cli("fit-pb", data, "--model", model_file, "--trial", "trial_001")
    assert code == 2 and err == (
        f"ttnpb: error: {data}: trial trial_001 has no recorded step (status stopped: max_total_force); pick "
        "a finished trial: trial_000")


def test_fit_pb_says_which_fits_come_from_a_trial_recorded_in_part(capsys, tmp_path, model_file):
    data = dataset_with_unrecorded_trials(tmp_path / "d.h5", {
        "trial_000": (30, "complete"), "trial_001": (12, "interrupted")})
    out = tmp_path / "fits.json"
    assert cli.main(["fit-pb", str(data), "--model", str(model_file), "--out", str(out)]) == 0
    lines = {line.split(" ")[0]: line for line in capsys.readouterr().out.splitlines()}
    note = "a partial trial: 12 of its 30 steps recorded (status 'interrupted')"
    assert "partial" not in lines["trial_000"] and lines["trial_001"].endswith(f"; {note}")
    fits = {fit["recording"]: fit for fit in json.loads(out.read_text())["fits"]}
    assert "partial" not in fits["trial_000"] and fits["trial_001"]["transitions"] < 12
    assert fits["trial_001"]["partial"] == note


# --- hw twin --out: a file, never a folder or an input ---------------------------------------------------

@pytest.fixture
def no_twin(monkeypatch):
    """The twin must not start: the check comes first."""
    from ttnpb.twin import rig

    def refuse(*args, **kwargs):
        raise AssertionError("the twin started before --out was checked")

    monkeypatch.setattr(rig, "DigitalTwin", refuse)


def test_hw_twin_out_a_folder_is_refused_by_its_name(run_cli, tmp_path, no_twin):
    folder = tmp_path / "twin_dir"
    folder.mkdir()
    code, err = run_cli("hw", "twin", "--out", folder, "--duration", "0.1")
    assert code == 2 and err == (f"ttnpb: error: --out {folder}: is a folder, where the hw.yaml file to "
                                 f"write is needed (e.g. --out {folder / 'twin.yaml'})")
    assert list(folder.iterdir()) == [] and ".tmp" not in err


def test_hw_twin_out_onto_its_own_wipe_config_is_refused(run_cli, tmp_path, no_twin):
    wipe = tmp_path / "wipe.yaml"
    wipe.write_text("controller: {}\n")
    code, err = run_cli("hw", "twin", "--wipe-config", wipe, "--out", wipe, "--duration", "0.1")
    assert code == 2 and err == (f"ttnpb: error: --out {wipe}: is the input file {wipe}, which writing it "
                                 "would destroy; choose another --out")
    assert wipe.read_text() == "controller: {}\n"


@pytest.mark.parametrize(("argv", "example"), [
    (("hw", "twin", "--duration", "0.1"), "twin.yaml"),
    (("collect", "--backend", "sim", "--surfaces", "desk", "--steps", "5"), "dataset.h5"),
    (("train", "data.h5"), "ttnpb.pt"),
    (("train-encoder", "m.pt", "data.h5"), "ttnpb.encoder.pt"),
    (("fit-pb", "--model", "m.pt", "data.h5"), "fits.json"),
    (("data", "import", "folder"), "dataset.h5"),
])
def test_an_output_file_named_as_a_folder_is_refused_while_parsing(capsys, tmp_path, no_twin, argv, example):
    """``--out newdir/`` (a trailing separator) names a folder: refused before any work, where Path would
    have dropped the separator and written a file called ``newdir``."""
    folder = f"{tmp_path / 'newdir'}/"
    with pytest.raises(SystemExit) as stop:
        cli.main([*argv, "--out", folder])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert stop.value.code == 2
    assert last.endswith(f"argument --out: {folder!r} ends in '/', which names a folder; name the file to "
                         f"write, e.g. {folder}{example}")
    assert list(tmp_path.iterdir()) == []


# --- collect: the printed resume command runs the same collection ----------------------------------------

def printed_resume_command(stderr: str) -> str:
    lines = stderr.splitlines()
    return lines[lines.index("to continue, run:") + 1].strip()


def assert_resumes_the_same_collection(argv: list[str], command: str) -> dict:
    """Parse the printed command with ttnpb's own parser: the original's settings, with --resume (and
    without --overwrite, which would record the file afresh). Returns the parsed settings."""
    parser = cli.build_parser()
    words = shlex.split(command)
    assert words[:2] == ["ttnpb", "collect"] and words[-1] == "--resume"
    original, again = vars(parser.parse_args(argv)), vars(parser.parse_args(words[1:]))
    expected = {**original, "resume": True, "overwrite": False}
    assert again == expected
    return again


@pytest.fixture
def hw_files(tmp_path):
    hw = tmp_path / "my hw.yaml"  # a space: the command must quote it
    hw.write_text("robot: {}\n")
    wipe = tmp_path / "wipe.yaml"
    wipe.write_text("controller: {}\n")
    return hw, wipe


@pytest.mark.parametrize("extra", [
    ["--yes"],
    ["--yes", "--no-progress", "--flush-interval", "0.25", "--split", "real"],
    [],  # without --yes the original waited for Enter; so does the resumed one
])
def test_an_interrupted_hardware_collect_prints_a_command_that_parses_to_the_same_run(
        capsys, monkeypatch, tmp_path, hw_files, extra):
    from ttnpb.commands import data

    def interrupted(out, *args, **kwargs):
        raise CollectionInterrupted(Path(out), 5, 20)

    monkeypatch.setattr(data, "collect_dataset", interrupted)
    hw, wipe = hw_files
    argv = ["collect", "--backend", "mycobot", "--config", str(hw), "--wipe-config", str(wipe), "--surfaces",
            "desk,foam", "--sigmas", "large", "--steps", "20", "--seed", "3", "--out", str(tmp_path / "r.h5"),
            *extra]
    assert cli.main(argv) == 130
    command = printed_resume_command(capsys.readouterr().err)
    again = assert_resumes_the_same_collection(argv, command)
    assert again["yes"] is ("--yes" in extra)


def test_the_resume_command_of_a_hardware_collect_given_yes_reads_exactly(capsys, monkeypatch, tmp_path,
                                                                          hw_files):
    from ttnpb.commands import data

    def interrupted(out, *args, **kwargs):
        raise CollectionInterrupted(Path(out), 5, 20)

    monkeypatch.setattr(data, "collect_dataset", interrupted)
    hw, _ = hw_files
    out = tmp_path / "r.h5"
    assert cli.main(["collect", "--backend", "mycobot", "--config", str(hw), "--surfaces", "desk",
                     "--steps", "20", "--out", str(out), "--yes"]) == 130
    err = capsys.readouterr().err
    assert err.splitlines() == [
        f"ttnpb: interrupted: 5 of 20 steps are stored in {out}", "to continue, run:",
        f"  ttnpb collect --surfaces desk --sigmas both --steps 20 --seed 0 --out {out} --backend mycobot "
        f"--config '{hw}' --yes --resume"]


def test_a_simulated_collect_keeps_its_workers_and_drops_overwrite(capsys, monkeypatch, tmp_path):
    from ttnpb.commands import data

    def interrupted(out, *args, **kwargs):
        raise CollectionInterrupted(Path(out), 5, 20)

    monkeypatch.setattr(data, "collect_dataset", interrupted)
    sim = tmp_path / "sim.yaml"
    sim.write_text("physics_timestep: 0.002\n")
    argv = ["collect", "--surfaces", "desk", "--steps", "20", "--out", str(tmp_path / "s.h5"), "--workers",
            "2", "--sim-config", str(sim), "--overwrite", "--flush-interval", str(DEFAULT_FLUSH_INTERVAL)]
    assert cli.main(argv) == 130
    command = printed_resume_command(capsys.readouterr().err)
    assert "--flush-interval" not in command and "--yes" not in command  # defaults stay out
    assert_resumes_the_same_collection(argv, command)


def test_a_hardware_collect_with_no_one_to_press_enter_stops_in_one_line_and_resumes_with_yes(
        capsys, monkeypatch, tmp_path, hw_files):
    """input() at the end of standard input used to end the collection in an EOFError traceback."""
    from ttnpb.commands import data

    header = TrialHeader(name="trial_000", index=0, surface="desk", surface_params={}, sigma_name="large",
                         sigma=(10.0, 30.0), seed=0, steps_requested=20, backend="mycobot")

    def asks(out, *args, before_trial=None, **kwargs):
        assert before_trial is not None  # no --yes: it asks before each trial
        before_trial(header)
        raise AssertionError("the prompt returned without an answer")

    monkeypatch.setattr(data, "collect_dataset", asks)
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    hw, _ = hw_files
    argv = ["collect", "--backend", "mycobot", "--config", str(hw), "--surfaces", "desk", "--steps", "20",
            "--out", str(tmp_path / "r.h5"), "--no-progress"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0] == ("ttnpb: error: trial_000: standard input is closed, so no one can press Enter once the "
                      "surface 'desk' is under the pad; put it there and run with --yes, which does not wait "
                      "(every step recorded so far is kept)")
    parser = cli.build_parser()
    again = vars(parser.parse_args(shlex.split(printed_resume_command("\n".join(err)))[1:]))
    assert again == {**vars(parser.parse_args(argv)), "resume": True, "yes": True}

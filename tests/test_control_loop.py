"""The closed loop with the MPC on the simulator and a small model trained here on simulated data:
it beats the Basic controller, user tasks and the adaptive PB run end to end, and the commands work."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ttnpb.cli import main
from ttnpb.data.collection import collect_dataset
from ttnpb.data.dataset import read_trials
from ttnpb.experiments.control import run_control
from ttnpb.model.checkpoint import TrainedModel, TrialInfo, load_model, save_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import fit_pb, pb_bounds, surface_distances
from ttnpb.model.training import train
from ttnpb.planning.tasks import Task, load_task

SMALL = NetworkConfig(encoder_units=(96, 64, 48), lstm_units=48, decoder_units=(48, 64, 96))


@pytest.fixture(scope="module")
def small_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small TTNPB trained on 2 simulated surfaces x 150 steps of the paper's random walk."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("small_model")
    dataset = collect_dataset(folder / "train.h5", ["foam", "desk"], "large", 150, seed=0, progress=False)
    # the plain MSE of F (summary_weight 0): on 300 steps the summary term overfits from epoch 6 on and
    # the model stays at persistence (see training's docstring)
    config = TrainConfig(network=SMALL, window=16, segment=32, batch=4, epochs=40, patience=10, lr=2e-3,
                         num_threads=1, seed=0, summary_weight=0.0)
    train(dataset, folder / "model.pt", config, progress=False)
    yield folder / "model.pt"
    torch.set_num_threads(threads)


@pytest.fixture
def untrained_model(tmp_path: Path) -> Path:
    """A small untrained TTNPB with PBs for desk and foam: made in no time, for tests of the files a run
    writes rather than of how well it controls."""
    torch.manual_seed(0)
    tiny = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))
    trials = [TrialInfo("trial_000", "desk", (10.0, 30.0)), TrialInfo("trial_001", "foam", (3.0, 10.0))]
    model = TrainedModel(network=TTNPB(tiny).eval(), pbs=torch.tensor([[0.1, 0.2], [-0.3, 0.4]]),
                         trials=trials, config=TrainConfig(network=tiny))
    return save_model(model, tmp_path / "ttnpb.pt")


def even_normal_force(forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Even normal force over all taxels: the variance of F_z over the taxels (a user-defined task)."""
    return (forces[..., 2] / 100.0).var(dim=-1, unbiased=False).mean(-1)


EVEN_FORCE = Task("even_force", even_normal_force, lambda f: float(np.std(f[:, 2])), key_input=0)


def test_mpc_with_the_correct_pb_beats_basic_on_task_3(small_model: Path) -> None:
    """Task 3 (force on the right line only): the Basic controller presses evenly, so its E3 stays near
    ||200 - F_right|| + ||F_left|| ~ 880 whatever it does; the MPC must shift the force to beat it.
    (Task 1 is not used here: in the simulator the Basic P-controller already regulates the mean normal
    force to 200 with the pad flat, so a small model's bias decides the sign of the small difference.)"""
    model = load_model(small_model)
    basic = run_control(model, "foam", 3, "basic", steps=60, seed=0)
    correct = run_control(model, "foam", 3, "correct", steps=60, seed=0)
    assert basic.stopped is None and correct.stopped is None
    assert correct.e_ave < 0.85 * basic.e_ave, (correct.e_ave, basic.e_ave)
    # the run also measures the loss the planner minimised, frame by frame, after the same warm-up
    task = load_task(3)
    assert correct.losses.shape == correct.errors.shape
    assert correct.loss_ave == pytest.approx(
        np.mean([task.frame_loss(f) for f in correct.forces[correct.warmup:]]), rel=1e-6)
    assert correct.loss_ave < basic.loss_ave
    assert correct.e_median == pytest.approx(float(np.median(correct.errors[correct.warmup:])))
    assert basic.input_ave == pytest.approx([0.0, 0.0, 200.0])


def test_a_user_defined_task_runs_end_to_end_from_the_command_line(small_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "even"
    code = main(["control", "--model", str(small_model), "--surface", "foam", "--task",
                 f"{__name__}:EVEN_FORCE", "--pb", "foam", "--steps", "25", "--smoothing", "0.5",
                 "--out", str(out), "--no-progress"])
    assert code == 0
    summary = json.loads((out / "control.json").read_text())
    assert summary["task"] == "even_force" and np.isfinite(summary["e_ave"])
    assert summary["smoothing"] == 0.5  # --smoothing replaced the task's own weight
    log = np.load(out / "log.npz")
    assert log["forces"].shape == (25, 24, 3) and log["inputs"].shape == (25, 3)
    assert (out / "errors.png").stat().st_size > 0 and (out / "input.png").stat().st_size > 0


def test_adaptive_control_estimates_the_pb_while_it_controls(small_model: Path) -> None:
    model = load_model(small_model)
    run = run_control(model, "foam", 3, "adaptive", steps=30, seed=1)
    assert run.stopped is None
    np.testing.assert_array_equal(run.pbs[:11], np.zeros((11, 2)))  # nothing before N_thre transitions
    assert np.linalg.norm(run.pbs[-1]) > 0


def test_recognize_writes_the_pb_trajectory_with_the_nearest_surface(small_model: Path,
                                                                     tmp_path: Path) -> None:
    out = tmp_path / "recognize"
    code = main(["recognize", "--model", str(small_model), "--surface", "desk", "--steps", "24",
                 "--change-to", "foam", "--change-at", "12", "--out", str(out), "--no-progress"])
    assert code == 0
    rows = (out / "pb_trajectory.csv").read_text().splitlines()
    assert rows[0] == "step,pb_1,pb_2,pc_1,pc_2,nearest" and len(rows) == 25
    assert {row.rsplit(",", 1)[1] for row in rows[1:]} <= {"desk", "foam"}
    summary = json.loads((out / "recognition.json").read_text())
    assert summary["change"]["to"] == "foam" and summary["change"]["at"] == 12
    # the small model has no encoder beside it: the paper's update, with no detector to fire or set aside
    assert summary["estimator"] == "paper" and summary["alarms"] == summary["recentred"] == []
    assert (out / "pb_trajectory.png").exists() and (out / "surface_change.png").exists()


def test_bad_arguments_fail_with_one_clear_line(small_model: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["control", "--model", str(small_model), "--task", "nope.module:x", "--out",
                 str(tmp_path)]) == 2
    assert "cannot import module 'nope.module'" in capsys.readouterr().err
    assert main(["control", "--model", str(small_model), "--pb", "granite", "--out", str(tmp_path)]) == 2
    assert ("--pb 'granite': expected basic, correct, wrong, online (adaptive), x,y or a trained surface "
            "(desk, foam)") in capsys.readouterr().err
    assert main(["control", "--model", str(small_model), "--study", "--controllers", "basic,magic",
                 "--out", str(tmp_path / "study")]) == 2
    assert "controller 'magic': expected basic, correct" in capsys.readouterr().err
    assert not (tmp_path / "study").exists()
    assert main(["control", "--model", str(small_model), "--gamma-max", "0", "--out", str(tmp_path)]) == 2
    assert "planner.gamma_max = 0.0: expected a positive number" in capsys.readouterr().err
    assert main(["control", "--model", str(small_model), "--smoothing", "-1", "--out", str(tmp_path)]) == 2
    assert "--smoothing = -1.0: expected a weight >= 0" in capsys.readouterr().err


def test_the_step_size_option_reaches_the_planner(small_model: Path, tmp_path: Path) -> None:
    # with steps a billion times smaller the plan cannot leave its start, the Basic input
    out = tmp_path / "tiny_steps"
    assert main(["control", "--model", str(small_model), "--task", "1", "--steps", "15",
                 "--gamma-max", "1e-10", "--out", str(out), "--no-progress"]) == 0
    inputs = np.load(out / "log.npz")["inputs"]
    np.testing.assert_allclose(inputs, np.tile([0.0, 0.0, 200.0], (15, 1)), atol=1e-3)


def test_a_new_material_runs_with_the_trained_pb_named_apart(small_model: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """--surface is the simulated material only; --pb-surface picks the trained PB Correct uses."""
    felt = tmp_path / "felt_sheet.yaml"
    felt.write_text("name: felt\nfriction: 0.7\ntimeconst: 0.05\ncompliant_depth: 2\nthickness: 2\n")
    # felt has no trained PB: Correct is undefined until a trained surface is named
    assert main(["control", "--model", str(small_model), "--surface", str(felt), "--steps", "5",
                 "--out", str(tmp_path / "none"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'felt'" in err[0] and "--pb-surface" in err[0] and "desk, foam" in err[0]
    out = tmp_path / "felt"
    assert main(["control", "--model", str(small_model), "--surface", str(felt), "--pb-surface", "foam",
                 "--steps", "5", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "control.json").read_text())
    assert summary["surface"] == "felt" and summary["pb"] == "foam"  # the declared name, not the file's
    model = load_model(small_model)
    run = run_control(model, str(felt), 1, "correct", steps=3, pb_surface="desk")
    np.testing.assert_allclose(run.pbs[0], model.pb_for_surface("desk"))
    assert run.surface == "felt"


def test_fit_pb_names_the_surface_a_recording_was_made_on(small_model: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    dataset = small_model.parent / "train.h5"
    out = tmp_path / "fit.json"
    assert main(["fit-pb", str(dataset), "--model", str(small_model), "--trial", "trial_000",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (fit,) = result["fits"]
    assert fit["recording"] == "trial_000" and fit["recorded_surface"] == "foam"
    assert fit["nearest"] in ("desk", "foam") and fit["loss"] <= fit["loss_at_zero"]
    # the fit is at least as good as the PB training gave the trial, and inside the trained map's box
    model = load_model(small_model)
    trial = read_trials(dataset)[0]
    own = fit_pb(model, trial, starts=[model.pbs_numpy()[0]])
    assert fit["loss"] <= own.loss + 1e-6
    box = pb_bounds(model)
    assert np.all(box[:, 0] <= fit["pb"]) and np.all(np.array(fit["pb"]) <= box[:, 1])
    assert set(result["surface_positions"]) == {"desk", "foam"}
    # PC1 points from low to high friction: foam (0.9) lies on the positive side of desk (0.22)
    assert result["surface_positions"]["foam"][0] > result["surface_positions"]["desk"][0]
    # a simulated run's log.npz is a recording too
    assert main(["sim", "--surface", "desk", "--steps", "30", "--out", str(tmp_path / "sim"),
                 "--no-plots"]) == 0
    capsys.readouterr()
    assert main(["fit-pb", str(tmp_path / "sim" / "log.npz"), "--model", str(small_model)]) == 0
    assert "log (recorded on desk): PB (" in capsys.readouterr().out
    assert main(["fit-pb", str(dataset), "--model", str(small_model), "--trial", "trial_009"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no trial trial_009" in err[0] and "trial_000" in err[0]
    assert main(["fit-pb", str(tmp_path / "missing.h5"), "--model", str(small_model)]) == 2
    assert "missing.h5: no such file" in capsys.readouterr().err


def test_the_detector_trace_script_records_every_step_of_a_change(small_model: Path, small_encoder) -> None:
    """scripts/detector_trace.py: the per-step evidence, CUSUM sum and distances of a Desk -> Foam run."""
    from repo_scripts import load_script

    script = load_script("scripts/detector_trace.py")
    model = load_model(small_model)
    forces, positions, inputs = script.record_motion("desk", 40, 0, "foam", 20)
    assert forces.shape == (40, 24, 3) and positions.shape == (40, 3) and inputs.shape == (40, 3)
    rows = script.trace(model, small_encoder, "hybrid", "foam", forces, positions, inputs)
    assert all(len(values) == 39 for values in rows.values())  # one per completed transition
    assert all(np.isfinite(rows[key]).all() for key in ("z", "S", "d_estimate", "d_window", "d_recent"))
    assert min(rows["S"]) >= 0.0 and all(isinstance(a, bool) for a in rows["alarm"])
    trained = set(surface_distances(model, np.zeros(2)))
    assert set(rows["nearest"]) <= trained  # the trained surface nearest the estimate, at each step


SMALL_ENCODER = "encoder/small.encoder.pt"  # under the module's temporary folder, not beside the model (which
# would make the model's default Adaptive estimator hybrid in the other tests)


@pytest.fixture(scope="module")
def small_encoder(small_model: Path):
    from ttnpb.model.encoder import EncoderConfig, fit_encoder, save_encoder

    model = load_model(small_model)
    encoder, _ = fit_encoder(model, read_trials(small_model.parent / "train.h5"),
                             EncoderConfig(window=10, units=16, iterations=50))
    path = small_model.parent / SMALL_ENCODER
    path.parent.mkdir(exist_ok=True)
    save_encoder(encoder, path)
    return encoder


def test_one_run_feeds_every_estimator_what_it_would_see_alone(small_model: Path, small_encoder) -> None:
    """The random motion never reads the PB, so estimators fed one run match their runs of their own."""
    from ttnpb.experiments.recognition import run_recognition, run_recognitions

    model = load_model(small_model)
    together = run_recognitions(model, "desk", 30, seed=2, estimators=("paper", "hybrid"), change_to="foam",
                                change_at=15, encoder=small_encoder)
    for run in together:
        alone = run_recognition(model, "desk", 30, seed=2, estimator=run.estimator, change_to="foam",
                                change_at=15, encoder=small_encoder)
        np.testing.assert_array_equal(run.pb_history, alone.pb_history)
        np.testing.assert_array_equal(run.forces, alone.forces)
        assert run.alarms == alone.alarms and run.nearest == alone.nearest
    assert not np.array_equal(together[0].pb_history, together[1].pb_history)


def test_a_comparison_rerun_runs_only_the_estimators_it_lacks(small_model: Path, small_encoder,
                                                              tmp_path: Path) -> None:
    from ttnpb.experiments.recognition import compare_estimators

    settings = {"seeds": 1, "change": ("desk", "foam"), "change_at": 12, "change_steps": 10,
                "constant_steps": 25, "trained_surfaces": ("desk",), "unseen_surfaces": (), "progress": False}
    settings["encoder_path"] = small_model.parent / SMALL_ENCODER
    first = compare_estimators(small_model, tmp_path, estimators=("paper",), **settings)
    log = tmp_path / "runs.jsonl"
    paper_lines = log.read_text().splitlines()
    assert len(paper_lines) == 2  # the change run and the constant run, paper only
    both = compare_estimators(small_model, tmp_path, estimators=("paper", "encoder"), **settings)
    lines = log.read_text().splitlines()
    assert lines[:2] == paper_lines and len(lines) == 4  # encoder's two records added, paper's kept
    assert both["paper"] == first["paper"] and "encoder" in both


# -- Ctrl-C: a single run keeps its steps, a study stops without counting a partial run ---------------


class CtrlCAt:
    """A policy that is ``policy`` until its ``at``-th call overall, where it raises KeyboardInterrupt (as
    Ctrl-C would, in the middle of a control step); counted over every run it is given to."""

    def __init__(self, policy, at: int) -> None:
        self.policy, self.at, self.calls = policy, at, 0

    def reset(self, obs) -> None:
        self.policy.reset(obs)

    def __call__(self, step: int, obs) -> np.ndarray:
        self.calls += 1
        if self.calls == self.at:
            raise KeyboardInterrupt
        return self.policy(step, obs)


def interrupt_wipes_at(monkeypatch, module, at: int) -> None:
    """Make ``module``'s run_wipe interrupt at the ``at``-th control step, counted over all its runs."""
    from ttnpb.control import loop

    counter = {"calls": 0}

    def wipe(robot, policy, steps, *args, **kwargs):
        wrapped = CtrlCAt(policy, at - counter["calls"])
        try:
            return loop.run_wipe(robot, wrapped, steps, *args, **kwargs)
        finally:
            counter["calls"] += wrapped.calls

    monkeypatch.setattr(module, "run_wipe", wipe)


def test_ctrl_c_keeps_a_single_runs_steps_and_a_study_unit_raises(small_model: Path, monkeypatch,
                                                                   caplog) -> None:
    import logging

    from ttnpb.control import loop
    from ttnpb.experiments import control

    interrupt_wipes_at(monkeypatch, control, at=5)
    with caplog.at_level(logging.WARNING):
        run = run_control(load_model(small_model), "foam", 1, "basic", steps=8, seed=0, warmup=2)
    assert run.stopped == "interrupted" and len(run.errors) == 4  # the 4 steps before Ctrl-C are kept
    assert any("interrupted (Ctrl-C)" in r.getMessage() for r in caplog.records)
    interrupt_wipes_at(monkeypatch, control, at=5)
    with loop.interruption_ends_the_study(), pytest.raises(KeyboardInterrupt):  # as a study's unit
        run_control(load_model(small_model), "foam", 1, "basic", steps=8, seed=0, warmup=2)


def test_ctrl_c_in_a_control_study_ends_it_instead_of_counting_a_partial_run(small_model: Path,
                                                                              tmp_path: Path,
                                                                              monkeypatch) -> None:
    from ttnpb.experiments import control

    interrupt_wipes_at(monkeypatch, control, at=8 + 3)  # in the second run's third step
    out = tmp_path / "study"
    with pytest.raises(KeyboardInterrupt):
        control.run_control_study(small_model, out, tasks=(1,), controllers=("basic",), seeds=2, steps=8,
                                  warmup=2, progress=False)
    assert not (out / "control.json").exists()  # no table from a run cut short
    assert len((out / "units.jsonl").read_text().splitlines()) == 1  # the first run is kept
    monkeypatch.undo()
    wipes = count_wipes(monkeypatch, control)
    study = {"tasks": (1,), "controllers": ("basic",), "seeds": 2, "steps": 8, "warmup": 2, "progress": False}
    results = control.run_control_study(small_model, out, **study)
    assert wipes == [1]  # the rerun ran the missing run only
    assert results["task1"]["basic"]["stopped"] == []
    afresh = control.run_control_study(small_model, tmp_path / "afresh", **study)
    assert wipes == [3]
    assert results["task1"] == afresh["task1"]  # the kept run reads back as it was
    for seed in (0, 1):
        kept, new = (np.load(folder / "runs" / f"task1_basic_seed{seed}.npz")
                     for folder in (out, tmp_path / "afresh"))
        for name in ("forces", "inputs", "errors", "positions"):
            np.testing.assert_array_equal(kept[name], new[name])
    # another setting is another run: nothing kept is taken for it
    control.run_control_study(small_model, out, **{**study, "steps": 9})
    assert wipes == [5]


def count_wipes(monkeypatch, module) -> list[int]:
    """Count the calls of ``module``'s run_wipe, in a one-element list."""
    from ttnpb.control import loop

    calls = [0]

    def wipe(*args, **kwargs):
        calls[0] += 1
        return loop.run_wipe(*args, **kwargs)

    monkeypatch.setattr(module, "run_wipe", wipe)
    return calls


def test_a_recognition_study_rerun_takes_the_runs_it_finished(small_model: Path, tmp_path: Path,
                                                            monkeypatch) -> None:
    from ttnpb.experiments import recognition

    study = {"surfaces": ("desk",), "seeds": 2, "steps": 6, "change": ("desk", "foam"), "change_steps": 4,
             "progress": False}
    first = recognition.run_recognition_study(small_model, tmp_path / "a", **study)
    wipes = count_wipes(monkeypatch, recognition)
    again = recognition.run_recognition_study(small_model, tmp_path / "a", **study)
    assert wipes == [0] and again == first  # every run taken from units/, bit for bit the same figures
    (tmp_path / "a" / "units.jsonl").write_text(
        "\n".join((tmp_path / "a" / "units.jsonl").read_text().splitlines()[:-1]) + "\n")
    partly = recognition.run_recognition_study(small_model, tmp_path / "a", **study)
    assert wipes == [1] and partly == first  # a lost line: that run alone runs again


def test_ctrl_c_in_a_comparison_keeps_the_finished_runs_and_records_no_partial_one(
        small_model: Path, tmp_path: Path, monkeypatch) -> None:
    from ttnpb.experiments import recognition

    settings = {"seeds": 1, "change": None, "constant_steps": 25, "trained_surfaces": ("desk", "foam"),
                "unseen_surfaces": (), "progress": False}
    interrupt_wipes_at(monkeypatch, recognition, at=25 + 10)  # in the second run
    with pytest.raises(KeyboardInterrupt):
        recognition.compare_estimators(small_model, tmp_path, estimators=("paper",), **settings)
    lines = (tmp_path / "runs.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["record"]["stopped"] is None  # the first run alone
    monkeypatch.undo()
    metrics = recognition.compare_estimators(small_model, tmp_path, estimators=("paper",), **settings)
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 2  # only the missing run ran
    assert metrics["paper"]


def test_a_kept_run_is_found_only_by_the_same_model_settings_and_task(small_model: Path,
                                                                     tmp_path: Path) -> None:
    import shutil

    from ttnpb.experiments.recognition import unit_key
    from ttnpb.planning.mpc import PlannerConfig

    arguments = {"task": EVEN_FORCE, "steps": 8, "seed": 0, "planner": None, "encoder": None}
    key = unit_key("control run", small_model, arguments)
    assert unit_key("control run", small_model, dict(arguments)) == key
    # a default written out is the same setting; another value is not
    assert unit_key("control run", small_model, {**arguments, "planner": PlannerConfig()}) == key
    assert unit_key("control run", small_model, {**arguments, "planner": PlannerConfig(iterations=2)}) != key
    assert unit_key("control run", small_model, {**arguments, "seed": 1}) != key

    def even_normal_force(forces, u):  # the same name, other code: an edited task
        return forces[..., 2].var(dim=-1).mean(-1)

    edited = Task("even_force", even_normal_force, EVEN_FORCE.evaluate_fn, key_input=0)
    assert unit_key("control run", small_model, {**arguments, "task": edited}) != key
    copy = tmp_path / "model.pt"
    shutil.copy(small_model, copy)
    assert unit_key("control run", copy, arguments) == key  # the model is known by its content
    copy.write_bytes(copy.read_bytes() + b"\0")
    assert unit_key("control run", copy, arguments) != key


def test_a_pb_far_off_the_trained_map_runs_with_one_warning(small_model: Path, tmp_path: Path,
                                                          caplog: pytest.LogCaptureFixture) -> None:
    from ttnpb.model.checkpoint import load_model
    from ttnpb.planning.policies import warn_if_off_the_map

    model = load_model(small_model)
    trained = model.pbs_numpy()  # (K, 2)
    diameter = max(np.linalg.norm(a - b) for a in trained for b in trained)
    assert not warn_if_off_the_map(model, trained.mean(axis=0))  # inside the map
    assert not warn_if_off_the_map(model, trained[0] + [0.99 * diameter, 0.0])  # nearer than the diameter
    with caplog.at_level(logging.WARNING, logger="ttnpb.planning.policies"):
        assert main(["control", "--model", str(small_model), "--task", "1", "--pb", "1e9,0", "--steps", "3",
                     "--out", str(tmp_path / "far"), "--no-progress"]) == 0
    warned = [r.getMessage() for r in caplog.records if r.name == "ttnpb.planning.policies"]
    assert len(warned) == 1  # checked before the run and resolved again where it starts: said once
    assert warned[0].startswith("--pb 1e+09,0 lies 1e+09 from the nearest trained PB")
    assert "an extrapolation" in warned[0]
    assert (tmp_path / "far" / "log.npz").exists()  # the run was made: a far PB is a choice, not an error


def complete_lines(path: Path) -> list[str]:
    """The lines of ``path`` that end in a newline (a writer may be halfway through the last one)."""
    text = path.read_text() if path.exists() else ""
    return text[:text.rfind("\n") + 1].splitlines()


def run_and_kill(arguments: list[str], log: Path, rows: int = 5) -> list[str]:
    """Run ``ttnpb <arguments>`` in a process, SIGKILL it once ``log`` holds ``rows`` complete data rows,
    and return the complete lines it left (the header first)."""
    process = subprocess.Popen([sys.executable, "-m", "ttnpb.cli", *arguments], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        while len(complete_lines(log)) < 1 + rows:
            assert process.poll() is None, f"the run ended before it was killed: {process.communicate()}"
            assert time.monotonic() < deadline, f"the run never logged {rows} steps"
            time.sleep(0.02)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        process.kill()
    assert process.returncode == -signal.SIGKILL
    lines = complete_lines(log)
    assert len(lines) - 1 >= rows
    return lines


def test_a_control_run_killed_with_sigkill_keeps_every_logged_step(untrained_model: Path, tmp_path: Path
                                                                   ) -> None:
    """log.csv is written row by row while the run goes on and control.json says "recording" until the
    end, so a run killed mid-way leaves its steps and says it did not finish; a finished run's streamed
    log.csv is the one the whole run gives."""
    arguments = ["control", "--model", str(untrained_model), "--surface", "foam", "--task", "1",
                 "--pb", "foam", "--seed", "2", "--iterations", "1", "--no-progress"]
    killed = tmp_path / "killed"
    rows = run_and_kill([*arguments, "--steps", "1000", "--out", str(killed)], killed / "log.csv")
    summary = json.loads((killed / "control.json").read_text())
    assert summary["stopped"] == "recording" and summary["steps"] is None and summary["e_ave"] is None
    assert summary["seed"] == 2 and summary["pb"] == "foam"  # the settings of the run are there already
    assert not (killed / "log.npz").exists()
    # the same seed's run to the end: the killed run's rows are its first rows, value for value
    finished = tmp_path / "finished"
    assert main([*arguments, "--steps", str(len(rows) - 1 + 2), "--out", str(finished)]) == 0
    expected = (finished / "log.csv").read_text().splitlines()
    assert rows == expected[:len(rows)] and len(expected) == len(rows) + 2
    assert json.loads((finished / "control.json").read_text())["stopped"] is None
    # the streamed file is byte for byte the rows of the run's whole log (log.npz)
    from ttnpb.commands.control import log_header, log_row

    log = np.load(finished / "log.npz")
    whole = [log_header(), *(log_row(t, float(log["errors"][t]), log["inputs"][t], log["positions"][t],
                                     log["forces"][t], log["pbs"][t]) for t in range(len(log["errors"])))]
    assert (finished / "log.csv").read_text() == "\n".join(whole) + "\n"


def test_a_recognition_run_killed_with_sigkill_keeps_every_logged_step(untrained_model: Path,
                                                                       tmp_path: Path) -> None:
    """pb_trajectory.csv is written row by row and recognition.json says "recording" until the end."""
    arguments = ["recognize", "--model", str(untrained_model), "--surface", "desk", "--seed", "1",
                 "--no-progress"]
    killed = tmp_path / "killed"
    rows = run_and_kill([*arguments, "--steps", "1000", "--out", str(killed)], killed / "pb_trajectory.csv")
    summary = json.loads((killed / "recognition.json").read_text())
    assert summary["stopped"] == "recording" and summary["steps"] is None and summary["seed"] == 1
    finished = tmp_path / "finished"
    assert main([*arguments, "--steps", str(len(rows) - 1 + 2), "--out", str(finished)]) == 0
    expected = (finished / "pb_trajectory.csv").read_text().splitlines()
    assert len(expected) == len(rows) + 2 and rows[0] == expected[0]
    for row, whole in zip(rows[1:], expected[1:], strict=False):
        # the PB and the nearest surface as the finished run's; its map coordinates, projected one step at
        # a time rather than all at once, to the last printed digit
        step, pb_1, pb_2, pc_1, pc_2, nearest = row.split(",")
        assert [step, pb_1, pb_2, nearest] == [whole.split(",")[i] for i in (0, 1, 2, 5)]
        np.testing.assert_allclose([float(pc_1), float(pc_2)],
                                   [float(v) for v in whole.split(",")[3:5]], rtol=1e-5)
    assert json.loads((finished / "recognition.json").read_text())["stopped"] is None


@pytest.mark.parametrize("command, summary_file, log_file", [
    ("control", "control.json", "log.csv"), ("recognize", "recognition.json", "pb_trajectory.csv")])
def test_a_run_that_fails_midway_says_so_in_its_summary_and_keeps_its_rows(
        untrained_model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture,
        command: str, summary_file: str, log_file: str) -> None:
    """A run ended by an error after its start (here a backend failure at the 4th step) leaves its summary
    saying "failed: <the error>" rather than "recording", the rows logged before it, and one line."""
    from ttnpb.control import loop
    from ttnpb.robot.base import RobotError

    real_apply = loop.WipeSession.apply

    def failing_apply(self, u):  # noqa: ANN001, ANN202
        if self.steps_done >= 3:
            raise RobotError("myCobot: the serial port vanished")
        self.steps_done += 1
        return real_apply(self, u)

    monkeypatch.setattr(loop.WipeSession, "steps_done", 0, raising=False)
    monkeypatch.setattr(loop.WipeSession, "apply", failing_apply)
    out = tmp_path / "run"
    arguments = [command, "--model", str(untrained_model), "--surface", "desk", "--seed", "0",
                 "--steps", "20", "--out", str(out), "--no-progress"]
    if command == "control":
        arguments += ["--pb", "desk", "--iterations", "1"]
    assert main(arguments) == 2
    assert capsys.readouterr().err.strip().splitlines() == ["ttnpb: error: myCobot: the serial port vanished"]
    summary = json.loads((out / summary_file).read_text())
    assert summary["stopped"] == "failed: myCobot: the serial port vanished" and summary["seed"] == 0
    assert len(complete_lines(out / log_file)) == 1 + 3  # the header and the 3 steps recorded

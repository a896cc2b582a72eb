"""Evaluation: the rollout harness, the baselines, the PB-map figures (PCA, nearest neighbour,
silhouette, rank correlation), the whole evaluate() and its command."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb.commands import model as model_command
from ttnpb.experiments.evaluation import (
    EvaluationError,
    evaluate_trials,
    format_prediction_table,
    format_seed_table,
    nearest_same_label_fraction,
    no_pb_baseline,
    pb_map_metrics,
    pb_pca,
    pca,
    prediction_table,
    project_pbs,
    rmse_over_horizon,
    rollout_squared_errors,
    seed_comparison,
    seed_pairs,
    silhouette_score,
    spearman,
    summary_change_r2,
    surface_positions,
)
from ttnpb.model.baselines import PERSISTENCE
from ttnpb.model.checkpoint import TrainedModel, TrialInfo, load_model, save_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.training import controlled_summary, heldout_losses, prepare_trials, train_on_trials
from ttnpb.sensor.layout import SUMMARY_NAMES

TINY = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                   window=8, segment=16, batch=8, epochs=2, checkpoint_interval=0.0, num_threads=1)


@pytest.fixture(scope="module")
def trials():
    return make_trials(steps=80)


@pytest.fixture(scope="module")
def tiny_model(trials, tmp_path_factory) -> TrainedModel:
    return train_on_trials(trials, tmp_path_factory.mktemp("m") / "ttnpb.pt", TINY, progress=False)


def _model_with_pbs(pbs: list[list[float]], surfaces: list[str]) -> TrainedModel:
    infos = [TrialInfo(f"trial_{i:03d}", s, (10.0, 30.0) if i % 2 == 0 else (3.0, 10.0))
             for i, s in enumerate(surfaces)]
    return TrainedModel(network=TTNPB(), pbs=torch.tensor(pbs), trials=infos, config=TrainConfig())


# --- the prediction harness ------------------------------------------------------------------------


def test_persistence_errors_are_the_plain_differences(trials) -> None:
    seq = prepare_trials(trials, 0.2)[0]  # 80 steps: rows 64.. are held out
    errors = rollout_squared_errors(None, torch.zeros(2), seq, horizon=4)  # (N, 4, 72)
    assert errors.shape == (80 - 64, 4, 72)
    forces = seq.forces.numpy().astype(np.float64)
    t = 63  # the first start: F_64 is the first held-out row
    np.testing.assert_allclose(errors[0, 2], (forces[t + 3] - forces[t]) ** 2, rtol=1e-5)
    assert np.isnan(errors[-1, 1:]).all() and not np.isnan(errors[-1, 0]).any()  # beyond the trial
    # the 4-step RMSE uses only starts with all 4 steps inside the trial
    complete = errors[:-3, :4]
    assert rmse_over_horizon([errors], 4) == pytest.approx(math.sqrt(complete.mean()))


def test_model_rollout_first_step_is_the_teacher_forced_prediction(trials, tiny_model) -> None:
    sequences = prepare_trials(trials, 0.2)
    network, pbs = tiny_model.network, tiny_model.pbs
    seq = sequences[2]
    errors = rollout_squared_errors(network, pbs[2], seq, horizon=4)
    with torch.no_grad():
        inputs = (seq.forces[None, :-1], seq.position[None, :-1], seq.inputs[None, :-1])
        predicted, _ = network(*inputs, pbs[2:3])
    teacher = (predicted[0, seq.n_train - 1 :] - seq.forces[seq.n_train :]).pow(2).numpy()
    np.testing.assert_allclose(errors[:, 0], teacher, rtol=2e-3, atol=1e-3)
    # and its one-step error is what training's validation loss measures (there in normalised units)
    std = network.normalizer.force_std.numpy()
    normalised = np.concatenate([
        (rollout_squared_errors(network, pbs[k], s, 1)[:, 0] / std**2) for k, s in enumerate(sequences)])
    assert normalised.mean() == pytest.approx(heldout_losses(network, pbs, sequences)["model"], rel=1e-3)


def test_short_history_warms_the_state_over_only_the_last_steps(trials, tiny_model) -> None:
    seq = prepare_trials(trials, 0.2)[1]
    network, pb = tiny_model.network, tiny_model.pbs[1]
    errors = rollout_squared_errors(network, pb, seq, horizon=2, warmup=5)
    t = seq.n_train + 3  # one start: the first-step prediction is the model run over rows t-5..t from 0
    rows = slice(t - 5, t + 1)
    with torch.no_grad():
        predicted, _ = network(seq.forces[None, rows], seq.position[None, rows], seq.inputs[None, rows],
                               pb[None])
    expected = (predicted[0, -1] - seq.forces[t + 1]).pow(2).numpy()
    np.testing.assert_allclose(errors[t - (seq.n_train - 1), 0], expected, rtol=2e-3, atol=1e-3)
    assert not np.allclose(errors, rollout_squared_errors(network, pb, seq, horizon=2), equal_nan=True)


def test_format_prediction_table_marks_the_best() -> None:
    table = {"foam": {"ttnpb_1step": 1.0, "no_pb_1step": 2.0, "persistence_1step": 3.0,
                      "ttnpb_4step": 4.0, "no_pb_4step": 3.5, "persistence_4step": 9.0}}
    text = format_prediction_table(table)
    assert "foam" in text and "3.50*" in text and "4.00 " in text


# --- the PB map ----------------------------------------------------------------------------------


def test_pca_finds_the_main_axis_and_is_a_rotation() -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 2)) * [5.0, 0.5]
    angle = 0.6
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    points = points @ rotation.T + [3.0, -1.0]
    mean, components, explained = pca(points)
    np.testing.assert_allclose(mean, points.mean(0))
    np.testing.assert_allclose(components @ components.T, np.eye(2), atol=1e-12)
    assert abs(abs(components[0] @ rotation[:, 0]) - 1.0) < 1e-2  # PC1 along the long axis
    assert explained[0] > 0.95 and explained.sum() == pytest.approx(1.0)
    projected = project_pbs(points, mean, components)
    distance = np.linalg.norm(points[0] - points[1])
    np.testing.assert_allclose(np.linalg.norm(projected[0] - projected[1]), distance)


def test_nearest_neighbour_and_silhouette_on_known_clusters() -> None:
    tight = [[0, 0], [0, 0.1], [5, 5], [5, 5.1], [-5, 5], [-5, 5.1]]
    labels = ["a", "a", "b", "b", "c", "c"]
    assert nearest_same_label_fraction(np.array(tight), labels) == 1.0
    assert silhouette_score(np.array(tight), labels) > 0.95
    mixed = [[0, 0], [5, 5], [0, 0.1], [5, 5.1]]
    assert nearest_same_label_fraction(np.array(mixed), ["a", "a", "b", "b"]) == 0.0
    assert silhouette_score(np.array(mixed), ["a", "a", "b", "b"]) < -0.4  # each is nearer the other group
    # by hand: a at 0 and 1, b at 3 -> s(0) = (3-1)/3, s(1) = (2-1)/2, s(b) = 0 (a singleton)
    points = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    assert silhouette_score(points, ["a", "a", "b"]) == pytest.approx((2 / 3 + 1 / 2 + 0) / 3)


def test_spearman() -> None:
    assert spearman([1, 2, 3, 4], [10, 20, 30, 45]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(spearman([1, 2, 3], [5, 5, 5]))


def test_pb_map_metrics_and_pca_plane() -> None:
    model = _model_with_pbs([[0, 0], [0.1, 0.1], [1, 0.3], [1.1, 0.3], [3, 0], [3.1, 0.1]],
                            ["desk", "desk", "paper", "paper", "foam", "foam"])
    metrics = pb_map_metrics(model)
    assert metrics["nn_same_surface"] == 1.0 and metrics["silhouette"] > 0.7
    mean, components = pb_pca(model)
    assert mean.shape == (2,) and components.shape == (2, 2)
    coordinates = np.array([p["pc"] for p in metrics["points"]])
    np.testing.assert_allclose(coordinates, project_pbs(model.pbs_numpy(), mean, components))
    # PC1 is the long axis (x), pointing from low (desk) to high friction (foam)
    assert metrics["pc1_order"] == ["desk", "paper", "foam"]
    assert metrics["explained_variance"][0] > 0.95


def test_the_pb_map_axes_point_to_higher_friction_and_to_softer_surfaces() -> None:
    """Foam (friction 0.9) at small x and desk (0.22) at large x: pca's own rule (largest entry positive)
    puts desk at the high end of PC1; the map's rule turns PC1 so that it points to higher friction. PC2
    points from rigid (desk) to soft (cardboard, the softest preset)."""
    pbs = [[0, 0.3], [0.1, 0.35], [1.5, -0.3], [1.6, -0.25], [3, 0], [3.1, 0.05]]
    model = _model_with_pbs(pbs, ["foam", "foam", "cardboard", "cardboard", "desk", "desk"])
    _, raw, _ = pca(model.pbs_numpy())
    mean, components = pb_pca(model)
    np.testing.assert_allclose(np.abs(components), np.abs(raw))  # only signs change
    assert raw[0, 0] > 0 and components[0, 0] < 0
    positions = surface_positions(model)
    assert positions["desk"][0] < positions["cardboard"][0] < positions["foam"][0]
    assert positions["desk"][1] < positions["cardboard"][1]
    metrics = pb_map_metrics(model)
    assert metrics["pc1_order"] == ["desk", "cardboard", "foam"]
    assert metrics["pc1_friction_spearman"] == pytest.approx(1.0)
    assert metrics["pc2_softness_spearman"] > 0
    # surfaces that are not presets keep pca's rule
    unknown = _model_with_pbs(pbs, ["a", "a", "b", "b", "c", "c"])
    np.testing.assert_allclose(pb_pca(unknown)[1], raw)


def test_persistence_is_a_predictor_like_the_networks(trials) -> None:
    sequences = prepare_trials(trials, 0.2)
    seq = sequences[0]
    np.testing.assert_array_equal(rollout_squared_errors(PERSISTENCE, torch.zeros(2), seq, horizon=4),
                                  rollout_squared_errors(None, torch.zeros(2), seq, horizon=4))
    predicted, _ = PERSISTENCE.rollout(seq.forces[:3], seq.position[None, :4].expand(3, -1, -1),
                                       seq.inputs[None, :4].expand(3, -1, -1), torch.zeros(3, 2))
    assert predicted.shape == (3, 4, 72)
    np.testing.assert_array_equal(predicted[:, 3], seq.forces[:3])
    table = prediction_table({"persistence": PERSISTENCE}, sequences, horizon=4)
    assert table == prediction_table({"persistence": None}, sequences, horizon=4)


# --- the whole evaluation ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def evaluated(trials, tiny_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("evaluation")
    return evaluate_trials(tiny_model, list(reversed(trials)), out, progress=False), out


def test_evaluate_writes_the_table_the_figure_and_json(trials, evaluated) -> None:
    result, out = evaluated
    assert set(result["prediction"]) == {t.surface for t in trials}
    for row in result["prediction"].values():
        assert set(row) == {f"{p}_{h}step" for p in ("ttnpb", "no_pb", "persistence") for h in (1, 4)}
        assert all(np.isfinite(v) and v >= 0 for v in row.values())
        assert row["persistence_4step"] > row["persistence_1step"]  # the forces drift: 4 steps err more
    assert set(result["pb_map"]) >= {"nn_same_surface", "silhouette", "pc1_order", "pc2_order", "points"}
    for network in ("ttnpb", "no_pb"):
        r2 = result["summary_change_r2"][network]
        assert set(r2) == {t.surface for t in trials}
        for row in r2.values():
            assert set(row) == set(SUMMARY_NAMES) and all(v <= 1 for v in row.values())
    assert set(result["prediction_short_history"]) == set(result["prediction"])
    assert result["prediction_short_history"] != result["prediction"]
    assert (out / "pb_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["prediction"] == result["prediction"]


def test_the_no_pb_baseline_is_trained_alike_and_cached(trials, tiny_model, evaluated) -> None:
    _, out = evaluated
    cached = out / "no_pb_model.pt"
    baseline = load_model(cached)
    assert not baseline.uses_pb and torch.count_nonzero(baseline.pbs) == 0
    assert replace(baseline.config, use_pb=True) == tiny_model.config  # the model's config, p fixed to 0
    stamp = cached.stat().st_mtime_ns
    again = no_pb_baseline(tiny_model, trials, cached, progress=False)  # finished: nothing is retrained
    assert again.metadata["epochs_run"] == baseline.metadata["epochs_run"]
    assert torch.equal(again.network.state_dict()["decoder.0.weight"],
                       baseline.network.state_dict()["decoder.0.weight"])
    assert cached.stat().st_mtime_ns >= stamp


def test_evaluate_refuses_a_mismatched_dataset_or_baseline(trials, tiny_model, tmp_path: Path) -> None:
    with pytest.raises(EvaluationError, match=r"trials \['trial_005'\] that the dataset lacks"):
        evaluate_trials(tiny_model, trials[:-1], tmp_path, progress=False)
    shorter = make_trials(steps=70)
    with pytest.raises(EvaluationError, match="trial_000 has 70 steps, the model was trained on 80"):
        evaluate_trials(tiny_model, shorter, tmp_path, progress=False)
    with pytest.raises(EvaluationError, match="trained with PBs"):
        evaluate_trials(tiny_model, trials, tmp_path, no_pb_model=tiny_model, progress=False)
    no_pb = replace(tiny_model, config=replace(tiny_model.config, use_pb=False))
    with pytest.raises(EvaluationError, match="has no PB"):
        evaluate_trials(no_pb, trials, tmp_path, progress=False)


def test_evaluate_refuses_a_horizon_no_rollout_completes_before_any_training(trials, tiny_model,
                                                                              tmp_path: Path) -> None:
    out = tmp_path / "out"
    held_out = max(len(seq) - seq.n_train for seq in prepare_trials(trials, TINY.validation_fraction))
    with pytest.raises(EvaluationError, match=r"horizon = 0: expected a positive integer"):
        evaluate_trials(tiny_model, trials, out, horizon=0, progress=False)
    with pytest.raises(EvaluationError, match=rf"horizon = {held_out + 1}: longer than the longest held-out "
                                              rf"part of a trial \({held_out} steps\)"):
        evaluate_trials(tiny_model, trials, out, horizon=held_out + 1, progress=False)
    with pytest.raises(EvaluationError, match=r"short_history = -1: expected an integer >= 0"):
        evaluate_trials(tiny_model, trials, out, short_history=-1, progress=False)
    with pytest.raises(EvaluationError, match=r"short_history = 81: longer than the longest trial "
                                              r"\(80 steps\); expected <= 80"):
        evaluate_trials(tiny_model, trials, out, short_history=81, progress=False)
    assert not out.exists()  # refused before the no-PB baseline is trained into it


@pytest.mark.parametrize(("flags", "message"), [
    (("--horizon", "0"), "--horizon = 0: expected a positive integer"),
    (("--horizon", "-3"), "--horizon = -3: expected a positive integer"),
    (("--horizon", "100000"), "horizon = 100000: longer than the longest held-out part of a trial"),
    (("--short-history", "-1"), "--short-history = -1: expected an integer >= 0 steps (0 skips the table)"),
    (("--short-history", "100000"), "short_history = 100000: longer than the longest trial (80 steps)"),
])
def test_the_command_refuses_a_bad_horizon_in_one_line(trials, tiny_model, tmp_path: Path, capsys, flags,
                                                       message) -> None:
    from ttnpb import cli

    dataset = write_dataset(tmp_path / "train.h5", trials)
    model_path = save_model(tiny_model, tmp_path / "ttnpb.pt")
    code = cli.main(["evaluate", str(model_path), str(dataset), "--out", str(tmp_path / "out"), *flags,
                     "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"ttnpb: error: {message}")
    assert not (tmp_path / "out").exists()


def test_evaluate_from_files_and_the_command(trials, tiny_model, evaluated, tmp_path: Path, capsys) -> None:
    result, out = evaluated
    dataset = write_dataset(tmp_path / "train.h5", trials)
    model_path = save_model(tiny_model, tmp_path / "ttnpb.pt")
    parser = argparse.ArgumentParser(prog="ttnpb")
    model_command.register(parser.add_subparsers())
    args = parser.parse_args(["evaluate", str(model_path), str(dataset), "--out", str(tmp_path / "cli"),
                              "--no-pb-model", str(out / "no_pb_model.pt"), "--no-progress"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "persistence_4step" in printed and "PB map" in printed and "silhouette" in printed
    for surface in result["prediction"]:
        assert surface in printed
    saved = json.loads((tmp_path / "cli" / "evaluation.json").read_text())
    assert saved["prediction"] == result["prediction"]  # the files give what the in-memory run gave
    assert (tmp_path / "cli" / "pb_map.png").is_file()
    with pytest.raises(SystemExit) as help_exit:
        parser.parse_args(["evaluate", "--help"])
    assert help_exit.value.code == 0


# --- over training seeds -------------------------------------------------------------------------


def test_seed_comparison_summarises_every_seed(trials, tiny_model, evaluated) -> None:
    _, out = evaluated
    baseline = load_model(out / "no_pb_model.pt")
    sequences = prepare_trials(trials, tiny_model.config.validation_fraction)
    # the same pair under two seeds: the means are that pair's table and the spread is 0
    comparison = seed_comparison({0: (tiny_model, baseline), 1: (tiny_model, baseline)}, sequences)
    single = seed_comparison({0: (tiny_model, baseline)}, sequences)
    assert comparison["seeds"] == [0, 1] and comparison["horizon"] == 4
    for surface, row in comparison["mean"].items():
        for column, value in row.items():
            assert value == pytest.approx(single["per_seed"]["0"][surface][column])
            assert comparison["std"][surface][column] == pytest.approx(0.0, abs=1e-9)
        ttnpb_wins = row["ttnpb_4step"] < row["no_pb_4step"]
        assert comparison["ttnpb_wins"][surface] == (2 if ttnpb_wins else 0)
        assert comparison["beats_baselines"][surface] == (
            ttnpb_wins and row["ttnpb_4step"] < row["persistence_4step"])
    assert set(seed_comparison({3: (tiny_model, baseline)}, sequences)["per_seed"]) == {"3"}  # JSON keys
    text = format_seed_table(comparison)
    assert all(surface in text for surface in comparison["mean"]) and "of 2" in text
    with pytest.raises(EvaluationError, match="at least one seed"):
        seed_comparison({}, sequences)


def test_seed_pairs_train_both_networks_per_seed_and_are_reused(trials, tiny_model, tmp_path: Path) -> None:
    dataset = write_dataset(tmp_path / "train.h5", trials)
    folder = tmp_path / "seeds"
    pairs = seed_pairs(tiny_model, dataset, folder, [5], workers=1, progress=False)
    ttnpb, no_pb = pairs[5]
    assert ttnpb.uses_pb and not no_pb.uses_pb
    assert ttnpb.config == replace(tiny_model.config, seed=5)
    assert no_pb.config == replace(tiny_model.config, seed=5, use_pb=False)
    assert [t.name for t in ttnpb.trials] == [t.name for t in tiny_model.trials]
    # another seed gives other weights
    assert not torch.equal(ttnpb.network.state_dict()["decoder.0.weight"],
                           tiny_model.network.state_dict()["decoder.0.weight"])
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.pt")}
    again = seed_pairs(tiny_model, dataset, folder, [5], workers=1, progress=False)  # finished: reused
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("*.pt")} == stamps
    assert torch.equal(again[5][0].pbs, ttnpb.pbs)
    # how a training is run (threads, checkpoint interval; workers train with one thread) is no reason
    run_otherwise = replace(tiny_model.config, num_threads=2, checkpoint_interval=5.0)
    two_threads = replace(tiny_model, config=run_otherwise)
    seed_pairs(two_threads, dataset, folder, [5], workers=2, progress=False)
    assert {p.name: p.stat().st_mtime_ns for p in folder.glob("*.pt")} == stamps
    # a file from another config is not reused: it is trained afresh with the one asked for
    longer = replace(tiny_model, config=replace(tiny_model.config, epochs=3))
    retrained = seed_pairs(longer, dataset, folder, [5], workers=1, progress=False)
    assert retrained[5][0].config.epochs == 3 and retrained[5][1].config.epochs == 3
    # nor one trained on another recording with the same trials (names, lengths)
    other = write_dataset(tmp_path / "other.h5", make_trials(steps=80, seed=1))
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.glob("*.pt")}
    elsewhere = seed_pairs(longer, other, folder, [5], workers=1, progress=False)
    assert all(p.stat().st_mtime_ns != stamps[p.name] for p in folder.glob("*_seed5.pt"))
    assert not torch.equal(elsewhere[5][0].pbs, retrained[5][0].pbs)


def test_evaluate_over_seeds_from_the_command(trials, tiny_model, tmp_path: Path, capsys) -> None:
    dataset = write_dataset(tmp_path / "train.h5", trials)
    model_path = save_model(tiny_model, tmp_path / "ttnpb.pt")
    parser = argparse.ArgumentParser(prog="ttnpb")
    model_command.register(parser.add_subparsers())
    out = tmp_path / "eval"
    args = parser.parse_args(["evaluate", str(model_path), str(dataset), "--out", str(out), "--seeds", "2",
                              "--workers", "1", "--short-history", "0", "--no-progress"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "over training seeds 0, 1" in printed and "of 2" in printed
    saved = json.loads((out / "evaluation.json").read_text())
    assert saved["prediction_seeds"]["seeds"] == [0, 1]
    for surface, row in saved["prediction"].items():  # seed 0 is the model itself
        assert saved["prediction_seeds"]["per_seed"]["0"][surface]["ttnpb_4step"] == pytest.approx(
            row["ttnpb_4step"])
    assert sorted(p.name for p in (out / "seeds").glob("*_seed1.pt")) == ["no_pb_seed1.pt", "ttnpb_seed1.pt"]
    args = parser.parse_args(["evaluate", str(model_path), str(dataset), "--out", str(out), "--seeds", "0"])
    with pytest.raises(EvaluationError, match="seeds = 0"):
        args.func(args)


# --- what the model predicts of the controlled summaries ----------------------------------------


class _FixedPrediction(TTNPB):
    """A 'network' that returns a given prediction of F_{t+1} (the formula's known cases)."""

    def __init__(self, predict) -> None:
        super().__init__()
        self.predict = predict

    def forward(self, forces, position, inputs, pb, state=None):
        return self.predict(forces), state


def test_summary_change_r2_is_one_for_the_truth_and_at_most_zero_for_no_change(trials) -> None:
    trial = trials[0]
    sequences = prepare_trials([trial], 0.2)
    seq = sequences[0]
    info = [TrialInfo(trial.name, trial.surface, trial.sigma)]

    def model(predict) -> TrainedModel:
        return TrainedModel(network=_FixedPrediction(predict), pbs=torch.zeros(1, 2), trials=info,
                            config=TrainConfig())

    truth = summary_change_r2(model(lambda forces: seq.forces[None, 1:]), sequences)
    assert list(truth) == [trial.surface]
    assert all(value == pytest.approx(1.0) for value in truth[trial.surface].values())
    # predicting no change (persistence): R² = -mean² / var of the true change, never above 0
    still = summary_change_r2(model(lambda forces: forces), sequences)[trial.surface]
    summary = controlled_summary(seq.forces[seq.n_train - 1 :]).numpy()
    change = np.diff(summary, axis=0)  # (N, 3)
    expected = -change.mean(0) ** 2 / change.var(0)
    np.testing.assert_allclose([still[name] for name in SUMMARY_NAMES], expected, rtol=1e-4, atol=1e-6)
    assert all(value <= 0 for value in still.values())

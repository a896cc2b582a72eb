"""Where the PB matters: the cold-start and unseen-surface analyses on a small model of the generated
system (tests/model_data.py), checked against direct rollouts, and their errors on bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb.experiments.evaluation import rmse_over_horizon, rollout_squared_errors
from ttnpb.experiments.pb_value import (
    UNSEEN_PREDICTORS,
    PBValueError,
    cold_start,
    fit_pb_online,
    run_pb_value,
    unseen_surface,
)
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import no_pb_config, prepare_trials, torch_threads, train_on_trials

SMALL = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                    window=8, segment=16, batch=8, epochs=2, checkpoint_interval=0.0, num_threads=1)
TRAINED = ("stiff_slippery", "soft_grippy")
UNSEEN = ("stiff_grippy",)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pb_value")
    trials = make_trials(steps=80, surfaces=TRAINED)
    model = train_on_trials(trials, folder / "ttnpb.pt", SMALL, progress=False)
    no_pb = train_on_trials(trials, folder / "no_pb.pt", no_pb_config(SMALL), progress=False)
    unseen = make_trials(steps=40, seed=7, surfaces=UNSEEN)  # 20 steps fit the PB online (slow)
    return folder, trials, unseen, model, no_pb


def test_cold_start_gives_one_curve_per_trained_surface_and_predictor(setup):
    _, trials, _, model, no_pb = setup
    result = cold_start(model, no_pb, trials, warmups=(0, 1, 5, 30))
    assert result["warmups"] == [0, 1, 5, 30] and result["horizon"] == 4
    assert sorted(result["surfaces"]) == sorted(TRAINED)
    for rows in result["surfaces"].values():
        assert set(rows) == {"ttnpb", "no_pb"}
        for curve in rows.values():
            assert len(curve) == 4 and all(math.isfinite(v) and v > 0 for v in curve)
    # the figure of one point, computed directly: TTNPB with the surface's trained PB, 5 steps of history
    sequences = [s for s in prepare_trials(trials, model.config.validation_fraction)
                 if s.info.surface == "soft_grippy"]
    pb = torch.as_tensor(model.pb_for_surface("soft_grippy"), dtype=torch.float32)
    direct = rmse_over_horizon([rollout_squared_errors(model.network, pb, s, 4, 5) for s in sequences], 4)
    assert result["surfaces"]["soft_grippy"]["ttnpb"][2] == pytest.approx(direct)


def test_cold_start_refuses_bad_models_and_settings(setup):
    _, trials, unseen, model, no_pb = setup
    with pytest.raises(PBValueError, match="has no PB"):
        cold_start(no_pb, no_pb, trials)
    with pytest.raises(PBValueError, match="baseline model was trained with PBs"):
        cold_start(model, model, trials)
    with pytest.raises(PBValueError, match="warmups"):
        cold_start(model, no_pb, trials, warmups=(0, -1))
    with pytest.raises(PBValueError, match="no trial of a trained surface"):
        cold_start(model, no_pb, unseen)


def test_unseen_surface_compares_the_four_predictors(setup):
    _, _, unseen, model, _ = setup
    result = unseen_surface(model, unseen, fit_fraction=0.5)  # two trials of one surface: pooled
    entry = result["surfaces"]["stiff_grippy"]
    assert set(UNSEEN_PREDICTORS) <= set(entry) and entry["nearest"] in TRAINED
    assert all(math.isfinite(entry[name]) and entry[name] > 0 for name in UNSEEN_PREDICTORS)
    assert len(entry["fitted_pbs"]) == len(unseen) == 2
    # the PB fitted online moved away from p0 = 0, and each predictor is its plain rollout
    sequences = prepare_trials(unseen, 0.5)
    with torch_threads(1):
        fitted = fit_pb_online(model, unseen[0], sequences[0].n_train)
    assert np.allclose(entry["fitted_pbs"][0], fitted) and np.linalg.norm(fitted) > 0
    p0 = torch.zeros(2)
    zero = rmse_over_horizon([rollout_squared_errors(model.network, p0, s, 4) for s in sequences], 4)
    persistence = rmse_over_horizon([rollout_squared_errors(None, p0, s, 4) for s in sequences], 4)
    assert entry["zero_pb"] == pytest.approx(zero) and entry["persistence"] == pytest.approx(persistence)
    assert entry["online_pb"] != entry["zero_pb"]


def test_unseen_surface_refuses_trained_surfaces_and_bad_fractions(setup):
    _, trials, unseen, model, _ = setup
    with pytest.raises(PBValueError, match="are not unseen"):
        unseen_surface(model, trials[:1])
    with pytest.raises(PBValueError, match="fit_fraction"):
        unseen_surface(model, unseen, fit_fraction=1.0)


def test_both_analyses_from_files_write_their_figures(setup):
    folder, trials, unseen, _, _ = setup
    out = folder / "out"
    train, held_out = write_dataset(folder / "train.h5", trials), write_dataset(folder / "unseen.h5", unseen)
    result = run_pb_value(folder / "ttnpb.pt", folder / "no_pb.pt", train, held_out, out, warmups=(0, 2, 10))
    assert result["cold_start"]["warmups"] == [0, 2, 10] and "stiff_grippy" in result["unseen"]["surfaces"]
    for name in ("cold_start.png", "unseen_surface.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

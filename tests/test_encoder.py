"""The PB encoder: trained on the trials' windows it estimates a trial's PB better than chance; its file
sits beside the model, round-trips, and refuses another model or a damaged file with one clear error."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb.cli import main
from ttnpb.config import ConfigError
from ttnpb.model.checkpoint import ModelFileError
from ttnpb.model.encoder import (
    EncoderConfig,
    EncoderInputError,
    encoder_path_for,
    fit_encoder,
    load_encoder,
    load_encoder_for,
    save_encoder,
    transition_features,
)
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import TrainConfig, train_on_trials

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=16, decoder_units=(16,)),
                    window=8, segment=16, batch=8, epochs=25, patience=50, checkpoint_interval=0.0,
                    num_threads=1, pb_lr=0.03)
QUICK = EncoderConfig(window=6, units=32, iterations=400, batch=64)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    trials = make_trials(steps=150)
    folder = tmp_path_factory.mktemp("encoder")
    model = train_on_trials(trials, folder / "ttnpb.pt", SMALL, progress=False, log_dir=folder / "tb")
    return model, trials, folder


@pytest.fixture(scope="module")
def fitted(trained):
    model, trials, _ = trained
    return fit_encoder(model, trials, QUICK)


def test_held_out_windows_give_pbs_nearer_their_trials_own_than_chance(trained, fitted) -> None:
    model, trials, _ = trained
    encoder, report = fitted
    assert report["chance_rmse"] > 0
    assert report["validation_rmse"] < 0.7 * report["chance_rmse"], report
    # one held-out window of each trial: the estimate is nearer its own trial's PB than the mean PB is
    pbs = model.pbs_numpy()
    nearer = 0
    for index, trial in enumerate(trials):
        f = trial.flat_forces
        estimate = encoder.estimate(f[-7:-1], trial.position[-7:-1], trial.inputs[-7:-1], f[-6:])
        nearer += np.linalg.norm(estimate - pbs[index]) < np.linalg.norm(pbs.mean(0) - pbs[index])
    assert nearer >= len(trials) - 1, nearer


def test_estimate_reads_only_the_newest_window_and_accepts_one_transition(fitted) -> None:
    encoder, _ = fitted
    rng = np.random.default_rng(0)
    f, x, u = rng.normal(80, 30, (20, 72)), rng.normal(0, 10, (20, 3)), rng.normal(0, 30, (20, 3))
    nf = f + rng.normal(0, 5, (20, 72))
    full = encoder.estimate(f, x, u, nf)
    newest = encoder.estimate(f[-QUICK.window:], x[-QUICK.window:], u[-QUICK.window:], nf[-QUICK.window:])
    np.testing.assert_allclose(full, newest, rtol=1e-6)
    assert encoder.estimate(f[-1:], x[-1:], u[-1:], nf[-1:]).shape == (2,)
    for args in ((f[:0], x[:0], u[:0], nf[:0]),  # no transition
                 (f[:, :5], x, u, nf),  # forces of 5 values: before, a torch size mismatch
                 (f, x[:2], u, nf)):  # positions of 2 rows for 20 transitions: before, torch.cat's error
        with pytest.raises(EncoderInputError, match=r"encoder estimate: forces, positions, inputs, "
                                                    r"next_forces have shapes .* with L >= 1"):
            encoder.estimate(*args)


def test_estimate_refuses_nan_or_inf_in_the_window_it_reads(fitted) -> None:
    encoder, _ = fitted
    rng = np.random.default_rng(2)
    f, x, u = rng.normal(80, 30, (12, 72)), rng.normal(0, 10, (12, 3)), rng.normal(0, 30, (12, 3))
    nf = f + rng.normal(0, 5, (12, 72))
    f[0, 0] = np.nan  # older than the window of 6: never read
    assert np.isfinite(encoder.estimate(f, x, u, nf)).all()
    bad_forces = f.copy()
    bad_forces[-1, 4] = np.inf  # an inf the MLP's tanh would saturate into a finite PB
    with pytest.raises(EncoderInputError, match=r"encoder estimate: forces hold NaN or inf "
                                                r"\(row 5 of the newest 6, column 4\)"):
        encoder.estimate(bad_forces, x, u, nf)
    bad_inputs = u.copy()
    bad_inputs[-3, 2] = np.nan
    with pytest.raises(EncoderInputError,
                       match=r"inputs hold NaN or inf \(row 3 of the newest 6, column 2\)"):
        encoder.estimate(f, x, bad_inputs, nf)


def test_the_file_round_trips_beside_the_model_and_refuses_another_model(trained, fitted, tmp_path) -> None:
    model, _, folder = trained
    encoder, _ = fitted
    path = save_encoder(encoder, encoder_path_for(folder / "ttnpb.pt"))
    assert path == folder / "ttnpb.encoder.pt"
    loaded = load_encoder_for(folder / "ttnpb.pt", model)
    rng = np.random.default_rng(1)
    f = rng.normal(80, 30, (5, 72))
    args = (f, rng.normal(0, 10, (5, 3)), rng.normal(0, 30, (5, 3)), f + 1.0)
    np.testing.assert_array_equal(loaded.estimate(*args), encoder.estimate(*args))
    other = type(model)(network=model.network, pbs=model.pbs + 0.5, trials=model.trials, config=model.config)
    with pytest.raises(ModelFileError, match="fitted to another model"):
        load_encoder(path, other)
    damaged = tmp_path / "bad.encoder.pt"
    damaged.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ModelFileError, match="damaged or not a ttnpb encoder file"):
        load_encoder(damaged, model)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ModelFileError, match="not a ttnpb encoder file"):
        load_encoder(tmp_path / "other.pt", model)
    with pytest.raises(ModelFileError, match="train-encoder"):
        load_encoder_for(tmp_path / "ttnpb.pt", model)
    # a file whose contents would give NaN PBs, or that a loader would fail on with a raw error
    payload = torch.load(path, weights_only=True)
    for key, value, message in (("state_dict", {k: torch.full_like(v, float("nan"))
                                                 for k, v in payload["state_dict"].items()},
                                 r"weights \S+ hold NaN or inf"),
                                ("trained_pbs", [[1.0, 2.0], [3.0]], r"damaged encoder file"),
                                ("metadata", [1, 2], r"metadata is a list, expected a mapping")):
        torch.save({**payload, key: value}, tmp_path / "odd.pt")
        with pytest.raises(ModelFileError, match=rf"odd\.pt: {message}"):
            load_encoder(tmp_path / "odd.pt", model)


def test_bad_encoder_settings_are_rejected() -> None:
    for field, value in (("window", 0), ("units", -1), ("iterations", 0), ("lr", 0.0)):
        with pytest.raises(ConfigError, match=f"encoder.{field}"):
            EncoderConfig(**{field: value})


def test_cli_trains_the_encoder_beside_the_model_and_rejects_bad_options(trained, tmp_path, capsys) -> None:
    model, trials, folder = trained
    dataset = write_dataset(tmp_path / "train.h5", trials)
    model_path = tmp_path / "ttnpb.pt"
    model_path.write_bytes((folder / "ttnpb.pt").read_bytes())
    assert main(["train-encoder", str(model_path), str(dataset), "--iterations", "20", "--window", "4",
                 "--no-progress"]) == 0
    assert (tmp_path / "ttnpb.encoder.pt").is_file()
    assert "validation_rmse" in capsys.readouterr().out
    assert main(["train-encoder", str(model_path), str(dataset), "--window", "0"]) == 2
    assert "encoder.window = 0" in capsys.readouterr().err
    assert main(["train-encoder", str(tmp_path / "missing.pt"), str(dataset)]) == 2
    assert "no such model file" in capsys.readouterr().err


def test_a_window_longer_than_every_run_of_the_data_is_refused(trained, tmp_path, capsys) -> None:
    model, trials, folder = trained
    # 150 steps, 80 % for training: 119 training transitions per trial
    with pytest.raises(EncoderInputError, match=r"^window = 100000: longer than the longest run of training "
                                                r"transitions in the dataset \(119\); expected <= 119$"):
        fit_encoder(model, trials, EncoderConfig(window=100_000, iterations=1))
    dataset = write_dataset(tmp_path / "train.h5", trials)
    assert main(["train-encoder", str(folder / "ttnpb.pt"), str(dataset), "--window", "100000",
                 "--out", str(tmp_path / "e.pt"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttnpb: error: window = 100000: longer than the longest run")
    assert not (tmp_path / "e.pt").exists()


def test_a_model_trained_without_pb_is_refused(trained, tmp_path, capsys) -> None:
    import dataclasses

    from ttnpb.model.checkpoint import save_model

    model, trials, _ = trained
    no_pb = dataclasses.replace(model, config=dataclasses.replace(model.config, use_pb=False),
                                pbs=torch.zeros_like(model.pbs))
    with pytest.raises(EncoderInputError, match=r"trained without PB \(ttnpb train --no-pb\)"):
        fit_encoder(no_pb, trials, QUICK)
    path = save_model(no_pb, tmp_path / "nopb.pt")
    dataset = write_dataset(tmp_path / "train.h5", trials)
    assert main(["train-encoder", str(path), str(dataset), "--iterations", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained without PB" in err[0]
    assert not encoder_path_for(path).exists()


def test_a_transitions_embedding_is_the_same_alone_and_in_a_window(fitted) -> None:
    """The hybrid estimator embeds each transition once, as it arrives, and keeps it: the embedding of a
    transition alone must be its row of a window's, and the PB of kept embeddings the window's estimate."""
    encoder, _ = fitted
    rng = np.random.default_rng(3)
    n = QUICK.window
    f = rng.normal(80, 30, (n, 72))
    args = (f, rng.normal(0, 10, (n, 3)), rng.normal(0, 30, (n, 3)), f + rng.normal(0, 2, (n, 72)))
    window = encoder.embed(*args)
    assert window.shape == (n, QUICK.units) and window.dtype == np.float32
    alone = np.concatenate([encoder.embed(*(a[i:i + 1] for a in args)) for i in range(n)])
    np.testing.assert_array_equal(alone, window)
    np.testing.assert_array_equal(encoder.pb_of(alone), encoder.estimate(*args))
    # the compiled inference computes the PBEncoder module's function (to float32 round-off)
    tensors = [torch.as_tensor(np.asarray(a, np.float32)) for a in args]
    features = transition_features(encoder.network, *tensors)  # (n, 150)
    with torch.no_grad():
        expected = encoder.encoder(features[None])[0].double().numpy()
    np.testing.assert_allclose(encoder.estimate(*args), expected, rtol=0, atol=1e-5)
    with pytest.raises(EncoderInputError, match=r"embeddings of shape \(0, 32\)"):
        encoder.pb_of(window[:0])


def test_the_compiled_features_are_transition_features_to_the_last_bit(fitted) -> None:
    encoder, _ = fitted
    rng = np.random.default_rng(4)
    f = rng.normal(80, 30, (4, 72)).astype(np.float32)
    args = (f, rng.normal(0, 10, (4, 3)).astype(np.float32), rng.normal(0, 30, (4, 3)).astype(np.float32),
            (f + rng.normal(0, 2, (4, 72))).astype(np.float32))
    features = transition_features(encoder.network, *(torch.from_numpy(a) for a in args)).numpy()
    encoder.estimate(*args)  # makes the compiled inference's arrays
    inference = encoder._inference
    assert inference is not None
    again = (np.concatenate([*args[:3], args[3] - args[0]], axis=-1) - inference.mean) / inference.std
    np.testing.assert_array_equal(again, features)


def test_a_change_of_the_encoders_weights_is_seen_by_the_next_estimate(trained) -> None:
    model, trials, _ = trained
    encoder, _ = fit_encoder(model, trials, EncoderConfig(window=4, units=16, iterations=20, batch=16))
    rng = np.random.default_rng(5)
    f = rng.normal(80, 30, (4, 72))
    args = (f, rng.normal(0, 10, (4, 3)), rng.normal(0, 30, (4, 3)), f + 1.0)
    before = encoder.estimate(*args)
    with torch.no_grad():
        encoder.encoder.head[-1].bias.add_(0.25)  # in place: the compiled copies must be made again
    np.testing.assert_allclose(encoder.estimate(*args), before + 0.25, rtol=0, atol=1e-5)

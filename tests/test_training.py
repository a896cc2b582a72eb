"""Training: PBs start at 0 and learn, the model learns a generated system well below persistence,
reproducibility from a seed, resume, early stop, bad input, the dataset file and the command line."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from model_data import make_trials, write_dataset
from ttnpb.commands import model as model_command
from ttnpb.config import ConfigError
from ttnpb.model import training
from ttnpb.model.checkpoint import ModelFileError, load_model
from ttnpb.model.network import NetworkConfig
from ttnpb.model.training import (
    TrainConfig,
    TrainingDataError,
    heldout_losses,
    init_model,
    normalized_mse,
    prepare_trials,
    resume_path,
    split_index,
    train,
    train_on_trials,
)

# a small network for the mechanics tests (the learning test uses the paper's)
TINY = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                   window=8, segment=16, batch=8, epochs=4, patience=50, checkpoint_interval=0.0,
                   num_threads=1)
# what the learning test trains with: the paper's network on 3 surfaces x 2 σ x 200 steps
LEARN = TrainConfig(window=16, segment=16, batch=32, epochs=60, patience=30, num_threads=1)


@pytest.fixture(scope="module")
def small_trials():
    return make_trials(steps=120)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    trials = make_trials(steps=200)
    out = tmp_path_factory.mktemp("learn") / "ttnpb.pt"
    model = train_on_trials(trials, out, LEARN, progress=False, log_dir=out.parent / "tb")
    return model, trials, out


def test_split_index_holds_out_the_last_part() -> None:
    assert split_index(1000, 0.2) == 800
    assert split_index(10, 0.2) == 8
    assert split_index(3, 0.01) == 2  # at least one held-out step


def test_pbs_start_at_zero_and_receive_gradients(small_trials) -> None:
    sequences = prepare_trials(small_trials, 0.2)
    network, pbs = init_model(TINY, sequences)
    assert pbs.shape == (len(small_trials), 2)
    assert torch.count_nonzero(pbs) == 0 and pbs.requires_grad
    seq = sequences[0]
    predicted, _ = network(seq.forces[None, :-1], seq.position[None, :-1], seq.inputs[None, :-1], pbs[:1])
    normalized_mse(network, predicted, seq.forces[None, 1:]).backward()
    assert pbs.grad[0].abs().sum() > 0  # the trial's own PB gets a gradient ...
    assert pbs.grad[1:].abs().sum() == 0  # ... the others do not
    _, frozen = init_model(replace(TINY, use_pb=False), sequences)
    assert not frozen.requires_grad


def test_training_learns_well_below_persistence(learned) -> None:
    model, trials, out = learned
    meta = model.metadata
    persistence = meta["persistence_validation_loss"]
    # the held-out one-step loss of the trained model, recomputed from the saved file
    loaded = load_model(out)
    sequences = prepare_trials(trials, LEARN.validation_fraction)
    losses = heldout_losses(loaded.network, loaded.pbs, sequences)
    assert losses["persistence"] == pytest.approx(persistence)
    assert losses["model"] == pytest.approx(meta["validation_loss"], rel=1e-4)
    assert losses["model"] < 0.4 * persistence, (losses, meta["history"]["validation"][-5:])
    assert loaded.pbs.norm(dim=1).min() > 1e-3  # every PB moved away from 0
    assert (out.parent / "tb").is_dir() and any((out.parent / "tb").iterdir())  # TensorBoard scalars


def test_model_file_is_the_best_epoch(learned) -> None:
    model, _, out = learned
    history = model.metadata["history"]["validation"]
    assert model.metadata["best_epoch"] == int(np.argmin(history)) + 1
    assert model.metadata["validation_loss"] == pytest.approx(min(history))
    assert resume_path(out).is_file()


def test_no_pb_baseline_keeps_p_at_zero(small_trials, tmp_path: Path) -> None:
    model = train_on_trials(small_trials, tmp_path / "no_pb.pt", replace(TINY, use_pb=False), progress=False)
    assert not model.uses_pb
    assert torch.count_nonzero(model.pbs) == 0
    assert torch.count_nonzero(load_model(tmp_path / "no_pb.pt").pbs) == 0


def test_same_seed_same_model_other_seed_other_model(small_trials, tmp_path: Path) -> None:
    config = replace(TINY, epochs=2)
    a = train_on_trials(small_trials, tmp_path / "a.pt", config, progress=False)
    b = train_on_trials(small_trials, tmp_path / "b.pt", config, progress=False)
    c = train_on_trials(small_trials, tmp_path / "c.pt", replace(config, seed=1), progress=False)
    assert torch.equal(a.pbs, b.pbs)
    assert all(torch.equal(x, y) for x, y in zip(a.network.state_dict().values(),
                                                  b.network.state_dict().values(), strict=True))
    assert not torch.equal(a.pbs, c.pbs)


def test_resume_continues_exactly(small_trials, tmp_path: Path) -> None:
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", TINY, progress=False)
    # the same run cut after 2 epochs (as if it had been killed there), then resumed to 4
    train_on_trials(small_trials, tmp_path / "cut.pt", replace(TINY, epochs=2), progress=False)
    resumed = train_on_trials(small_trials, tmp_path / "cut.pt", TINY, resume=True, progress=False)
    assert resumed.metadata["epochs_run"] == 4
    for key in ("train", "validation"):
        assert resumed.metadata["history"][key] == straight.metadata["history"][key]
    assert torch.equal(resumed.pbs, straight.pbs)
    weights = zip(resumed.network.state_dict().values(), straight.network.state_dict().values(), strict=True)
    assert all(torch.equal(x, y) for x, y in weights)
    # resuming a finished run trains nothing more and returns the same model
    again = train_on_trials(small_trials, tmp_path / "cut.pt", TINY, resume=True, progress=False)
    assert again.metadata["epochs_run"] == 4 and torch.equal(again.pbs, resumed.pbs)


def test_ctrl_c_saves_the_last_completed_epoch_and_resume_goes_on(small_trials, tmp_path: Path,
                                                                  monkeypatch) -> None:
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", TINY, progress=False)
    real_epoch = training._train_epoch
    calls = []

    def interrupted_in_epoch_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_epoch(*args, **kwargs)

    monkeypatch.setattr(training, "_train_epoch", interrupted_in_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        # checkpoints only at the end: what --resume finds was written on the way out
        train_on_trials(small_trials, tmp_path / "m.pt", replace(TINY, checkpoint_interval=1e9),
                        progress=False)
    monkeypatch.undo()
    assert load_model(tmp_path / "m.pt").metadata["epochs_run"] <= 2  # the best of the completed epochs
    resumed = train_on_trials(small_trials, tmp_path / "m.pt", TINY, resume=True, progress=False)
    assert resumed.metadata["history"]["validation"] == straight.metadata["history"]["validation"]
    assert torch.equal(resumed.pbs, straight.pbs)


def test_resume_refuses_another_config_or_dataset(small_trials, tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    train_on_trials(small_trials, out, replace(TINY, epochs=1), progress=False)
    with pytest.raises(ModelFileError, match=r"different training config \(lr: 0.001 -> 0.01\)"):
        train_on_trials(small_trials, out, replace(TINY, lr=1e-2), resume=True, progress=False)
    with pytest.raises(ModelFileError, match="trials .* differ"):
        train_on_trials(small_trials[:-1], out, TINY, resume=True, progress=False)
    resume_path(out).write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError, match="damaged or not a ttnpb training checkpoint"):
        train_on_trials(small_trials, out, TINY, resume=True, progress=False)


def test_early_stop_after_patience_epochs_without_improvement(small_trials, tmp_path: Path) -> None:
    # a learning rate too small to improve by 50%: only the first epoch counts as an improvement
    config = replace(TINY, epochs=20, patience=3, lr=1e-9, min_improvement=0.5)
    model = train_on_trials(small_trials, tmp_path / "m.pt", config, progress=False)
    assert model.metadata["best_epoch"] == 1
    assert model.metadata["epochs_run"] == 4
    assert model.metadata["stopped_early"]


def test_bad_configs_are_named() -> None:
    with pytest.raises(ConfigError, match="training.window = 0"):
        TrainConfig(window=0)
    with pytest.raises(ConfigError, match="training.segment = 8"):
        TrainConfig(window=16, segment=8)
    with pytest.raises(ConfigError, match="training.validation_fraction = 1.5"):
        TrainConfig(validation_fraction=1.5)


def test_config_from_yaml(tmp_path: Path) -> None:
    path = tmp_path / "train.yaml"
    path.write_text("window: 8\nsegment: 24\nnetwork:\n  lstm_units: 16\n")
    config = TrainConfig.from_yaml(path)
    assert (config.window, config.segment, config.network.lstm_units) == (8, 24, 16)
    path.write_text("windw: 8\n")
    with pytest.raises(ConfigError, match="unknown key.*windw"):
        TrainConfig.from_yaml(path)


def test_bad_data_is_named(small_trials, tmp_path: Path) -> None:
    with pytest.raises(TrainingDataError, match="too few"):
        train_on_trials(make_trials(steps=6), tmp_path / "m.pt", TINY, progress=False)
    broken = make_trials(steps=60)
    broken[1].forces[30, 4, 2] = np.nan
    with pytest.raises(TrainingDataError, match="trial_001: forces is not finite at step 30"):
        train_on_trials(broken, tmp_path / "m.pt", TINY, progress=False)
    with pytest.raises(TrainingDataError, match="no trials"):
        train_on_trials([], tmp_path / "m.pt", TINY, progress=False)


def test_train_reads_the_dataset_store_and_the_command_line_runs(small_trials, tmp_path: Path,
                                                                 capsys) -> None:
    dataset = write_dataset(tmp_path / "train.h5", small_trials)
    model = train(dataset, tmp_path / "api.pt", replace(TINY, epochs=1), progress=False)
    assert [t.name for t in model.trials] == [t.name for t in small_trials]
    assert [t.surface for t in model.trials] == [t.surface for t in small_trials]
    assert model.trials[1].sigma == (3.0, 10.0)

    parser = argparse.ArgumentParser(prog="ttnpb")
    model_command.register(parser.add_subparsers())
    config = tmp_path / "tiny.yaml"
    config.write_text("network:\n  encoder_units: [32, 16]\n  lstm_units: 8\n  decoder_units: [16]\n"
                      "window: 8\nsegment: 16\n")
    args = parser.parse_args(["train", str(dataset), "--out", str(tmp_path / "cli.pt"), "--config",
                              str(config), "--epochs", "1", "--threads", "1", "--no-progress"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "best epoch 1 of 1" in out and "trial_005" in out
    assert load_model(tmp_path / "cli.pt").config.network.lstm_units == 8
    assert (tmp_path / "runs" / "cli").is_dir()
    with pytest.raises(SystemExit) as help_exit:
        parser.parse_args(["train", "--help"])
    assert help_exit.value.code == 0
    args = parser.parse_args(["train", str(dataset), "--out", str(tmp_path / "x.pt"), "--window", "0"])
    with pytest.raises(ConfigError, match="command line: training.window = 0"):
        args.func(args)

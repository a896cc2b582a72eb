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
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.training import (
    TrainingDataError,
    TrainingLoss,
    controlled_summary,
    heldout_losses,
    init_model,
    normalized_mse,
    prepare_trials,
    resume_path,
    split_index,
    train,
    train_on_trials,
)
from ttnpb.sensor.layout import FORCE_SUMMARY, TAXEL_XY_CM, force_modes, moments

TAXEL_Y_POSITIVE = TAXEL_XY_CM[:, 1] > 0  # (24,) the taxels on the left half of the pad
# a small network for the mechanics tests (the learning test uses the paper's)
TINY = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                   window=8, segment=16, batch=8, epochs=4, patience=50, checkpoint_interval=0.0,
                   num_threads=1)
# what the learning test trains with: the paper's network on 3 surfaces x 2 σ x 200 steps (summary weight
# 0.5: this generated system's moments are large against its forces' changes, see training's docstring;
# the summary of F_z alone: with all three axes' modes, 60 epochs on these 960 steps left the R² of τ_roll
# at −0.08, the network busy with F_y's modes, which follow the path's phase)
LEARN = TrainConfig(window=16, segment=16, batch=32, epochs=60, patience=30, num_threads=1,
                    summary_weight=0.5, summary_axes="z")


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
    objective = TrainingLoss.for_training(LEARN, sequences)  # what training minimised and validated with
    losses = heldout_losses(loaded.network, loaded.pbs, sequences, objective, warmup=LEARN.validation_warmup)
    assert losses["persistence"] == pytest.approx(persistence)
    assert losses["model"] == pytest.approx(meta["validation_loss"], rel=1e-4)
    assert losses["model"] < 0.7 * persistence, (losses, meta["history"]["validation"][-5:])
    plain = heldout_losses(loaded.network, loaded.pbs, sequences)  # the MSE of F alone
    assert plain["model"] < 0.4 * plain["persistence"], plain
    assert loaded.pbs.norm(dim=1).min() > 1e-3  # every PB moved away from 0
    assert (out.parent / "tb").is_dir() and any((out.parent / "tb").iterdir())  # TensorBoard scalars


def test_the_trained_model_predicts_how_the_inputs_move_the_moments(learned) -> None:
    # the generated system's moments follow τ_ref: Δτ = 0.5 · rate · (τ_ref − τ). The one-step change of
    # τ_roll that the model predicts on the held-out parts explains most of the true change
    model, trials, _ = learned
    r2 = []
    for k, seq in enumerate(prepare_trials(trials, LEARN.validation_fraction)):
        with torch.no_grad():
            predicted, _ = model.network(seq.forces[None, :-1], seq.position[None, :-1],
                                         seq.inputs[None, :-1], model.pbs[k : k + 1])
        first = seq.n_train - 1
        now = controlled_summary(seq.forces[first:-1])[:, 0]
        true_change = controlled_summary(seq.forces[first + 1 :])[:, 0] - now
        predicted_change = controlled_summary(predicted[0, first:])[:, 0] - now
        r2.append(1 - float((true_change - predicted_change).pow(2).mean() / true_change.var()))
    assert np.median(r2) > 0.5, r2


def test_the_summary_term_of_the_loss(small_trials) -> None:
    forces = torch.randn(5, 72, dtype=torch.float64) * 50 + 100  # (N, 72)
    fz = forces.reshape(5, 24, 3)[..., 2].numpy()
    summary = controlled_summary(forces).numpy()  # (N, 3): (τ_roll, τ_pitch, F^ave_z)
    np.testing.assert_allclose(summary[:, :2], moments(fz), rtol=1e-5)
    np.testing.assert_allclose(summary[:, 2], fz.mean(axis=1), rtol=1e-5)

    config = replace(TINY, summary_weight=2.0, summary_axes="z")
    sequences = prepare_trials(small_trials, config.validation_fraction)
    loss = TrainingLoss.for_training(config, sequences)
    # scaled so that persistence errs as much in the summary term as in the MSE of F
    persistence = [(s.forces[: s.n_train - 1], s.forces[1 : s.n_train]) for s in sequences]
    now, after = (torch.cat(rows) for rows in zip(*persistence, strict=True))
    network, _ = init_model(config, sequences)
    summary_error = (controlled_summary(now) - controlled_summary(after)) / torch.tensor(loss.summary_scale)
    assert float(summary_error.pow(2).mean()) == pytest.approx(float(normalized_mse(network, now, after)),
                                                               rel=0.05)

    target = sequences[0].forces[None, 1:20]  # (1, 19, 72)
    plain = TrainingLoss()
    assert float(plain(network, target, target)) == 0.0 and float(loss(network, target, target)) == 0.0
    # an error the summary does not see (Fx of every taxel) costs the same with and without the term
    fx_error = target.clone()
    fx_error[..., 0::3] += 5.0
    plain_fx = float(normalized_mse(network, fx_error, target))
    assert float(loss(network, fx_error, target)) == pytest.approx(plain_fx)
    # an error of the left-right balance of Fz (the roll moment) costs more with the term, by its formula
    roll_error = target.clone()
    left = torch.tensor(TAXEL_Y_POSITIVE)
    roll_error[..., 2::3] += torch.where(left, 5.0, -5.0)
    extra = (controlled_summary(roll_error) - controlled_summary(target)) / torch.tensor(loss.summary_scale)
    assert float(loss(network, roll_error, target)) == pytest.approx(
        float(normalized_mse(network, roll_error, target) + 2.0 * extra.pow(2).mean()), rel=1e-5)
    assert float(extra[..., 0].abs().min()) > 0


def test_the_summary_term_over_all_axes(small_trials) -> None:
    # force_modes: per axis (mean(f·y), −mean(f·x), mean(f)); its z columns are the controlled summary
    modes = force_modes("xyz")  # (72, 9)
    assert modes.shape == (72, 9)
    np.testing.assert_array_equal(modes[:, 6:], FORCE_SUMMARY)
    forces = torch.randn(4, 72, dtype=torch.float64) * 30 + 50
    fy = forces.reshape(4, 24, 3)[..., 1].numpy()
    projected = forces.numpy() @ modes
    np.testing.assert_allclose(projected[:, 3:5], moments(fy), rtol=1e-6)
    np.testing.assert_allclose(projected[:, 5], fy.mean(axis=1), rtol=1e-6)

    sequences = prepare_trials(small_trials, TINY.validation_fraction)
    network, _ = init_model(TINY, sequences)
    z_only = TrainingLoss.for_training(replace(TINY, summary_weight=1.0, summary_axes="z"), sequences)
    every_axis = TrainingLoss.for_training(replace(TINY, summary_weight=1.0, summary_axes="xyz"), sequences)
    assert len(z_only.summary_scale) == 3 and len(every_axis.summary_scale) == 9
    assert every_axis.summary_scale[6:] == pytest.approx(z_only.summary_scale)  # the same modes, same data
    # a left-right gradient of Fy: invisible to the z-only summary, costed by the all-axes one
    target = sequences[0].forces[None, 1:20]  # (1, 19, 72)
    fy_gradient = target.clone()
    fy_gradient[..., 1::3] += torch.where(torch.tensor(TAXEL_Y_POSITIVE), 5.0, -5.0)
    plain = float(normalized_mse(network, fy_gradient, target))
    assert float(z_only(network, fy_gradient, target)) == pytest.approx(plain)
    assert float(every_axis(network, fy_gradient, target)) > plain * 1.01
    assert float(every_axis(network, target, target)) == 0.0


def test_bad_summary_axes_are_refused() -> None:
    for bad in ("", "w", "zz", 3):
        with pytest.raises(ConfigError, match="summary_axes"):
            replace(TINY, summary_axes=bad)
    with pytest.raises(ValueError, match="axes"):
        force_modes("q")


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


def test_constant_learning_rates_train_and_resume(small_trials, tmp_path: Path) -> None:
    constant = replace(TINY, lr_decay_factor=1.0, lr_decay_patience=0)  # 1: no decay on a plateau
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", constant, progress=False)
    train_on_trials(small_trials, tmp_path / "cut.pt", replace(constant, epochs=2), progress=False)
    resumed = train_on_trials(small_trials, tmp_path / "cut.pt", constant, resume=True, progress=False)
    assert resumed.metadata["history"]["validation"] == straight.metadata["history"]["validation"]
    state = torch.load(resume_path(tmp_path / "cut.pt"), weights_only=True)
    assert state["scheduler"] is None
    assert [group["lr"] for group in state["optimizer"]["param_groups"]] == [constant.lr, constant.pb_lr]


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
    # another recording with the same trials (names, lengths): its steps are not the ones trained on
    with pytest.raises(ModelFileError, match="recorded steps differ"):
        train_on_trials(make_trials(steps=120, seed=1), out, TINY, resume=True, progress=False)
    resume_path(out).write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError, match="damaged or not a ttnpb training checkpoint"):
        train_on_trials(small_trials, out, TINY, resume=True, progress=False)


def test_a_checkpoint_from_before_the_data_digest_resumes_on_names_and_lengths(small_trials,
                                                                             tmp_path: Path) -> None:
    out = tmp_path / "m.pt"
    train_on_trials(small_trials, out, replace(TINY, epochs=1), progress=False)
    state = torch.load(resume_path(out), weights_only=False)
    del state["data_digest"]
    torch.save(state, resume_path(out))
    resumed = train_on_trials(small_trials, out, replace(TINY, epochs=2), resume=True, progress=False)
    assert resumed.metadata["epochs_run"] == 2


def test_a_checkpoint_from_before_the_validation_warmup_resumes_as_it_validated(small_trials,
                                                                                tmp_path: Path) -> None:
    # a checkpoint written before validation_warmup existed validated from each trial's start
    out = tmp_path / "m.pt"
    train_on_trials(small_trials, out, replace(TINY, epochs=1), progress=False)
    state = torch.load(resume_path(out), weights_only=False)
    del state["config"]["validation_warmup"]
    torch.save(state, resume_path(out))
    with pytest.raises(ModelFileError, match=r"different training config \(validation_warmup: None -> 64\)"):
        train_on_trials(small_trials, out, replace(TINY, epochs=2), resume=True, progress=False)
    resumed = train_on_trials(small_trials, out, replace(TINY, epochs=2, validation_warmup=None), resume=True,
                              progress=False)
    assert resumed.metadata["epochs_run"] == 2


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


@pytest.mark.parametrize(("text", "message"), [
    ("network: {n_force: 71}\n", r"train\.yaml\.network: network\.n_force = 71: expected 72, the sensor's"),
    ("network: {n_input: 4}\n", r"train\.yaml\.network: network\.n_input = 4: expected 3, the width of u"),
    ("network: {encoder_units: []}\n",
     r"train\.yaml\.network: network\.encoder_units = \(\): expected a list of at least one layer"),
    ("network: {n_pb: 1}\n", r"train\.yaml\.network: network\.n_pb = 1: expected an integer >= 2"),
    ("num_threads: 100000\n",
     r"train\.yaml: training\.num_threads = 100000: expected 0 \(torch's setting\) to"),
])
def test_a_network_or_thread_count_the_code_cannot_run_is_refused(tmp_path: Path, text: str,
                                                                   message: str) -> None:
    path = tmp_path / "train.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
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


def test_heldout_losses_batch_trials_of_equal_length_and_equal_one_trial_at_a_time() -> None:
    """Trials of the same length run as one batch; the result is the per-trial computation's, with trials
    of another length in the same call."""
    sequences = prepare_trials(make_trials(60, seed=3)[:3] + make_trials(45, seed=4)[:2], 0.2)
    network, _ = init_model(TINY, sequences)
    pbs = torch.randn(len(sequences), TINY.network.n_pb)
    objective = TrainingLoss(summary_weight=1.0, summary_axes="z")
    total, count = {"model": 0.0, "persistence": 0.0}, 0
    with torch.no_grad():
        for k, seq in enumerate(sequences):  # one trial at a time, from the zero state
            predicted, _ = network(seq.forces[None, :-1], seq.position[None, :-1], seq.inputs[None, :-1],
                                   pbs[k : k + 1])
            target = seq.forces[None, seq.n_train :]
            first = seq.n_train - 1
            total["model"] += objective(network, predicted[:, first:], target).item() * target.shape[1]
            total["persistence"] += (objective(network, seq.forces[None, first:-1], target).item()
                                     * target.shape[1])
            count += target.shape[1]
    batched = heldout_losses(network, pbs, sequences, objective)
    assert batched["model"] == pytest.approx(total["model"] / count, rel=1e-5)
    assert batched["persistence"] == pytest.approx(total["persistence"] / count, rel=1e-6)


@pytest.mark.parametrize("warmup", [0, 5, 1000])
def test_heldout_losses_warm_the_state_up_over_the_steps_before_the_heldout_part(warmup: int) -> None:
    """With ``warmup`` the state starts from zero that many steps before the first held-out prediction (all
    of the training part when it is shorter); the held-out rows and the persistence reference are the same."""
    sequences = prepare_trials(make_trials(60, seed=3)[:3] + make_trials(45, seed=4)[:2], 0.2)
    network, _ = init_model(TINY, sequences)
    pbs = torch.randn(len(sequences), TINY.network.n_pb)
    total, count = 0.0, 0
    with torch.no_grad():
        for k, seq in enumerate(sequences):  # one trial at a time, from the zero state at the warm-up's start
            first = seq.n_train - 1
            start = max(0, first - warmup)
            predicted, _ = network(seq.forces[None, start:-1], seq.position[None, start:-1],
                                   seq.inputs[None, start:-1], pbs[k : k + 1])
            target = seq.forces[None, seq.n_train :]
            total += normalized_mse(network, predicted[:, first - start :], target).item() * target.shape[1]
            count += target.shape[1]
    bounded = heldout_losses(network, pbs, sequences, warmup=warmup)
    assert bounded["model"] == pytest.approx(total / count, rel=1e-5)
    assert bounded["persistence"] == heldout_losses(network, pbs, sequences)["persistence"]
    if warmup == 1000:  # longer than every training part: the whole-trial computation
        assert bounded["model"] == pytest.approx(heldout_losses(network, pbs, sequences)["model"], rel=1e-6)
    else:  # the state's history matters to this untrained network
        assert bounded["model"] != pytest.approx(heldout_losses(network, pbs, sequences)["model"], rel=1e-6)
    assert set(heldout_losses(network, pbs, sequences, warmup=warmup, persistence=False)) == {"model"}


def test_a_negative_validation_warmup_is_refused() -> None:
    with pytest.raises(ConfigError, match="training.validation_warmup = -1: expected >= 0 steps"):
        TrainConfig(validation_warmup=-1)
    assert TrainConfig(validation_warmup=None).validation_warmup is None  # the whole training part


def test_row_shared_adam_steps_each_pb_along_its_gradient() -> None:
    # one (K, 2) table of PBs with gradients of very different scales per coordinate: per-element Adam's
    # first step is -lr·sign(g) (a diagonal of PB space), the row-shared step is parallel to -g
    gradient = torch.tensor([[1.0, 0.01], [-0.2, 0.6]])
    steps = {}
    for name, make in (("element", lambda p: torch.optim.Adam([p], lr=0.1)),
                       ("row", lambda p: training.RowSharedAdam([{"params": [p], "lr": 0.1,
                                                                  "row_shared": True}]))):
        p = torch.nn.Parameter(torch.zeros(2, 2))
        optimizer = make(p)
        p.grad = gradient.clone()
        optimizer.step()
        steps[name] = p.detach().clone()
    assert torch.allclose(steps["element"], -0.1 * gradient.sign(), atol=1e-6)
    direction = -gradient / gradient.norm(dim=1, keepdim=True)
    row = steps["row"] / steps["row"].norm(dim=1, keepdim=True)
    assert torch.allclose(row, direction, atol=1e-6)
    # the step is the same however PB space is rotated
    rotation = torch.tensor([[0.6, -0.8], [0.8, 0.6]])
    p = torch.nn.Parameter(torch.zeros(2, 2))
    optimizer = training.RowSharedAdam([{"params": [p], "lr": 0.1, "row_shared": True}])
    p.grad = gradient @ rotation.T
    optimizer.step()
    assert torch.allclose(p.detach(), steps["row"] @ rotation.T, atol=1e-6)


@pytest.mark.parametrize(("reference_optimizer", "decay"),
                         [(torch.optim.Adam, 0.0), (torch.optim.AdamW, 0.5)])
def test_row_shared_adam_equals_torch_adam_on_other_groups(reference_optimizer, decay: float) -> None:
    # a group without the row flag steps as torch's Adam does, and with a decay as torch's AdamW does
    torch.manual_seed(0)
    weights = [torch.nn.Parameter(torch.randn(3, 4)) for _ in range(2)]
    reference = reference_optimizer([weights[0]], lr=0.01, weight_decay=decay)
    ours = training.RowSharedAdam([{"params": [weights[1]], "lr": 0.01, "weight_decay": decay}])
    with torch.no_grad():
        weights[1].copy_(weights[0])
    for _ in range(5):
        gradient = torch.randn(3, 4)
        for w, optimizer in zip(weights, (reference, ours), strict=True):
            w.grad = gradient.clone()
            optimizer.step()
    assert torch.allclose(weights[0], weights[1], atol=1e-6)


def test_row_shared_pb_moments_train_and_resume(small_trials, tmp_path: Path) -> None:
    config = replace(TINY, pb_second_moment="row")
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", config, progress=False)
    assert torch.count_nonzero(straight.pbs) > 0
    assert load_model(tmp_path / "straight.pt").config.pb_second_moment == "row"
    train_on_trials(small_trials, tmp_path / "cut.pt", replace(config, epochs=2), progress=False)
    resumed = train_on_trials(small_trials, tmp_path / "cut.pt", config, resume=True, progress=False)
    assert torch.equal(resumed.pbs, straight.pbs)
    with pytest.raises(ModelFileError, match="pb_second_moment: 'row' -> 'element'"):
        train_on_trials(small_trials, tmp_path / "cut.pt", TINY, resume=True, progress=False)
    with pytest.raises(ConfigError, match="training.pb_second_moment = 'column'"):
        TrainConfig(pb_second_moment="column")


def test_row_shared_adam_decay_without_a_gradient_only_scales() -> None:
    # with no gradient a step only decays: p x (1 - lr x decay)
    p = torch.nn.Parameter(torch.ones(2, 2))
    optimizer = training.RowSharedAdam([{"params": [p], "lr": 0.1, "weight_decay": 2.0, "row_shared": True}])
    p.grad = torch.zeros(2, 2)
    optimizer.step()
    assert torch.allclose(p.detach(), torch.full((2, 2), 0.8))


@pytest.mark.parametrize("second_moment", ["element", "row"])
def test_pb_weight_decay_pulls_the_pbs_towards_zero(small_trials, tmp_path: Path, second_moment: str) -> None:
    config = replace(TINY, epochs=3, pb_second_moment=second_moment)
    plain = train_on_trials(small_trials, tmp_path / "plain.pt", config, progress=False)
    decayed = train_on_trials(small_trials, tmp_path / "decayed.pt", replace(config, pb_weight_decay=50.0),
                              progress=False)
    assert torch.count_nonzero(decayed.pbs) > 0
    # the same seed and data: only the pull towards 0 differs, so every trial's PB ends nearer 0
    assert bool((decayed.pbs.norm(dim=1) < plain.pbs.norm(dim=1)).all())
    assert load_model(tmp_path / "decayed.pt").config.pb_weight_decay == 50.0
    # the weights' own decay leaves the PBs' pull alone and shrinks the weights
    shrunk = train_on_trials(small_trials, tmp_path / "shrunk.pt", replace(config, weight_decay=50.0),
                             progress=False)

    def weights_norm(model) -> float:
        return sum(float(w.detach().norm()) for w in model.network.parameters())

    assert weights_norm(shrunk) < weights_norm(plain)


def test_weight_decay_fields_refuse_negative_values() -> None:
    for name in ("weight_decay", "pb_weight_decay"):
        with pytest.raises(ConfigError, match=f"training.{name} = -0.1.*>= 0"):
            TrainConfig(**{name: -0.1})
    assert TrainConfig().weight_decay == TrainConfig().pb_weight_decay == 0.0  # the paper's: none


def test_cosine_schedule_warms_up_then_decays_to_its_floor() -> None:
    config = TrainConfig(lr_schedule="cosine", lr_warmup_epochs=2, lr_cosine_epochs=6, lr_final_fraction=0.1)
    factors = [training.cosine_lr_factor(config, epoch) for epoch in range(10)]
    assert factors[:3] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert all(a > b for a, b in zip(factors[2:6], factors[3:7], strict=True))  # decreasing over 2..6
    assert factors[4] == pytest.approx(0.1 + 0.9 * 0.5)  # half way down the cosine
    assert factors[6:] == pytest.approx([0.1] * 4)  # the floor, kept
    with pytest.raises(ConfigError, match="training.lr_schedule = 'linear'"):
        TrainConfig(lr_schedule="linear")
    with pytest.raises(ConfigError, match="training.lr_cosine_epochs = 5"):
        TrainConfig(lr_warmup_epochs=5, lr_cosine_epochs=5)
    with pytest.raises(ConfigError, match="training.lr_final_fraction = 0"):
        TrainConfig(lr_final_fraction=0)


def test_cosine_schedule_sets_the_rates_and_resumes_exactly(small_trials, tmp_path: Path) -> None:
    config = replace(TINY, lr_schedule="cosine", lr_warmup_epochs=1, lr_cosine_epochs=3,
                     lr_final_fraction=0.2)
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", config, progress=False)
    state = torch.load(resume_path(tmp_path / "straight.pt"), weights_only=True)
    # after 4 epochs the rates are at the floor: lr_final_fraction of lr and pb_lr
    assert [group["lr"] for group in state["optimizer"]["param_groups"]] == pytest.approx(
        [0.2 * config.lr, 0.2 * config.pb_lr])
    train_on_trials(small_trials, tmp_path / "cut.pt", replace(config, epochs=2), progress=False)
    resumed = train_on_trials(small_trials, tmp_path / "cut.pt", config, resume=True, progress=False)
    assert resumed.metadata["history"]["validation"] == straight.metadata["history"]["validation"]
    assert torch.equal(resumed.pbs, straight.pbs)


def test_weight_average_follows_the_weights_with_a_warm_up() -> None:
    network = TTNPB(TINY.network)
    pbs = torch.zeros(3, 2)
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.zero_()
    average = training.WeightAverage(network, pbs, decay=0.9)
    with torch.no_grad():
        for parameter in network.parameters():
            parameter.fill_(1.0)
    expected = 0.0
    for n in range(1, 41):
        average.update(network, pbs + 1.0)
        expected += (1.0 - min(0.9, (1 + n) / (10 + n))) * (1.0 - expected)
        assert all(torch.allclose(p, torch.full_like(p, expected)) for p in average.network.parameters())
        assert torch.allclose(average.pbs, torch.full_like(pbs, expected))
    assert 0.98 < expected < 1.0  # it approaches the weights, from below


def test_averaged_training_keeps_the_average_and_resumes_exactly(small_trials, tmp_path: Path) -> None:
    config = replace(TINY, weight_average=0.9)
    straight = train_on_trials(small_trials, tmp_path / "straight.pt", config, progress=False)
    # the model file holds what validation scored: its held-out loss is the recorded best
    loss = TrainingLoss.for_training(config, prepare_trials(small_trials, config.validation_fraction))
    sequences = prepare_trials(small_trials, config.validation_fraction)
    saved = load_model(tmp_path / "straight.pt")
    assert heldout_losses(saved.network, saved.pbs, sequences, loss,
                          warmup=config.validation_warmup)["model"] == pytest.approx(
        saved.metadata["validation_loss"], rel=1e-5)
    state = torch.load(resume_path(tmp_path / "straight.pt"), weights_only=True)
    assert not torch.equal(state["average"]["pbs"], state["pbs"])  # the average lags the trained PBs
    train_on_trials(small_trials, tmp_path / "cut.pt", replace(config, epochs=2), progress=False)
    resumed = train_on_trials(small_trials, tmp_path / "cut.pt", config, resume=True, progress=False)
    assert resumed.metadata["history"]["validation"] == straight.metadata["history"]["validation"]
    assert torch.equal(resumed.pbs, straight.pbs)
    with pytest.raises(ConfigError, match="training.weight_average = 1"):
        TrainConfig(weight_average=1.0)

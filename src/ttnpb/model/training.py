"""Training of the TTNPB: one PB per trial, all starting at 0, learned together with the weights by Adam
on the predicted next-step forces. No labels are used.

- Each trial is split in time: the first ``1 - validation_fraction`` trains (weights and the trial's PB),
  the rest is held out, so the validation loss measures prediction on unseen steps of a known surface.
- Truncated BPTT: every epoch each trial's training part is cut at a random offset into segments of
  ``segment`` steps, batched across trials; the network runs a segment ``window`` steps at a time from a
  zero LSTM state, one Adam step per window, the (detached) state carried to the next window.
- Loss (:class:`TrainingLoss`): the normalised MSE of F_{t+1} plus ``summary_weight`` times the MSE of
  the predicted forces' lowest spatial modes (``summary_axes``), scaled so that persistence errs as much
  in them as in the MSE of F. Without it the network does not learn how τ_ref moves the roll moment.
- Validation runs each trial teacher forced, the LSTM state warmed up over the ``validation_warmup``
  steps before its held-out part, and scores the held-out steps (:func:`heldout_losses`); training
  stops after ``patience`` epochs without improvement, halves the learning rates after
  ``lr_decay_patience``, and keeps the best epoch's weights and PBs. The PBs have their own, larger,
  learning rate (``pb_lr``). Optionally (``lr_schedule="cosine"``) the rates follow a warm-up and a
  cosine decay instead (:func:`cosine_lr_factor`), and (``weight_average``) validation scores and the
  model file keeps a moving average of the weights and PBs (:class:`WeightAverage`).

Training runs the network's fully connected layers on oneDNN's fused linear and tanh (``mlp_kernels``,
:mod:`ttnpb.model.mlp_kernels`): the same function as ``nn.Linear`` and ``nn.Tanh``, faster, with other
round-off; the returned model predicts on ATen's modules, as every other user of the network does.

The no-PB baseline is the same network and training with ``use_pb=False`` (p fixed to 0). The reasons
for each default, with the measurements behind them, are in ``docs/method.md`` (Training).
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ttnpb.config import to_dict
from ttnpb.data.trial import Trial
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor, make_executor
from ttnpb.model.baselines import PERSISTENCE
from ttnpb.model.checkpoint import (
    ModelFileError,
    TrainedModel,
    TrialInfo,
    atomic_torch_save,
    load_model,
    model_from_payload,
    model_payload,
    read_torch_file,
    save_model,
)
from ttnpb.model.config import FIELDS_BEFORE_ADDED, TrainConfig
from ttnpb.model.features import trial_position_features
from ttnpb.model.mlp_kernels import mlp_kernels
from ttnpb.model.network import TTNPB, LSTMState
from ttnpb.sensor.layout import FORCE_SUMMARY, force_modes

TRAIN_STATE_FORMAT = "ttnpb-train-state"
TRAIN_STATE_VERSION = 1
# fields of TrainConfig that may differ between a run and its resumption: they say how long to go on, or
# (the kernels) only change the round-off of the same function
RESUMABLE_CHANGES = ("epochs", "patience", "checkpoint_interval", "num_threads", "mlp_kernels")


class TrainingDataError(TTNPBError, ValueError):
    """The training data cannot be used (too short, not finite, no trials); the message names the trial."""


@dataclass
class Sequences:
    """One trial as float32 tensors, with its train/held-out split."""

    info: TrialInfo
    forces: torch.Tensor  # (T, 72) [sensor unit] F_t, taxel-major
    position: torch.Tensor  # (T, N_x) x_t (ttnpb.model.features: [mm], then [deg] with orientation)
    inputs: torch.Tensor  # (T, 3) u_t
    n_train: int  # rows [0, n_train) are the training part, [n_train, T) held out

    def __len__(self) -> int:
        return len(self.forces)


def split_index(length: int, validation_fraction: float) -> int:
    """Number of leading rows of a trial of ``length`` steps that belong to its training part."""
    return length - max(1, int(round(length * validation_fraction)))


def prepare_trials(trials: Sequence[Trial], validation_fraction: float, min_train_steps: int = 2,
                   min_heldout_steps: int = 2, *, position_features: str = "xyz") -> list[Sequences]:
    """Trials as tensors with their split, checked (finite values, long enough parts); x_t is what
    ``position_features`` names (the model's ``NetworkConfig.position_features``,
    :mod:`ttnpb.model.features`)."""
    if not trials:
        raise TrainingDataError("no trials to train on")
    prepared = []
    for trial in trials:
        forces = np.asarray(trial.flat_forces, dtype=np.float32)  # (T, 72)
        arrays = {"forces": forces, "position": trial_position_features(position_features, trial),
                  "inputs": np.asarray(trial.inputs, dtype=np.float32)}
        for name, values in arrays.items():
            bad = ~np.isfinite(values)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise TrainingDataError(f"trial {trial.name}: {name} is not finite at step {row}")
        n_train = split_index(len(trial), validation_fraction)
        if n_train < min_train_steps or len(trial) - n_train < min_heldout_steps:
            raise TrainingDataError(
                f"trial {trial.name}: {len(trial)} steps are too few for a training part of at least "
                f"{min_train_steps} and a held-out part of at least {min_heldout_steps} steps"
            )
        info = TrialInfo(trial.name, trial.surface, (float(trial.sigma[0]), float(trial.sigma[1])))
        prepared.append(Sequences(info, *(torch.from_numpy(v) for v in arrays.values()), n_train=n_train))
    return prepared


def read_dataset(dataset_path: str | Path) -> list[Trial]:
    """Every trial of a dataset file written by ``ttnpb collect`` (ttnpb.data.dataset)."""
    from ttnpb.data.dataset import read_trials

    return read_trials(dataset_path)


def fit_normalizer(network: TTNPB, sequences: Sequence[Sequences]) -> None:
    """Set the network's normaliser from the training parts of all trials."""
    rows = [(s.forces[: s.n_train], s.position[: s.n_train], s.inputs[: s.n_train],
             s.forces[1 : s.n_train] - s.forces[: s.n_train - 1]) for s in sequences]
    forces, position, inputs, change = (torch.cat(parts) for parts in zip(*rows, strict=True))
    network.normalizer.fit(forces, position, inputs, change=change)


def normalized_mse(network: TTNPB, predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of forces (..., 72) in the normaliser's units (each feature has unit std)."""
    n = network.normalizer
    return (n.encode("force", predicted) - n.encode("force", target)).pow(2).mean()


_FORCE_SUMMARY = torch.tensor(FORCE_SUMMARY, dtype=torch.float32)  # (72, 3) F -> (τ_roll, τ_pitch, F^ave_z)


def controlled_summary(forces: torch.Tensor) -> torch.Tensor:
    """(τ_roll, τ_pitch, F^ave_z) of forces (..., 72) -> (..., 3): what the P-controller acts on."""
    return forces @ _FORCE_SUMMARY.to(forces.dtype)


@dataclass(frozen=True)
class TrainingLoss:
    """What training minimises and validation measures (see the module docstring): the normalised MSE of
    the predicted F_{t+1} plus ``summary_weight`` x the MSE of its spatial modes
    (:func:`~ttnpb.sensor.layout.force_modes` of ``summary_axes``; "z" alone is the controlled summary
    τ_roll, τ_pitch, F^ave_z), each mode divided by its ``summary_scale``. The default is the plain
    normalised MSE."""

    summary_weight: float = 0.0
    summary_axes: str = "z"
    summary_scale: tuple[float, ...] = (1.0, 1.0, 1.0)  # per mode [sensor unit·cm, sensor unit·cm, unit]

    def __post_init__(self) -> None:
        modes = force_modes(self.summary_axes)  # checks the axes
        if len(self.summary_scale) != modes.shape[1]:
            raise ValueError(f"TrainingLoss: {len(self.summary_scale)} scales for the "
                             f"{modes.shape[1]} modes of axes {self.summary_axes!r}")
        object.__setattr__(self, "_modes", torch.tensor(modes, dtype=torch.float32))  # (72, 3·axes)

    def modes(self, forces: torch.Tensor) -> torch.Tensor:
        """The summary term's spatial modes of forces (..., 72) -> (..., 3·len(summary_axes))."""
        return forces @ self._modes.to(forces.dtype)

    @classmethod
    def for_training(cls, config: TrainConfig, sequences: Sequence[Sequences]) -> TrainingLoss:
        """The loss of ``config``, its mode scales from the trials' training parts: each chosen so that
        persistence (F_{t+1} = F_t) has the same error in each mode as in the MSE of F, so
        ``summary_weight`` is the summary's weight relative to the forces', whatever the data."""
        forces = torch.cat([s.forces[: s.n_train] for s in sequences])  # (N, 72)
        force_changes = torch.cat([s.forces[1 : s.n_train] - s.forces[: s.n_train - 1] for s in sequences])
        # persistence's normalised MSE of F: the mean over features of (std of change / std of level)²
        persistence_mse = (force_changes.std(0) / forces.std(0).clamp_min(1e-3)).pow(2).mean()
        unscaled = cls(config.summary_weight, config.summary_axes, (1.0,) * 3 * len(config.summary_axes))
        summaries = [unscaled.modes(s.forces[: s.n_train]) for s in sequences]  # each (n_train, M)
        changes = torch.cat([summary[1:] - summary[:-1] for summary in summaries])  # (N - K, M)
        scale = changes.std(0).clamp_min(1e-3) / persistence_mse.clamp_min(1e-9).sqrt()
        return cls(config.summary_weight, config.summary_axes, tuple(float(v) for v in scale))

    def __call__(self, network: TTNPB, predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = normalized_mse(network, predicted, target)
        if self.summary_weight:
            scale = torch.tensor(self.summary_scale, dtype=predicted.dtype)
            error = (self.modes(predicted) - self.modes(target)) / scale  # (..., M)
            loss = loss + self.summary_weight * error.pow(2).mean()
        return loss


@torch.no_grad()
def heldout_losses(network: TTNPB, pbs: torch.Tensor, sequences: Sequence[Sequences],
                   loss: TrainingLoss | None = None, *, warmup: int | None = None,
                   persistence: bool = True) -> dict[str, float]:
    """One-step ``loss`` (default: the normalised MSE) over the held-out parts, teacher forced:
    ``{"model": ..., "persistence": ...}`` (persistence: F_{t+1} = F_t; left out with
    ``persistence=False``), the mean over every held-out row of every trial.

    The LSTM state is warmed up from zero over the ``warmup`` steps of each trial just before its first
    held-out prediction (None: over the whole training part, from the trial's start). **Why a bounded
    warm-up** (``TrainConfig.validation_warmup``, 64 by default): training never carries the state over
    more than one ``segment`` (32 steps), so nothing the network learned depends on older history; a
    bounded warm-up gives the whole-trial loss to round-off at a fraction of its cost (measured in
    docs/method.md, Training).

    Trials of the same length and split run through the network as one batch (a data set's trials usually
    all have the same length: one LSTM call instead of one per trial), and over the warm-up, whose
    predictions are not scored, the decoder is not run (:meth:`TTNPB.hidden`): the same numbers to
    round-off. Each trial's loss is then taken on its own rows, as for a batch of one."""
    loss = loss or TrainingLoss()
    total = {"model": 0.0, "persistence": 0.0} if persistence else {"model": 0.0}
    count = 0
    groups: dict[tuple[int, int], list[int]] = {}
    for k, seq in enumerate(sequences):
        groups.setdefault((len(seq), seq.n_train), []).append(k)
    for (_, n_train), indices in groups.items():
        group = [sequences[k] for k in indices]
        forces = torch.stack([seq.forces for seq in group])  # (G, T, 72)
        position = torch.stack([seq.position for seq in group])  # (G, T, N_x)
        inputs = torch.stack([seq.inputs for seq in group])  # (G, T, 3)
        pb = pbs[indices]  # (G, 2)
        first = n_train - 1  # transition t -> t+1 with t+1 the first held-out row
        start = 0 if warmup is None else max(0, first - warmup)  # the warm-up's first row
        # the state after rows start..first-1 (zero without warm-up), then the predictions of rows
        # n_train..T-1
        state = None
        if first > start:
            _, state = network.hidden(forces[:, start:first], position[:, start:first],
                                      inputs[:, start:first], pb)
        predicted, _ = network(forces[:, first:-1], position[:, first:-1], inputs[:, first:-1], pb, state)
        for row, seq in enumerate(group):
            target = seq.forces[None, n_train:]  # (1, n_rows, 72)
            n_rows = target.shape[1]
            total["model"] += loss(network, predicted[row : row + 1], target).item() * n_rows
            if persistence:
                persisted, _ = PERSISTENCE(seq.forces[None, first:-1], seq.position[None, first:-1],
                                           seq.inputs[None, first:-1], pb[row : row + 1])  # (1, n_rows, 72)
                total["persistence"] += loss(network, persisted, target).item() * n_rows
            count += n_rows
    return {name: value / count for name, value in total.items()}


def init_model(config: TrainConfig, sequences: Sequence[Sequences]) -> tuple[TTNPB, nn.Parameter]:
    """The untrained network (seeded init, normaliser fitted) and the K PBs, all 0 (as in the paper); the PBs
    are learnable unless ``config.use_pb`` is false (the no-PB baseline)."""
    torch.manual_seed(config.seed)
    network = TTNPB(config.network)
    fit_normalizer(network, sequences)
    pbs = nn.Parameter(torch.zeros(len(sequences), config.network.n_pb), requires_grad=config.use_pb)
    return network, pbs


def _segment_length(config: TrainConfig, sequences: Sequence[Sequences]) -> int:
    """The segment length used: config.segment, shortened (to a multiple of the window where possible) so
    that every trial's training part holds at least one segment after a random offset below a window."""
    shortest = min(s.n_train - 1 for s in sequences)  # training transitions of the shortest trial
    room = shortest - (config.window - 1)
    if room < 1:
        raise TrainingDataError(
            f"the shortest training part has {shortest} transitions, too few for windows of "
            f"{config.window} steps; use a shorter window or longer trials"
        )
    if room >= config.segment:
        return config.segment
    return (room // config.window) * config.window or room


def _epoch_batches(config: TrainConfig, sequences: Sequence[Sequences], segment: int,
                   generator: torch.Generator) -> list[list[tuple[int, int]]]:
    """The (trial index, start row) of every segment of one epoch, shuffled and grouped into batches."""
    items = []
    for k, seq in enumerate(sequences):
        n_transitions = seq.n_train - 1
        max_offset = min(config.window, n_transitions - segment + 1)
        offset = int(torch.randint(0, max_offset, (1,), generator=generator))
        items += [(k, start) for start in range(offset, n_transitions - segment + 1, segment)]
    order = torch.randperm(len(items), generator=generator).tolist()
    shuffled = [items[i] for i in order]
    return [shuffled[i : i + config.batch] for i in range(0, len(shuffled), config.batch)]


class RowSharedAdam(torch.optim.Optimizer):
    """Adam (Kingma & Ba, torch's defaults: betas (0.9, 0.999), eps 1e-8, bias-corrected) in which a
    parameter group with ``row_shared=True`` keeps one second moment per row of each (K, D) parameter:
    the mean over the row of the squared gradient, instead of one per element.

    Why (the PBs, one row per trial): per-element Adam divides each PB coordinate's step by that
    coordinate's own gradient scale, so early in training, when the steps are about ``lr`` in every
    coordinate whatever the gradient's direction, each PB moves along a diagonal (±1, ±1) of PB space.
    With the second moment shared over the row, a PB's step is its gradient direction scaled by one
    number, so training does not depend on how PB space is rotated (its axes mean nothing: the map is
    read in its PCA plane). Groups without the flag follow torch's Adam. A group's ``weight_decay`` is
    decoupled, as torch's AdamW has it: the parameter is scaled by 1 - lr x weight_decay before the step.
    """

    def __init__(self, params: Any, lr: float = 1e-3, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8, weight_decay: float = 0.0) -> None:
        super().__init__(params, {"lr": lr, "betas": betas, "eps": eps, "weight_decay": weight_decay,
                                  "row_shared": False})

    @torch.no_grad()
    def step(self, closure: Any = None) -> Any:
        loss = None if closure is None else closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            for param in group["params"]:
                if param.grad is None:
                    continue
                grad = param.grad
                state = self.state[param]
                if not state:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(param)
                    shape = (*param.shape[:-1], 1) if group["row_shared"] and param.dim() > 1 else param.shape
                    state["exp_avg_sq"] = torch.zeros(shape, dtype=param.dtype)
                state["step"] += 1
                decay = group.get("weight_decay", 0.0)  # absent from checkpoints written before it
                if decay:
                    param.mul_(1 - group["lr"] * decay)
                squared = grad * grad
                if group["row_shared"] and param.dim() > 1:
                    squared = squared.mean(dim=-1, keepdim=True)  # (K, 1): one per row
                state["exp_avg"].mul_(beta1).add_(grad, alpha=1 - beta1)
                state["exp_avg_sq"].mul_(beta2).add_(squared, alpha=1 - beta2)
                step = state["step"]
                corrected_sq = state["exp_avg_sq"] / (1 - beta2**step)
                denominator = corrected_sq.sqrt().add_(group["eps"])
                param.addcdiv_(state["exp_avg"], denominator, value=-group["lr"] / (1 - beta1**step))
        return loss


def cosine_lr_factor(config: TrainConfig, epoch: int) -> float:
    """The ``"cosine"`` schedule's factor on lr and pb_lr in epoch ``epoch`` (0-based): rising linearly
    to 1 over ``lr_warmup_epochs`` (Adam's first steps, from moments of a few batches, are the least
    reliable), then a half cosine down to ``lr_final_fraction`` at ``lr_cosine_epochs``, constant after."""
    final = config.lr_final_fraction
    if epoch < config.lr_warmup_epochs:
        return (epoch + 1) / (config.lr_warmup_epochs + 1)
    decay_epochs = config.lr_cosine_epochs - config.lr_warmup_epochs
    progress = min(1.0, (epoch - config.lr_warmup_epochs) / decay_epochs)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


class WeightAverage:
    """An exponential moving average of the network's weights and the PBs over the Adam steps (Polyak
    averaging): after each step ``average += (1 - d) (current - average)``, with ``d`` the configured decay,
    lowered over the first steps (``(1 + n) / (10 + n)`` after n steps) so the average does not hold on
    to the initial weights.

    Why: at a learning rate that makes fast progress the weights jitter around the path the loss descends
    along, and the held-out loss of the weights of any one epoch jumps with them; their average follows
    the path without the jitter. Validation scores the average, and the model file keeps it (the early
    stop's best epoch is the average's best)."""

    def __init__(self, network: TTNPB, pbs: torch.Tensor, decay: float) -> None:
        self.decay = decay
        self.network = copy.deepcopy(network).eval()
        for parameter in self.network.parameters():
            parameter.requires_grad_(False)
        self.pbs = pbs.detach().clone()  # (K, n_pb)
        self.steps = 0

    @torch.no_grad()
    def update(self, network: TTNPB, pbs: torch.Tensor) -> None:
        """Move the average towards the current weights and PBs (after an Adam step)."""
        self.steps += 1
        weight = 1.0 - min(self.decay, (1 + self.steps) / (10 + self.steps))
        for average, current in zip(self.network.parameters(), network.parameters(), strict=True):
            average.lerp_(current, weight)
        self.pbs.lerp_(pbs.detach(), weight)

    def state_dict(self) -> dict[str, Any]:
        return {"network": {k: v.detach().clone() for k, v in self.network.state_dict().items()},
                "pbs": self.pbs.clone(), "steps": self.steps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.network.load_state_dict(state["network"])
        self.pbs.copy_(state["pbs"])
        self.steps = int(state["steps"])


def _train_epoch(network: TTNPB, pbs: nn.Parameter, optimizer: torch.optim.Optimizer, config: TrainConfig,
                 sequences: Sequence[Sequences], segment: int, generator: torch.Generator,
                 loss_fn: TrainingLoss, average: WeightAverage | None = None) -> float:
    """One pass over every trial's training part; returns the mean training loss (normalised MSE)."""
    network.train()
    losses = []
    parameters = [*network.parameters(), pbs]
    for batch in _epoch_batches(config, sequences, segment, generator):
        def rows(name: str, shift: int, batch: list[tuple[int, int]] = batch) -> torch.Tensor:
            return torch.stack([getattr(sequences[k], name)[s + shift : s + shift + segment]
                                for k, s in batch])

        forces, position, inputs = rows("forces", 0), rows("position", 0), rows("inputs", 0)  # (B, S, ·)
        target = rows("forces", 1)  # (B, S, 72) F_{t+1}
        pb = pbs[[k for k, _ in batch]]  # (B, 2)
        state: LSTMState | None = None
        for w in range(0, segment, config.window):
            part = slice(w, w + config.window)
            predicted, state = network(forces[:, part], position[:, part], inputs[:, part], pb, state)
            loss = loss_fn(network, predicted, target[:, part])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            optimizer.step()
            if average is not None:
                average.update(network, pbs)
            state = (state[0].detach(), state[1].detach())
            pb = pbs[[k for k, _ in batch]]  # re-index: the PBs changed in the step
            losses.append(loss.item())
    network.eval()
    return float(np.mean(losses))


@contextmanager
def torch_threads(n: int):
    """``torch.set_num_threads(n)`` inside the block (0: leave it), restored after."""
    previous = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def resume_path(out_path: str | Path) -> Path:
    """Where training keeps its resume checkpoint for the model file ``out_path``."""
    out_path = Path(out_path)
    return out_path.with_name(f"{out_path.stem}.resume{out_path.suffix or '.pt'}")


def _check_resumable(state: dict[str, Any], config: TrainConfig, sequences: Sequence[Sequences],
                     digest: str, where: str) -> None:
    """Raise ModelFileError unless the checkpoint ``state`` continues this training: its format, config
    (but the resumable fields), trials and the :func:`data_digest` ``digest`` of ``sequences``."""
    if state.get("format") != TRAIN_STATE_FORMAT or state.get("version") != TRAIN_STATE_VERSION:
        raise ModelFileError(f"{where}: not a ttnpb training checkpoint of version {TRAIN_STATE_VERSION}")
    current = to_dict(config)
    # a field added after the checkpoint was written: the value that describes how it trained
    defaults = {**to_dict(TrainConfig()), **FIELDS_BEFORE_ADDED}
    saved = {k: state["config"].get(k, defaults[k]) for k in current}
    differing = sorted(k for k in current if k not in RESUMABLE_CHANGES and saved[k] != current[k])
    if differing:
        details = "; ".join(f"{k}: {saved[k]!r} -> {current[k]!r}" for k in differing)
        raise ModelFileError(f"{where}: cannot resume with a different training config ({details})")
    trials = [[s.info.name, len(s)] for s in sequences]
    if [list(t) for t in state["trials"]] != trials:
        raise ModelFileError(f"{where}: cannot resume: the dataset's trials (names, lengths) differ from "
                             "the checkpoint's")
    # a checkpoint written before the digest was kept has none: its names and lengths are checked above
    if state.get("data_digest", digest) != digest:
        raise ModelFileError(f"{where}: cannot resume: the dataset's recorded steps differ from the ones "
                             "the checkpoint trained on (another dataset with the same trials?)")


def data_digest(sequences: Sequence[Sequences]) -> str:
    """SHA-256 of what training reads of the trials: each one's name, surface, σ, split and arrays."""
    digest = hashlib.sha256()
    for s in sequences:
        digest.update(repr((s.info.name, s.info.surface, tuple(s.info.sigma), s.n_train)).encode())
        for values in (s.forces, s.position, s.inputs):
            digest.update(repr(tuple(values.shape)).encode())
            digest.update(values.contiguous().numpy().tobytes())
    return digest.hexdigest()


def train_on_trials(
    trials: Sequence[Trial],
    out_path: str | Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    log_dir: str | Path | None = None,
    dataset_label: str = "",
) -> TrainedModel:
    """Train on in-memory trials; the model file goes to ``out_path`` (see :func:`train`)."""
    config = config or TrainConfig()
    out_path = Path(out_path)
    checkpoint_path = resume_path(out_path)
    sequences = prepare_trials(trials, config.validation_fraction, min_train_steps=config.window + 1,
                               position_features=config.network.position_features)
    segment = _segment_length(config, sequences)
    infos = [s.info for s in sequences]
    digest = data_digest(sequences)

    with torch_threads(config.num_threads), mlp_kernels(config.mlp_kernels):
        network, pbs = init_model(config, sequences)
        groups: list[dict[str, Any]] = [{"params": list(network.parameters()), "lr": config.lr,
                                         "weight_decay": config.weight_decay}]
        if config.use_pb:
            groups.append({"params": [pbs], "lr": config.pb_lr or config.lr,
                           "weight_decay": config.pb_weight_decay,
                           "row_shared": config.pb_second_moment == "row"})
        torch_groups = [{k: v for k, v in g.items() if k != "row_shared"} for g in groups]
        if config.use_pb and config.pb_second_moment == "row":
            optimizer: torch.optim.Optimizer = RowSharedAdam(groups)
        elif any(g["weight_decay"] for g in groups):
            optimizer = torch.optim.AdamW(torch_groups)  # decoupled decay, per group
        else:  # no decay: torch's Adam, as the models before the decay fields were trained
            optimizer = torch.optim.Adam(torch_groups)
        scheduler = None  # lr_decay_factor 1: constant rates (torch's scheduler refuses a factor of 1)
        if config.lr_schedule == "cosine":
            scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda e: cosine_lr_factor(config, e))
        elif config.lr_decay_factor < 1.0:
            scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
                optimizer, mode="min", factor=config.lr_decay_factor, patience=config.lr_decay_patience,
                threshold=config.min_improvement, threshold_mode="rel")
        generator = torch.Generator().manual_seed(config.seed)
        average = WeightAverage(network, pbs, config.weight_average) if config.weight_average else None
        # what validation scores and the model file keeps: the averaged weights and PBs, or the current ones
        scored, scored_pbs = (average.network, average.pbs) if average else (network, pbs)

        history: dict[str, list[float]] = {"train": [], "validation": [], "seconds": []}
        epoch, best_loss, best_epoch, best_payload = 0, math.inf, 0, None
        elapsed = 0.0
        if resume and checkpoint_path.is_file():
            state = read_torch_file(checkpoint_path, what="training checkpoint")
            _check_resumable(state, config, sequences, digest, str(checkpoint_path))
            network.load_state_dict(state["network"])
            with torch.no_grad():
                pbs.copy_(state["pbs"])
            optimizer.load_state_dict(state["optimizer"])
            if scheduler is not None:
                scheduler.load_state_dict(state["scheduler"])
            if average is not None:
                average.load_state_dict(state["average"])
            generator.set_state(state["data_rng"])
            torch.set_rng_state(state["torch_rng"])
            epoch, best_loss, best_epoch = state["epoch"], state["best_loss"], state["best_epoch"]
            best_payload, history, elapsed = state["best_model"], state["history"], state["elapsed_s"]
        loss_fn = TrainingLoss.for_training(config, sequences)
        reference = heldout_losses(network, pbs.detach(), sequences, loss_fn,
                                   warmup=config.validation_warmup)["persistence"]

        writer = None
        if log_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(log_dir=str(log_dir), purge_step=epoch + 1 if epoch else None)

        def snapshot(val_loss: float, stopped_early: bool) -> TrainedModel:
            metadata = {
                "dataset": dataset_label, "trial_lengths": [len(s) for s in sequences],
                "n_train": [s.n_train for s in sequences], "segment": segment, "best_epoch": best_epoch,
                "epochs_run": epoch, "validation_loss": val_loss, "persistence_validation_loss": reference,
                "stopped_early": stopped_early, "train_seconds": elapsed, "data_digest": digest,
                "summary_scale": list(loss_fn.summary_scale),
                "history": {k: list(v) for k, v in history.items()},
            }
            return TrainedModel(network=scored, pbs=scored_pbs.detach().clone(), trials=infos, config=config,
                                metadata=metadata)

        def train_state() -> dict[str, Any]:
            """The state after the last completed epoch (tensors copied: training goes on in place)."""
            return {
                "format": TRAIN_STATE_FORMAT, "version": TRAIN_STATE_VERSION, "config": to_dict(config),
                "trials": [[s.info.name, len(s)] for s in sequences], "data_digest": digest,
                "epoch": epoch,
                "network": {k: v.detach().clone() for k, v in network.state_dict().items()},
                "pbs": pbs.detach().clone(), "optimizer": copy.deepcopy(optimizer.state_dict()),
                "scheduler": None if scheduler is None else copy.deepcopy(scheduler.state_dict()),
                "average": None if average is None else average.state_dict(),
                "data_rng": generator.get_state(), "torch_rng": torch.get_rng_state(),
                "best_loss": best_loss, "best_epoch": best_epoch, "best_model": best_payload,
                "history": copy.deepcopy(history), "elapsed_s": elapsed,
            }

        def write_checkpoints(state: dict[str, Any]) -> None:
            atomic_torch_save(state, checkpoint_path)
            if state["best_model"] is not None:
                atomic_torch_save(state["best_model"], out_path)

        last_state = train_state()
        last_write = time.perf_counter()
        bar = tqdm(total=config.epochs, initial=epoch, desc="train", unit="epoch", disable=not progress,
                   dynamic_ncols=True)
        try:
            while epoch < config.epochs and epoch - best_epoch < config.patience:
                started = time.perf_counter()
                train_loss = _train_epoch(network, pbs, optimizer, config, sequences, segment, generator,
                                          loss_fn, average)
                val_loss = heldout_losses(scored, scored_pbs.detach(), sequences, loss_fn,
                                          warmup=config.validation_warmup, persistence=False)["model"]
                epoch += 1
                elapsed += time.perf_counter() - started
                history["train"].append(train_loss)
                history["validation"].append(val_loss)
                history["seconds"].append(time.perf_counter() - started)
                if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
                    scheduler.step(val_loss)
                elif scheduler is not None:
                    scheduler.step()
                if val_loss < best_loss * (1.0 - config.min_improvement):
                    best_loss, best_epoch = val_loss, epoch
                    best_payload = model_payload(snapshot(val_loss, stopped_early=False))
                last_state = train_state()
                if writer is not None:
                    writer.add_scalar("loss/train", train_loss, epoch)
                    writer.add_scalar("loss/validation", val_loss, epoch)
                    writer.add_scalar("loss/validation_persistence", reference, epoch)
                    writer.add_scalar("pb/mean_norm", pbs.detach().norm(dim=1).mean().item(), epoch)
                    writer.add_scalar("lr", optimizer.param_groups[0]["lr"], epoch)
                if time.perf_counter() - last_write >= config.checkpoint_interval:
                    write_checkpoints(last_state)
                    last_write = time.perf_counter()
                bar.update(1)
                bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}", best=f"{best_loss:.4f}",
                                persistence=f"{reference:.4f}")
        finally:
            # also on Ctrl-C or an error: the state of the last completed epoch, so --resume goes on from it
            write_checkpoints(last_state)
            bar.close()
            if writer is not None:
                writer.close()

    if best_payload is None:
        raise TrainingDataError("training ran no epoch (epochs is 0?)")
    stopped_early = epoch < config.epochs
    best_payload["metadata"].update(epochs_run=epoch, stopped_early=stopped_early, train_seconds=elapsed,
                                    history={k: list(v) for k, v in history.items()})
    model = model_from_payload(best_payload, where=str(out_path))
    save_model(model, out_path)
    return model


def train(
    dataset_path: str | Path,
    out_path: str | Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    progress: bool = True,
    log_dir: str | Path | None = None,
) -> TrainedModel:
    """Train a TTNPB on every trial of ``dataset_path`` (written by ``ttnpb collect``).

    The model file (best validation epoch) is written atomically to ``out_path`` whenever the validation
    loss improves and at the end; the resume checkpoint (last epoch: weights, PBs, optimizer, RNG,
    history) to :func:`resume_path` after every epoch. ``resume=True`` continues from that checkpoint
    (``epochs`` and ``patience`` may be raised; any other change of the config is refused). TensorBoard
    scalars go to ``log_dir`` when given. Returns the best model, as saved.
    """
    trials = read_dataset(dataset_path)
    return train_on_trials(trials, out_path, config, resume=resume, progress=progress, log_dir=log_dir,
                           dataset_label=str(dataset_path))


def no_pb_config(config: TrainConfig) -> TrainConfig:
    """The same training without PB: the baseline of the evaluation."""
    return replace(config, use_pb=False)


def seed_pair_configs(config: TrainConfig, seeds: Sequence[int]) -> dict[str, TrainConfig]:
    """For each seed, the training and its no-PB baseline with that seed (weight init and data order):
    ``{"ttnpb_seed<s>": ..., "no_pb_seed<s>": ...}``. Used to measure how much a comparison of the two
    depends on the seed."""
    configs: dict[str, TrainConfig] = {}
    for seed in seeds:
        configs[f"ttnpb_seed{seed}"] = replace(config, seed=int(seed), use_pb=True)
        configs[f"no_pb_seed{seed}"] = replace(config, seed=int(seed), use_pb=False)
    return configs


def _train_job(job: tuple[str, str, TrainConfig, bool, bool]) -> str:
    """One training of :func:`train_models` as a unit of work (in this process, a worker process or a Ray
    task): reads the dataset file, writes the model file, returns its path (files on shared storage)."""
    dataset_path, out_path, config, resume, progress = job
    train(dataset_path, out_path, config, resume=resume, progress=progress)
    return out_path


def train_models(dataset_path: str | Path, jobs: dict[str, tuple[str | Path, TrainConfig]], *,
                 workers: int = 1, resume: bool = False, progress: bool = True,
                 executor: Executor | None = None) -> dict[str, TrainedModel]:
    """Train several models on one dataset: ``jobs`` maps a name to (model file, config).

    The trainings are units of work on ``executor`` (default: ``workers`` local processes). With more than
    one worker each training runs with one torch thread (**choice**: processes, not threads, share the
    cores; see ``docs/method.md``); a training's result depends on its seed and thread count only, so a
    model trained on Ray equals the one trained locally with one thread. The dataset and the model files
    are paths: on a cluster they must lie on storage every node sees. ``resume`` continues each training
    from its resume checkpoint where there is one (a finished one is returned as it is). Returns the
    trained models by name, read back from their files.
    """
    executor = executor if executor is not None else make_executor(workers)
    dataset = str(dataset_path)
    # a pooled executor is shared with other callers working in threads of this process: every training
    # goes to it, since a training here would seed torch's global generator beside theirs
    parallel = getattr(executor, "pooled", False) or (executor.workers >= 2 and len(jobs) >= 2)
    units = [(dataset, str(out), replace(cfg, num_threads=1) if parallel else cfg, resume,
              progress and (i == 0 or not parallel))
             for i, (out, cfg) in enumerate(jobs.values())]
    paths = executor.map(_train_job, units) if parallel else [_train_job(unit) for unit in units]
    return {name: load_model(path) for name, path in zip(jobs, paths, strict=True)}


__all__ = [
    "TrainConfig",
    "TrainingDataError",
    "TrainingLoss",
    "WeightAverage",
    "controlled_summary",
    "cosine_lr_factor",
    "data_digest",
    "heldout_losses",
    "init_model",
    "no_pb_config",
    "prepare_trials",
    "resume_path",
    "seed_pair_configs",
    "split_index",
    "train",
    "train_models",
    "train_on_trials",
]

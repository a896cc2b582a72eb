"""An amortised PB estimate: a small encoder from the last few transitions to a PB.

The paper's online recognition (:class:`~ttnpb.model.recognition.PBEstimator`) moves p by gradient steps
and needs tens of steps to follow a change of surface. The encoder gives a PB from one forward pass over
the newest ``window`` transitions, in the manner of RMA's adaptation module and CaDM's context encoder
(both map a short history of state-action pairs to a latent in one pass). The hybrid estimator uses it
as the starting point that the paper's update then refines, and as the centre of the disc the refined
PB is kept in (its radius from this encoder's held-out RMSE, ``metadata["validation_rmse"]``).

Architecture (a set encoder, so any number of transitions from 1 to ``window`` is accepted): each
transition (F_t, x_t, u_t, F_{t+1} - F_t), normalised with the TTNPB's own normaliser, goes through a
per-transition MLP; the mean over the window goes through a second MLP to p (2,). The mean makes the
estimate defined from the first transition on, which the change detector needs right after a reset.
Because each transition's embedding depends on that transition alone, the hybrid estimator embeds each
new transition once, as it arrives, and pools the embeddings it keeps (:meth:`FittedEncoder.embed`,
:meth:`FittedEncoder.pb_of`); inference runs the two MLPs as compiled calls
(:func:`ttnpb.model.kernels.tanh_mlp`), training runs the PyTorch modules.

Training (**choice**, measured in docs/recognition.md): regression on each training trial's learned PB
(MSE in the PB plane), over windows of random length 1..``window`` cut from the training part of every
trial (the held-out last part of each trial, the same split as the TTNPB's training, is the validation
set). The alternative, end to end through the frozen TTNPB's prediction loss, was not taken: the learned
PBs are the targets the nearest-surface rule measures against, and regression on them is one small
network trained in seconds.

The file sits beside the model file (``ttnpb.pt`` -> ``ttnpb.encoder.pt``, :func:`encoder_path_for`) and
records the trained PBs of the model it was fitted to, so an encoder is never used with another model.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ttnpb import __version__
from ttnpb.config import ConfigError, check_field_types, check_seed, from_dict, to_dict
from ttnpb.errors import TTNPBError
from ttnpb.model import kernels
from ttnpb.model.checkpoint import (
    ModelFileError,
    TrainedModel,
    atomic_torch_save,
    check_weights,
    read_torch_file,
)
from ttnpb.model.features import require_xyz
from ttnpb.model.folded import storage_signature
from ttnpb.model.network import TTNPB
from ttnpb.sensor.layout import N_FORCE

ENCODER_FORMAT = "ttnpb-pb-encoder"
ENCODER_FORMAT_VERSION = 1
N_FEATURES = 2 * N_FORCE + 6  # F_t (72), x_t (3), u_t (3), F_{t+1} - F_t (72)


class EncoderInputError(TTNPBError, ValueError):
    """The transitions given to :meth:`FittedEncoder.estimate` do not have the shapes it reads."""


@dataclass(frozen=True)
class EncoderConfig:
    """Size of the encoder and how it is trained."""

    window: int = 10  # [transitions] the longest history the encoder reads
    units: int = 128  # width of both MLPs
    iterations: int = 3000  # Adam steps
    batch: int = 256  # windows per step
    lr: float = 1e-3  # Adam learning rate
    seed: int = 0  # seed of the init and the window sampling

    def __post_init__(self) -> None:
        check_field_types(self, "encoder")
        for name in ("window", "units", "iterations", "batch"):
            value = getattr(self, name)
            if value < 1:  # an integer: check_field_types
                raise ConfigError(f"encoder.{name} = {value!r}: expected an integer >= 1")
        if not self.lr > 0:
            raise ConfigError(f"encoder.lr = {self.lr!r}: expected a positive number")
        check_seed("encoder.seed", self.seed)


class PBEncoder(nn.Module):
    """(B, L, 150) normalised transitions, (B, L) mask -> (B, 2) PB. L may be anything from 1."""

    def __init__(self, config: EncoderConfig | None = None, n_pb: int = 2) -> None:
        super().__init__()
        self.config = config or EncoderConfig()
        u = self.config.units
        self.per_step = nn.Sequential(nn.Linear(N_FEATURES, u), nn.Tanh(), nn.Linear(u, u), nn.Tanh())
        self.head = nn.Sequential(nn.Linear(u, u // 2), nn.Tanh(), nn.Linear(u // 2, n_pb))

    def forward(self, features: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        embedded = self.per_step(features)  # (B, L, U)
        if mask is None:
            pooled = embedded.mean(1)  # (B, U)
        else:
            weights = mask.to(embedded.dtype)[..., None]  # (B, L, 1)
            pooled = (embedded * weights).sum(1) / weights.sum(1).clamp_min(1.0)
        return self.head(pooled)  # (B, 2)


def _kernel_layers(layers: nn.Sequential) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], bool]:
    """The Linear layers of ``layers`` (each but perhaps the last followed by a Tanh) as
    :func:`ttnpb.model.kernels.tanh_mlp` takes them: weights (in, out) and biases (out,), float32 copies,
    and whether a Tanh follows the last Linear."""
    modules = list(layers)
    linear = [m for m in modules if isinstance(m, nn.Linear)]
    expected = [kind for _ in linear for kind in (nn.Linear, nn.Tanh)]
    if [type(m) for m in modules] not in (expected, expected[:-1]):
        raise TypeError(f"the encoder's layers {[type(m).__name__ for m in modules]}: expected Linear "
                        "layers each followed by Tanh (the last one perhaps not)")
    weights = tuple(np.ascontiguousarray(m.weight.detach().float().numpy().T) for m in linear)
    biases = tuple(np.ascontiguousarray(m.bias.detach().float().numpy()) for m in linear)
    return weights, biases, isinstance(modules[-1], nn.Tanh)


def feature_statistics(network: TTNPB) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean and std (150,) each of :func:`transition_features`' columns is normalised by: the TTNPB
    normaliser's force, position, input and change statistics side by side."""
    n = network.normalizer
    names = ("force", "position", "input", "change")
    return (torch.cat([getattr(n, f"{name}_mean") for name in names]),
            torch.cat([getattr(n, f"{name}_std") for name in names]))


def transition_features(network: TTNPB, forces: torch.Tensor, positions: torch.Tensor, inputs: torch.Tensor,
                        next_forces: torch.Tensor) -> torch.Tensor:
    """(..., 72) F_t, (..., 3) x_t [mm], (..., 3) u_t, (..., 72) F_{t+1} -> (..., 150), each part in the
    TTNPB normaliser's units (the change in its ``change`` statistics): (value - mean) / std per column, as
    the normaliser's ``encode`` computes it. :meth:`FittedEncoder.embed` computes the same float32
    arithmetic in numpy (tests/test_encoder.py holds the two equal to the last bit)."""
    mean, std = feature_statistics(network)  # (150,) each
    return (torch.cat([forces, positions, inputs, next_forces - forces], dim=-1) - mean) / std


def _float32_array(values: np.ndarray | torch.Tensor) -> np.ndarray:
    """A float32 numpy array of ``values`` (a view of a float32 tensor's data, no copy)."""
    if isinstance(values, torch.Tensor):
        return (values if values.dtype == torch.float32 else values.float()).detach().numpy()
    return np.asarray(values, np.float32)


def _first_non_finite(parts: Sequence[np.ndarray]) -> str:
    """Where the first NaN or inf of the encoder's inputs (forces, positions, inputs, next_forces) lies."""
    for name, part in zip(("forces", "positions", "inputs", "next_forces"), parts, strict=True):
        bad = np.argwhere(~np.isfinite(part))
        if len(bad):
            row, column = (int(i) for i in bad[0])
            return f"{name} hold NaN or inf (row {row} of the newest {len(part)}, column {column})"
    return "the normalised transitions overflow float32 (values too large)"


@dataclass
class _InferenceArrays:
    """What :meth:`FittedEncoder.embed` and :meth:`FittedEncoder.pb_of` read: the features' statistics and
    the two MLPs as :func:`ttnpb.model.kernels.tanh_mlp` takes them, float32 numpy copies, with the
    storage and version of every tensor they were made from, so that a change of the weights or the
    normaliser (in place, or new data) makes them again."""

    mean: np.ndarray  # (150,) feature_statistics
    std: np.ndarray  # (150,)
    per_step: tuple  # (weights, biases, tanh_last) of PBEncoder.per_step
    head: tuple  # the same of PBEncoder.head
    sources: list[torch.Tensor]  # the encoder's parameters and the normaliser's buffers
    signature: tuple

    @classmethod
    def of(cls, fitted: FittedEncoder) -> _InferenceArrays:
        mean, std = (t.detach().float().numpy().copy() for t in feature_statistics(fitted.network))
        sources = [*fitted.encoder.parameters(), *fitted.network.normalizer.buffers()]
        return cls(mean, std, _kernel_layers(fitted.encoder.per_step), _kernel_layers(fitted.encoder.head),
                   sources, storage_signature(sources))

    def current(self) -> bool:
        return storage_signature(self.sources) == self.signature


@dataclass
class FittedEncoder:
    """A trained encoder with the TTNPB normaliser it reads through and the PBs it was fitted to."""

    encoder: PBEncoder
    network: TTNPB  # the frozen TTNPB (its normaliser scales the features)
    trained_pbs: torch.Tensor  # (K, 2) the model's PBs at fitting time (a check against another model)
    metadata: dict[str, Any]
    # what the compiled inference reads, made at its first use and again whenever the encoder's weights
    # change (_InferenceArrays)
    _inference: _InferenceArrays | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def window(self) -> int:
        return self.encoder.config.window

    def estimate(self, forces: np.ndarray | torch.Tensor, positions: np.ndarray | torch.Tensor,
                 inputs: np.ndarray | torch.Tensor, next_forces: np.ndarray | torch.Tensor) -> np.ndarray:
        """PB (2,) from the newest ``window`` of the transitions given, oldest first: forces (L, 72),
        positions (L, 3) [mm], inputs (L, 3), next_forces (L, 72); L >= 1 (older rows beyond the window
        are ignored). ``pb_of(embed(...))``: the same PB, to the last bit, as the hybrid estimator's from
        the embeddings it keeps of the same transitions."""
        return self.pb_of(self.embed(forces, positions, inputs, next_forces))

    def embed(self, forces: np.ndarray | torch.Tensor, positions: np.ndarray | torch.Tensor,
              inputs: np.ndarray | torch.Tensor, next_forces: np.ndarray | torch.Tensor) -> np.ndarray:
        """(n, U) float32: the per-transition MLP's output for each of the newest n = min(L, ``window``) of
        the transitions given (as :meth:`estimate` takes them). The features are the float32 arithmetic of
        :func:`transition_features`; the MLP runs as one compiled call
        (:func:`ttnpb.model.kernels.tanh_mlp`), where each row's arithmetic is its own, so a transition's
        embedding is the same whether it is computed as it arrives (the hybrid estimator embeds each new
        transition once and keeps it) or with the others of a window. Why compiled: at one transition the
        seven PyTorch modules' calls cost several times their arithmetic (docs/recognition.md)."""
        parts = [_float32_array(a) for a in (forces, positions, inputs, next_forces)]
        # one list comparison (this runs in each step of the hybrid estimator): rows that do not match
        # would be cut to the window below and paired up wrongly, without an error
        shapes = [p.shape for p in parts]
        length, x_width = (shapes[0][0] if len(shapes[0]) == 2 else 0), self.network.config.x_width
        if length == 0 or shapes != [(length, N_FORCE), (length, x_width), (length, 3), (length, N_FORCE)]:
            raise EncoderInputError(f"encoder estimate: forces, positions, inputs, next_forces have shapes "
                                    f"{', '.join(map(str, shapes))}, expected (L, 72), (L, {x_width}), "
                                    "(L, 3), (L, 72) with L >= 1")
        parts = [p[-self.window:] for p in parts]
        forces, positions, inputs, next_forces = parts
        if self._inference is None or not self._inference.current():  # once per call: pb_of trusts it
            self._inference = _InferenceArrays.of(self)
        arrays = self._inference
        with np.errstate(invalid="ignore", over="ignore"):  # NaN and inf are refused below, in one line
            features = (np.concatenate([forces, positions, inputs, next_forces - forces], axis=-1)
                        - arrays.mean) / arrays.std  # (n, 150)
            # on the hot path, one sum (finite unless a value is NaN or inf, or the values overflow): the
            # MLP would give NaN, or a finite PB from an inf that its tanh saturates, and the planner would
            # act on it
            total = float(features.sum())
        if not math.isfinite(total):
            raise EncoderInputError(f"encoder estimate: {_first_non_finite(parts)}")
        return kernels.tanh_mlp(features, *arrays.per_step)

    def pb_of(self, embeddings: np.ndarray) -> np.ndarray:
        """PB (2,) from the embeddings (L, U) of the newest transitions, oldest first (:meth:`embed`'s rows):
        the head MLP on the mean of the newest ``window`` of them, as :class:`PBEncoder` pools a window."""
        if embeddings.ndim != 2 or len(embeddings) == 0:
            raise EncoderInputError(f"encoder estimate: embeddings of shape {embeddings.shape}, expected "
                                    "(L, U) with L >= 1")
        if self._inference is None:  # embed made them, and checks them in each call
            self._inference = _InferenceArrays.of(self)
        pooled = kernels.mean_of_rows(np.ascontiguousarray(embeddings[-self.window:], np.float32))  # (1, U)
        return kernels.tanh_mlp(pooled, *self._inference.head)[0].astype(np.float64)

    def matches(self, model: TrainedModel) -> bool:
        """Whether this encoder was fitted to ``model`` (same trained PBs)."""
        pbs = model.pbs.detach().cpu().float()
        return pbs.shape == self.trained_pbs.shape and bool(torch.allclose(pbs, self.trained_pbs, atol=1e-6))


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


class _Windows:
    """All transitions of a set of trials as one feature table, with each row's trial and PB, for cutting
    windows that never cross a trial's end or its train/held-out boundary."""

    def __init__(self, network: TTNPB, model: TrainedModel, trials: Sequence[Any], part: str,
                 validation_fraction: float) -> None:
        from ttnpb.model.training import split_index

        by_name = {t.name: i for i, t in enumerate(model.trials)}
        features, targets, starts, ends = [], [], [], []
        offset = 0
        for trial in trials:
            if trial.name not in by_name:
                raise ModelFileError(f"dataset trial {trial.name!r} has no trained PB in the model "
                                     f"(model trials: {', '.join(by_name)})")
            forces = torch.as_tensor(np.asarray(trial.flat_forces, np.float32))  # (T, 72)
            positions = torch.as_tensor(np.asarray(trial.position, np.float32))  # (T, 3)
            inputs = torch.as_tensor(np.asarray(trial.inputs, np.float32))  # (T, 3)
            n_train = split_index(len(trial), validation_fraction)
            lo, hi = (0, n_train) if part == "train" else (n_train, len(trial))
            # transitions t -> t+1 with both rows inside [lo, hi); never across a segment start (a reset)
            segment_starts = sorted({int(s) for s in np.atleast_1d(trial.attrs.get("segment_starts", [0]))})
            bounds = [s for s in segment_starts if lo < s < hi]
            for a, b in zip([lo, *bounds], [*bounds, hi], strict=True):
                if b - a < 2:
                    continue
                with torch.no_grad():
                    rows = transition_features(network, forces[a:b - 1], positions[a:b - 1], inputs[a:b - 1],
                                               forces[a + 1:b])  # (b - a - 1, 150)
                features.append(rows)
                targets.append(model.pbs[by_name[trial.name]].detach().float().expand(len(rows), -1))
                starts.append(offset)
                ends.append(offset + len(rows))
                offset += len(rows)
        if not features:
            raise ModelFileError(f"no {part} transitions to train the encoder on")
        self.features = torch.cat(features)  # (M, 150)
        self.targets = torch.cat(targets)  # (M, 2)
        self.run_start = np.concatenate([np.full(e - s, s) for s, e in zip(starts, ends, strict=True)])
        self.run_end = np.concatenate([np.full(e - s, e) for s, e in zip(starts, ends, strict=True)])

    def sample(self, rng: np.random.Generator, batch: int, window: int) -> tuple[torch.Tensor, ...]:
        """``batch`` windows of random length 1..window ending at random rows: features (B, W, 150),
        mask (B, W), targets (B, 2)."""
        last = rng.integers(0, len(self.features), size=batch)  # the newest transition of each window
        lengths = rng.integers(1, window + 1, size=batch)
        lengths = np.minimum(lengths, last - self.run_start[last] + 1)
        return self.windows(last, lengths, window)

    def windows(self, last: np.ndarray, lengths: np.ndarray, window: int) -> tuple[torch.Tensor, ...]:
        offsets = np.arange(-window + 1, 1)  # (W,)
        index = last[:, None] + offsets[None]  # (B, W)
        mask = offsets[None] > -lengths[:, None]  # (B, W) the newest `length` rows
        index = np.where(mask, index, last[:, None])
        rows = torch.as_tensor(index)
        return self.features[rows], torch.as_tensor(mask), self.targets[torch.as_tensor(last)]

    def all_full(self, window: int) -> tuple[torch.Tensor, ...]:
        """Every window of ``window`` transitions (shorter at the start of a run), for validation."""
        last = np.arange(len(self.features))
        lengths = np.minimum(window, last - self.run_start + 1)
        return self.windows(last, lengths, window)


def require_pb(model: TrainedModel) -> None:
    """Refuse a model trained without PB (``ttnpb train --no-pb``): its PBs are all 0, so an encoder of
    them would estimate nothing."""
    if not model.uses_pb:
        raise EncoderInputError("the model was trained without PB (ttnpb train --no-pb): every trial's PB "
                                "is 0 and an encoder would estimate nothing; give a model trained with PB")


def fit_encoder(model: TrainedModel, trials: Sequence[Any], config: EncoderConfig | None = None, *,
                progress: Any = None) -> tuple[FittedEncoder, dict[str, Any]]:
    """Train an encoder on the trials the model was trained on (their training parts), each window's
    target the trial's learned PB. Returns the encoder and a report: the validation RMSE in the PB plane
    on the held-out parts, windows of full length, against the chance level (the RMSE of predicting the
    mean trained PB), and the fraction of held-out windows whose estimate is nearest their own surface."""
    require_xyz(model.network.config, "the PB encoder")
    require_pb(model)
    config = config or EncoderConfig()
    fraction = model.config.validation_fraction
    network = model.network.eval()
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train = _Windows(network, model, trials, "train", fraction)
    longest = int((train.run_end - train.run_start).max())
    if config.window > longest:  # windows (B, window, 150) of padding that no run fills
        raise EncoderInputError(f"window = {config.window}: longer than the longest run of training "
                                f"transitions in the dataset ({longest}); expected <= {longest}")
    held_out = _Windows(network, model, trials, "held_out", fraction)
    encoder = PBEncoder(config, network.config.n_pb)
    optimizer = torch.optim.Adam(encoder.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.iterations)
    started = time.perf_counter()
    for _ in range(config.iterations):
        features, mask, targets = train.sample(rng, config.batch, config.window)
        loss = (encoder(features, mask) - targets).pow(2).sum(-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        if progress is not None:
            progress(1)
    encoder.eval()
    with torch.no_grad():
        features, mask, targets = held_out.all_full(config.window)
        estimates = encoder(features, mask)  # (M, 2)
        rmse = float((estimates - targets).pow(2).sum(-1).mean().sqrt())
        chance = float((model.pbs.float().mean(0) - targets).pow(2).sum(-1).mean().sqrt())
    # the surface of the trained PB nearest each estimate against that of the window's own trial
    surfaces = np.array([t.surface for t in model.trials])  # (K,)
    pbs = model.pbs.detach().float()  # (K, 2)
    own = surfaces[torch.cdist(targets, pbs).argmin(1).numpy()]  # (M,) the target is its trial's PB
    nearest = surfaces[torch.cdist(estimates, pbs).argmin(1).numpy()]  # (M,)
    report = {"validation_rmse": rmse, "chance_rmse": chance,
              "validation_nearest_own": float(np.mean(own == nearest)),
              "train_windows": len(train.features), "validation_windows": len(held_out.features),
              "seconds": time.perf_counter() - started, "config": to_dict(config)}
    fitted = FittedEncoder(encoder, network, model.pbs.detach().cpu().float().clone(), report)
    return fitted, report


# --------------------------------------------------------------------------------------------------
# The file
# --------------------------------------------------------------------------------------------------


def encoder_path_for(model_path: str | Path) -> Path:
    """Where the encoder of a model file lives: beside it, ``ttnpb.pt`` -> ``ttnpb.encoder.pt``."""
    path = Path(model_path)
    return path.with_name(f"{path.stem}.encoder.pt")


def save_encoder(fitted: FittedEncoder, path: str | Path) -> Path:
    """Write the encoder atomically (plain tensors and dicts, read back with weights_only)."""
    return atomic_torch_save({
        "format": ENCODER_FORMAT, "version": ENCODER_FORMAT_VERSION, "ttnpb_version": __version__,
        "config": to_dict(fitted.encoder.config),
        "state_dict": {k: v.detach().cpu().clone() for k, v in fitted.encoder.state_dict().items()},
        "trained_pbs": fitted.trained_pbs.clone(), "metadata": dict(fitted.metadata),
    }, path)


def load_encoder(path: str | Path, model: TrainedModel) -> FittedEncoder:
    """Read an encoder file for ``model``; a missing, damaged or foreign file raises ModelFileError."""
    require_xyz(model.network.config, "the PB encoder")
    payload = read_torch_file(path, what="encoder file")
    where = str(path)
    if payload.get("format") != ENCODER_FORMAT:
        raise ModelFileError(f"{where}: not a ttnpb encoder file (format {payload.get('format')!r})")
    if payload.get("version") != ENCODER_FORMAT_VERSION:
        raise ModelFileError(f"{where}: encoder format version {payload.get('version')!r} is not supported "
                             f"(this ttnpb reads version {ENCODER_FORMAT_VERSION}); run ttnpb train-encoder")
    try:
        config = from_dict(EncoderConfig, payload["config"], where="encoder.config")
        encoder = PBEncoder(config, model.network.config.n_pb)
        encoder.load_state_dict(payload["state_dict"], strict=True)
        trained_pbs = torch.as_tensor(payload["trained_pbs"]).float()
    except (ConfigError, KeyError, TypeError, ValueError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise ModelFileError(f"{where}: damaged encoder file ({first})") from None
    check_weights(encoder, where)
    metadata = payload.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise ModelFileError(f"{where}: metadata is a {type(metadata).__name__}, expected a mapping")
    fitted = FittedEncoder(encoder.eval(), model.network, trained_pbs, dict(metadata))
    if not fitted.matches(model):
        raise ModelFileError(f"{where}: this encoder was fitted to another model (its trained PBs differ); "
                             "run ttnpb train-encoder MODEL DATASET again")
    return fitted


def load_encoder_for(model_path: str | Path, model: TrainedModel, encoder_path: str | Path | None = None
                     ) -> FittedEncoder:
    """The encoder of the model file at ``model_path`` (beside it unless ``encoder_path`` is given)."""
    require_xyz(model.network.config, "the PB encoder")
    path = Path(encoder_path) if encoder_path is not None else encoder_path_for(model_path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no encoder for {model_path}; train one with "
                             f"'ttnpb train-encoder {model_path} DATASET'")
    return load_encoder(path, model)

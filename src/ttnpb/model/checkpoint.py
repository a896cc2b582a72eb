"""The model file: a trained TTNPB with its normaliser, its config, the trained PBs and the trial each
belongs to.

Format (one ``torch.save`` of plain data, read back with ``torch.load(weights_only=True)``, so loading a
file never runs code from it)::

    {"format": "ttnpb-model", "version": 1, "ttnpb_version": str,
     "config": {"network": {...NetworkConfig}, "training": {...TrainConfig}},
     "state_dict": {...},            # TTNPB weights and normaliser buffers
     "pbs": Tensor (K, 2),           # trained PB of each trial, in the order of "trials"
     "trials": [{"name", "surface", "sigma": [σ_θ, σ_z]}, ...],
     "metadata": {...}}              # dataset path, epochs, validation losses, ...

Writes are atomic (a temporary file in the same folder, then ``os.replace``): a crash leaves either the
old file or the new one, never a broken one. Anything wrong with a file (missing, truncated, not a model
file, another format version, shapes that do not fit the config) raises :class:`ModelFileError` naming
the file and the problem.
"""

from __future__ import annotations

import io
import pickle
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ttnpb.config import ConfigError, from_dict, to_dict
from ttnpb.errors import TTNPBError
from ttnpb.files import atomic_write
from ttnpb.model.config import FIELDS_BEFORE_ADDED, TrainConfig
from ttnpb.model.network import TTNPB
from ttnpb.version import __version__

MODEL_FORMAT = "ttnpb-model"
MODEL_FORMAT_VERSION = 1


class ModelFileError(TTNPBError, ValueError):
    """A model file is missing, damaged or incompatible; the message names the file and the problem."""


class UnknownSurfaceError(TTNPBError, ValueError):
    """A surface the model was not trained on; the message lists the surfaces it knows."""


@dataclass(frozen=True)
class TrialInfo:
    """The trial a trained PB belongs to."""

    name: str  # e.g. "trial_003"
    surface: str  # e.g. "foam"
    sigma: tuple[float, float]  # (σ_θ, σ_z) of the data-collection random walk


@dataclass
class TrainedModel:
    """A trained TTNPB (normaliser inside), its K trained PBs and the trials they belong to."""

    network: TTNPB
    pbs: torch.Tensor  # (K, 2) trained PB of each trial, same order as ``trials``
    trials: list[TrialInfo]
    config: TrainConfig  # training config; ``config.network`` is the network's
    metadata: dict[str, Any] = field(default_factory=dict)  # dataset, epochs, losses, ...

    def __post_init__(self) -> None:
        if self.pbs.shape != (len(self.trials), self.network.config.n_pb):
            raise ValueError(
                f"pbs has shape {tuple(self.pbs.shape)}, expected ({len(self.trials)}, "
                f"{self.network.config.n_pb}) (one PB per trial)"
            )

    @property
    def surfaces(self) -> list[str]:
        """Sorted unique surface names of the training trials."""
        return sorted({t.surface for t in self.trials})

    @property
    def uses_pb(self) -> bool:
        """False for the no-PB baseline (p fixed to 0, not learned)."""
        return bool(self.config.use_pb)

    def pb_for_surface(self, surface: str) -> np.ndarray:
        """(2,) the mean of the trained PBs of ``surface``'s trials."""
        rows = [i for i, t in enumerate(self.trials) if t.surface == surface]
        if not rows:
            raise UnknownSurfaceError(
                f"surface {surface!r} is not in this model; it was trained on {', '.join(self.surfaces)}"
            )
        return self.pbs[rows].mean(0).detach().cpu().numpy().astype(np.float64)

    def pbs_numpy(self) -> np.ndarray:
        """(K, 2) the trained PBs as float64."""
        return self.pbs.detach().cpu().numpy().astype(np.float64)


def model_payload(model: TrainedModel) -> dict[str, Any]:
    """The plain data written to a model file (also embedded in training's resume checkpoint)."""
    return {
        "format": MODEL_FORMAT,
        "version": MODEL_FORMAT_VERSION,
        "ttnpb_version": __version__,
        "config": {"network": to_dict(model.network.config), "training": to_dict(model.config)},
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.network.state_dict().items()},
        "pbs": model.pbs.detach().cpu().clone(),
        "trials": [{"name": t.name, "surface": t.surface, "sigma": list(t.sigma)} for t in model.trials],
        "metadata": dict(model.metadata),
    }


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` to ``path`` whole or not at all (:func:`ttnpb.files.atomic_write`), its folder made
    if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda handle: torch.save(obj, handle))


def save_model(model: TrainedModel, path: str | Path) -> Path:
    """Write ``model`` to ``path`` atomically; returns the path."""
    return atomic_torch_save(model_payload(model), path)


def read_torch_file(path: str | Path, what: str = "model file") -> dict[str, Any]:
    """``torch.load(weights_only=True)`` a file, turning every failure into a ModelFileError."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"{path}: no such {what}" + (" (it is a folder)" if path.is_dir() else ""))
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ModelFileError(f"{path}: cannot read {what} ({err.strerror})") from None
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's refusal suggests loading the file unsafely: never repeat that, say what is in it
        text = str(err)
        found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if found:
            raise ModelFileError(f"{path}: not a ttnpb {what}: it holds Python objects other than tensors "
                                 f"and plain data (it names {found.group(1)}); ttnpb loads weights only, "
                                 "never code") from None
        detail = text.partition("WeightsUnpickler error:")[2].strip().split("\n")[0].strip() or \
            text.strip().split("\n")[0][:100]
        raise ModelFileError(f"{path}: damaged or not a ttnpb {what} (unreadable as weights: {detail})") \
            from None
    except Exception as err:  # truncated zip, random bytes, ...
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelFileError(
            f"{path}: damaged or not a ttnpb {what} (torch.load failed: {reason[:200]})"
        ) from None
    if not isinstance(payload, dict):
        raise ModelFileError(f"{path}: not a ttnpb {what} (it holds a {type(payload).__name__})")
    return payload


def model_from_payload(payload: dict[str, Any], where: str) -> TrainedModel:
    """Rebuild a TrainedModel from :func:`model_payload` data; ``where`` names the source in errors."""
    if payload.get("format") != MODEL_FORMAT:
        raise ModelFileError(f"{where}: not a ttnpb model file (format {payload.get('format')!r})")
    version = payload.get("version")
    if version != MODEL_FORMAT_VERSION:
        raise ModelFileError(
            f"{where}: model file format version {version!r} is not supported by ttnpb {__version__} "
            f"(it reads version {MODEL_FORMAT_VERSION}); retrain or use the ttnpb version that wrote it"
        )
    missing = [k for k in ("config", "state_dict", "pbs", "trials") if k not in payload]
    if missing:
        raise ModelFileError(f"{where}: model file lacks {', '.join(missing)}")
    try:
        config_data = dict(payload["config"]["training"])
        config_data["network"] = payload["config"]["network"]
        for name, value in FIELDS_BEFORE_ADDED.items():  # files from before the field: how they trained
            config_data.setdefault(name, value)
        config = from_dict(TrainConfig, config_data, where="config.training")
        trials = [
            TrialInfo(str(t["name"]), str(t["surface"]), (float(t["sigma"][0]), float(t["sigma"][1])))
            for t in payload["trials"]
        ]
    except (ConfigError, KeyError, TypeError, IndexError, ValueError) as err:
        raise ModelFileError(f"{where}: incompatible config or trial list in model file: {err}") from None
    repeated = sorted(name for name, count in Counter(t.name for t in trials).items() if count > 1)
    if repeated:  # the evaluation pairs each trained PB with the data set's trial of the same name
        raise ModelFileError(f"{where}: the trial list names {', '.join(repeated)} more than once; each "
                             "trained PB belongs to one trial")
    network = TTNPB(config.network)
    try:
        network.load_state_dict(payload["state_dict"], strict=True)
    except (RuntimeError, TypeError, AttributeError) as err:
        first = str(err).strip().splitlines()
        raise ModelFileError(
            f"{where}: weights do not fit the network config {config.network}: "
            f"{' '.join(line.strip() for line in first[:3])[:300]}"
        ) from None
    network.eval()
    check_weights(network, where)
    pbs = payload["pbs"]
    expected = (len(trials), config.network.n_pb)
    if not isinstance(pbs, torch.Tensor) or tuple(pbs.shape) != expected:
        shape = tuple(pbs.shape) if isinstance(pbs, torch.Tensor) else type(pbs).__name__
        raise ModelFileError(f"{where}: pbs has shape {shape}, expected {expected} (one PB per trial)")
    if not torch.isfinite(pbs).all():
        raise ModelFileError(f"{where}: pbs hold NaN or inf")
    metadata = payload.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise ModelFileError(f"{where}: metadata is a {type(metadata).__name__}, expected a mapping")
    return TrainedModel(network=network, pbs=pbs.float(), trials=trials, config=config,
                        metadata=dict(metadata))


def check_weights(module: torch.nn.Module, where: str) -> None:
    """Raise :class:`ModelFileError` naming the first parameter or buffer of ``module`` (just loaded from
    ``where``) that holds NaN or inf, or the first normaliser scale (a buffer named ``*_std``) that is not
    positive: such a network predicts NaN or inf, which a planner or estimator would act on."""
    for name, tensor in (*module.named_parameters(), *module.named_buffers()):
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ModelFileError(f"{where}: weights {name} hold NaN or inf")
        if name.endswith("_std") and not (tensor > 0).all():
            raise ModelFileError(f"{where}: normaliser scale {name} has values <= 0 (it divides the inputs)")


def load_model(path: str | Path) -> TrainedModel:
    """Load a model file written by :func:`save_model` (or ``ttnpb train``); the network is in eval mode.

    Raises :class:`ModelFileError` for a missing, damaged or incompatible file.
    """
    return model_from_payload(read_torch_file(path), where=str(path))

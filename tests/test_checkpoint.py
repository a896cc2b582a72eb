"""The model file: round trip, atomic writes, and a clear error for every kind of bad file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ttnpb
from ttnpb.errors import TTNPBError
from ttnpb.model import checkpoint
from ttnpb.model.checkpoint import (
    ModelFileError,
    TrainedModel,
    TrialInfo,
    UnknownSurfaceError,
    load_model,
    model_payload,
    save_model,
)
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB, NetworkConfig

TRIALS = [TrialInfo("trial_000", "foam", (10.0, 30.0)), TrialInfo("trial_001", "foam", (3.0, 10.0)),
          TrialInfo("trial_002", "desk", (10.0, 30.0)), TrialInfo("trial_003", "desk", (3.0, 10.0))]


def _model(config: TrainConfig | None = None) -> TrainedModel:
    config = config or TrainConfig(epochs=7, seed=3)
    torch.manual_seed(1)
    network = TTNPB(config.network)
    with torch.no_grad():
        network.normalizer.force_mean.uniform_(-5, 5)
        network.normalizer.force_std.uniform_(1, 3)
    pbs = torch.tensor([[1.0, 2.0], [1.5, 2.5], [-1.0, 0.0], [-2.0, 1.0]])
    return TrainedModel(network=network.eval(), pbs=pbs, trials=list(TRIALS), config=config,
                        metadata={"dataset": "data/train.h5", "validation_loss": 0.1})


def test_round_trip_restores_weights_normaliser_pbs_trials_and_config(tmp_path: Path) -> None:
    model = _model()
    path = save_model(model, tmp_path / "models" / "ttnpb.pt")
    loaded = ttnpb.load_model(path)  # the package-level entry point
    assert loaded.trials == TRIALS
    assert loaded.config == model.config
    assert loaded.metadata["dataset"] == "data/train.h5"
    torch.testing.assert_close(loaded.pbs, model.pbs)
    g = torch.Generator().manual_seed(0)
    args = (100 * torch.randn(2, 5, 72, generator=g), torch.randn(2, 5, 3, generator=g),
            torch.randn(2, 5, 3, generator=g), torch.randn(2, 2, generator=g))
    with torch.no_grad():
        torch.testing.assert_close(loaded.network(*args)[0], model.network(*args)[0])
    torch.testing.assert_close(loaded.network.normalizer.force_std, model.network.normalizer.force_std)
    assert not loaded.network.training


def test_surfaces_and_pb_for_surface() -> None:
    model = _model()
    assert model.surfaces == ["desk", "foam"]
    np.testing.assert_allclose(model.pb_for_surface("foam"), [1.25, 2.25])
    np.testing.assert_allclose(model.pb_for_surface("desk"), [-1.5, 0.5])
    with pytest.raises(UnknownSurfaceError, match="'paper'.*desk, foam"):
        model.pb_for_surface("paper")


def test_pbs_must_match_the_trials() -> None:
    with pytest.raises(ValueError, match="one PB per trial"):
        TrainedModel(network=TTNPB(), pbs=torch.zeros(3, 2), trials=list(TRIALS), config=TrainConfig())


def test_a_non_default_network_config_round_trips(tmp_path: Path) -> None:
    small = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)))
    path = save_model(_model(small), tmp_path / "small.pt")
    assert load_model(path).network.config == small.network


def test_save_replaces_atomically_and_a_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch) -> None:
    path = tmp_path / "ttnpb.pt"
    save_model(_model(), path)
    before = path.read_bytes()

    def crash(obj, handle, *args, **kwargs):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        save_model(_model(), path)
    assert path.read_bytes() == before  # the old file is untouched ...
    assert [p.name for p in tmp_path.iterdir()] == ["ttnpb.pt"]  # ... and no temporary file is left
    monkeypatch.undo()
    load_model(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "absent.pt")
    with pytest.raises(ModelFileError, match="it is a folder"):
        load_model(tmp_path)


@pytest.mark.parametrize("cut", [0.5, 0.95])
def test_truncated_file(tmp_path: Path, cut: float) -> None:
    path = save_model(_model(), tmp_path / "ttnpb.pt")
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * cut)])
    with pytest.raises(ModelFileError, match="damaged or not a ttnpb model file"):
        load_model(path)


def test_not_a_checkpoint(tmp_path: Path) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("a text file\n")
    with pytest.raises(ModelFileError, match="damaged or not a ttnpb model file"):
        load_model(text)
    other = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), other)
    with pytest.raises(ModelFileError, match="not a ttnpb model file"):
        load_model(other)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": {"weight": torch.zeros(2)}}, foreign)
    with pytest.raises(ModelFileError, match="format None"):
        load_model(foreign)


def test_a_pickle_with_code_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({"format": "ttnpb-model", "hook": Path("/tmp")}, path)  # an arbitrary class in the pickle
    with pytest.raises(ModelFileError, match="not a ttnpb model file: it holds Python objects") as refused:
        load_model(path)
    assert "weights_only" not in str(refused.value)  # never the hint to load it unsafely


def test_incompatible_version(tmp_path: Path) -> None:
    payload = model_payload(_model())
    payload["version"] = 99
    path = tmp_path / "future.pt"
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match="format version 99 is not supported"):
        load_model(path)


def test_incompatible_shapes(tmp_path: Path) -> None:
    payload = model_payload(_model())
    payload["config"]["network"]["lstm_units"] = 64  # weights of 100 units, config says 64
    path = tmp_path / "shapes.pt"
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match="weights do not fit the network config"):
        load_model(path)
    payload = model_payload(_model())
    payload["pbs"] = torch.zeros(3, 2)
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match=r"pbs has shape \(3, 2\), expected \(4, 2\)"):
        load_model(path)
    payload = model_payload(_model())
    payload["config"]["training"]["window"] = -1
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match="training.window"):
        load_model(path)


def test_a_trial_named_twice_is_refused(tmp_path: Path) -> None:
    payload = model_payload(_model())
    payload["trials"][3]["name"] = "trial_001"  # two PBs for one trial name: the evaluation pairs by name
    path = tmp_path / "twice.pt"
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match=r"twice\.pt: the trial list names trial_001 more than once"):
        load_model(path)


@pytest.mark.parametrize(("change", "message"), [
    (lambda p: p["state_dict"]["encoder.0.weight"].__setitem__((0, 0), float("nan")),
     r"weights encoder\.0\.weight hold NaN or inf"),
    (lambda p: p["state_dict"]["normalizer.force_std"].zero_(),
     r"normaliser scale normalizer\.force_std has values <= 0"),
    (lambda p: p.__setitem__("metadata", [1, 2]), r"metadata is a list, expected a mapping"),
])
def test_weights_that_would_predict_nan_are_refused(tmp_path: Path, change, message) -> None:
    """Before, a NaN weight or a zero normaliser scale loaded, and the network predicted NaN or inf."""
    payload = model_payload(_model())
    change(payload)
    path = tmp_path / "nan.pt"
    torch.save(payload, path)
    with pytest.raises(ModelFileError, match=rf"^{path}: {message}"):
        load_model(path)


def test_errors_are_ttnpb_errors() -> None:
    assert issubclass(ModelFileError, TTNPBError) and issubclass(UnknownSurfaceError, TTNPBError)


def test_import_ttnpb_does_not_import_torch() -> None:
    code = ("import sys, ttnpb; assert 'torch' not in sys.modules; ttnpb.load_model; "
            "assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_a_file_from_before_the_summary_fields_loads_with_the_plain_loss(tmp_path: Path) -> None:
    # files written before summary_weight / summary_axes existed were trained on the MSE of F alone
    payload = model_payload(_model())
    del payload["config"]["training"]["summary_weight"], payload["config"]["training"]["summary_axes"]
    path = tmp_path / "old.pt"
    torch.save(payload, path)
    config = load_model(path).config
    assert config.summary_weight == 0.0 and config.summary_axes == "z"


def test_a_file_from_before_the_schedule_fields_loads_as_trained(tmp_path: Path) -> None:
    # files written before lr_schedule / weight_average existed: the plateau decay, the weights as trained
    payload = model_payload(_model())
    added = ("lr_schedule", "lr_warmup_epochs", "lr_cosine_epochs", "lr_final_fraction", "weight_average")
    for name in added:
        del payload["config"]["training"][name]
    path = tmp_path / "old.pt"
    torch.save(payload, path)
    config = load_model(path).config
    assert config.lr_schedule == "plateau" and config.weight_average == 0.0


def test_a_file_from_before_the_validation_warmup_loads_as_validated_from_the_start(tmp_path: Path) -> None:
    # files written before validation_warmup existed validated from each trial's start
    payload = model_payload(_model())
    del payload["config"]["training"]["validation_warmup"]
    path = tmp_path / "old.pt"
    torch.save(payload, path)
    assert load_model(path).config.validation_warmup is None

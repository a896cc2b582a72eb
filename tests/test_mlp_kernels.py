"""The fully connected layers on oneDNN's fused linear and tanh: the same function and gradients as ATen's
modules to float32 round-off, the kernels in effect only inside the block, the fallbacks, and training
with either (a config field, resumable across the two, old files read as ATen's)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from model_data import make_trials
from repo_scripts import load_script
from ttnpb.config import ConfigError
from ttnpb.errors import TTNPBError
from ttnpb.model import mlp_kernels as kernels_module
from ttnpb.model.checkpoint import load_model
from ttnpb.model.config import TrainConfig
from ttnpb.model.mlp_kernels import kernels_in_effect, mlp_kernels, onednn_available
from ttnpb.model.network import MLP, TTNPB, NetworkConfig
from ttnpb.model.training import resume_path, train_on_trials

needs_onednn = pytest.mark.skipif(not onednn_available(), reason="this torch build has no oneDNN linear")
TINY = TrainConfig(network=NetworkConfig(encoder_units=(32, 16), lstm_units=8, decoder_units=(16,)),
                   window=8, segment=16, batch=8, epochs=2, patience=50, checkpoint_interval=0.0,
                   num_threads=1)


def _forward_and_grads(network: TTNPB, kernels: str, *, pb_grad: bool = True):
    """Predictions (B, T, 72) and the gradients of a loss with respect to every weight and the PBs."""
    generator = torch.Generator().manual_seed(0)
    forces = 100.0 + 30.0 * torch.randn(4, 6, 72, generator=generator)  # (B, T, 72)
    position, inputs = torch.randn(4, 6, 3, generator=generator), torch.randn(4, 6, 3, generator=generator)
    pb = torch.randn(4, 2, generator=generator).requires_grad_(pb_grad)
    network.zero_grad(set_to_none=True)
    with mlp_kernels(kernels):
        predicted, _ = network(forces, position, inputs, pb)
        predicted.pow(2).mean().backward()
    grads = {name: p.grad.clone() for name, p in network.named_parameters()}
    return predicted.detach(), grads, (pb.grad.clone() if pb_grad else None)


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


@needs_onednn
@pytest.mark.parametrize("pb_grad", [True, False])  # False: the no-PB network, no gradient of the input
def test_onednn_layers_compute_atens_function_and_gradients(pb_grad: bool) -> None:
    torch.manual_seed(0)
    network = TTNPB()
    aten = _forward_and_grads(network, "aten", pb_grad=pb_grad)
    onednn = _forward_and_grads(network, "onednn", pb_grad=pb_grad)
    assert _relative(onednn[0], aten[0]) < 1e-6
    assert aten[1].keys() == onednn[1].keys()
    for name in aten[1]:
        assert _relative(onednn[1][name], aten[1][name]) < 1e-5, name
    if pb_grad:
        assert _relative(onednn[2], aten[2]) < 1e-5
    # other round-off, not the same computation
    assert not torch.equal(onednn[0], aten[0])


@needs_onednn
def test_the_kernels_are_in_effect_only_inside_the_block() -> None:
    layers = MLP(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 3))
    x = torch.randn(2, 4, 5)  # (B, T, in): the leading dimensions are kept
    assert kernels_in_effect() == "aten"
    with mlp_kernels("onednn") as in_effect:
        assert in_effect == "onednn" and kernels_in_effect() == "onednn"
        inside = layers(x)
        copied = torch.nn.Sequential(*layers)  # not an MLP: ATen's modules whatever is in effect
        assert torch.equal(copied(x), torch.nn.Sequential.forward(layers, x))
        with mlp_kernels("aten"):
            assert torch.equal(layers(x), torch.nn.Sequential.forward(layers, x))
        assert kernels_in_effect() == "onednn"
    assert kernels_in_effect() == "aten"
    assert inside.shape == (2, 4, 3)
    assert torch.allclose(inside, layers(x), rtol=1e-5, atol=1e-6)


def test_float64_and_a_build_without_onednn_run_atens_modules(monkeypatch) -> None:
    layers = MLP(torch.nn.Linear(5, 7), torch.nn.Tanh()).double()
    x = torch.randn(3, 5, dtype=torch.float64)
    with mlp_kernels("onednn"):
        assert torch.equal(layers(x), torch.tanh(layers[0](x)))  # float64: ATen's, bit for bit
    monkeypatch.setattr(kernels_module, "onednn_available", lambda: False)
    with mlp_kernels("onednn") as in_effect:
        assert in_effect == "aten" and kernels_in_effect() == "aten"


def test_unknown_kernels_are_a_one_line_config_error() -> None:
    with pytest.raises(ConfigError, match=r"^mlp_kernels = 'mkl': expected one of \('onednn', 'aten'\)$"):
        with mlp_kernels("mkl"):
            pass
    with pytest.raises(ConfigError, match=r"training.mlp_kernels = 'mkl': expected one of"):
        TrainConfig(mlp_kernels="mkl")


@needs_onednn
def test_training_on_either_kernels_learns_alike_and_leaves_aten_in_effect(tmp_path: Path,
                                                                           monkeypatch) -> None:
    calls = []
    onednn_linear = kernels_module._onednn_linear

    def counted(*args):
        calls.append(args[-1])
        return onednn_linear(*args)

    monkeypatch.setattr(kernels_module, "_onednn_linear", counted)
    trials = make_trials(steps=120)
    aten = train_on_trials(trials, tmp_path / "aten.pt", replace(TINY, mlp_kernels="aten"), progress=False)
    assert calls == []  # ATen's training never reaches oneDNN's fused linear
    onednn = train_on_trials(trials, tmp_path / "onednn.pt", TINY, progress=False)
    assert "tanh" in calls and "none" in calls  # the fused forwards and the backward's products ran
    assert TrainConfig().mlp_kernels == "onednn"
    assert kernels_in_effect() == "aten"  # the returned models predict on ATen's modules
    first, second = aten.metadata["history"]["validation"], onednn.metadata["history"]["validation"]
    # the same training, two epochs in; whether the two round-offs part in the validation's figures at
    # this size depends on the CPU (on an AVX2 EPYC they agreed to the last digit), so it is not asserted
    assert second == pytest.approx(first, rel=1e-3)
    assert load_model(tmp_path / "onednn.pt").config.mlp_kernels == "onednn"


def test_a_run_resumes_on_other_kernels_and_old_files_read_as_atens(tmp_path: Path) -> None:
    trials = make_trials(steps=120)
    out = tmp_path / "m.pt"
    train_on_trials(trials, out, replace(TINY, epochs=1, mlp_kernels="aten"), progress=False)
    resumed = train_on_trials(trials, out, TINY, resume=True, progress=False)  # onednn from epoch 2
    assert resumed.metadata["epochs_run"] == 2
    # a model file written before the field existed trained on ATen's kernels
    payload = torch.load(out, weights_only=False)
    del payload["config"]["training"]["mlp_kernels"]
    torch.save(payload, out)
    assert load_model(out).config.mlp_kernels == "aten"
    state = torch.load(resume_path(out), weights_only=False)
    assert "mlp_kernels" in state["config"]


@needs_onednn
def test_compare_trainings_pairs_the_model_files_of_two_runs(tmp_path: Path, capsys) -> None:
    trials = make_trials(steps=120)
    for run, kernels in (("a", "aten"), ("b", "onednn")):
        folder = tmp_path / run / "replica0" / "model"
        folder.mkdir(parents=True)
        train_on_trials(trials, folder / "ttnpb.pt", replace(TINY, mlp_kernels=kernels), progress=False)
    script = load_script("scripts/compare_trainings.py")
    assert script.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "replica0/model/ttnpb.pt" in out and "(aten)" in out and "(onednn)" in out
    assert "TTNPB: 1 pairs" in out and "too few pairs for an interval" in out and "no-PB:" not in out
    # a model trained on other data is no pair
    train_on_trials(make_trials(steps=120, seed=1), tmp_path / "b" / "replica0" / "model" / "ttnpb.pt", TINY,
                    progress=False)
    with pytest.raises(TTNPBError, match="replica0/model/ttnpb.pt: trained on other data"):
        script.main([str(tmp_path / "a"), str(tmp_path / "b")])
    # a model file without its training record (history, wall time) cannot be compared
    payload = torch.load(tmp_path / "a" / "replica0" / "model" / "ttnpb.pt", weights_only=False)
    del payload["metadata"]["history"]
    torch.save(payload, tmp_path / "a" / "replica0" / "model" / "ttnpb.pt")
    with pytest.raises(TTNPBError, match="ttnpb.pt: no training record to compare"):
        script.main([str(tmp_path / "a"), str(tmp_path / "b")])
    with pytest.raises(SystemExit):
        script.main([str(tmp_path / "a"), str(tmp_path / "absent")])
    assert "absent: not a folder" in capsys.readouterr().err

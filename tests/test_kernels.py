"""The compiled kernels (ttnpb.model.kernels) compute what FoldedTTNPB's PyTorch code computes: the rollout,
its gradient to u for one row and for all rows, the PB update's loss and gradient, the change detector's
errors; and where they do not apply, the PyTorch code runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from test_folded import HORIZON, _case, _network
from ttnpb.model import kernels
from ttnpb.model.folded import FoldedTTNPB
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import PBEstimator
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.tasks import TASK1

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SCALE, OFFSET = torch.tensor([50.0, 50.0, 125.0]), torch.tensor([0.0, 0.0, 175.0])  # the planner's u scaling


def _pb_sensitive_network(predict_change: bool) -> TTNPB:
    """The random network with its PB columns of the first layer scaled up, so that p moves the predictions
    as a trained network's PB does (random PB weights barely do)."""
    network = _network(predict_change)
    with torch.no_grad():
        network.encoder[0].weight[:, -2:] *= 30.0
    return network


def _pair(predict_change: bool) -> tuple[FoldedTTNPB, FoldedTTNPB]:
    network = _network(predict_change)
    compiled, plain = FoldedTTNPB(network), FoldedTTNPB(network, compiled=False)
    assert compiled.compiled and not plain.compiled
    return compiled, plain


def _start(folded: FoldedTTNPB, case: dict, per_step: bool):
    position = case["position"]
    if per_step:  # one x per step: held (Bc, H, E)
        position = position[:, None] + torch.linspace(-5.0, 5.0, HORIZON)[None, :, None]
    return folded.start(case["forces"], position, case["pb"], case["state"], input_scale=SCALE,
                        input_offset=OFFSET)


def _scaled_inputs(case: dict, batch: int) -> torch.Tensor:
    return ((case["inputs"][:1].expand(batch, -1, -1) - OFFSET) / SCALE).contiguous()  # (B, H, 3)


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
@pytest.mark.parametrize("start_batch, batch", [(1, 1), (1, 4), (3, 3)])
@pytest.mark.parametrize("per_step", [False, True], ids=["held", "per-step"])
def test_compiled_rollout_equals_the_pytorch_rollout(predict_change: bool, start_batch: int, batch: int,
                                                     per_step: bool) -> None:
    compiled, plain = _pair(predict_change)
    case = _case(start_batch)
    noise = torch.randn(batch, HORIZON, 3, generator=torch.Generator().manual_seed(4))
    u = _scaled_inputs(case, batch) + 0.1 * noise  # (B, H, 3) scaled
    with torch.no_grad():
        new = compiled.rollout_from(_start(compiled, case, per_step), u)[0]
        old = plain.rollout_from(_start(plain, case, per_step), u)[0]
    assert new.shape == (batch, HORIZON, 72)
    torch.testing.assert_close(new, old, rtol=1e-5, atol=2e-4)  # forces of order 100
    assert float((new[:, 1:] - new[:, :1]).abs().max()) > 1.0  # the steps differ: the rollout ran


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
@pytest.mark.parametrize("rows", [[2], [0, 1, 2, 3]], ids=["one-row", "all-rows"])
def test_compiled_gradient_to_u_equals_the_pytorch_gradient(predict_change: bool, rows: list[int]) -> None:
    """The planner backpropagates the kept candidate alone (one row of four); any loss may touch all."""
    compiled, plain = _pair(predict_change)
    case = _case(1)
    weights = torch.zeros(4, HORIZON, 72)
    weights[rows] = case["weights"].expand(len(rows), -1, -1)
    grads = []
    for folded in (compiled, plain):
        u = (_scaled_inputs(case, 4) + torch.linspace(-0.2, 0.2, 4)[:, None, None]).requires_grad_(True)
        predicted = folded.rollout_from(_start(folded, case, False), u)[0]
        (grad,) = torch.autograd.grad((predicted * weights).sum(), u)
        grads.append(grad)
    new, old = grads
    assert float(old[rows].abs().max()) > 1e-3  # the predictions depend on u
    others = [r for r in range(4) if r not in rows]
    if others:
        assert float(new[others].abs().max()) == 0.0  # rows without a loss get no gradient
    torch.testing.assert_close(new, old, rtol=1e-4, atol=1e-5 * float(old.abs().max()))


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_compiled_buffer_loss_and_gradient_equal_autograd_through_the_network(predict_change: bool) -> None:
    network = _pb_sensitive_network(predict_change)
    estimator = PBEstimator(network)
    assert estimator.folded.compiled
    rng = np.random.default_rng(5)
    for _ in range(20):
        forces = rng.normal(120.0, 40.0, 72)
        estimator.add_transition(forces, np.array([190.0, rng.uniform(-30, 30), -8.0]),
                                 np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(60, 290)]),
                                 forces + rng.normal(0.0, 6.0, 72), update=False)
    pb = torch.tensor([[0.4, -0.7]])
    loss, grad = estimator._folded_buffer_loss()(pb)
    reference_pb = pb.clone().requires_grad_(True)
    reference_loss = estimator.buffer_loss(reference_pb)
    (reference_grad,) = torch.autograd.grad(reference_loss, reference_pb)
    assert float(reference_grad.abs().max()) > 1e-5
    assert float(loss) == pytest.approx(float(reference_loss.detach()), rel=1e-5)
    torch.testing.assert_close(grad, reference_grad, rtol=1e-4, atol=1e-5 * float(reference_grad.abs().max()))
    assert estimator._folded_buffer_loss()(pb, False)[0] is None  # the loss only where it is recorded


def _compiled_and_plain_estimators(network: TTNPB) -> list[PBEstimator]:
    """Two estimators on ``network``: with the compiled kernels, and with the PyTorch code alone."""
    estimators = [PBEstimator(network), PBEstimator(network)]
    estimators[1].folded = FoldedTTNPB(network, compiled=False)
    assert estimators[0].folded.compiled and not estimators[1].folded.compiled
    return estimators


def _feed_random_transitions(estimators: list[PBEstimator], count: int, seed: int, update: bool) -> None:
    """The same ``count`` random transitions of realistic scale to every estimator."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        forces = rng.normal(120.0, 40.0, 72)
        transition = (forces, np.array([190.0, rng.uniform(-30, 30), -8.0]),
                      rng.uniform(-1, 1, 3) * 40.0 + 150.0, forces + rng.normal(0.0, 6.0, 72))
        for estimator in estimators:
            estimator.add_transition(*transition, update=update)


def test_the_pb_update_gives_the_same_estimates_compiled_and_not() -> None:
    estimators = _compiled_and_plain_estimators(_pb_sensitive_network(True))
    _feed_random_transitions(estimators, 40, seed=6, update=True)
    assert estimators[0].updates == estimators[1].updates == 30
    travel = np.abs(estimators[1].history[-1] - estimators[1].history[0]).max()
    assert travel > 1e-5  # the PB moved
    np.testing.assert_allclose(estimators[0].history, estimators[1].history, rtol=0, atol=0.01 * travel)
    np.testing.assert_allclose(estimators[0].losses, estimators[1].losses, rtol=1e-4)


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_compiled_detector_errors_equal_the_pytorch_code(predict_change: bool) -> None:
    """The change detector's error of the newest transition for several PBs (PBEstimator.newest_errors_for),
    compiled and not, over fewer rows than the buffer holds and over all of them."""
    network = _pb_sensitive_network(predict_change)
    with torch.no_grad():
        network.normalizer.force_std.copy_(torch.linspace(2.0, 80.0, 72))  # columns the PB's effect shows in
        for weight in network.lstm.parameters():
            weight.mul_(3.0)  # a state that remembers: the rows before the newest matter
    estimators = _compiled_and_plain_estimators(network)
    _feed_random_transitions(estimators, 15, seed=8, update=False)
    pbs = torch.tensor([[0.0, 0.0], [0.4, -0.7], [-0.3, 0.2]])
    for rows in (1, 10, 15):
        new, old = (estimator.newest_errors_for(pbs, rows) for estimator in estimators)
        assert new.shape == (3,) and new.dtype == torch.float32
        torch.testing.assert_close(new, old, rtol=1e-5, atol=0.0)
        # the part of the error that the PB moves, far above float32's round-off of the error itself
        moved_new, moved_old = new - new[0], old - old[0]  # (3,)
        assert float(moved_old.abs().max()) > 1000 * float(torch.finfo(torch.float32).eps * old.max())
        torch.testing.assert_close(moved_new, moved_old, rtol=0, atol=0.02 * float(moved_old.abs().max()))


def test_the_detectors_pbs_side_by_side_give_each_the_error_it_gives_alone() -> None:
    """kernels.newest_errors runs its K sequences side by side; each PB's error is the one it has alone, to
    the last bit (each row's arithmetic is its own), whatever the PBs beside it."""
    network = _pb_sensitive_network(True)
    estimator = _compiled_and_plain_estimators(network)[0]
    _feed_random_transitions([estimator], 12, seed=9, update=False)
    pbs = torch.tensor([[0.0, 0.0], [0.4, -0.7], [-0.3, 0.2]])
    together = estimator.newest_errors_for(pbs, 10)
    alone = torch.cat([estimator.newest_errors_for(pb[None], 10) for pb in pbs])
    assert torch.equal(together, alone)
    assert len(set(together.tolist())) == 3  # three different errors, so no row was read for another


def test_tanh_mlp_computes_linear_and_tanh_layers_row_by_row() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(5, 7)).astype(np.float32)
    weights = (rng.normal(size=(7, 6)).astype(np.float32), rng.normal(size=(6, 3)).astype(np.float32))
    biases = (rng.normal(size=6).astype(np.float32), rng.normal(size=3).astype(np.float32))
    hidden = np.tanh(x.astype(np.float64) @ weights[0] + biases[0])
    expected = hidden @ weights[1] + biases[1]  # (5, 3) float64, the last layer without tanh
    np.testing.assert_allclose(kernels.tanh_mlp(x, weights, biases, False), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(kernels.tanh_mlp(x, weights, biases, True), np.tanh(expected), rtol=1e-5,
                               atol=1e-5)
    whole = kernels.tanh_mlp(x, weights, biases, True)
    for row in range(len(x)):  # a row alone gives its row of the batch, to the last bit
        np.testing.assert_array_equal(kernels.tanh_mlp(x[row:row + 1].copy(), weights, biases, True),
                                      whole[row:row + 1])
    np.testing.assert_allclose(kernels.mean_of_rows(x), x.mean(0, keepdims=True), rtol=1e-6, atol=1e-7)


def test_the_planner_and_the_estimator_use_the_kernels_by_default() -> None:
    network = _network(True)
    estimator = PBEstimator(network)
    policy = MPCPolicy(network, TASK1, estimator=estimator)
    assert policy.folded is estimator.folded and policy.folded.compiled


def test_a_float64_network_runs_the_pytorch_code() -> None:
    torch.manual_seed(0)
    network = TTNPB(NetworkConfig()).double().eval()
    folded = FoldedTTNPB(network)
    assert not folded.compiled
    double = {"dtype": torch.float64}
    start = folded.start(torch.full((1, 72), 100.0, **double), torch.tensor([[190.0, 0.0, -8.0]], **double),
                         torch.zeros(1, 2, **double))
    predicted, _ = folded.rollout_from(start, torch.zeros(2, HORIZON, 3, **double))
    assert predicted.dtype == torch.float64 and predicted.shape == (2, HORIZON, 72)
    assert folded.buffer_loss_function(torch.zeros(3, 300, **double), torch.zeros(3, 72),
                                       torch.zeros(3, 72), torch.ones(72)) is None


def test_inputs_that_do_not_fit_the_start_are_refused() -> None:
    compiled, _ = _pair(True)
    start = _start(compiled, _case(3), per_step=True)  # batch 3, positions for 4 steps
    with pytest.raises(ValueError, match="do not fit the start"):
        compiled.rollout_from(start, torch.zeros(2, HORIZON, 3))  # batch 2 against 3
    with pytest.raises(ValueError, match="do not fit the start"):
        compiled.rollout_from(start, torch.zeros(3, HORIZON + 1, 3))  # 5 steps against 4 positions


def test_the_sigmoid_is_accurate_over_the_whole_range() -> None:
    z = np.concatenate([np.linspace(-120.0, 120.0, 4001), [-1e30, 1e30, 0.0]]).astype(np.float32)
    out = np.empty((1, z.size), np.float32)
    kernels._sigmoid_rows(z.reshape(1, -1), out, 1.0)
    exact = 0.5 * (1.0 + np.tanh(0.5 * z.astype(np.float64)))  # sigmoid without overflow
    assert np.isfinite(out).all()
    assert np.abs(out[0] - exact).max() < 2e-7
    tanh = np.empty_like(out)
    kernels._tanh_rows(z.reshape(1, -1), tanh)
    assert np.abs(tanh[0] - np.tanh(z.astype(np.float64))).max() < 5e-7


def test_a_kernel_that_cannot_be_cached_is_compiled_without_the_cache() -> None:
    """numba refuses to cache a function it has no writable place for (here: one without a source file);
    the kernel runs all the same."""
    namespace: dict = {}
    exec("def add_one(x):\n    return x + 1.0\n", namespace)  # noqa: S102 - a function without a file
    kernel = kernels._compiled(namespace["add_one"])
    assert kernel(np.float32(1.5)) == 2.5

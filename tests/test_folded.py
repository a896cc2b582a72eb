"""The folded TTNPB computes the reference network's function: rollout, one step, gradients, refresh."""

from __future__ import annotations

import pytest
import torch

from ttnpb.model.folded import FoldedTTNPB
from ttnpb.model.network import TTNPB, NetworkConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

HORIZON = 4


def _network(predict_change: bool, seed: int = 0) -> TTNPB:
    """A paper-size TTNPB with random weights and a normaliser fitted to data of realistic scale, so that
    every mean and std differs from 0 and 1 (a folding error would show)."""
    torch.manual_seed(seed)
    network = TTNPB(NetworkConfig(predict_change=predict_change))
    g = torch.Generator().manual_seed(seed + 1)
    forces = 120.0 + 40.0 * torch.randn(400, 72, generator=g)  # [sensor unit]
    position = torch.tensor([190.0, 0.0, -8.0]) + torch.tensor([5.0, 30.0, 3.0]) * torch.randn(400, 3,
                                                                                                generator=g)
    inputs = torch.tensor([0.0, 0.0, 175.0]) + torch.tensor([20.0, 20.0, 60.0]) * torch.randn(400, 3,
                                                                                              generator=g)
    network.normalizer.fit(forces, position, inputs, change=3.0 + 8.0 * torch.randn(399, 72, generator=g))
    return network.eval()


def _case(batch: int, seed: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "forces": 120.0 + 40.0 * torch.randn(batch, 72, generator=g),  # (B, 72) F_t
        "position": torch.tensor([190.0, 10.0, -8.0]) + torch.randn(batch, 3, generator=g),  # (B, 3) [mm]
        "inputs": torch.tensor([0.0, 0.0, 200.0])
        + torch.tensor([20.0, 20.0, 50.0]) * torch.randn(batch, HORIZON, 3, generator=g),  # (B, H, 3)
        "pb": 0.3 * torch.randn(batch, 2, generator=g),  # (B, 2)
        "state": (0.4 * torch.randn(2, batch, 100, generator=g), torch.randn(2, batch, 100, generator=g)),
        "weights": torch.randn(batch, HORIZON, 72, generator=g),  # a random linear loss on the predictions
    }


def _assert_rollouts_match(network: TTNPB, folded: FoldedTTNPB, case: dict, held: bool = True) -> None:
    batch = case["forces"].shape[0]
    position = case["position"][:, None].expand(-1, HORIZON, -1)  # (B, H, 3) x held
    if not held:  # one x per step
        position = position + torch.linspace(-5.0, 5.0, HORIZON)[None, :, None]
    u_ref = case["inputs"].clone().requires_grad_(True)
    u_new = case["inputs"].clone().requires_grad_(True)
    reference, reference_state = network.rollout(case["forces"], position, u_ref, case["pb"], case["state"])
    folded_position = case["position"] if held else position
    predicted, state = folded.rollout(case["forces"], folded_position, u_new, case["pb"], case["state"])
    assert predicted.shape == (batch, HORIZON, 72)
    torch.testing.assert_close(predicted, reference, rtol=1e-5, atol=2e-4)  # forces of order 100
    torch.testing.assert_close(state[0], reference_state[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(state[1], reference_state[1], rtol=1e-5, atol=1e-5)
    (grad_ref,) = torch.autograd.grad((reference * case["weights"]).sum(), u_ref)
    (grad_new,) = torch.autograd.grad((predicted * case["weights"]).sum(), u_new)
    assert grad_ref.abs().max() > 1e-5  # the predictions do depend on u
    torch.testing.assert_close(grad_new, grad_ref, rtol=1e-4, atol=1e-5 * float(grad_ref.abs().max()))


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
@pytest.mark.parametrize("batch", [1, 5])
def test_folded_rollout_equals_the_reference_rollout_and_its_gradient(predict_change: bool,
                                                                       batch: int) -> None:
    network = _network(predict_change)
    folded = FoldedTTNPB(network)
    _assert_rollouts_match(network, folded, _case(batch))
    _assert_rollouts_match(network, folded, _case(batch, seed=3), held=False)


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_one_start_is_shared_by_a_batch_of_input_sequences(predict_change: bool) -> None:
    """The planner's use: F_t, x_t, p and the state of batch 1, five candidate sequences, u scaled."""
    network = _network(predict_change)
    folded = FoldedTTNPB(network)
    case = _case(1)
    scale, offset = torch.tensor([50.0, 50.0, 125.0]), torch.tensor([0.0, 0.0, 175.0])
    g = torch.Generator().manual_seed(5)
    u_scaled = (2 * torch.rand(5, HORIZON, 3, generator=g) - 1).requires_grad_(True)  # (5, H, 3) in [-1, 1]
    u_ref = u_scaled.detach().clone().requires_grad_(True)
    start = folded.start(case["forces"], case["position"], case["pb"], case["state"], input_scale=scale,
                         input_offset=offset)
    predicted, _ = folded.rollout_from(start, u_scaled)  # (5, H, 72)
    h, c = case["state"]
    position = case["position"][:, None].expand(5, HORIZON, -1)  # (5, H, 3) x held
    reference, _ = network.rollout(case["forces"].expand(5, -1), position, u_ref * scale + offset,
                                   case["pb"].expand(5, -1), (h.expand(-1, 5, -1), c.expand(-1, 5, -1)))
    torch.testing.assert_close(predicted, reference, rtol=1e-5, atol=2e-4)
    weights = torch.randn(5, HORIZON, 72, generator=g)
    (grad_new,) = torch.autograd.grad((predicted * weights).sum(), u_scaled)
    (grad_ref,) = torch.autograd.grad((reference * weights).sum(), u_ref)
    torch.testing.assert_close(grad_new, grad_ref, rtol=1e-4, atol=1e-5 * float(grad_ref.abs().max()))


def test_one_step_equals_the_network_forward_and_the_zero_state_is_the_default() -> None:
    network = _network(True)
    folded = FoldedTTNPB(network)
    case = _case(3)
    u = case["inputs"][:, 0]  # (3, 3)
    with torch.no_grad():
        for state in (case["state"], None):
            reference, reference_state = network(case["forces"][:, None], case["position"][:, None],
                                                 u[:, None], case["pb"], state)  # (3, 1, 72)
            predicted, new_state = folded.step(case["forces"], case["position"], u, case["pb"], state)
            torch.testing.assert_close(predicted, reference[:, 0], rtol=1e-5, atol=2e-4)
            for a, b in zip(new_state, reference_state, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
def test_advance_gives_the_state_of_one_step(predict_change: bool) -> None:
    network = _network(predict_change)
    folded = FoldedTTNPB(network)
    case = _case(3)
    u = case["inputs"][:, 0]  # (3, 3)
    with torch.no_grad():
        _, reference_state = network(case["forces"][:, None], case["position"][:, None], u[:, None],
                                     case["pb"], case["state"])
        _, step_state = folded.step(case["forces"], case["position"], u, case["pb"], case["state"])
        state = folded.advance(case["forces"], case["position"], u, case["pb"], case["state"])
    for a, b, c in zip(state, reference_state, step_state, strict=True):  # each (layers, 3, U)
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(a, c, rtol=0.0, atol=0.0)  # the same operations in the same order


def test_sequence_hidden_is_the_network_lstm_with_a_gradient_to_its_input_only() -> None:
    network = _network(True)
    folded = FoldedTTNPB(network)
    encoded = torch.randn(2, 30, 100, generator=torch.Generator().manual_seed(4))  # (B, N, 100)
    output_grad = torch.randn(2, 30, 100, generator=torch.Generator().manual_seed(5))  # (B, N, U)
    leaf, reference_leaf = encoded.clone().requires_grad_(True), encoded.clone().requires_grad_(True)
    hidden = folded.sequence_hidden(leaf)
    reference, _ = network.lstm(reference_leaf)
    assert torch.equal(hidden, reference)  # the same oneDNN call
    (grad,) = torch.autograd.grad(hidden, leaf, output_grad)
    (reference_grad,) = torch.autograd.grad(reference, reference_leaf, output_grad)
    assert torch.equal(grad, reference_grad)
    hidden = folded.sequence_hidden(leaf)
    hidden.backward(output_grad)  # a full backward reaches no parameter of the network
    assert all(p.grad is None for p in network.parameters())


def test_gradient_with_respect_to_the_pb_over_a_sequence_equals_the_reference() -> None:
    """The PB update's use: first layer without p once, then the p term; nn.LSTM over the sequence."""
    network = _network(True)
    folded = FoldedTTNPB(network)
    g = torch.Generator().manual_seed(4)
    forces = 120.0 + 40.0 * torch.randn(30, 72, generator=g)
    position = torch.tensor([190.0, 0.0, -8.0]) + torch.randn(30, 3, generator=g)
    inputs = torch.tensor([0.0, 0.0, 200.0]) + 30.0 * torch.randn(30, 3, generator=g)
    pb_ref = (0.2 * torch.randn(1, 2, generator=g)).requires_grad_(True)
    pb_new = pb_ref.detach().clone().requires_grad_(True)
    reference, _ = network(forces[None], position[None], inputs[None], pb_ref)  # (1, 30, 72)
    fixed = folded.first_layer(forces, position, inputs)  # (30, E)
    hidden, _ = network.lstm(folded.encode(fixed + folded.pb_term(pb_new))[None])  # (1, 30, 100)
    predicted = folded.decode(hidden[0], forces)  # (30, 72)
    torch.testing.assert_close(predicted, reference[0], rtol=1e-5, atol=2e-4)
    (grad_ref,) = torch.autograd.grad(reference.pow(2).mean(), pb_ref)
    (grad_new,) = torch.autograd.grad(predicted.pow(2).mean(), pb_new)
    torch.testing.assert_close(grad_new, grad_ref, rtol=1e-4, atol=1e-6)


def test_refresh_rebuilds_only_when_the_network_changed() -> None:
    network = _network(True)
    folded = FoldedTTNPB(network)
    case = _case(2)
    assert folded.refresh() is False
    with torch.no_grad():
        network.decoder[-1].bias.add_(1.0)  # an in-place edit of a weight
    assert folded.refresh() is True and folded.refresh() is False
    _assert_rollouts_match(network, folded, case)
    other = _network(True, seed=7)
    network.load_state_dict(other.state_dict())  # new weights and normaliser, copied into the same tensors
    assert folded.refresh() is True
    _assert_rollouts_match(network, folded, case)
    # the folded weights are copies: they never require or receive gradients
    assert all(not p.requires_grad for p in (folded.w_force, folded.w_out, *folded.lstm[0]))


@pytest.mark.parametrize("predict_change", [True, False], ids=["change", "direct"])
@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("held", [True, False], ids=["held_x", "per_step_x"])
def test_the_written_out_backward_equals_autograd(predict_change: bool, batch: int, held: bool) -> None:
    """rollout_from with a gradient to u only runs the hand-written backward (one autograd node); it
    equals autograd through the reference rollout and through the folded operations themselves."""
    network = _network(predict_change)
    folded = FoldedTTNPB(network)
    case = _case(batch, seed=6)
    scale, offset = torch.tensor([50.0, 50.0, 125.0]), torch.tensor([0.0, 0.0, 175.0])
    position = case["position"][:, None].expand(-1, HORIZON, -1)  # (B, H, 3)
    if not held:
        position = position + torch.linspace(-5.0, 5.0, HORIZON)[None, :, None]
    start = folded.start(case["forces"], case["position"] if held else position, case["pb"], case["state"],
                         input_scale=scale, input_offset=offset)
    u_scaled = (case["inputs"] - offset) / scale  # (B, H, 3)
    u_new, u_ref = (u_scaled.clone().requires_grad_(True) for _ in range(2))
    predicted, _ = folded.rollout_from(start, u_new)
    assert type(predicted.grad_fn).__name__ == "_RolloutBackward"  # the written-out backward
    reference, _ = network.rollout(case["forces"], position, u_ref * scale + offset, case["pb"],
                                   case["state"])
    torch.testing.assert_close(predicted, reference, rtol=1e-5, atol=2e-4)
    (grad_new,) = torch.autograd.grad((predicted * case["weights"]).sum(), u_new)
    (grad_ref,) = torch.autograd.grad((reference * case["weights"]).sum(), u_ref)
    assert grad_ref.abs().max() > 1e-5
    torch.testing.assert_close(grad_new, grad_ref, rtol=1e-4, atol=1e-5 * float(grad_ref.abs().max()))
    # autograd through the folded operations (what a gradient to a start tensor uses) agrees as well
    u_auto = u_scaled.clone().requires_grad_(True)
    auto = torch.stack(folded._forward(start, u_auto, False, False)[0], dim=1)
    (grad_auto,) = torch.autograd.grad((auto * case["weights"]).sum(), u_auto)
    torch.testing.assert_close(grad_new, grad_auto, rtol=1e-5, atol=1e-6 * float(grad_auto.abs().max()))


def test_gradients_to_the_start_still_flow_through_autograd() -> None:
    """With p requiring a gradient, rollout_from records autograd (no hand-written node) and both the p and
    the u gradients equal the reference's; without any gradient the results are ordinary tensors."""
    network = _network(True)
    folded = FoldedTTNPB(network)
    case = _case(2, seed=8)
    position = case["position"][:, None].expand(-1, HORIZON, -1)
    pb_new, pb_ref = (case["pb"].clone().requires_grad_(True) for _ in range(2))
    u_new, u_ref = (case["inputs"].clone().requires_grad_(True) for _ in range(2))
    start = folded.start(case["forces"], case["position"], pb_new, case["state"])
    predicted, _ = folded.rollout_from(start, u_new)
    assert type(predicted.grad_fn).__name__ != "_RolloutBackward"
    reference, _ = network.rollout(case["forces"], position, u_ref, pb_ref, case["state"])
    grads_new = torch.autograd.grad((predicted * case["weights"]).sum(), (pb_new, u_new))
    grads_ref = torch.autograd.grad((reference * case["weights"]).sum(), (pb_ref, u_ref))
    for new, ref in zip(grads_new, grads_ref, strict=True):
        torch.testing.assert_close(new, ref, rtol=1e-4, atol=1e-5 * float(ref.abs().max()))
    with torch.no_grad():
        plain, state = folded.rollout_from(folded.start(case["forces"], case["position"], case["pb"]),
                                           case["inputs"], return_state=True)
    assert not plain.is_inference() and not state[0].is_inference()
    plain.add_(1.0)  # an ordinary tensor: in-place use outside inference mode works


def test_the_backward_of_one_row_alone_equals_the_full_backward() -> None:
    """The planner backpropagates only the kept candidate's loss: the node then runs that row alone (the
    other rows' gradient is zero); the result equals the row of the full batch's gradient."""
    network = _network(True)
    folded = FoldedTTNPB(network)
    case = _case(1, seed=9)
    start = folded.start(case["forces"], case["position"], case["pb"], case["state"])
    g = torch.Generator().manual_seed(10)
    inputs = case["inputs"].expand(4, -1, -1) + 5.0 * torch.randn(4, HORIZON, 3, generator=g)  # (4, H, 3)
    weights = torch.randn(4, HORIZON, 72, generator=g)
    u_row, u_all = (inputs.clone().requires_grad_(True) for _ in range(2))
    losses = (folded.rollout_from(start, u_row)[0] * weights).sum(dim=(1, 2))  # (4,)
    (grad_row,) = torch.autograd.grad(losses[2], u_row)
    losses_all = (folded.rollout_from(start, u_all)[0] * weights).sum(dim=(1, 2))
    (grad_all,) = torch.autograd.grad(losses_all.sum(), u_all)
    assert torch.count_nonzero(grad_row[[0, 1, 3]]) == 0
    torch.testing.assert_close(grad_row[2], grad_all[2], rtol=1e-5, atol=1e-5 * float(grad_all.abs().max()))
    u_zero = inputs.clone().requires_grad_(True)
    (zero,) = torch.autograd.grad(folded.rollout_from(start, u_zero)[0], u_zero, torch.zeros(4, HORIZON, 72))
    assert zero.shape == (4, HORIZON, 3) and torch.count_nonzero(zero) == 0
    # two rows of four: each gets its own gradient, the others none
    u_two = inputs.clone().requires_grad_(True)
    losses_two = (folded.rollout_from(start, u_two)[0] * weights).sum(dim=(1, 2))
    (grad_two,) = torch.autograd.grad(losses_two[1] + losses_two[3], u_two)
    assert torch.count_nonzero(grad_two[[0, 2]]) == 0
    torch.testing.assert_close(grad_two[[1, 3]], grad_all[[1, 3]], rtol=1e-5,
                               atol=1e-5 * float(grad_all.abs().max()))

"""The TTNPB network: the paper's layers, shapes, step-by-step vs whole-sequence, rollout, PB gradients."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from ttnpb.model.network import TTNPB, NetworkConfig, Normalizer


def _inputs(batch: int, steps: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    forces = 50.0 + 30.0 * torch.randn(batch, steps, 72, generator=g)  # (B, T, 72) [sensor unit]
    position = torch.tensor([190.0, 0.0, 20.0]) + 10.0 * torch.randn(batch, steps, 3, generator=g)  # [mm]
    inputs = torch.tensor([0.0, 0.0, 200.0]) + 20.0 * torch.randn(batch, steps, 3, generator=g)
    pb = torch.randn(batch, 2, generator=g)
    return forces, position, inputs, pb


@pytest.fixture(scope="module")
def network() -> TTNPB:
    torch.manual_seed(0)
    net = TTNPB()
    forces, position, inputs, _ = _inputs(4, 50, seed=1)
    flat = forces.reshape(-1, 72)
    net.normalizer.fit(flat, position.reshape(-1, 3), inputs.reshape(-1, 3), change=flat[1:] - flat[:-1])
    return net.eval()


def test_layers_are_the_papers_ten() -> None:
    net = TTNPB()
    linear_in = [m for m in net.encoder if isinstance(m, nn.Linear)]
    linear_out = [m for m in net.decoder if isinstance(m, nn.Linear)]
    sizes_in = [(m.in_features, m.out_features) for m in linear_in]
    assert sizes_in == [(72 + 3 + 3 + 2, 300), (300, 200), (200, 100)]
    assert (net.lstm.input_size, net.lstm.hidden_size, net.lstm.num_layers) == (100, 100, 2)
    sizes_out = [(m.in_features, m.out_features) for m in linear_out]
    assert sizes_out == [(100, 100), (100, 200), (200, 300), (300, 72)]
    # tanh after every FC layer but the output
    assert sum(isinstance(m, nn.Tanh) for m in net.encoder) == 3
    assert sum(isinstance(m, nn.Tanh) for m in net.decoder) == 3
    assert isinstance(net.decoder[-1], nn.Linear)


def test_forward_and_rollout_shapes(network: TTNPB) -> None:
    forces, position, inputs, pb = _inputs(3, 7)
    predicted, (h, c) = network(forces, position, inputs, pb)
    assert predicted.shape == (3, 7, 72)
    assert h.shape == c.shape == (2, 3, 100)
    # a PB per step is accepted too
    per_step, _ = network(forces, position, inputs, pb[:, None, :].expand(-1, 7, -1))
    torch.testing.assert_close(per_step, predicted)
    rolled, (h, _) = network.rollout(forces[:, 0], position[:, :4], inputs[:, :4], pb)
    assert rolled.shape == (3, 4, 72)
    assert h.shape == (2, 3, 100)
    assert torch.isfinite(rolled).all()


def test_step_by_step_equals_whole_sequence(network: TTNPB) -> None:
    forces, position, inputs, pb = _inputs(2, 12)
    with torch.no_grad():
        whole, whole_state = network(forces, position, inputs, pb)
        state = network.initial_state(2)
        steps = []
        for t in range(12):
            now = slice(t, t + 1)
            step, state = network(forces[:, now], position[:, now], inputs[:, now], pb, state)
            steps.append(step)
    torch.testing.assert_close(torch.cat(steps, dim=1), whole, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(state[0], whole_state[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[1], whole_state[1], rtol=1e-5, atol=1e-6)


def test_rollout_feeds_its_own_predictions(network: TTNPB) -> None:
    forces, position, inputs, pb = _inputs(2, 5)
    with torch.no_grad():
        warm = network(forces, position, inputs, pb)[1]
        rolled, _ = network.rollout(forces[:, -1], position[:, :3], inputs[:, :3], pb, warm)
        current, state = forces[:, -1:], warm
        for k in range(3):
            current, state = network(current, position[:, k : k + 1], inputs[:, k : k + 1], pb, state)
            torch.testing.assert_close(rolled[:, k : k + 1], current)
        # the state matters: a cold start predicts something else
        cold, _ = network.rollout(forces[:, -1], position[:, :3], inputs[:, :3], pb)
    assert (cold - rolled).abs().max() > 1e-3


def test_pb_receives_gradients_and_changes_the_prediction(network: TTNPB) -> None:
    forces, position, inputs, _ = _inputs(2, 6)
    pb = torch.zeros(2, 2, requires_grad=True)
    predicted, _ = network(forces, position, inputs, pb)
    predicted.pow(2).mean().backward()
    assert pb.grad is not None and pb.grad.abs().sum() > 0
    with torch.no_grad():
        other, _ = network(forces, position, inputs, torch.ones(2, 2))
    assert (other - predicted).abs().max() > 1e-3


def test_predict_change_adds_to_the_input_forces() -> None:
    torch.manual_seed(0)
    forces, position, inputs, pb = _inputs(2, 3)
    change_net = TTNPB(NetworkConfig(predict_change=True))
    direct_net = TTNPB(NetworkConfig(predict_change=False))
    direct_net.load_state_dict(change_net.state_dict())
    with torch.no_grad():
        for net in (change_net, direct_net):
            net.normalizer.change_std.fill_(2.0)
            net.normalizer.force_std.fill_(2.0)
        delta, _ = change_net(forces, position, inputs, pb)
        absolute, _ = direct_net(forces, position, inputs, pb)
    # same layers and weights: the two forms differ by exactly F_t (the means are 0 here)
    torch.testing.assert_close(delta - forces, absolute, rtol=1e-4, atol=1e-3)


def test_normalizer_fit_and_round_trip() -> None:
    g = torch.Generator().manual_seed(3)
    forces = 100.0 + 20.0 * torch.randn(500, 72, generator=g)
    position, inputs = 5.0 * torch.randn(500, 3, generator=g), torch.randn(500, 3, generator=g)
    constant = torch.full((500, 72), 7.0)
    norm = Normalizer()
    norm.fit(forces, position, inputs, change=constant)
    encoded = norm.encode("force", forces)
    torch.testing.assert_close(encoded.mean(0), torch.zeros(72), atol=1e-4, rtol=0)
    torch.testing.assert_close(encoded.std(0), torch.ones(72), atol=1e-4, rtol=0)
    torch.testing.assert_close(norm.decode("force", encoded), forces, rtol=1e-5, atol=1e-3)
    assert (norm.change_std == 1e-3).all()  # a constant feature gets the floor std, never 0
    # the statistics are buffers: saved with the model
    assert {"force_mean", "force_std", "change_mean", "change_std"} <= set(norm.state_dict())

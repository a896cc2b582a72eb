"""The gradient MPC: the gradient through the model, the warm start, the batched step-size search."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ttnpb.arm.pose import PoseTarget
from ttnpb.config import BASIC_INPUT, ConfigError, InputRange
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.recognition import PBEstimator, RecognitionConfig
from ttnpb.planning.mpc import GradientOptimizer, InputScaler, MPCPolicy, PlannerConfig, shift_warm_start
from ttnpb.planning.tasks import TASK1, TASK2, TASK3
from ttnpb.robot.base import Observation

pytestmark = pytest.mark.usefixtures("one_torch_thread")


SMALL = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))


def _network(seed: int = 0, dtype: torch.dtype = torch.float32) -> TTNPB:
    torch.manual_seed(seed)
    network = TTNPB(SMALL).to(dtype)
    with torch.no_grad():  # realistic normaliser: forces of order 100, positions of order 100 mm
        network.normalizer.force_mean.fill_(80.0)
        network.normalizer.force_std.fill_(40.0)
        network.normalizer.position_mean.copy_(torch.tensor([190.0, 0.0, 20.0]))
        network.normalizer.position_std.fill_(20.0)
        network.normalizer.input_mean.copy_(torch.tensor([0.0, 0.0, 175.0]))
        network.normalizer.input_std.copy_(torch.tensor([25.0, 25.0, 60.0]))
    return network.eval()


def _observation(rng: np.random.Generator) -> Observation:
    return Observation(forces=rng.normal(100.0, 30.0, size=(24, 3)), joint_angles=np.zeros(6),
                       hand_position=np.array([190.0, rng.uniform(-30, 30), 20.0]), joint_targets=np.zeros(6),
                       pose_target=PoseTarget(190.0, 0.0, 20.0), time=0.0)


def test_step_sizes_are_zero_then_exponentially_spaced_up_to_gamma_max() -> None:
    gammas = PlannerConfig().step_sizes()
    np.testing.assert_allclose(gammas.numpy(), [0.0, 1e-4, 1e-3, 1e-2, 1e-1], rtol=1e-6)
    with pytest.raises(ConfigError, match="planner.horizon = 0"):
        PlannerConfig(horizon=0)
    with pytest.raises(ConfigError, match="planner.gamma_max"):
        PlannerConfig(gamma_max=-1.0)
    with pytest.raises(ConfigError, match="planner.iterations = 0: expected an integer >= 1"):
        PlannerConfig(iterations=0)


@pytest.mark.parametrize("folded", [True, False], ids=["folded", "reference"])
@pytest.mark.parametrize("task", [TASK1, TASK2, TASK3], ids=["task1", "task2", "task3"])
def test_gradient_of_the_planning_loss_matches_finite_differences(task, folded: bool) -> None:
    network = _network(dtype=torch.float64)
    policy = MPCPolicy(network, task, pb=np.array([0.3, -0.2]), folded=folded)
    rng = np.random.default_rng(0)
    obs = _observation(rng)
    policy.reset(obs)
    policy(0, obs)  # one real step, so the LSTM state is not the zero state
    loss_fn = policy.sequence_loss(_observation(rng))
    u = torch.tensor(rng.uniform(-0.8, 0.8, size=(1, 4, 3)), requires_grad=True)
    (grad,) = torch.autograd.grad(loss_fn(u).sum(), u)
    eps = 1e-6
    numeric = np.zeros((4, 3))
    for k in range(4):
        for d in range(3):
            step = torch.zeros_like(u)
            step[0, k, d] = eps
            with torch.no_grad():
                numeric[k, d] = float(loss_fn(u + step)[0] - loss_fn(u - step)[0]) / (2 * eps)
    assert np.abs(numeric).max() > 1e-4  # the loss does depend on u
    np.testing.assert_allclose(grad[0].numpy(), numeric, rtol=1e-5, atol=1e-9)


def test_warm_start_shifts_by_one_and_duplicates_the_last_element() -> None:
    plan = torch.arange(12.0).reshape(4, 3)
    shifted = shift_warm_start(plan)
    assert torch.equal(shifted[:3], plan[1:])
    assert torch.equal(shifted[3], plan[3])

    policy = MPCPolicy(_network(), TASK1, pb=np.zeros(2))
    rng = np.random.default_rng(1)
    obs = _observation(rng)
    policy.reset(obs)
    basic = InputScaler().scale(torch.tensor(BASIC_INPUT))
    assert torch.allclose(policy.plan, basic.expand(4, 3))  # first warm start: the Basic input
    for step in range(3):
        u = policy(step, _observation(rng))
        solution = policy.solution
        np.testing.assert_allclose(u, InputScaler().unscale(solution[0]).numpy(), rtol=1e-6)
        assert torch.equal(policy.plan[:3], solution[1:]) and torch.equal(policy.plan[3], solution[3])


def test_the_best_step_size_is_kept_and_zero_when_every_step_overshoots() -> None:
    target = torch.tensor([[0.2, -0.1, 0.4]]).expand(4, 3)
    optimizer = GradientOptimizer(PlannerConfig(iterations=3))

    # curvature 500: the exact minimiser along the gradient is γ = 1 / (2 · 500) = 1e-3, one of the five
    def quadratic(u: torch.Tensor) -> torch.Tensor:  # (B, 4, 3) -> (B,)
        return 500.0 * (u - target).pow(2).sum(dim=(1, 2))

    solution = optimizer.optimize(quadratic, torch.zeros(4, 3))
    assert optimizer.chosen_gammas[0] == pytest.approx(1e-3)
    torch.testing.assert_close(solution, target)

    # curvature 1e6: every γ > 0 jumps past the minimum and raises the loss, so γ = 0 is kept
    def steep(u: torch.Tensor) -> torch.Tensor:
        return 1e6 * (u - target).pow(2).sum(dim=(1, 2))

    start = torch.full((4, 3), 0.5)
    solution = optimizer.optimize(steep, start)
    assert optimizer.chosen_gammas == [0.0, 0.0, 0.0]
    assert torch.equal(solution, start)


def test_candidates_are_evaluated_as_one_batch_per_iteration() -> None:
    batches: list[int] = []

    def loss(u: torch.Tensor) -> torch.Tensor:
        batches.append(u.shape[0])
        return u.pow(2).sum(dim=(1, 2))

    GradientOptimizer(PlannerConfig()).optimize(loss, torch.ones(4, 3))
    # the gradient at the start, then one batch per iteration of the 4 non-zero γ (γ = 0 is the kept
    # sequence, whose loss and gradient are known)
    assert batches == [1, 4, 4, 4]


def test_the_search_stops_once_no_step_size_lowers_the_loss() -> None:
    """After a γ = 0 iteration u and its gradient are unchanged, so every later iteration would evaluate
    the same candidates: none is evaluated, and the remaining iterations are recorded as γ = 0."""
    batches: list[int] = []
    target = torch.tensor([[0.2, -0.1, 0.4]]).expand(4, 3)

    def steep(u: torch.Tensor) -> torch.Tensor:  # (B, 4, 3) -> (B,): every γ > 0 overshoots
        batches.append(u.shape[0])
        return 1e6 * (u - target).pow(2).sum(dim=(1, 2))

    optimizer = GradientOptimizer(PlannerConfig(iterations=3))
    start = torch.full((4, 3), 0.5)
    solution = optimizer.optimize(steep, start)
    assert batches == [1, 4]  # the start's gradient, then one batch of candidates only
    assert optimizer.chosen_gammas == [0.0, 0.0, 0.0]
    assert len(optimizer.losses) == 4 and len(set(optimizer.losses)) == 1
    assert torch.equal(solution, start)


def _optimize_over_all_step_sizes(config: PlannerConfig, loss_fn, u_init: torch.Tensor):
    """The line search as it was defined: all N step sizes, γ = 0 included, as one batch; argmin."""
    gammas = config.step_sizes().to(u_init.dtype)[:, None, None]  # (N, 1, 1)
    u = u_init.clamp(-1.0, 1.0)[None].requires_grad_(True)
    loss = loss_fn(u)
    (grad,) = torch.autograd.grad(loss.sum(), u)
    u, losses_kept, chosen = u.detach(), [float(loss.detach()[0])], []
    for _ in range(config.iterations):
        candidates = (u - gammas * grad).clamp(-1.0, 1.0).requires_grad_(True)  # (N, H, D)
        losses = loss_fn(candidates)
        (grads,) = torch.autograd.grad(losses.sum(), candidates)
        best = int(torch.argmin(losses.detach()))
        u, grad = candidates.detach()[best : best + 1], grads[best : best + 1]
        losses_kept.append(float(losses.detach()[best]))
        chosen.append(float(config.step_sizes()[best]))
    return u[0], losses_kept, chosen


@pytest.mark.parametrize("curvature", [30.0, 500.0, 3e3, 1e6], ids=["small", "exact", "large", "steep"])
def test_skipping_the_zero_step_size_makes_the_same_choices(curvature: float) -> None:
    """Evaluating only the non-zero γ and comparing with the known loss of the kept sequence gives the
    same sequence, losses and γ as the search over all N (per-row sums: batch-independent in float)."""
    target = torch.tensor([[0.2, -0.1, 0.4], [0.0, 0.3, -0.2], [0.1, 0.1, 0.1], [-0.3, 0.2, 0.0]],
                          dtype=torch.float64)
    scale = torch.tensor([1.0, 0.3, 3.0], dtype=torch.float64)

    def loss(u: torch.Tensor) -> torch.Tensor:  # (B, 4, 3) -> (B,), anisotropic: γ = 0 wins sometimes
        return curvature * ((u - target).pow(2) * scale).sum(dim=(1, 2)) + (u.pow(4)).sum(dim=(1, 2))

    config = PlannerConfig(iterations=5)
    for start in (torch.zeros(4, 3, dtype=torch.float64), torch.full((4, 3), 0.9, dtype=torch.float64)):
        optimizer = GradientOptimizer(config)
        solution = optimizer.optimize(loss, start)
        expected, losses, chosen = _optimize_over_all_step_sizes(config, loss, start)
        assert optimizer.chosen_gammas == chosen
        assert optimizer.losses == losses
        assert torch.equal(solution, expected)
        assert all(b <= a for a, b in zip(optimizer.losses, optimizer.losses[1:], strict=False))
    if curvature == 1e6:
        assert optimizer.chosen_gammas == [0.0] * 5  # every γ > 0 overshoots


def test_the_loss_never_rises_within_a_control_step() -> None:
    rng = np.random.default_rng(2)
    for task in (TASK1, TASK2, TASK3):
        policy = MPCPolicy(_network(seed=3), task, pb=np.array([0.5, 0.5]))
        policy.reset(_observation(rng))
        for step in range(5):
            policy(step, _observation(rng))
            losses = np.array(policy.plan_losses[-1])  # before, then after each iteration
            assert np.all(np.diff(losses) <= 1e-6 * np.abs(losses[:-1]) + 1e-9), losses


def test_applied_input_is_clipped_to_the_collection_range() -> None:
    narrow = InputRange(tau_max=5.0, f_min=190.0, f_max=195.0)
    policy = MPCPolicy(_network(), TASK1, pb=np.zeros(2), input_range=narrow)
    rng = np.random.default_rng(4)
    policy.reset(_observation(rng))
    for step in range(4):
        u = policy(step, _observation(rng))
        assert np.all(u >= np.array(narrow.low) - 1e-9) and np.all(u <= np.array(narrow.high) + 1e-9)


def test_adaptive_mode_feeds_every_real_transition_to_the_estimator() -> None:
    network = _network()
    estimator = PBEstimator(network)
    policy = MPCPolicy(network, TASK1, estimator=estimator)
    rng = np.random.default_rng(5)
    observations = [_observation(rng) for _ in range(14)]
    policy.reset(observations[0])
    inputs = [policy(step, obs) for step, obs in enumerate(observations)]
    assert estimator.n_transitions == 13
    buffer = estimator.buffer()
    np.testing.assert_allclose(buffer["forces"][0], observations[0].forces.reshape(72), rtol=1e-6)
    np.testing.assert_allclose(buffer["next_forces"][-1], observations[-1].forces.reshape(72), rtol=1e-6)
    np.testing.assert_allclose(buffer["u"][-1], inputs[-2], rtol=1e-6)
    assert estimator.updates == 3  # transitions 11, 12, 13
    np.testing.assert_allclose(policy.pb, estimator.pb)


def test_policy_needs_exactly_one_source_of_pb() -> None:
    network = _network()
    with pytest.raises(ValueError, match="exactly one"):
        MPCPolicy(network, TASK1)
    with pytest.raises(ValueError, match="exactly one"):
        MPCPolicy(network, TASK1, pb=np.zeros(2), estimator=PBEstimator(network))
    with pytest.raises(ValueError, match="the estimator must run on the same network as the planner"):
        MPCPolicy(network, TASK1, estimator=PBEstimator(_network(seed=1)))


def test_offset_correction_adds_the_last_one_step_error_to_the_predictions() -> None:
    network = _network()
    rng = np.random.default_rng(6)
    first, second = _observation(rng), _observation(rng)
    policy = MPCPolicy(network, TASK1, pb=np.zeros(2), offset_gain=1.0)
    policy.reset(first)
    u0 = policy(0, first)
    with torch.no_grad():
        predicted, _ = network(torch.as_tensor(first.forces, dtype=torch.float32).reshape(1, 1, 72),
                               torch.as_tensor(first.hand_position, dtype=torch.float32).reshape(1, 1, 3),
                               torch.as_tensor(u0, dtype=torch.float32).reshape(1, 1, 3), torch.zeros(1, 2))
    policy(1, second)
    expected = torch.as_tensor(second.forces, dtype=torch.float32).reshape(1, 72) - predicted[:, 0]
    torch.testing.assert_close(policy.offset, expected)
    half = MPCPolicy(network, TASK1, pb=np.zeros(2), offset_gain=0.5)  # a first-order filter of the error
    half.reset(first)
    np.testing.assert_allclose(half(0, first), u0)  # no offset yet: the same first input
    half(1, second)
    torch.testing.assert_close(half.offset, 0.5 * expected)
    plain = MPCPolicy(network, TASK1, pb=np.zeros(2))
    plain.reset(first)
    plain(0, first)
    plain(1, second)
    assert torch.count_nonzero(plain.offset) == 0  # off by default, as in the paper
    with pytest.raises(ValueError, match="offset_gain"):
        MPCPolicy(network, TASK1, pb=np.zeros(2), offset_gain=1.5)


def _u_sensitive_network(dtype: torch.dtype) -> TTNPB:
    """``_network`` with predictions that move with u by tens of sensor units, so that the plans move."""
    network = _network(dtype=dtype)
    with torch.no_grad():
        network.normalizer.change_std.fill_(100.0)
        network.encoder[0].weight[:, 75:78] *= 30.0  # the u columns
    return network


def _run_side_by_side(fast: MPCPolicy, reference: MPCPolicy, steps: int = 16):
    """Both policies on the same scripted observations; yields after each step."""
    assert fast.folded is not None and reference.folded is None
    rng = np.random.default_rng(8)
    observations = [_observation(rng) for _ in range(steps)]
    for policy in (fast, reference):
        policy.reset(observations[0])
    for step, obs in enumerate(observations):
        yield fast(step, obs), reference(step, obs)


@pytest.mark.parametrize("gamma_max", [0.1, 30.0], ids=["paper_gamma", "large_gamma"])
@pytest.mark.parametrize("task", [TASK1, TASK2], ids=["task1", "task2"])
def test_the_folded_planner_chooses_the_reference_inputs(task, gamma_max: float) -> None:
    """The default policy (folded network) and the reference (``TTNPB.rollout``) in float64, where
    round-off cannot tip a choice: the same step size at every iteration and the same inputs. The large
    γ_max makes the line search choose among several step sizes."""
    network = _u_sensitive_network(torch.float64)
    planner = PlannerConfig(gamma_max=gamma_max)
    fast, reference = (MPCPolicy(network, task, pb=np.array([0.4, -0.3]), planner=planner, folded=folded)
                       for folded in (True, False))
    inputs, gammas = [], set()
    for u_fast, u_reference in _run_side_by_side(fast, reference):
        assert fast.optimizer.chosen_gammas == reference.optimizer.chosen_gammas
        np.testing.assert_allclose(u_fast, u_reference, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.plan_losses[-1], reference.plan_losses[-1], rtol=1e-9)
        torch.testing.assert_close(fast.state, reference.state, rtol=1e-9, atol=1e-9)
        inputs.append(u_reference)
        gammas.update(reference.optimizer.chosen_gammas)
    assert np.ptp(np.array(inputs), axis=0).max() > 1e-2  # the plans did move
    assert len(gammas) > 1 or gamma_max == 0.1


@pytest.mark.parametrize("task", [TASK1, TASK2], ids=["task1", "task2"])
def test_the_folded_adaptive_policy_follows_the_reference_in_float32(task) -> None:
    """Adaptive mode with offset correction, float32 (the PB estimator's dtype), the paper's planner: the
    folded planner and PB update against the reference ones, step by step."""
    network = _u_sensitive_network(torch.float32)
    fast, reference = (
        MPCPolicy(network, task, estimator=PBEstimator(network, RecognitionConfig(threshold=5, lr=1.0),
                                                       folded=folded), folded=folded, offset_gain=0.5)
        for folded in (True, False))
    inputs = []
    for u_fast, u_reference in _run_side_by_side(fast, reference):
        assert fast.optimizer.chosen_gammas == reference.optimizer.chosen_gammas
        np.testing.assert_allclose(u_fast, u_reference, rtol=1e-6, atol=1e-4)  # u of order 1 to 200
        np.testing.assert_allclose(fast.plan_losses[-1], reference.plan_losses[-1], rtol=1e-5)
        torch.testing.assert_close(fast.state, reference.state, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(fast.pb, reference.pb, rtol=1e-5, atol=1e-6)
        inputs.append(u_reference)
    assert np.ptp(np.array(inputs), axis=0).max() > 1e-2 and np.abs(reference.pb).max() > 1e-3


@pytest.mark.parametrize("folded", [True, False], ids=["folded", "reference"])
def test_the_planning_loss_is_the_task_on_the_rollout_from_the_observed_forces_and_position(folded) -> None:
    """Written out: the network rolled out H steps from F_t, with x held at the observed hand position, the
    current LSTM state and PB, the scaled u unscaled by the collection range; the task's objective of it."""
    network = _u_sensitive_network(torch.float64)
    with torch.no_grad():
        network.encoder[0].weight[:, 72:75] *= 30.0  # the x columns: x moves the predictions too
    pb = np.array([0.3, -0.2])
    policy = MPCPolicy(network, TASK3, pb=pb, folded=folded)
    rng = np.random.default_rng(9)
    first, second = _observation(rng), _observation(rng)
    policy.reset(first)
    policy(0, first)
    policy(1, second)  # the state now holds two real steps
    obs = _observation(rng)
    u = torch.tensor(rng.uniform(-0.9, 0.9, size=(3, 4, 3)))
    forces = torch.as_tensor(obs.forces).reshape(1, 72).expand(3, -1)
    positions = torch.as_tensor(obs.hand_position).reshape(1, 1, 3).expand(3, 4, -1)
    h, c = policy.state
    with torch.no_grad():
        predicted, _ = network.rollout(forces, positions, InputScaler().unscale(u),
                                       torch.as_tensor(pb).reshape(1, 2).expand(3, -1),
                                       (h.expand(-1, 3, -1), c.expand(-1, 3, -1)))
        expected = TASK3.objective(predicted.reshape(3, 4, 24, 3), u)
        actual = policy.sequence_loss(obs)(u)
    torch.testing.assert_close(actual, expected, rtol=1e-9, atol=1e-12)
    elsewhere = Observation(obs.forces, obs.joint_angles, obs.hand_position + np.array([0.0, 25.0, -10.0]),
                            obs.joint_targets, obs.pose_target, obs.time)
    with torch.no_grad():
        moved = policy.sequence_loss(elsewhere)(u)
    assert float((moved - actual).abs().max()) > 2e-4 * float(actual.abs().max())  # x_t matters

"""Gradient MPC through the learned model, in three layers as in mbrl-lib's ``trajectory_opt.py``:

1. :class:`GradientOptimizer`, model-agnostic: ``optimize(loss_fn, u_init) -> u_opt``, ``loss_fn`` mapping
   a batch of sequences (B, H, D) to (B,) losses. Each iteration takes the gradient at the current
   sequence and keeps the best of N step sizes γ, γ = 0 included so the loss never rises. The γ = 0
   candidate is the current sequence (loss and gradient known), so only the N − 1 others are evaluated,
   as one batch, whose graph also gives the kept candidate's gradient (the losses are independent per
   row): one forward/backward at B = 1 and ``iterations`` forward passes at B = N − 1 in all, fewer when
   an iteration keeps γ = 0 (the later ones would try the same candidates; the search stops there).
2. The trajectory layer: :class:`InputScaler` (u <-> [-1, 1] by the collection range) and
   :func:`shift_warm_start` (the previous plan shifted by one step, its last element duplicated).
3. :class:`MPCPolicy`, an :class:`~ttnpb.control.loop.InputPolicy` around the TTNPB and a
   :class:`~ttnpb.planning.tasks.Task`: it feeds every real transition to the LSTM state and, in adaptive
   mode, to the :class:`~ttnpb.model.recognition.PBEstimator`, plans u_t..u_{t+H-1} from the current
   (F_t, x_t, state) and applies the first input, clipped. By default it rolls the model out with
   :class:`~ttnpb.model.folded.FoldedTTNPB` (the same function as ``TTNPB.rollout``, cheaper per step);
   ``folded=False`` runs the reference rollout (tests and benchmarks compare).

The future x is held at x_t (the model does not predict x, and the planner does not know the caller's
path; x_t is what the model's ``position_features`` name, built by :mod:`ttnpb.model.features`, with the
commanded orientation, where the model takes it, from the observation's last pose target); the first
plan starts from the Basic input repeated H times. ``offset_gain`` in (0, 1] (off by default, beyond the
paper) adds the low-pass filtered last one-step error F_t − F̂_t to every predicted
step, as offset-free MPC does, so a constant model bias does not become a constant control error. The
defaults and their reasons: ``docs/method.md`` (The gradient MPC).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ttnpb.config import BASIC_INPUT, ConfigError, InputRange, check_field_types, config_or_default
from ttnpb.model import kernels
from ttnpb.model.features import position_features, uses_orientation
from ttnpb.model.folded import FoldedTTNPB
from ttnpb.model.network import TTNPB, LSTMState
from ttnpb.planning.tasks import Task
from ttnpb.robot.base import Observation
from ttnpb.sensor.layout import N_AXES, N_FORCE, N_TAXELS

SequenceLoss = Callable[[torch.Tensor], torch.Tensor]  # (B, H, D) -> (B,)


@dataclass(frozen=True)
class PlannerConfig:
    """The gradient MPC's settings (the defaults are the paper's)."""

    horizon: int = 4  # N_step: steps the model is rolled out
    n_step_sizes: int = 5  # N_batch^control: values of γ tried per iteration (0 included)
    gamma_max: float = 0.1  # largest γ, on u scaled to [-1, 1]
    gamma_decades: float = 3.0  # the non-zero γ span gamma_max · [10^-decades, 1], log-spaced
    iterations: int = 3  # N_epoch^control

    def __post_init__(self) -> None:
        check_field_types(self, "planner")
        if self.horizon < 1:
            raise ConfigError(f"planner.horizon = {self.horizon!r}: expected an integer >= 1")
        if self.n_step_sizes < 2:
            raise ConfigError(f"planner.n_step_sizes = {self.n_step_sizes!r}: expected >= 2 (0 and γ_max)")
        if not self.gamma_max > 0:
            raise ConfigError(f"planner.gamma_max = {self.gamma_max!r}: expected a positive number")
        if not self.gamma_decades >= 0:
            raise ConfigError(f"planner.gamma_decades = {self.gamma_decades!r}: expected >= 0")
        if self.iterations < 1:
            raise ConfigError(f"planner.iterations = {self.iterations!r}: expected an integer >= 1")

    def step_sizes(self) -> torch.Tensor:
        """(n_step_sizes,) γ values: 0, then gamma_max · 10^-decades ... gamma_max, log-spaced."""
        nonzero = self.gamma_max * torch.logspace(-self.gamma_decades, 0.0, self.n_step_sizes - 1)
        return torch.cat([torch.zeros(1), nonzero])


class GradientOptimizer:
    """Model-agnostic gradient descent with a batched line search over fixed step sizes.

    ``loss_fn`` must treat the batch elements independently (the loss of one sequence does not depend on
    the others), which holds for any model applied per sequence, and be a function of its input (the same
    sequences give the same losses: the search stops once an iteration keeps γ = 0).
    """

    def __init__(self, config: PlannerConfig | None = None, lower: float = -1.0, upper: float = 1.0) -> None:
        self.config = config_or_default("planner config", config, PlannerConfig)
        self.lower, self.upper = lower, upper
        self.gammas = self.config.step_sizes()  # (N,)
        self.losses: list[float] = []  # loss of the kept sequence: before, then after each iteration
        self.chosen_gammas: list[float] = []  # γ kept at each iteration

    def optimize(self, loss_fn: SequenceLoss, u_init: torch.Tensor) -> torch.Tensor:
        """Minimise ``loss_fn`` from ``u_init`` (H, D); returns the best sequence found (H, D)."""
        with torch.enable_grad():  # callers may run under no_grad
            return self._optimize(loss_fn, u_init)

    def _optimize(self, loss_fn: SequenceLoss, u_init: torch.Tensor) -> torch.Tensor:
        # the γ = 0 candidate is the kept sequence, whose loss and gradient are known: only the N - 1
        # non-zero step sizes are evaluated, and the kept sequence stays unless one of them is lower
        # (argmin over all N with γ = 0 first, as ties go to the first index)
        gammas = self.gammas[1:].to(u_init.dtype)[:, None, None]  # (N - 1, 1, 1), all > 0
        u = u_init.detach().clamp(self.lower, self.upper)[None].requires_grad_(True)  # (1, H, D)
        loss = loss_fn(u)  # (1,)
        (grad,) = torch.autograd.grad(loss.sum(), u)  # (1, H, D)
        u = u.detach()
        current = float(loss.detach()[0])
        self.losses = [current]
        self.chosen_gammas = []
        for iteration in range(self.config.iterations):
            candidates = (u - gammas * grad).clamp(self.lower, self.upper)  # (N - 1, H, D)
            last = iteration == self.config.iterations - 1
            if not last:
                candidates.requires_grad_(True)
                losses = loss_fn(candidates)  # (N - 1,)
            else:  # the last iteration needs no gradient
                with torch.inference_mode():
                    losses = loss_fn(candidates)
            best = int(torch.argmin(losses.detach()))
            best_loss = float(losses.detach()[best])
            if best_loss < current:  # else γ = 0: u, its loss and its gradient stay
                u, current = candidates.detach()[best : best + 1], best_loss
                if not last:  # the kept candidate's gradient, from the batch's graph: the losses are
                    # independent per row, so the chosen loss alone gives its row's gradient
                    (grads,) = torch.autograd.grad(losses[best], candidates)  # (N - 1, H, D), one row used
                    grad = grads[best : best + 1]
                self.chosen_gammas.append(float(self.gammas[best + 1]))
            else:  # γ = 0: u and its gradient stay, so every later iteration would try the same candidates
                # and keep u again; it is recorded as such without evaluating them
                remaining = self.config.iterations - iteration
                self.chosen_gammas += [float(self.gammas[0])] * remaining
                self.losses += [current] * remaining
                break
            self.losses.append(current)
        return u[0]


def shift_warm_start(u_seq: torch.Tensor) -> torch.Tensor:
    """The previous plan shifted by one step, the last element duplicated. (H, D) -> (H, D)."""
    return torch.cat([u_seq[1:], u_seq[-1:]], dim=0)


class InputScaler:
    """u <-> [-1, 1] by the data-collection range (config.InputRange), per component."""

    def __init__(self, input_range: InputRange | None = None) -> None:
        r = input_range or InputRange()
        low = torch.tensor(r.low, dtype=torch.float32)
        high = torch.tensor(r.high, dtype=torch.float32)
        self.center = (high + low) / 2  # (3,)
        self.half_width = (high - low) / 2  # (3,)
        self.low_np, self.high_np = np.asarray(r.low), np.asarray(r.high)

    def scale(self, u: torch.Tensor) -> torch.Tensor:
        return (u - self.center.to(u.dtype)) / self.half_width.to(u.dtype)

    def unscale(self, u_scaled: torch.Tensor) -> torch.Tensor:
        return u_scaled * self.half_width.to(u_scaled.dtype) + self.center.to(u_scaled.dtype)

    def clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.low_np, self.high_np)


def _expand_state(state: LSTMState, batch: int) -> LSTMState:
    h, c = state  # each (layers, 1, units)
    return h.expand(-1, batch, -1), c.expand(-1, batch, -1)


class MPCPolicy:
    """The MPC controller as an input policy for :func:`ttnpb.control.loop.run_wipe`.

    ``pb``: the fixed parametric bias (2,) to plan with (Correct: the PB learned for this surface, Wrong:
    another surface's). ``estimator``: a :class:`~ttnpb.model.recognition.PBEstimator` on the same network
    (Adaptive: the PB is re-estimated from the real transitions every step and used at once). Give one of
    the two. The network's weights are never changed. ``offset_gain``: see the module docstring.
    ``folded`` (default): roll the model out with :class:`~ttnpb.model.folded.FoldedTTNPB` (the same
    function as ``TTNPB.rollout`` in fewer operations, x and p terms computed once per plan); False: with
    the reference ``TTNPB.rollout`` (for tests and benchmarks).
    """

    def __init__(self, network: TTNPB, task: Task, *, pb: np.ndarray | None = None, estimator=None,
                 planner: PlannerConfig | None = None, input_range: InputRange | None = None,
                 initial_input: tuple[float, float, float] = BASIC_INPUT, offset_gain: float = 0.0,
                 folded: bool = True) -> None:
        if (pb is None) == (estimator is None):
            raise ValueError("MPCPolicy needs exactly one of pb (fixed PB) or estimator (adaptive)")
        if estimator is not None and estimator.network is not network:
            raise ValueError("MPCPolicy: the estimator must run on the same network as the planner")
        self.network = network.eval()
        shared = getattr(estimator, "folded", None)  # the estimator's folded copy of the same network
        self.folded = (shared or FoldedTTNPB(network)) if folded else None
        self.task = task
        self.estimator = estimator
        self.fixed_pb = None if pb is None else torch.as_tensor(np.asarray(pb, np.float64)).reshape(1, 2)
        self.planner = config_or_default("planner config", planner, PlannerConfig)
        self.optimizer = GradientOptimizer(self.planner)
        self.scaler = InputScaler(input_range)
        self.initial_input = torch.tensor(initial_input, dtype=torch.float32)
        self.dtype = next(network.parameters()).dtype
        self.state: LSTMState = self._initial_state()
        self.plan: torch.Tensor = self._initial_plan()  # (H, 3) scaled, the warm start of the next call
        self.solution: torch.Tensor | None = None  # (H, 3) scaled, the last optimised sequence
        self._previous: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None  # F, x, u of t-1
        self.plan_losses: list[list[float]] = []  # per step: the loss before and after each iteration
        if not 0.0 <= offset_gain <= 1.0:
            raise ValueError(f"MPCPolicy: offset_gain = {offset_gain!r}, expected 0 <= offset_gain <= 1")
        self.offset_gain = offset_gain
        self.offset = torch.zeros(1, N_FORCE, dtype=self.dtype)  # (1, 72) filtered one-step error [unit]

    # -- InputPolicy --------------------------------------------------------------------------------
    def reset(self, obs: Observation) -> None:
        self.state = self._initial_state()
        self.plan = self._initial_plan()
        self._previous = None
        self.solution = None
        self.plan_losses = []
        self.offset = torch.zeros(1, N_FORCE, dtype=self.dtype)
        if self.estimator is not None:
            self.estimator.reset()

    def prepare(self) -> None:
        """Load, before a run, what the first steps would otherwise load while the arm moves: the
        planner's compiled rollout and its backward (one plan and one transition on a copy of this
        policy, at the normaliser's means; once per process, :func:`ttnpb.model.kernels.prepare_once`)
        and the estimator's (:meth:`PBEstimator.prepare`). :func:`~ttnpb.control.loop.run_wipe` calls it
        before the trial starts; this policy's state is untouched."""

        def plan_on_a_copy() -> None:
            # the copy shares what it only reads (the network, its folded copy, the task) and has no
            # estimator (its own prepare feeds it enough transitions for an update): the PB is held
            shared = {id(part): part for part in (self.network, self.folded, self.task)}
            scratch = copy.deepcopy(self, memo={**shared, id(self.estimator): None})
            scratch.fixed_pb = self._pb().detach().clone()
            n = self.network.normalizer
            forces, position, u = (getattr(n, f"{name}_mean").detach().to(self.dtype).reshape(1, -1)
                                   for name in ("force", "position", "input"))
            scratch.optimizer.optimize(scratch._loss_fn(forces, position), scratch.plan)
            scratch._observe_transition(forces, position, u, forces)

        compiled = self.folded is not None and self.folded.compiled
        kernels.prepare_once("planner" if compiled else "planner (PyTorch)", plan_on_a_copy)
        if self.estimator is not None:
            self.estimator.prepare()

    def __call__(self, step: int, obs: Observation) -> np.ndarray:
        if self.folded is not None:
            self.folded.refresh()  # a no-op unless the network's weights changed since the last step
        forces, position = self._tensors(obs)
        if self._previous is not None:
            self._observe_transition(*self._previous, forces)
        u_scaled = self.optimizer.optimize(self._loss_fn(forces, position), self.plan)  # (H, 3)
        self.plan_losses.append(list(self.optimizer.losses))
        u = self.scaler.clip(self.scaler.unscale(u_scaled[0]).numpy().astype(np.float64))  # (3,)
        self.solution = u_scaled
        self.plan = shift_warm_start(u_scaled)
        self._previous = (forces, position, torch.as_tensor(u, dtype=self.dtype).reshape(1, 3))
        return u

    def sequence_loss(self, obs: Observation) -> SequenceLoss:
        """The planner's loss of scaled u sequences (B, H, 3) -> (B,) from ``obs``'s F_t, x_t and the
        current LSTM state and PB (what :meth:`__call__` minimises; for tests and diagnostics)."""
        return self._loss_fn(*self._tensors(obs))

    # -- internals ----------------------------------------------------------------------------------
    def _tensors(self, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        forces = torch.as_tensor(obs.forces, dtype=self.dtype).reshape(1, N_FORCE)  # (1, 72)
        # x_t as the model was trained on it: the pose target in effect is the last one sent (read only
        # where the model takes the orientation)
        pose = obs.pose_target.as_array() if uses_orientation(self.network.config) else None
        x = position_features(self.network.config, obs.hand_position, pose, where="MPC observation",
                              dtype=np.float64)
        position = torch.as_tensor(x, dtype=self.dtype).reshape(1, -1)  # (1, N_x)
        return forces, position

    @property
    def pb(self) -> np.ndarray:
        """(2,) the PB the planner uses now."""
        return self._pb().numpy()[0].astype(np.float64)

    def _pb(self) -> torch.Tensor:  # (1, 2)
        pb = self.fixed_pb if self.fixed_pb is not None else torch.as_tensor(self.estimator.pb)
        return pb.to(self.dtype).reshape(1, 2)

    def _initial_state(self) -> LSTMState:
        h, c = self.network.initial_state(1)  # each (layers, 1, units)
        return h.to(self.dtype), c.to(self.dtype)

    def _initial_plan(self) -> torch.Tensor:
        plan = self.scaler.scale(self.initial_input).expand(self.planner.horizon, 3)
        return plan.to(self.dtype).clone()  # (H, 3)

    def _observe_transition(self, forces: torch.Tensor, position: torch.Tensor, u: torch.Tensor,
                            next_forces: torch.Tensor) -> None:
        """Advance the LSTM state on the real (F_{t-1}, x_{t-1}, u_{t-1}); update the PB estimate."""
        with torch.no_grad():
            if self.folded is not None and not self.offset_gain:  # the state alone: no prediction needed
                self.state = self.folded.advance(forces, position, u, self._pb(), self.state)
            elif self.folded is not None:
                predicted, self.state = self.folded.step(forces, position, u, self._pb(), self.state)
            else:
                predicted, self.state = self.network(forces[:, None], position[:, None], u[:, None],
                                                     self._pb(), self.state)
                predicted = predicted[:, 0]  # (1, 72) the model's F_t
            if self.offset_gain:
                error = next_forces - predicted  # (1, 72)
                self.offset = self.offset + self.offset_gain * (error - self.offset)
        if self.estimator is not None:
            self.estimator.add_transition(forces[0].numpy(), position[0].numpy(), u[0].numpy(),
                                          next_forces[0].numpy())

    def _positions(self, position: torch.Tensor) -> torch.Tensor:
        """x over the horizon: held at x_t (choice, see the module docstring). (1, N_x) -> (1, H, N_x)."""
        return position[:, None, :].expand(-1, self.planner.horizon, -1)

    def _rollout(self, forces: torch.Tensor, positions: torch.Tensor, pb: torch.Tensor,
                 state: LSTMState) -> Callable[[torch.Tensor], torch.Tensor]:
        """h_expand from F_t (1, 72), x over the horizon (1, H, N_x), p (1, 2) and the LSTM state, as a
        function of scaled input sequences (B, H, 3) -> (B, H, 72) F_{t+1}..F_{t+H}."""
        if self.folded is not None:
            folded, scaler = self.folded, self.scaler
            # once per plan: the F_t, x and p terms, the state's recurrent terms, the unscaling of u
            start = folded.start(forces, positions, pb, state, input_scale=scaler.half_width,
                                 input_offset=scaler.center)
            return lambda u_scaled: folded.rollout_from(start, u_scaled)[0]

        def reference(u_scaled: torch.Tensor) -> torch.Tensor:
            batch = u_scaled.shape[0]
            return self.network.rollout(forces.expand(batch, -1), positions.expand(batch, -1, -1),
                                        self.scaler.unscale(u_scaled), pb.expand(batch, -1),
                                        _expand_state(state, batch))[0]

        return reference

    def _loss_fn(self, forces: torch.Tensor, position: torch.Tensor) -> SequenceLoss:
        rollout = self._rollout(forces, self._positions(position), self._pb(), self.state)
        horizon = self.planner.horizon
        offset = self.offset[:, None, :] if self.offset_gain else None  # (1, 1, 72)

        def loss_fn(u_scaled: torch.Tensor) -> torch.Tensor:  # (B, H, 3) -> (B,)
            batch = u_scaled.shape[0]
            predicted = rollout(u_scaled)  # (B, H, 72)
            if offset is not None:
                predicted = predicted + offset
            return self.task.objective(predicted.reshape(batch, horizon, N_TAXELS, N_AXES), u_scaled)

        return loss_fn

"""Recognition of the surface from its parametric bias, with the weights frozen.

:class:`PBEstimator` (online): keeps the newest ``buffer_size`` = N_max = 30 transitions
(F_t, x_t, u_t → F_{t+1}); once it holds more than ``threshold`` = N_thre = 10 it runs ``epochs`` = 3
steps of MomentumSGD on p for every new transition, each on the whole buffer as one sequence from the zero
LSTM state, on the normalised MSE of the predicted F_{t+1} (the training loss on F). Only p gets a
gradient. Any loop feeds it step by step (:meth:`PBEstimator.observe` or
:meth:`PBEstimator.add_transition`). By default the update computes the same loss and gradient with
:class:`~ttnpb.model.folded.FoldedTTNPB`: the buffer's F, x, u part of the first layer once per
transition, the encoder, decoder and loss differentiated by hand, autograd only through the LSTM's oneDNN call
(:meth:`PBEstimator.buffer_loss` is the definition; tests/test_recognition.py proves both equal).

:func:`fit_pb` (offline): the one PB that best explains a whole recording.

The learning rate (0.003), momentum (0.9) and start (p = 0) are choices; their reasons and the update's
timings are in ``docs/method.md`` (Online recognition).
"""

from __future__ import annotations

import copy
import itertools
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ttnpb.config import ConfigError, check_field_types, config_or_default
from ttnpb.data.trial import Trial
from ttnpb.errors import TTNPBError
from ttnpb.model import kernels
from ttnpb.model.features import PositionFeatureError, sequence_position_features, uses_orientation
from ttnpb.model.folded import BufferLoss, FoldedTTNPB
from ttnpb.model.network import TTNPB
from ttnpb.sensor.layout import N_FORCE

# where hybrid's refinement disc is centred: ``window``, the encoder's PB of the newest ``encoder.window``
# transitions; ``buffer``, the mean of the encoder's window PBs of the newest ``buffer_size`` steps since
# the last reset or alarm; ``run``, the mean of all of them since then (see SwitchingEstimator)
REFINE_CENTERS = ("window", "buffer", "run")
# how hybrid's refinement radius is sized: ``held_out``, REFINE_RADIUS_RMSE x the encoder's held-out RMSE;
# ``scatter``, at least REFINE_RADIUS_RMSE x the RMS scatter of the window PBs the centre reads, when they
# scatter more than the held-out RMSE (see SwitchingEstimator)
REFINE_RADII = ("held_out", "scatter")
# the PB of the change detector's null hypothesis ("no change"): ``estimate``, the current PB estimate;
# ``center``, the centre of hybrid's refinement disc, as ``refine_center`` places it (see SwitchingEstimator)
CHANGE_NULLS = ("estimate", "center")
# what an alarm of the change detector must show to count as a change of surface: ``none``, nothing more;
# ``disc``, the alternative PB lies outside the disc around the window PBs' centre (see SwitchingEstimator)
CHANGE_CONFIRMS = ("none", "disc")


@dataclass(frozen=True)
class RecognitionConfig:
    """Settings of the online PB estimator (the paper's N_max, N_thre, N_epoch; our lr, momentum, p0)."""

    buffer_size: int = 30  # N_max: newest transitions kept
    threshold: int = 10  # N_thre: updates run once more than this many transitions are held
    epochs: int = 3  # N_epoch: SGD steps per new transition, each on the whole buffer
    lr: float = 0.003  # learning rate of MomentumSGD on p (choice, see the module docstring)
    momentum: float = 0.9  # momentum of MomentumSGD (choice)
    initial_pb: tuple[float, float] = (0.0, 0.0)  # p0 (choice: 0, as in training)
    # hybrid only: the centre of the refinement's disc (REFINE_CENTERS; see SwitchingEstimator)
    refine_center: str = "buffer"
    # hybrid only: how the refinement's radius is sized (REFINE_RADII; see SwitchingEstimator)
    refine_radius_from: str = "held_out"
    # encoder and hybrid: the PB the change detector's "no change" prediction uses (CHANGE_NULLS)
    change_null: str = "estimate"
    # encoder and hybrid: what an alarm must show to count as a change of surface (CHANGE_CONFIRMS)
    confirm_change: str = "disc"

    def __post_init__(self) -> None:
        check_field_types(self, "recognition")
        if self.buffer_size < 1:
            raise ConfigError(f"recognition.buffer_size = {self.buffer_size!r}: expected an integer >= 1")
        if not 0 <= self.threshold < self.buffer_size:
            raise ConfigError(f"recognition.threshold = {self.threshold!r}: expected 0 <= threshold < "
                              f"buffer_size ({self.buffer_size})")
        if self.epochs < 1:
            raise ConfigError(f"recognition.epochs = {self.epochs!r}: expected an integer >= 1")
        if not self.lr > 0:
            raise ConfigError(f"recognition.lr = {self.lr!r}: expected a positive number")
        if not 0 <= self.momentum < 1:
            raise ConfigError(f"recognition.momentum = {self.momentum!r}: expected 0 <= momentum < 1")
        for name, choices in (("refine_center", REFINE_CENTERS), ("refine_radius_from", REFINE_RADII),
                              ("change_null", CHANGE_NULLS), ("confirm_change", CHANGE_CONFIRMS)):
            value = getattr(self, name)
            if value not in choices:
                raise ConfigError(f"recognition.{name} = {value!r}: expected one of {', '.join(choices)}")


class _StepFeeder:
    """Turns control steps into transitions: :meth:`observe` keeps the last step and hands
    (F_t, x_t, u_t, F_{t+1}) to the subclass's ``add_transition`` once the next step's F arrives."""

    _pending: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # the last observed step
    network: TTNPB
    folded: FoldedTTNPB | None  # None: the update and the detector run the network itself
    config: RecognitionConfig
    kind: str  # its name among ESTIMATORS

    def checked_position(self, position: np.ndarray) -> np.ndarray:
        """x_t as (N_x,) float32; a vector of another width than the model's position features give (e.g.
        the hand position alone for a model with orientation) is refused."""
        position = np.asarray(position, np.float32)
        width = self.network.config.x_width
        if position.size != width:
            raise ValueError(f"{type(self).__name__}: x_t has {position.size} values, the model's position "
                             f"features {self.network.config.position_features!r} have {width}")
        return position.reshape(width)

    def add_transition(self, forces: np.ndarray, position: np.ndarray, u: np.ndarray,
                       next_forces: np.ndarray) -> bool:
        raise NotImplementedError

    def prepare(self) -> None:
        """Load, before a run, what this estimator's first steps would otherwise load while the arm moves:
        the compiled kernels of the update and the change detector (:func:`ttnpb.model.kernels.prepare_once`:
        once per process). A copy of this estimator is fed ``threshold + 2`` transitions at the
        normaliser's means, enough for its first update; this estimator's state is untouched."""

        def feed_a_copy() -> None:
            # the copy shares what it only reads: the network, its folded copy, the encoder
            shared = [self.network, self.folded, getattr(self, "encoder", None)]
            scratch = copy.deepcopy(self, memo={id(part): part for part in shared if part is not None})
            scratch.reset()
            n = self.network.normalizer
            forces, position, u = (getattr(n, f"{name}_mean").detach().numpy().copy()
                                   for name in ("force", "position", "input"))
            for _ in range(scratch.config.threshold + 2):
                scratch.add_transition(forces, position, u, forces)

        compiled = self.folded is not None and self.folded.compiled
        kernels.prepare_once(f"estimator {self.kind}{'' if compiled else ' (PyTorch)'}", feed_a_copy)

    def observe(self, forces: np.ndarray, position: np.ndarray, u: np.ndarray) -> bool:
        """Feed one control step (F_t (24, 3) or (72,), x_t (N_x,), u_t (3,)). The transition from the
        previous step completes here; returns whether the estimate changed."""
        step = (np.asarray(forces, dtype=np.float32).reshape(N_FORCE), self.checked_position(position),
                np.asarray(u, np.float32))
        updated = False
        if self._pending is not None:
            updated = self.add_transition(*self._pending, step[0])
        self._pending = step
        return updated


def _newest_of(buffer: deque, count: int) -> tuple:
    """The newest ``count`` items of ``buffer`` (all, if it holds fewer), oldest first."""
    return tuple(itertools.islice(buffer, max(0, len(buffer) - count), None))


def _keep_newest_of(buffer: deque, count: int) -> None:
    """Drop all but the newest ``count`` items of ``buffer``."""
    while len(buffer) > count:
        buffer.popleft()


class PBEstimator(_StepFeeder):
    """Estimates the PB of the surface under the pad from the newest transitions, weights frozen."""

    kind = "paper"

    def __init__(self, network: TTNPB, config: RecognitionConfig | None = None,
                 initial_pb: np.ndarray | None = None, *, folded: bool = True) -> None:
        self.network = network.eval()
        self.folded = FoldedTTNPB(network) if folded else None  # None: the update runs buffer_loss
        self.config = config_or_default("recognition config", config, RecognitionConfig)
        n = self.config.buffer_size
        self._forces: deque[torch.Tensor] = deque(maxlen=n)  # each (72,) F_t
        # each (N_x,) x_t as the model's position features name it (ttnpb.model.features)
        self._positions: deque[torch.Tensor] = deque(maxlen=n)
        self._inputs: deque[torch.Tensor] = deque(maxlen=n)  # each (3,) u_t
        self._targets: deque[torch.Tensor] = deque(maxlen=n)  # each (72,) F_{t+1}
        self.reset(initial_pb)

    def reset(self, initial_pb: np.ndarray | None = None) -> None:
        """Empty the buffer and start again from ``initial_pb`` (default ``config.initial_pb``)."""
        start = self.config.initial_pb if initial_pb is None else initial_pb
        self._pb = torch.nn.Parameter(torch.tensor(np.asarray(start, dtype=np.float32).reshape(1, 2)))
        self._optimizer = torch.optim.SGD([self._pb], lr=self.config.lr, momentum=self.config.momentum)
        for buffer in (self._forces, self._positions, self._inputs, self._targets):
            buffer.clear()
        self._first_layer: torch.Tensor | None = None  # _buffer_first_layer() of the buffer as it is
        self._pending = None
        self._history: list[np.ndarray] = [self.pb]
        self.losses: list[float] = []  # buffer loss before each update
        self.updates = 0  # number of transitions after which the PB was updated

    # -- feeding ------------------------------------------------------------------------------------
    def add_transition(self, forces: np.ndarray, position: np.ndarray, u: np.ndarray,
                       next_forces: np.ndarray, *, update: bool = True) -> bool:
        """Feed one transition (F_t, x_t, u_t → F_{t+1}); updates the PB once the buffer holds more than
        ``threshold`` transitions (never with ``update=False``: the buffer only). Returns whether it did."""
        self._forces.append(torch.as_tensor(np.asarray(forces, np.float32).reshape(N_FORCE)))
        self._positions.append(torch.as_tensor(self.checked_position(position)))
        self._inputs.append(torch.as_tensor(np.asarray(u, np.float32).reshape(3)))
        self._targets.append(torch.as_tensor(np.asarray(next_forces, np.float32).reshape(N_FORCE)))
        self._first_layer = None
        updated = update and len(self._forces) > self.config.threshold
        if updated:
            self.update()
        self._history.append(self.pb)
        return updated

    # -- the update ----------------------------------------------------------------------------------
    def buffer_loss(self, pb: torch.Tensor) -> torch.Tensor:
        """MSE (normalised units) of the network's one-step predictions over the buffer with PB ``pb``
        (1, 2); the buffer is one sequence from the zero LSTM state."""
        forces = torch.stack(tuple(self._forces))[None]  # (1, N, 72)
        positions = torch.stack(tuple(self._positions))[None]  # (1, N, N_x)
        inputs = torch.stack(tuple(self._inputs))[None]  # (1, N, 3)
        targets = torch.stack(tuple(self._targets))[None]  # (1, N, 72)
        predicted, _ = self.network(forces, positions, inputs, pb)  # (1, N, 72)
        std = self.network.normalizer.force_std  # (72,)
        return ((predicted - targets) / std).pow(2).mean()

    def _folded_buffer_loss(self) -> BufferLoss:
        """:meth:`buffer_loss` and its gradient with respect to p, computed with the folded network for the
        current buffer: the first layer's F, x, u part is computed here, once; the returned function of
        p (1, 2) gives (loss (), dL/dp (1, 2)), with ``with_loss=False`` (None, dL/dp) (the update records
        the loss of its first epoch only). Where the folded network has its compiled kernels, the function
        is :meth:`FoldedTTNPB.buffer_loss_function`'s single call per epoch; else autograd runs only
        through the network's LSTM
        (:meth:`FoldedTTNPB.sequence_hidden`: oneDNN, one call per layer, no weight gradient); the encoder,
        decoder and loss are differentiated by hand (batched over the buffer; tests/test_recognition.py
        proves the result equal to autograd's through buffer_loss)."""
        folded = self.folded
        assert folded is not None
        fixed = self._buffer_first_layer()  # (N, E) without p
        forces = torch.stack(tuple(self._forces))  # (N, 72)
        targets = torch.stack(tuple(self._targets))  # (N, 72)
        std = self.network.normalizer.force_std  # (72,)
        compiled = folded.buffer_loss_function(fixed, forces, targets, std)
        if compiled is not None:
            return compiled
        with torch.no_grad():
            # d mean(((F̂ - F) / s)²) / dF̂ = (F̂ - F) · 2 / (N · 72 · s²), per column (72,)
            coefficient = 2.0 / targets.numel() / std / std
            w_pb_t = folded.w_pb.T.contiguous()  # (E, 2)

        def loss_and_grad(pb: torch.Tensor, with_loss: bool = True
                          ) -> tuple[torch.Tensor | None, torch.Tensor]:  # (1, 2) -> (), (1, 2)
            encoder_out: list[torch.Tensor] = []  # (N, E), (N, 200), (N, 100)
            with torch.no_grad():
                encoded = folded.encode(fixed + folded.pb_term(pb), encoder_out)  # (N, 100) the LSTM input
            encoded.requires_grad_(True)
            with torch.enable_grad():
                hidden = folded.sequence_hidden(encoded[None])  # (1, N, U), from the zero state
            with torch.no_grad():
                decoder_out: list[torch.Tensor] = []  # (N, 100), (N, 200), (N, 300)
                predicted = folded.decode(hidden.detach()[0], forces, decoder_out)  # (N, 72) F_{t+1}
                error = predicted - targets  # (N, 72)
                loss = (error / std).pow(2).mean() if with_loss else None  # () only where it is recorded
                g = folded.decode_backward(error * coefficient, decoder_out)  # (N, U) dL/d(LSTM output)
            (g,) = torch.autograd.grad(hidden, encoded, g[None])  # (N, 100) through the LSTM
            with torch.no_grad():
                g = folded.encode_backward(g, encoder_out)  # (N, E) dL/d(pre-activation)
                return loss, g.sum(0, keepdim=True).mm(w_pb_t)  # (), (1, 2): p enters every row

        return loss_and_grad

    def update(self) -> None:
        """``epochs`` steps of MomentumSGD on p, each with the whole buffer as the batch."""
        if self.folded is None:
            for epoch in range(self.config.epochs):
                with torch.enable_grad():  # callers may run under no_grad
                    loss = self.buffer_loss(self._pb)
                    (grad,) = torch.autograd.grad(loss, self._pb)  # the weights get no gradient
                if epoch == 0:
                    self.losses.append(float(loss.detach()))
                self._pb.grad = grad
                self._optimizer.step()
        else:
            loss_and_grad = self._folded_buffer_loss()
            for epoch in range(self.config.epochs):
                loss, grad = loss_and_grad(self._pb.detach(), epoch == 0)  # (), (1, 2); the loss of epoch 0
                if loss is not None:
                    self.losses.append(float(loss))
                self._pb.grad = grad
                self._optimizer.step()
        self.updates += 1

    @torch.no_grad()
    def newest_errors_for(self, pbs: torch.Tensor, rows: int) -> torch.Tensor:
        """The newest transition's prediction error for each PB of ``pbs`` (K, 2) -> (K,): the MSE
        (normalised units) of F_{t+1} predicted at the last of the newest ``rows`` transitions, run from
        the zero LSTM state at the first of them (as the update runs its buffer); one batched forward, or
        one compiled call where the folded network has its kernels."""
        if not self._forces:
            raise ValueError("newest_errors_for needs at least one transition in the buffer")
        pbs = torch.as_tensor(pbs, dtype=self._forces[-1].dtype).reshape(-1, 1, 2)  # (K, 1, 2)
        std = self.network.normalizer.force_std  # (72,)
        if self.folded is None:
            forces, positions, inputs = self.newest(rows)[:3]  # (N, 72), (N, N_x), (N, 3)
            k, n = len(pbs), len(forces)
            predicted, _ = self.network(forces.expand(k, n, -1), positions.expand(k, n, -1),
                                        inputs.expand(k, n, -1), pbs[:, 0])
            newest = predicted[:, -1]  # (K, 72)
        else:
            folded = self.folded
            fixed = self._buffer_first_layer()[-rows:]  # (N, E) without p, the newest N
            k, n = len(pbs), len(fixed)
            compiled = folded.newest_errors(fixed, pbs.reshape(k, 2), self._forces[-1], self._targets[-1],
                                            std)
            if compiled is not None:
                return compiled  # (K,)
            pre_activation = fixed[None] + folded.pb_term(pbs.reshape(k, 2))[:, None]  # (K, N, E)
            encoded = folded.encode(pre_activation.reshape(k * n, -1))  # (K N, 100)
            hidden = folded.sequence_hidden(encoded.reshape(k, n, -1))  # (K, N, U)
            newest = folded.decode(hidden[:, -1], self._forces[-1][None].expand(k, -1))  # (K, 72)
        return ((newest - self._targets[-1]) / std).pow(2).mean(-1)

    @torch.no_grad()
    def _buffer_first_layer(self) -> torch.Tensor:
        """(N, E) the folded network's first-layer term without p (:meth:`FoldedTTNPB.first_layer`) of every
        transition in the buffer, computed once for the buffer as it is: the update and the change
        detector (its newest rows) both read it. The folded weights are refreshed first; if they changed,
        the term is computed again."""
        folded = self.folded
        assert folded is not None
        if folded.refresh() or self._first_layer is None:  # refresh: a no-op unless the weights changed
            self._first_layer = folded.first_layer(
                *(torch.stack(tuple(b)) for b in (self._forces, self._positions, self._inputs)))
        return self._first_layer

    def set_pb(self, pb: np.ndarray) -> None:
        """Move the estimate to ``pb`` (2,), keeping the buffer; the momentum starts again from 0 (a new
        starting point of the update, not a step of it)."""
        self._pb = torch.nn.Parameter(torch.tensor(np.asarray(pb, dtype=np.float32).reshape(1, 2)))
        self._optimizer = torch.optim.SGD([self._pb], lr=self.config.lr, momentum=self.config.momentum)

    def limit_to(self, center: np.ndarray, radius: float) -> bool:
        """Move p in place to the nearest point within ``radius`` of ``center`` (2,) if it lies farther;
        the momentum is kept (the update goes on from there). Returns whether p moved."""
        with torch.no_grad():
            offset = self._pb[0] - torch.as_tensor(np.asarray(center, np.float32))  # (2,)
            distance = float(offset.norm())
            if distance <= radius:
                return False
            self._pb[0] -= offset * (1.0 - radius / distance)
        return True

    def newest(self, count: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The newest ``count`` transitions, oldest first, as tensors (no copy to numpy): forces (n, 72),
        position (n, N_x), u (n, 3), next_forces (n, 72), n = min(count, transitions held)."""
        buffers = (self._forces, self._positions, self._inputs, self._targets)
        return tuple(torch.stack(_newest_of(b, count)) for b in buffers)

    def newest_transition(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The newest transition as the buffer holds it: forces (72,), position (N_x,), u (3,),
        next_forces (72,)."""
        if not self._forces:
            raise ValueError("newest_transition needs at least one transition in the buffer")
        return self._forces[-1], self._positions[-1], self._inputs[-1], self._targets[-1]

    def keep_newest(self, count: int) -> None:
        """Drop all but the newest ``count`` transitions from the buffer (the stale part after a change)."""
        for buffer in (self._forces, self._positions, self._inputs, self._targets):
            _keep_newest_of(buffer, count)
        self._first_layer = None

    # -- results -------------------------------------------------------------------------------------
    @property
    def pb(self) -> np.ndarray:
        """(2,) the current PB estimate."""
        return self._pb.detach().numpy()[0].astype(np.float64)

    @property
    def history(self) -> np.ndarray:
        """(n + 1, 2): the start value, then the PB after each transition fed (updated or not)."""
        return np.stack(self._history)

    def buffer(self) -> dict[str, np.ndarray]:
        """Copies of the buffer, oldest first: forces (N, 72), position (N, N_x), u (N, 3),
        next_forces (N, 72)."""
        names = ("forces", "position", "u", "next_forces")
        buffers = (self._forces, self._positions, self._inputs, self._targets)
        return {name: (torch.stack(tuple(b)).numpy().copy() if b else np.zeros((0, 0), np.float32))
                for name, b in zip(names, buffers, strict=True)}

    @property
    def n_transitions(self) -> int:
        """Transitions held in the buffer (at most ``buffer_size``)."""
        return len(self._forces)


# --------------------------------------------------------------------------------------------------
# The amortised estimate and the change detector
# --------------------------------------------------------------------------------------------------

ESTIMATORS = ("paper", "encoder", "hybrid")  # the --estimator choices


class SwitchingEstimator(_StepFeeder):
    """The encoder's PB, optionally refined by the paper's update, re-initialised on a change of surface.

    Each new transition: (1) the CUSUM detector (:class:`~ttnpb.model.change.CusumDetector`) weighs the
    model's prediction error of it with the current PB against that with the encoder's PB of the newest
    few transitions (:meth:`PBEstimator.newest_errors_for`, one compiled call); on an alarm the buffer
    keeps only the transitions after the estimated change point. (2) The estimate: with ``refine=False``
    (``encoder``) it is the encoder's PB from the newest ``encoder.window`` transitions of the buffer,
    every step; with ``refine=True``
    (``hybrid``) it is the encoder's PB while the buffer holds at most N_thre transitions since the last
    reset, and from then on the paper's update (N_max 30, N_thre 10, 3 epochs) refines it from there,
    kept within ``refine_radius`` of the encoder's PB of the newest ``encoder.window`` transitions.

    Why the radius: on a constant surface the paper's update fits the newest 30 steps, and the PB that
    fits them best moves with the phase of the wiping stroke (it reverses every 20 steps), not with the
    surface; unbounded, the refined PB drifted far from the surface's trained PB within a half-stroke
    while the encoder's window PB stayed close to it, and at the next reversal the drifted PB
    mispredicted the newest transition so badly that the detector fired (measured in
    docs/recognition.md, *False alarms on a constant surface*). The
    default radius is ``REFINE_RADIUS_RMSE`` = 2 times the encoder's held-out RMSE in the PB plane
    (measured on the training trials' held-out parts when it was fitted, ``metadata["validation_rmse"]``):
    for errors spread as a circular Gaussian, 98% of the true PBs lie that close to the encoder's
    estimate, so the update may move the PB anywhere the encoder's error allows, and no farther.

    The disc's centre is ``config.refine_center``: ``buffer`` (the default) the mean of the encoder's
    window PBs over the newest ``buffer_size`` steps since the last reset or alarm; ``window`` the encoder's
    PB of the newest window alone. A single window's PB moves with the stroke's phase and, on closed-loop
    data unlike the random walk the encoder was trained on, scatters farther from the surface's PB; the
    mean over the span the update fits averages that scatter out. After a change of surface the mean lags,
    so the refined PB keeps mispredicting the new surface until the detector fires and restarts the
    estimate from the encoder; the newest window's PB instead drags the refined PB across slowly, often
    without an alarm. ``config.refine_radius_from`` = ``scatter`` widens the radius to 2 times the RMS
    scatter of those window PBs about their mean where it exceeds the held-out RMSE: the encoder's spread
    on the data at hand in place of its error on the random walk it was trained on (not the default).
    ``config.refine_center`` = ``run`` (not the default) centres the disc on the mean of every window PB
    since the last reset or alarm: whole strokes averaged, at the cost of a centre that follows no drift
    within a surface.
    docs/recognition.md, *The centre of the refinement's disc*, has what each gave.

    The detector's "no change" prediction uses ``config.change_null``: ``estimate`` (the default) the
    current PB, or ``center`` the disc's centre, so that it weighs the newest steps against the surface the
    buffer shows rather than against the refined PB, which moves with the stroke's phase inside the disc
    (docs/recognition.md, *The detector's null*).

    ``config.confirm_change`` = ``disc`` (the default; ``none`` turns it off) asks more of an alarm before
    it counts as a change of surface: the alternative PB, the encoder's PB of the newest ``recent``
    transitions, must lie outside the disc of radius :meth:`same_surface_radius` around
    :meth:`refine_center_pb`, i.e. farther from what the buffer's windows show than the encoder's own error
    allows. An alarm whose alternative lies inside says that the estimate mispredicts, not that the
    surface changed (the refined PB drifts with the stroke's phase): the buffer and the window PBs are
    kept, the estimate restarts from the disc's centre, and the step is recorded in ``recentred``, not in
    ``alarms`` (docs/recognition.md, *Confirming an alarm*).

    The same interface as :class:`PBEstimator` (``observe``, ``add_transition``, ``pb``, ``history``,
    ``reset``, ``network``, ``folded``), so the MPC's Adaptive controller runs either.
    """

    def __init__(self, network: TTNPB, encoder, config: RecognitionConfig | None = None,
                 detector_config=None, *, refine: bool = True, folded: bool = True,
                 refine_radius: float | None = None) -> None:
        from ttnpb.model.change import ChangeDetectorConfig

        self.paper = PBEstimator(network, config, folded=folded)
        self.network = self.paper.network
        self.folded = self.paper.folded
        self.config = self.paper.config
        self.encoder = encoder  # a ttnpb.model.encoder.FittedEncoder on the same network
        self.detector_config = detector_config or ChangeDetectorConfig()
        self.refine = refine
        if refine_radius is None:
            refine_radius = default_refine_radius(encoder) if refine else math.inf  # encoder: no refinement
        self.refine_radius = refine_radius  # [PB plane] hybrid's refined PB stays this close to the encoder's
        # [PB plane] ``encoder`` with confirm_change = disc: the disc an alarm must leave (hybrid's radius),
        # sized here so that an encoder without a held-out RMSE is refused at once, not at its first alarm
        self._encoder_disc_radius = (default_refine_radius(encoder) if not refine
                                     and self.config.confirm_change == "disc" else None)
        if not (isinstance(refine_radius, (int, float)) and refine_radius > 0):
            raise ConfigError(f"refine_radius = {self.refine_radius!r}: expected a positive distance in "
                              "the PB plane")
        self.reset()

    @property
    def kind(self) -> str:
        return "hybrid" if self.refine else "encoder"

    def reset(self, initial_pb: np.ndarray | None = None) -> None:
        """Start over: empty buffer, a fresh detector, the PB at ``initial_pb`` (default p0) until the
        first transition gives the encoder something to read."""
        from ttnpb.model.change import CusumDetector

        self.paper.reset(initial_pb)
        # (U,) the encoder's embedding of each transition in the paper's buffer, oldest first, kept in step
        # with it (each transition is embedded once, as it arrives: FittedEncoder.embed)
        self._embeddings: deque[np.ndarray] = deque(maxlen=self.config.buffer_size)
        self.detector = CusumDetector(self.detector_config)
        self._pending = None
        self._history: list[np.ndarray] = [self.pb]
        self.evidence: list[float] = []  # the detector's z_t, each step
        self.alarms: list[int] = []  # transitions fed (0-based) at which the detector fired
        # transitions fed (0-based) at which it fired but confirm_change = disc kept the surface
        self.recentred: list[int] = []
        self.transitions = 0
        self._forget_window_pbs()

    def _forget_window_pbs(self) -> None:
        """Drop the encoder's window PBs the disc's centres average: at a reset, and at an alarm (they read
        the surface before the change)."""
        # (2,) the encoder's PB of the newest window after each transition since the last reset or alarm,
        # the newest ``buffer_size`` of them (the ``buffer`` centre averages these)
        self._window_pbs: deque[np.ndarray] = deque(maxlen=self.config.buffer_size)
        # (2,) the sum and the count of every window PB since the last reset or alarm (the ``run`` centre)
        self._window_pb_sum, self._window_pb_count = np.zeros(2), 0

    def add_transition(self, forces: np.ndarray, position: np.ndarray, u: np.ndarray,
                       next_forces: np.ndarray) -> bool:
        """Feed one transition (F_t, x_t, u_t → F_{t+1}): detector, then the estimate. Returns True."""
        paper = self.paper
        refining = self.refine and paper.n_transitions >= paper.config.threshold  # the update runs now
        paper.add_transition(forces, position, u, next_forces, update=False)
        self._embeddings.append(self.encoder.embed(*(part[None] for part in paper.newest_transition()))[0])
        alternative = self.encoder.pb_of(self._newest_embeddings(self.detector_config.recent))  # (2,)
        errors = paper.newest_errors_for(torch.tensor(np.stack([self.null_pb(), alternative])),
                                         self.detector_config.rows)  # (2,) null PB, recent PB
        evidence = float(torch.log(errors.clamp_min(1e-12)).diff().neg())  # log e(null) - log e(recent)
        self.evidence.append(evidence)
        # the first transition only replaces p0 by the encoder's PB: no estimate from data to test yet
        after_change = self.detector.update(evidence) if self.transitions else None
        if after_change is not None and self.shows_same_surface(alternative):
            self.recentred.append(self.transitions)
            paper.set_pb(self.refine_center_pb())
            after_change = None
        if after_change is not None:
            self.alarms.append(self.transitions)
            keep = min(after_change, self.encoder.window, paper.config.threshold)
            paper.keep_newest(keep)
            _keep_newest_of(self._embeddings, keep)
            self._forget_window_pbs()
            refining = False
        window_pb = self.encoder.pb_of(self._newest_embeddings(self.encoder.window))  # (2,)
        self._window_pbs.append(window_pb)
        self._window_pb_sum = self._window_pb_sum + window_pb
        self._window_pb_count += 1
        if refining and paper.n_transitions > paper.config.threshold:
            paper.update()
            paper.limit_to(self.refine_center_pb(), self.current_refine_radius())
        else:  # the encoder's PB: always for ``encoder``, until the update takes over for ``hybrid``
            paper.set_pb(window_pb)
        self.transitions += 1
        self._history.append(self.pb)
        return True

    def _newest_embeddings(self, count: int) -> np.ndarray:
        """(n, U) the embeddings of the newest n = min(count, held) transitions, oldest first."""
        return np.stack(_newest_of(self._embeddings, count))

    def refine_center_pb(self) -> np.ndarray:
        """(2,) the centre of the refinement's disc (``config.refine_center``): the encoder's PB of the
        newest window (``window``), or the mean of its window PBs over the newest ``buffer_size`` steps
        since the last reset or alarm (``buffer``), or over all of them since then (``run``)."""
        if not self._window_pbs:
            raise ValueError("refine_center_pb needs at least one transition since the last reset")
        if self.config.refine_center == "buffer":
            return np.mean(np.stack(tuple(self._window_pbs)), axis=0)
        if self.config.refine_center == "run":
            return self._window_pb_sum / self._window_pb_count
        return self._window_pbs[-1]

    def null_pb(self) -> np.ndarray:
        """(2,) the PB of the change detector's "no change" hypothesis (``config.change_null``): the current
        estimate (``estimate``), or the refinement disc's centre (``center``, :meth:`refine_center_pb`; the
        current estimate while no window PB is held, at the first transition after a reset)."""
        if self.config.change_null == "center" and self._window_pbs:
            return self.refine_center_pb()
        return self.pb

    def same_surface_radius(self) -> float:
        """[PB plane] how far from the disc's centre a PB may lie and still show the same surface:
        hybrid's current refinement radius, or for ``encoder`` (no refinement) the radius hybrid would
        use, ``REFINE_RADIUS_RMSE`` times the encoder's held-out RMSE."""
        if self.refine:
            return self.current_refine_radius()
        assert self._encoder_disc_radius is not None  # set whenever confirm_change = disc
        return self._encoder_disc_radius

    def shows_same_surface(self, pb: np.ndarray) -> bool:
        """Whether ``config.confirm_change`` = ``disc`` sets an alarm whose alternative is ``pb`` (2,) aside:
        ``pb`` lies within :meth:`same_surface_radius` of :meth:`refine_center_pb` (never with ``none``, nor
        at the first transition after a reset or alarm, when no window PB is held)."""
        if self.config.confirm_change != "disc" or not self._window_pbs:
            return False
        distance = float(np.linalg.norm(np.asarray(pb, np.float64) - self.refine_center_pb()))
        return distance <= self.same_surface_radius()

    def current_refine_radius(self) -> float:
        """[PB plane] the radius the refinement is held within now: ``refine_radius``, or with
        ``config.refine_radius_from`` = ``scatter`` at least ``REFINE_RADIUS_RMSE`` times the RMS distance of
        the window PBs held (those the ``buffer`` centre averages) from their mean."""
        if self.config.refine_radius_from != "scatter" or len(self._window_pbs) < 2:
            return self.refine_radius
        window_pbs = np.stack(tuple(self._window_pbs))  # (n, 2)
        scatter = float(np.sqrt(((window_pbs - window_pbs.mean(0)) ** 2).sum(1).mean()))
        return max(self.refine_radius, REFINE_RADIUS_RMSE * scatter)

    @property
    def pb(self) -> np.ndarray:
        """(2,) the current PB estimate."""
        return self.paper.pb

    @property
    def history(self) -> np.ndarray:
        """(n + 1, 2): the start value, then the PB after each transition fed."""
        return np.stack(self._history)

    @property
    def n_transitions(self) -> int:
        return self.paper.n_transitions


REFINE_RADIUS_RMSE = 2.0  # hybrid's refinement stays within this many encoder held-out RMSEs of its PB


def default_refine_radius(encoder) -> float:
    """The hybrid refinement's radius for ``encoder``: ``REFINE_RADIUS_RMSE`` times its held-out RMSE in
    the PB plane, recorded when it was fitted (see :class:`SwitchingEstimator`)."""
    rmse = (getattr(encoder, "metadata", None) or {}).get("validation_rmse")
    if not (isinstance(rmse, (int, float)) and math.isfinite(rmse) and rmse > 0):
        raise ConfigError(f"the PB encoder has no held-out RMSE (validation_rmse {rmse!r}) to size the "
                          "hybrid's refinement by; fit it again with ttnpb train-encoder MODEL DATASET")
    return REFINE_RADIUS_RMSE * float(rmse)


def make_estimator(kind: str, network: TTNPB, encoder=None, config: RecognitionConfig | None = None,
                   detector_config=None) -> PBEstimator | SwitchingEstimator:
    """The online PB estimator named ``kind``: ``paper`` (the gradient update from p0), ``encoder`` (the
    encoder alone, with the change detector) or ``hybrid`` (the encoder's start refined by the update,
    with the change detector). ``encoder``: a FittedEncoder, required for the last two."""
    if kind not in ESTIMATORS:
        raise ConfigError(f"estimator {kind!r}: expected one of {', '.join(ESTIMATORS)}")
    if kind == "paper":
        return PBEstimator(network, config)
    if encoder is None:
        raise ConfigError(f"estimator {kind!r} needs a PB encoder (ttnpb train-encoder MODEL DATASET)")
    return SwitchingEstimator(network, encoder, config, detector_config, refine=kind == "hybrid")


# --------------------------------------------------------------------------------------------------
# Distances on the PB map, and fitting a PB to a whole recording
# --------------------------------------------------------------------------------------------------


def surface_distances(model, pb: np.ndarray) -> dict[str, float]:
    """Distance from ``pb`` (2,) to each trained surface: to the nearest of that surface's trained PBs
    (Euclidean in the PB plane, as the PB map's nearest-neighbour figure counts)."""
    pbs = model.pbs_numpy()  # (K, 2)
    distance = np.linalg.norm(pbs - np.asarray(pb, dtype=np.float64)[None], axis=1)  # (K,)
    result: dict[str, float] = {}
    for trial, d in zip(model.trials, distance, strict=True):
        result[trial.surface] = min(result.get(trial.surface, np.inf), float(d))
    return result


def nearest_surface(model, pb: np.ndarray) -> str:
    """The trained surface nearest ``pb`` (2,) (:func:`surface_distances`)."""
    distances = surface_distances(model, pb)
    return min(distances, key=distances.get)


class PBFitError(TTNPBError, ValueError):
    """A PB cannot be fitted: the recording lacks an array, has wrong shapes, is too short or not finite,
    or the model was trained without PB."""


@dataclass(frozen=True)
class PBFit:
    """The PB that best explains a recording with the weights frozen (:func:`fit_pb`)."""

    pb: np.ndarray  # (2,) the fitted PB
    loss: float  # normalised one-step MSE of F_{t+1} over the recording with ``pb``
    loss_at_zero: float  # the same with p = 0 (the PB every trial starts from in training)
    transitions: int  # F_t -> F_{t+1} pairs the loss is taken over
    nearest: str  # the trained surface nearest ``pb``
    distances: dict[str, float]  # distance from ``pb`` to each trained surface
    at_bound: bool = False  # the fit stopped at the edge of the box it is kept in (see :func:`fit_pb`)


def recording_arrays(recording: Any, position_features: str = "xyz"
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F (T, 72), x (T, N_x), u (T, 3)) of a :class:`~ttnpb.data.trial.Trial`, of a mapping with
    ``forces`` and ``position``/``positions``/``hand_position`` and ``inputs``/``u`` (a control or sim
    ``log.npz``), or of step records with ``forces``, ``hand_position`` and ``u`` (the loop's records).
    x is what ``position_features`` names (:mod:`ttnpb.model.features`); with orientation it needs the
    pose targets sent (``pose_targets``/``pose_target`` of a Trial, mapping or the records)."""
    pose_targets = None  # (T, 5) [mm, deg] sent at each step, where recorded
    if isinstance(recording, Trial):
        forces, position, inputs = recording.flat_forces, recording.position, recording.inputs
        pose_targets = recording.pose_targets
    elif isinstance(recording, Mapping) or hasattr(recording, "files"):  # dict or np.load(...) of an .npz
        keys = set(getattr(recording, "files", None) or recording.keys())

        def pick(*names: str) -> np.ndarray:
            for name in names:
                if name in keys:
                    return np.asarray(recording[name])
            raise PBFitError(f"recording: no {' / '.join(names)} array (it has {', '.join(sorted(keys))})")

        forces = pick("forces")
        position, inputs = pick("position", "positions", "hand_position"), pick("inputs", "u")
        if uses_orientation(position_features):
            pose_targets = pick("pose_targets", "pose_target")
    else:
        records = list(recording)
        fields = ("forces", "hand_position", "u")
        if not records or not all(hasattr(r, name) for r in records for name in fields):
            raise PBFitError("recording: expected a Trial, a mapping of arrays or step records with "
                             "forces, hand_position and u")
        forces = np.stack([np.asarray(r.forces) for r in records])
        position = np.stack([np.asarray(r.hand_position) for r in records])
        inputs = np.stack([np.asarray(r.u) for r in records])
        if all(hasattr(r, "pose_target") for r in records):
            pose_targets = np.stack([np.asarray(r.pose_target) for r in records])
    forces = np.asarray(forces, dtype=np.float32)
    steps = len(forces) if forces.ndim else 0
    if steps == 0:  # e.g. the log.npz of a run that stopped before its first step
        raise PBFitError("recording: no step recorded; a PB fit needs at least one transition (2 steps)")
    forces = forces.reshape(steps, -1)
    position, inputs = np.asarray(position, np.float32), np.asarray(inputs, np.float32)
    if position.shape != (steps, 3):
        raise PBFitError(f"recording: position has shape {position.shape}, expected ({steps}, 3)")
    try:
        position = sequence_position_features(position_features, position, pose_targets, where="recording")
    except PositionFeatureError as err:
        raise PBFitError(str(err)) from None
    width_x = position.shape[1]
    for name, array, width in (("forces", forces, N_FORCE), ("position", position, width_x),
                               ("inputs", inputs, 3)):
        if array.shape != (steps, width):
            raise PBFitError(f"recording: {name} has shape {array.shape}, expected ({steps}, {width})")
        if not np.all(np.isfinite(array)):
            row = int(np.argwhere(~np.isfinite(array))[0][0])
            raise PBFitError(f"recording: {name} is not finite at step {row}")
    return forces, position, inputs


def pb_bounds(model, widening: float = 1.0) -> np.ndarray:
    """(n_pb, 2) the box a fitted PB is kept in: the trained PBs' box, widened on every side by
    ``widening`` times its width (a box of zero width, as with a single trial, by 1)."""
    pbs = model.pbs_numpy()  # (K, n_pb)
    low, high = pbs.min(0), pbs.max(0)
    width = np.where(high > low, high - low, 1.0)
    return np.stack([low - widening * width, high + widening * width], axis=1)


def fit_pb(model, recording: Any, *, starts: Sequence[np.ndarray] | None = None,
           bounds: np.ndarray | None = None, max_iter: int = 100) -> PBFit:
    """Fit one PB to a whole new recording, the weights frozen: the PB that minimises the normalised
    one-step MSE of F_{t+1} (the estimator's and training's loss on F) with the network run teacher forced
    over the recording from the zero LSTM state, as validation runs a trial.

    This is the offline counterpart of :class:`PBEstimator`, which follows the PB over the newest 30 steps
    while the arm moves. The PB is kept within ``bounds`` ((n_pb, 2) low/high; default :func:`pb_bounds`):
    the network has only seen PBs of the trained map, and on a model whose PB matters little the
    unbounded minimum can lie far outside it, where the network's response to p is an extrapolation. The
    loss is not convex in p, so scipy's L-BFGS-B (``max_iter`` iterations, the gradient by autograd)
    starts from every point of ``starts`` (default: p = 0 and each trained surface's mean PB) and the
    lowest loss wins. ``recording``: see :func:`recording_arrays`; at least 2 steps.
    """
    import scipy.optimize

    if not model.uses_pb:
        raise PBFitError("the model was trained without PB (--no-pb); it has no PB to fit")
    forces, position, inputs = (torch.from_numpy(a) for a in
                                recording_arrays(recording, model.network.config.position_features))
    if len(forces) < 2:
        raise PBFitError(f"recording: {len(forces)} step(s); a PB needs at least one transition")
    network = model.network.eval()
    std = network.normalizer.force_std  # (72,)
    n_pb = network.config.n_pb
    box = pb_bounds(model) if bounds is None else np.asarray(bounds, dtype=np.float64).reshape(n_pb, 2)
    if starts is None:
        starts = [np.zeros(n_pb), *(model.pb_for_surface(s) for s in model.surfaces)]

    def loss_of(pb: torch.Tensor) -> torch.Tensor:  # (1, n_pb) -> ()
        predicted, _ = network(forces[None, :-1], position[None, :-1], inputs[None, :-1], pb)  # (1, T-1, 72)
        return ((predicted - forces[None, 1:]) / std).pow(2).mean()

    def loss_and_grad(p: np.ndarray) -> tuple[float, np.ndarray]:  # (n_pb,) -> (), (n_pb,)
        pb = torch.tensor(p, dtype=torch.float32).reshape(1, n_pb).requires_grad_(True)
        with torch.enable_grad():
            loss = loss_of(pb)
            (grad,) = torch.autograd.grad(loss, pb)  # the weights get no gradient
        return float(loss.detach()), grad.numpy().astype(np.float64).reshape(n_pb)

    best: scipy.optimize.OptimizeResult | None = None
    for start in starts:
        start = np.clip(np.asarray(start, dtype=np.float64).reshape(n_pb), box[:, 0], box[:, 1])
        result = scipy.optimize.minimize(loss_and_grad, start, jac=True, method="L-BFGS-B",
                                         bounds=[tuple(b) for b in box], options={"maxiter": max_iter})
        if math.isfinite(result.fun) and (best is None or result.fun < best.fun):
            best = result
    if best is None:
        raise PBFitError("recording: the loss is not finite from any start")
    fitted = np.asarray(best.x, dtype=np.float64)
    with torch.no_grad():
        at_zero = float(loss_of(torch.zeros(1, n_pb)))
    return PBFit(pb=fitted, loss=float(best.fun), loss_at_zero=at_zero, transitions=len(forces) - 1,
                 nearest=nearest_surface(model, fitted), distances=surface_distances(model, fitted),
                 at_bound=bool(np.any(np.isclose(fitted, box[:, 0]) | np.isclose(fitted, box[:, 1]))))

"""The TTNPB with its normaliser folded into its weights: the same function as
:class:`~ttnpb.model.network.TTNPB`, in fewer and cheaper tensor operations, for the control loop.

Why: in a control step the batch is at most 5 and the layers are 100-300 wide, so the cost of the reference
:meth:`TTNPB.rollout <ttnpb.model.network.TTNPB.rollout>` is PyTorch's fixed cost per operation (and per
autograd node) rather than arithmetic: per step it normalises three inputs, concatenates them, calls
``nn.Linear`` seven times and ``nn.LSTM`` once for a sequence of length 1 (a oneDNN RNN primitive, about
0.4 ms forward and 1 ms backward at B = 5 on one core), then de-normalises. :class:`FoldedTTNPB` computes the
same function with:

- **the input normaliser folded into the first Linear**, split into its F, x, u and p column blocks:
  ``W1 [(F - m_F)/s_F; (x - m_x)/s_x; (u - m_u)/s_u; p] + b1 = W_F F + W_x x + W_u u + W_p p + b`` with
  ``W_F = W1_F / s_F`` (per column; the same for x and u) and
  ``b = b1 - W1_F (m_F/s_F) - W1_x (m_x/s_x) - W1_u (m_u/s_u)``. The blocks let a caller compute once the
  terms that do not change: within a plan x is held and p fixed (:meth:`FoldedTTNPB.start`), within a PB
  update F, x, u of the buffer are fixed and only the p term changes (:meth:`FoldedTTNPB.first_layer`);
- **the output de-normaliser folded into the last Linear**: ``s ⊙ (W_L h + b_L) + m`` (plus F_t with
  ``predict_change``) ``= (s ⊙ W_L) h + (s ⊙ b_L + m)``, s and m the change (or force) statistics;
- **the LSTM of the rollout as explicit cell math**, one ``addmm`` per layer and step for the input term
  and one for the recurrent term (the recurrent term ``h W_hh + b_ih + b_hh`` is computed as soon as h is
  known; the one of step 0 comes from the current state, once per plan), gate order i, f, g, o as in
  ``nn.LSTM``. All four gates go through one ``sigmoid``: the cell-input gate's rows of W_ih, W_hh and b
  are scaled by 2 (exact in binary floating point) and ``tanh(z) = 2 sigmoid(2z) - 1``, so
  ``c' = f c + i tanh(z_g) = f c - i + 2 i s_g``;
- weights stored transposed and contiguous, (in, out), so each layer is one ``torch.addmm`` (no ``t()``
  view, no ``cat``, no broadcasting of the normaliser).

For a whole sequence (the PB update's 30-step buffer) the LSTM stays the network's own ``nn.LSTM`` (one
oneDNN call per layer, much cheaper there than 30 explicit steps).

Measured (benchmarks/bench_control_step.py, one core of a 2-core AMD EPYC VM, torch 2.13): the planner's
part of a control step (4 rollouts of 4 steps, 3 of them with backward) fell from 40.5 to 18.9 ms, one
rollout at B = 5 with backward from about 11 to 5 ms. What remains is about 33 operations per step and
layer-sized matrix products at B = 5 (MKL reaches only ~15 GFLOP/s there); the autograd backward is about
half of it.

The folded weights are detached float64-folded copies in the network's dtype, so results equal the
reference to round-off of that dtype (tests/test_folded.py proves it for predictions and gradients);
gradients flow through autograd to the inputs (u, p, F), never to the weights. The network is frozen during
control; :meth:`FoldedTTNPB.refresh` (called once per control step by its users) rebuilds the copies if any
parameter or buffer of the network was written to since, detected by the tensors' version counters and data
pointers (an optimiser step, ``load_state_dict``, an in-place edit), at a cost of microseconds.

Shapes: B batch (Bc: the batch of a start, 1 or B, broadcast over B), H horizon, U LSTM units (100),
E the first layer's width (300). Forces [sensor unit], positions [mm], inputs u in raw units.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain

import torch
from torch import nn

from ttnpb.model.network import TTNPB, LSTMState


@dataclass(frozen=True)
class RolloutStart:
    """What all rollouts of one plan share (computed once by :meth:`FoldedTTNPB.start`)."""

    forces: torch.Tensor  # (Bc, 72) F_t [sensor unit]
    forces_term: torch.Tensor  # (Bc, E) W_F F_t: step 0's force term of the first layer
    held_term: torch.Tensor  # (Bc, 1 or H, E): W_x x + W_p p + b (+ W_u offset), the first layer without F, u
    input_weight: torch.Tensor  # (3, E) W_u, or W_u diag(scale) for inputs given as u = scale v + offset
    recurrent: tuple[torch.Tensor, ...]  # per LSTM layer (Bc, 4U): h_t W_hh + b_ih + b_hh of step 0
    cells: tuple[torch.Tensor, ...]  # per LSTM layer (Bc, U): the cell state c_t


def _signature(tensors: list[torch.Tensor]) -> tuple[tuple[int, int], ...]:
    """Storage and version counter of each tensor: changes whenever one of them is written to (in-place
    ops, ``copy_``, optimiser steps, ``load_state_dict``) or given new data (``.data = ...``)."""
    return tuple((t.data_ptr(), t._version) for t in tensors)


def _linear_layers(sequential: nn.Sequential) -> list[nn.Linear]:
    layers = [m for m in sequential if isinstance(m, nn.Linear)]
    others = [m for m in sequential if not isinstance(m, nn.Linear | nn.Tanh)]
    if others:
        raise TypeError(f"FoldedTTNPB: unexpected layer {type(others[0]).__name__} in the TTNPB")
    return layers


class FoldedTTNPB:
    """The TTNPB's function with folded normalisers and explicit LSTM cells (see the module docstring).

    ``step`` equals ``network(forces[:, None], position[:, None], inputs[:, None], pb, state)``,
    ``rollout`` equals ``network.rollout``; ``start`` + ``rollout_from`` split the rollout into the part a
    plan shares and the part that depends on u.
    """

    def __init__(self, network: TTNPB) -> None:
        self.network = network
        self._tensors: list[torch.Tensor] = []
        self._signature: tuple[tuple[int, int], ...] = ()
        self.rebuild()

    # -- building ---------------------------------------------------------------------------------------
    def refresh(self) -> bool:
        """Rebuild the folded weights if a parameter or buffer of the network was written to since they were
        built; returns whether it did. About 10 µs when nothing changed. A parameter or buffer *replaced* by
        a new tensor object (``module.weight = nn.Parameter(...)``) is not seen: call :meth:`rebuild`."""
        if _signature(self._tensors) == self._signature:
            return False
        self.rebuild()
        return True

    def rebuild(self) -> None:
        """Fold the network's current weights and normaliser (see the module docstring)."""
        self._tensors = list(chain(self.network.parameters(), self.network.buffers()))
        self._build()
        self._signature = _signature(self._tensors)

    @torch.no_grad()
    def _build(self) -> None:
        net, c = self.network, self.network.config
        norm = net.normalizer
        dtype = next(net.parameters()).dtype
        self.predict_change = c.predict_change

        def fold(t: torch.Tensor) -> torch.Tensor:  # float64 folding, one rounding to the network's dtype
            return t.to(dtype).contiguous()

        def f64(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(torch.float64)

        encoder, decoder = _linear_layers(net.encoder), _linear_layers(net.decoder)
        if net.lstm.proj_size or net.lstm.bidirectional or not net.lstm.bias or not net.lstm.batch_first:
            raise TypeError("FoldedTTNPB: expected a batch-first, biased, one-directional nn.LSTM")

        # first Linear: columns [F | x | u | p] of the (E, 72 + 3 + 3 + 2) weight, normaliser folded in
        weight, bias = f64(encoder[0].weight), f64(encoder[0].bias)  # (E, 80), (E,)
        w_force, w_position, w_input, w_pb = torch.split(weight, [c.n_force, c.n_position, c.n_input,
                                                                  c.n_pb], dim=1)
        folded_bias = bias.clone()
        blocks = []
        for w, name in ((w_force, "force"), (w_position, "position"), (w_input, "input")):
            mean, std = f64(getattr(norm, f"{name}_mean")), f64(getattr(norm, f"{name}_std"))
            blocks.append(fold((w / std).T))  # (n, E): acts on raw values
            folded_bias -= w @ (mean / std)
        self.w_force, self.w_position, self.w_input = blocks  # (72, E), (3, E), (3, E)
        self.w_pb = fold(w_pb.T)  # (2, E): the PB is not normalised
        self.b_first = fold(folded_bias)  # (E,)
        # the rest of the encoder, every Linear followed by tanh: (in, out) weights and (out,) biases
        self.encoder = [(fold(f64(m.weight).T), fold(f64(m.bias))) for m in encoder[1:]]

        # LSTM: per layer W_ih^T (in, 4U), W_hh^T (U, 4U), b_ih + b_hh (4U,); gate order i, f, g, o, the
        # g rows doubled (tanh(z) = 2 sigmoid(2z) - 1, see the module docstring)
        lstm, units = net.lstm, net.lstm.hidden_size
        gate_scale = torch.ones(4 * units, dtype=torch.float64)
        gate_scale[2 * units : 3 * units] = 2.0
        self.lstm = [
            (fold(f64(getattr(lstm, f"weight_ih_l{k}")).T * gate_scale),
             fold(f64(getattr(lstm, f"weight_hh_l{k}")).T * gate_scale),
             fold((f64(getattr(lstm, f"bias_ih_l{k}")) + f64(getattr(lstm, f"bias_hh_l{k}"))) * gate_scale))
            for k in range(lstm.num_layers)
        ]

        # decoder: tanh after every Linear but the last; the last one de-normalises its output
        self.decoder = [(fold(f64(m.weight).T), fold(f64(m.bias))) for m in decoder[:-1]]
        name = "change" if c.predict_change else "force"
        scale, offset = f64(getattr(norm, f"{name}_std")), f64(getattr(norm, f"{name}_mean"))  # (72,)
        self.w_out = fold(f64(decoder[-1].weight).T * scale)  # (U_dec, 72)
        self.b_out = fold(f64(decoder[-1].bias) * scale + offset)  # (72,)

    # -- pieces -------------------------------------------------------------------------------------------
    def first_layer(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor) -> torch.Tensor:
        """The first layer's pre-activation without the PB term: W_F F + W_x x + W_u u + b.
        (N, 72), (N, 3), (N, 3) -> (N, E); add :meth:`pb_term` for the full pre-activation."""
        out = torch.addmm(self.b_first, forces, self.w_force)
        out = torch.addmm(out, position, self.w_position)
        return torch.addmm(out, inputs, self.w_input)  # (N, E)

    def pb_term(self, pb: torch.Tensor) -> torch.Tensor:
        """W_p p. (B, 2) -> (B, E)."""
        return pb @ self.w_pb

    def encode(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """From the first layer's pre-activation to the LSTM input. (B, E) -> (B, 100)."""
        out = torch.tanh(pre_activation)
        for w, b in self.encoder:
            out = torch.tanh(torch.addmm(b, out, w))
        return out

    def decode(self, hidden: torch.Tensor, forces: torch.Tensor) -> torch.Tensor:
        """From the LSTM output to F_{t+1} [sensor unit]. (B, U), (B, 72) F_t -> (B, 72)."""
        for w, b in self.decoder:
            hidden = torch.tanh(torch.addmm(b, hidden, w))
        out = torch.addmm(self.b_out, hidden, self.w_out)  # (B, 72) change or force, de-normalised
        return out + forces if self.predict_change else out

    # -- one step and the rollout ------------------------------------------------------------------------
    def start(self, forces: torch.Tensor, position: torch.Tensor, pb: torch.Tensor,
              state: LSTMState | None = None, input_scale: torch.Tensor | None = None,
              input_offset: torch.Tensor | None = None) -> RolloutStart:
        """The part of a rollout that does not depend on u: forces (Bc, 72) F_t; position (Bc, 3) x held over
        the horizon, or (Bc, H, 3) one x per step; pb (Bc, 2); state each (layers, Bc, U) (None: zero).

        ``input_scale``, ``input_offset`` (3,): the inputs given to :meth:`rollout_from` are v with
        u = input_scale ⊙ v + input_offset (the planner's [-1, 1]-scaled u); the affine map is folded into
        W_u and the held term. None: the inputs are u in raw units."""
        if state is None:
            state = tuple(t.to(self.w_force.dtype) for t in self.network.initial_state(forces.shape[0]))
        h, c = state  # each (layers, Bc, U)
        held = self.pb_term(pb) + self.b_first  # (Bc, E)
        input_weight = self.w_input  # (3, E)
        if input_offset is not None:
            held = torch.addmm(held, input_offset.to(held.dtype).reshape(1, -1), input_weight)  # (Bc, E)
        if input_scale is not None:
            input_weight = input_weight * input_scale.to(held.dtype)[:, None]  # (3, E)
        if position.dim() == 2:
            held = torch.addmm(held, position, self.w_position)[:, None]  # (Bc, 1, E)
        else:
            held = (position @ self.w_position) + held[:, None]  # (Bc, H, E)
        recurrent = tuple(torch.addmm(b, h[k], w_hh) for k, (_, w_hh, b) in enumerate(self.lstm))  # (Bc, 4U)
        return RolloutStart(forces=forces, forces_term=forces @ self.w_force, held_term=held,
                            input_weight=input_weight, recurrent=recurrent, cells=tuple(c.unbind(0)))

    def rollout_from(self, start: RolloutStart, inputs: torch.Tensor,
                     return_state: bool = False) -> tuple[torch.Tensor, LSTMState | None]:
        """Roll out on the model's own predictions from ``start`` with inputs (B, H, 3) u_t..u_{t+H-1};
        returns (B, H, 72) F_{t+1}..F_{t+H} and, with ``return_state``, the LSTM state after the last step."""
        # the first layer without F: W_u u_k + W_x x_k + W_p p + b, H x (B, E)
        first = (inputs @ start.input_weight + start.held_term).unbind(1)
        horizon = len(first)
        forces, recurrent, cells = start.forces, list(start.recurrent), list(start.cells)
        hidden: list[torch.Tensor] = []
        predictions = []
        for k in range(horizon):
            if k == 0:
                out = self.encode(first[0] + start.forces_term)  # (B, 100)
            else:
                out = self.encode(torch.addmm(first[k], forces, self.w_force))  # (B, 100)
            hidden = []
            for layer, (w_ih, w_hh, b) in enumerate(self.lstm):
                gates = torch.sigmoid(torch.addmm(recurrent[layer], out, w_ih))  # (B, 4U)
                i, f, g, o = gates.chunk(4, dim=1)  # each (B, U); g = sigmoid(2 z_g)
                # c' = f c + i tanh(z_g) = f c - i + 2 i g
                cells[layer] = torch.addcmul(f * cells[layer] - i, i, g, value=2.0)  # (B, U)
                out = o * torch.tanh(cells[layer])  # (B, U) h
                hidden.append(out)
                if k < horizon - 1 or return_state:  # the next step's recurrent term
                    recurrent[layer] = torch.addmm(b, out, w_hh)  # (B, 4U)
            forces = self.decode(out, forces)  # (B, 72) F_{t+k+1}
            predictions.append(forces)
        state = (torch.stack(hidden), torch.stack(cells)) if return_state else None  # (layers, B, U)
        return torch.stack(predictions, dim=1), state  # (B, H, 72)

    def rollout(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
                state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """:meth:`TTNPB.rollout`'s signature and result: forces (B, 72), position (B, H, 3) or (B, 3) held,
        inputs (B, H, 3), pb (B, 2). Returns (B, H, 72) and the LSTM state after the last step."""
        predictions, state = self.rollout_from(self.start(forces, position, pb, state), inputs,
                                               return_state=True)
        assert state is not None
        return predictions, state

    def step(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
             state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """One step: forces (B, 72) F_t, position (B, 3), inputs (B, 3), pb (B, 2) -> (B, 72) F_{t+1} and
        the LSTM state after it (each (layers, B, U))."""
        predictions, state = self.rollout(forces, position, inputs[:, None], pb, state)
        return predictions[:, 0], state

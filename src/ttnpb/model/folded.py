"""The TTNPB with its normaliser folded into its weights: the same function as
:class:`~ttnpb.model.network.TTNPB`, in fewer and cheaper tensor operations, for the control loop.

In a control step the batch is at most 5 and the layers 100-300 wide, so the reference
:meth:`TTNPB.rollout <ttnpb.model.network.TTNPB.rollout>` costs PyTorch's fixed cost per operation rather
than arithmetic. :class:`FoldedTTNPB` computes the same function with:

- **the input normaliser folded into the first Linear**, split into its F, x, u and p column blocks
  (``W_F = W1_F / s_F`` per column, the bias absorbing ``-W1 m/s``), so a caller computes once the terms
  that do not change: within a plan x is held and p fixed (:meth:`FoldedTTNPB.start`), within a PB update
  F, x, u of the buffer are fixed and only the p term changes (:meth:`FoldedTTNPB.first_layer`);
- **the output de-normaliser folded into the last Linear**: ``s ⊙ (W_L h + b_L) + m = (s ⊙ W_L) h +
  (s ⊙ b_L + m)`` (plus F_t with ``predict_change``);
- **the rollout's LSTM as explicit cell math**, one ``addmm`` per layer and step for the input term and
  one for the recurrent term, gate order i, f, g, o as in ``nn.LSTM``; all four gates go through one
  ``sigmoid`` (the g rows scaled by 2, exact, and ``tanh(z) = 2 sigmoid(2z) - 1``);
- weights stored transposed and contiguous, (in, out), so each layer is one ``torch.addmm``.

For a whole sequence (the PB update's buffer) the LSTM stays the network's own ``nn.LSTM`` call (oneDNN), its
parameters detached (:meth:`FoldedTTNPB.sequence_hidden`).

**Compiled kernels.** For a float32 network (:attr:`FoldedTTNPB.compiled`) the two hot paths of a control
step run as compiled loops instead of PyTorch operations (:mod:`ttnpb.model.kernels`, numba): the
planner's rollout with its written-out backward (:meth:`FoldedTTNPB.rollout_from` without a gradient to
the start), and the PB update's buffer loss with its gradient to p
(:meth:`FoldedTTNPB.buffer_loss_function`). They compute the same function, to float32 round-off; the
PyTorch code below stays for the other cases (float64 networks, gradients to the start, the LSTM state).

**The planner's gradient is written out.** When only the inputs u need a gradient,
:meth:`FoldedTTNPB.rollout_from` is one autograd node (``_Rollout``): its forward keeps, per step, the
tanh outputs of every layer and the LSTM gates' factors; its backward (:meth:`FoldedTTNPB._backward`)
runs the steps in reverse with one product per layer. With a gradient to a tensor of the start (p, F_t,
the state) or with ``return_state`` the same operations are recorded by autograd instead.
tests/test_folded.py proves predictions and gradients equal to the reference's to round-off, and
tests/test_kernels.py the compiled kernels equal to the PyTorch code.

The folded weights are detached copies in the network's dtype (folded in float64); gradients flow to the
inputs (u, p, F), never to the weights. :meth:`FoldedTTNPB.refresh` (called once per control step by its
users) rebuilds the copies if any parameter or buffer of the network was written to since, detected by
the tensors' version counters and data pointers. Timings: ``docs/method.md`` (The gradient MPC) and
``benchmarks/bench_control_step.py``.

Shapes: B batch (Bc: the batch of a start, 1 or B, broadcast over B), H horizon, U LSTM units (100),
E the first layer's width (300), N_x the width of x_t (3, or 5 with ``position_features``
"xyz+orientation", see :mod:`ttnpb.model.features`). Forces [sensor unit], positions x_t (N_x) in raw
units ([mm], [deg]), inputs u in raw units.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from itertools import chain

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from ttnpb.model import kernels
from ttnpb.model.network import TTNPB, LSTMState

_tanh_backward = torch.ops.aten.tanh_backward  # (grad, tanh(z)) -> grad (1 - tanh(z)^2)
_sigmoid_backward = torch.ops.aten.sigmoid_backward  # (grad, sigmoid(z)) -> grad s (1 - s)


@dataclass(frozen=True)
class RolloutStart:
    """What all rollouts of one plan share (computed once by :meth:`FoldedTTNPB.start`)."""

    forces: torch.Tensor  # (Bc, 72) F_t [sensor unit]
    forces_term: torch.Tensor  # (Bc, E) W_F F_t: step 0's force term of the first layer
    held_term: torch.Tensor  # (Bc, 1 or H, E): W_x x + W_p p + b (+ W_u offset), the first layer without F, u
    input_weight: torch.Tensor  # (3, E) W_u, or W_u diag(scale) for inputs given as u = scale v + offset
    recurrent: tuple[torch.Tensor, ...]  # per LSTM layer (Bc, 4U): h_t W_hh + b_ih + b_hh of step 0
    cells: tuple[torch.Tensor, ...]  # per LSTM layer (Bc, U): the cell state c_t
    first_back: torch.Tensor  # (E, 72 + 3) [W_F | input_weight]^T: the first layer's backward to F and u

    @cached_property
    def arrays(self) -> dict[str, np.ndarray]:
        """The start as the compiled rollout takes it (:mod:`ttnpb.model.kernels`): C-contiguous numpy
        arrays, the recurrent terms and cells stacked per layer, (L, Bc, 4U) and (L, Bc, U); built once per
        plan."""
        tensors = {"held": self.held_term, "start_forces": self.forces, "forces_term": self.forces_term,
                   "input_weight": self.input_weight, "recurrent": torch.stack(self.recurrent),
                   "cells": torch.stack(self.cells), "back_first": self.first_back}
        return {name: np.ascontiguousarray(t.detach().numpy()) for name, t in tensors.items()}


BufferLoss = Callable[..., tuple[torch.Tensor | None, torch.Tensor]]  # p (1, 2) -> loss (), dL/dp (1, 2)


def _numpy_views(**tensors: torch.Tensor | list[torch.Tensor]) -> dict:
    """Each tensor as a numpy view of its data, each list of tensors as a tuple of them."""
    return {name: tuple(t.numpy() for t in value) if isinstance(value, list) else value.numpy()
            for name, value in tensors.items()}


def storage_signature(tensors: list[torch.Tensor]) -> tuple[tuple[int, int], ...]:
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
    plan shares and the part that depends on u. ``compiled=False``: never the compiled kernels (the
    PyTorch code alone, which tests and benchmarks compare them with).
    """

    def __init__(self, network: TTNPB, compiled: bool = True) -> None:
        self.network = network
        self._compile = compiled  # False: the PyTorch code only (tests and benchmarks compare)
        self._tensors: list[torch.Tensor] = []
        self._signature: tuple[tuple[int, int], ...] = ()
        self.rebuild()

    # -- building ---------------------------------------------------------------------------------------
    def refresh(self) -> bool:
        """Rebuild the folded weights if a parameter or buffer of the network was written to since they were
        built; returns whether it did. A parameter or buffer *replaced* by a new tensor object
        (``module.weight = nn.Parameter(...)``) is not seen: call :meth:`rebuild`."""
        if storage_signature(self._tensors) == self._signature:
            return False
        self.rebuild()
        return True

    def rebuild(self) -> None:
        """Fold the network's current weights and normaliser (see the module docstring)."""
        self._tensors = list(chain(self.network.parameters(), self.network.buffers()))
        self._build()
        self._signature = storage_signature(self._tensors)

    @torch.no_grad()
    def _build(self) -> None:
        net, c = self.network, self.network.config
        norm = net.normalizer
        dtype = next(net.parameters()).dtype
        self.predict_change = c.predict_change
        self._minus_one = torch.tensor(-1.0, dtype=dtype)

        def fold(t: torch.Tensor) -> torch.Tensor:  # float64 folding, one rounding to the network's dtype
            return t.to(dtype).contiguous()

        def f64(t: torch.Tensor) -> torch.Tensor:
            return t.detach().to(torch.float64)

        encoder, decoder = _linear_layers(net.encoder), _linear_layers(net.decoder)
        if net.lstm.proj_size or net.lstm.bidirectional or not net.lstm.bias or not net.lstm.batch_first:
            raise TypeError("FoldedTTNPB: expected a batch-first, biased, one-directional nn.LSTM")

        # first Linear: columns [F | x | u | p] of the (E, 72 + N_x + 3 + 2) weight, normaliser folded in
        weight, bias = f64(encoder[0].weight), f64(encoder[0].bias)  # (E, 77 + N_x), (E,)
        w_force, w_position, w_input, w_pb = torch.split(weight, [c.n_force, c.x_width, c.n_input,
                                                                  c.n_pb], dim=1)
        folded_bias = bias.clone()
        blocks = []
        for w, name in ((w_force, "force"), (w_position, "position"), (w_input, "input")):
            mean, std = f64(getattr(norm, f"{name}_mean")), f64(getattr(norm, f"{name}_std"))
            blocks.append(fold((w / std).T))  # (n, E): acts on raw values
            folded_bias -= w @ (mean / std)
        self.w_force, self.w_position, self.w_input = blocks  # (72, E), (N_x, E), (3, E)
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

        # the nn.LSTM's own parameters, detached (views, not copies), in its order, for sequence_hidden
        self._lstm_parameters = [getattr(lstm, f"{name}_l{k}").detach() for k in range(lstm.num_layers)
                                 for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")]

        # decoder: tanh after every Linear but the last; the last one de-normalises its output
        self.decoder = [(fold(f64(m.weight).T), fold(f64(m.bias))) for m in decoder[:-1]]
        name = "change" if c.predict_change else "force"
        scale, offset = f64(getattr(norm, f"{name}_std")), f64(getattr(norm, f"{name}_mean"))  # (72,)
        self.w_out = fold(f64(decoder[-1].weight).T * scale)  # (U_dec, 72)
        self.b_out = fold(f64(decoder[-1].bias) * scale + offset)  # (72,)

        # the same weights as (out, in) matrices for the analytic backward of rollout_from (row-vector
        # gradients times W^T without a transposed view, which MKL runs slower at these sizes)
        self._back_encoder = [fold(f64(m.weight)) for m in encoder[1:]]  # (out, in)
        self._back_decoder = [fold(f64(m.weight)) for m in decoder[:-1]]  # (out, in)
        self._back_out = fold(f64(decoder[-1].weight) * scale[:, None])  # (72, U_dec)
        # per LSTM layer [W_ih | W_hh] (4U, in + U): a gate gradient (B, 4U) times it gives the gradients
        # of the layer's input and of the previous h in one product. The g rows are scaled by 4: 2 for the
        # doubled pre-activation, 2 for d(2 s - 1)/ds, so the backward leaves both factors out (exact)
        back_scale = gate_scale * gate_scale
        self._back_lstm = [
            fold(torch.cat([f64(getattr(lstm, f"weight_ih_l{k}")), f64(getattr(lstm, f"weight_hh_l{k}"))],
                           dim=1) * back_scale[:, None])
            for k in range(lstm.num_layers)
        ]
        self._back_lstm_input = [w[:, : w.shape[1] - units].contiguous() for w in self._back_lstm]  # (4U, in)

        # the same weights as numpy views (no copies) for the compiled kernels: float32 networks with at
        # least two encoder layers and one hidden decoder layer (numba takes no empty tuples); else None
        self._arrays: dict | None = None
        if self._compile and dtype == torch.float32 and self.encoder and self.decoder:
            self._back_lstm_recurrent = [w[:, w.shape[1] - units :].contiguous() for w in self._back_lstm]
            self._arrays = _numpy_views(
                encoder_w=[w for w, _ in self.encoder], encoder_b=[b for _, b in self.encoder],
                lstm_ih=[w for w, _, _ in self.lstm], lstm_hh=[w for _, w, _ in self.lstm],
                lstm_b=[b for _, _, b in self.lstm],
                decoder_w=[w for w, _ in self.decoder], decoder_b=[b for _, b in self.decoder],
                back_encoder=self._back_encoder, back_lstm=self._back_lstm,
                back_lstm_input=self._back_lstm_input, back_lstm_recurrent=self._back_lstm_recurrent,
                back_decoder=self._back_decoder,
                w_out=self.w_out, b_out=self.b_out, w_force=self.w_force, w_pb=self.w_pb,
                back_out=self._back_out)

    @property
    def compiled(self) -> bool:
        """Whether the planner's rollout and the PB update's loss run as compiled kernels
        (:mod:`ttnpb.model.kernels`): float32 networks with at least two encoder layers and a hidden decoder
        layer, unless made with ``compiled=False``; else the PyTorch code here."""
        return self._arrays is not None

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

    def encode(self, pre_activation: torch.Tensor, outputs: list[torch.Tensor] | None = None) -> torch.Tensor:
        """From the first layer's pre-activation to the LSTM input. (B, E) -> (B, 100). With ``outputs``,
        every tanh output is appended to it (what :meth:`encode_backward` needs)."""
        out = torch.tanh(pre_activation)
        if outputs is not None:
            outputs.append(out)
        for w, b in self.encoder:
            out = torch.tanh(torch.addmm(b, out, w))
            if outputs is not None:
                outputs.append(out)
        return out

    def decode(self, hidden: torch.Tensor, forces: torch.Tensor,
               outputs: list[torch.Tensor] | None = None) -> torch.Tensor:
        """From the LSTM output to F_{t+1} [sensor unit]. (B, U), (B, 72) F_t -> (B, 72). With ``outputs``,
        every tanh output is appended to it (what :meth:`decode_backward` needs)."""
        for w, b in self.decoder:
            hidden = torch.tanh(torch.addmm(b, hidden, w))
            if outputs is not None:
                outputs.append(hidden)
        out = torch.addmm(self.b_out, hidden, self.w_out)  # (B, 72) change or force, de-normalised
        return out + forces if self.predict_change else out

    def sequence_hidden(self, encoded: torch.Tensor) -> torch.Tensor:
        """The network's ``nn.LSTM`` over whole sequences from the zero state: (B, N, 100) LSTM inputs ->
        (B, N, U) outputs h. The same oneDNN call as the module's, with its parameters detached: autograd
        records the gradient to ``encoded`` only (the PB update asks for no weight gradient), and the module's
        Python-side checks are skipped (timings: benchmarks/README.md, Control step)."""
        lstm = self.network.lstm
        zeros = encoded.new_zeros(lstm.num_layers, encoded.shape[0], lstm.hidden_size)  # (layers, B, U)
        hidden, _, _ = torch.ops.aten.lstm.input(encoded, [zeros, zeros], self._lstm_parameters, True,
                                                 lstm.num_layers, 0.0, False, False, True)
        return hidden

    def buffer_loss_function(self, fixed: torch.Tensor, forces: torch.Tensor, targets: torch.Tensor,
                             std: torch.Tensor) -> BufferLoss | None:
        """The PB update's buffer loss and gradient as one compiled call
        (:func:`ttnpb.model.kernels.buffer_loss_and_grad`), for the buffer's first-layer term without p
        ``fixed`` (N, E), forces (N, 72) F_t, targets (N, 72) F_{t+1} and the forces' std (72,): a function
        of p (1, 2) giving (loss (), dL/dp (1, 2)), with ``with_loss=False`` (None, dL/dp). None where the
        kernels do not apply (:attr:`compiled`)."""
        if not self._uses_kernels(fixed):
            return None
        w = self._arrays
        arrays = [np.ascontiguousarray(t.detach().numpy()) for t in (fixed, forces, targets)]
        inverse_std = (1.0 / std.detach().to(torch.float32)).numpy()

        def loss_and_grad(pb: torch.Tensor, with_loss: bool = True
                          ) -> tuple[torch.Tensor | None, torch.Tensor]:  # (1, 2) -> (), (1, 2)
            loss, grad = kernels.buffer_loss_and_grad(
                arrays[0], pb.detach().reshape(-1).numpy(), w["w_pb"], w["encoder_w"], w["encoder_b"],
                w["lstm_ih"], w["lstm_hh"], w["lstm_b"], w["decoder_w"], w["decoder_b"], w["w_out"],
                w["b_out"], self.predict_change, arrays[1], arrays[2], inverse_std, w["back_encoder"],
                w["back_lstm_input"], w["back_lstm_recurrent"], w["back_decoder"], w["back_out"])
            return (torch.tensor(loss) if with_loss else None), torch.from_numpy(grad).reshape(1, -1)

        return loss_and_grad

    def newest_errors(self, fixed: torch.Tensor, pbs: torch.Tensor, newest_forces: torch.Tensor,
                      newest_target: torch.Tensor, std: torch.Tensor) -> torch.Tensor | None:
        """The change detector's error of the newest transition for each PB as one compiled call
        (:func:`ttnpb.model.kernels.newest_errors`): the first-layer term without p ``fixed`` (N, E) of the
        newest N transitions, pbs (K, 2), the newest F_t (72,) and F_{t+1} (72,), the forces' std (72,) ->
        (K,) the mean of ((F̂_{t+1} - F_{t+1}) / s)² from the zero LSTM state at the first of the N. None
        where the kernels do not apply (:attr:`compiled`)."""
        if not self._uses_kernels(fixed):
            return None
        w = self._arrays
        fixed_array, pb_array, forces_array, target_array = (
            np.ascontiguousarray(t.detach().to(torch.float32).numpy())
            for t in (fixed, pbs, newest_forces, newest_target))
        inverse_std = (1.0 / std.detach().to(torch.float32)).numpy()
        errors = kernels.newest_errors(
            fixed_array, pb_array, w["w_pb"], w["encoder_w"], w["encoder_b"], w["lstm_ih"], w["lstm_hh"],
            w["lstm_b"], w["decoder_w"], w["decoder_b"], w["w_out"], w["b_out"], self.predict_change,
            forces_array, target_array, inverse_std)
        return torch.from_numpy(errors)

    def encode_backward(self, grad: torch.Tensor, outputs: list[torch.Tensor]) -> torch.Tensor:
        """dL/d(the first layer's pre-activation) (B, E) from dL/d(the LSTM input) (B, 100), ``outputs``
        those :meth:`encode` kept. The weights are constants."""
        for w, out in zip(reversed(self._back_encoder), reversed(outputs[1:]), strict=True):
            grad = _tanh_backward(grad, out).mm(w)  # through tanh, then the Linear: (B, in)
        return _tanh_backward(grad, outputs[0])

    def decode_backward(self, grad: torch.Tensor, outputs: list[torch.Tensor]) -> torch.Tensor:
        """dL/d(the LSTM output) (B, U) from dL/dF_{t+1} (B, 72) (the direct path only, not through F_t),
        ``outputs`` those :meth:`decode` kept. The weights are constants."""
        grad = grad.mm(self._back_out)  # (B, last decoder width)
        for w, out in zip(reversed(self._back_decoder), reversed(outputs), strict=True):
            grad = _tanh_backward(grad, out).mm(w)  # through tanh, then the Linear: (B, in)
        return grad

    # -- one step and the rollout ------------------------------------------------------------------------
    def start(self, forces: torch.Tensor, position: torch.Tensor, pb: torch.Tensor,
              state: LSTMState | None = None, input_scale: torch.Tensor | None = None,
              input_offset: torch.Tensor | None = None) -> RolloutStart:
        """The part of a rollout that does not depend on u: forces (Bc, 72) F_t; position (Bc, N_x) x held
        over the horizon, or (Bc, H, N_x) one x per step; pb (Bc, 2); state each (layers, Bc, U) (None: zero).

        ``input_scale``, ``input_offset`` (3,): the inputs given to :meth:`rollout_from` are v with
        u = input_scale ⊙ v + input_offset (the planner's [-1, 1]-scaled u); the affine map is folded into
        W_u and the held term. None: the inputs are u in raw units."""
        if state is None:
            state = tuple(t.to(self.w_force.dtype) for t in self.network.initial_state(forces.shape[0]))
        h, c = state  # each (layers, Bc, U)
        held = self.pb_term(pb) + self.b_first  # (Bc, E)
        input_weight = self.w_input  # (3, E)
        if input_offset is not None:
            held = held + input_offset.to(held.dtype).reshape(1, -1) @ input_weight  # (Bc, E)
        if input_scale is not None:
            input_weight = input_weight * input_scale.to(held.dtype)[:, None]  # (3, E)
        if position.dim() == 2:
            held = torch.addmm(held, position, self.w_position)[:, None]  # (Bc, 1, E)
        else:
            held = (position @ self.w_position) + held[:, None]  # (Bc, H, E)
        recurrent = tuple(torch.addmm(b, h[k], w_hh) for k, (_, w_hh, b) in enumerate(self.lstm))  # (Bc, 4U)
        first_back = torch.cat([self.w_force, input_weight.detach()], dim=0).T.contiguous()  # (E, 75)
        return RolloutStart(forces=forces, forces_term=forces @ self.w_force, held_term=held,
                            input_weight=input_weight, recurrent=recurrent, cells=tuple(c.unbind(0)),
                            first_back=first_back)

    def rollout_from(self, start: RolloutStart, inputs: torch.Tensor,
                     return_state: bool = False) -> tuple[torch.Tensor, LSTMState | None]:
        """Roll out on the model's own predictions from ``start`` with inputs (B, H, 3) u_t..u_{t+H-1};
        returns (B, H, 72) F_{t+1}..F_{t+H} and, with ``return_state``, the LSTM state after the last step.

        Three ways to the same numbers: without a gradient to compute, the plain forward; with a gradient
        to ``inputs`` only (the planner's case), one autograd node whose forward records nothing and whose
        backward is written out (:class:`_Rollout`); in both, the compiled kernels where :attr:`compiled`
        (:mod:`ttnpb.model.kernels`), else :meth:`_forward` and :meth:`_backward` in inference mode. With a
        gradient to a tensor of ``start`` (p, F_t, the state) or with ``return_state``, autograd through
        :meth:`_forward`'s operations."""
        start_grad = any(t.requires_grad for t in (start.forces, start.held_term, start.input_weight,
                                                    *start.recurrent, *start.cells))
        if not torch.is_grad_enabled() or not (inputs.requires_grad or start_grad):
            if self._uses_kernels(inputs) and not return_state:
                return torch.from_numpy(self._compiled_forward(start, inputs)[0]), None
            with torch.inference_mode():
                predictions, hidden, cells, _ = self._forward(start, inputs, return_state, False)
        elif start_grad or return_state:  # autograd records the same operations
            predictions, hidden, cells, _ = self._forward(start, inputs, return_state, False)
        else:
            return _Rollout.apply(inputs, self, start), None
        # stacked outside inference mode: the results are ordinary tensors
        state = (torch.stack(hidden), torch.stack(cells)) if return_state else None  # (layers, B, U)
        return torch.stack(predictions, dim=1), state  # (B, H, 72)

    def _uses_kernels(self, inputs: torch.Tensor) -> bool:
        return self._arrays is not None and inputs.dtype == torch.float32

    def _compiled_forward(self, start: RolloutStart, inputs: torch.Tensor) -> tuple[np.ndarray, tuple]:
        """:meth:`_forward` as one compiled call (:func:`ttnpb.model.kernels.rollout_forward`): the
        predictions (B, H, 72) and the caches :meth:`_compiled_backward` takes."""
        w, s = self._arrays, start.arrays
        u = np.ascontiguousarray(inputs.detach().numpy())  # (B, H, 3)
        start_batch, n_input = s["start_forces"].shape[0], s["input_weight"].shape[0]
        held_steps = s["held"].shape[1]
        if (u.ndim != 3 or start_batch not in (1, u.shape[0]) or u.shape[2] != n_input
                or held_steps not in (1, u.shape[1])):
            raise ValueError(f"FoldedTTNPB.rollout_from: inputs of shape {tuple(u.shape)} do not fit the "
                             f"start (batch {start_batch}, {n_input} inputs, positions for {held_steps} "
                             "steps)")
        batch, horizon = u.shape[:2]
        units, n_layers = self.lstm[0][1].shape[0], len(self.lstm)
        predictions = np.empty((batch, horizon, self.w_force.shape[0]), np.float32)
        encoder_widths = (self.w_force.shape[1], *(weight.shape[1] for weight in w["encoder_w"]))
        caches = (tuple(np.empty((horizon, batch, n), np.float32) for n in encoder_widths),
                  np.empty((n_layers, horizon, batch, 4 * units), np.float32),
                  np.empty((n_layers, horizon, batch, units), np.float32),
                  np.empty((n_layers, horizon, batch, units), np.float32),
                  tuple(np.empty((horizon, batch, weight.shape[1]), np.float32)
                        for weight in w["decoder_w"]))
        kernels.rollout_forward(u, s["input_weight"], s["held"], s["start_forces"], s["forces_term"],
                                w["w_force"], w["encoder_w"], w["encoder_b"], w["lstm_ih"], w["lstm_hh"],
                                w["lstm_b"], s["recurrent"], s["cells"], w["decoder_w"], w["decoder_b"],
                                w["w_out"], w["b_out"], self.predict_change, predictions, *caches)
        return predictions, caches

    def _compiled_backward(self, start: RolloutStart, caches: tuple, grad: torch.Tensor, rows: list[int]
                           ) -> torch.Tensor:
        """dL/du (R, H, 3) of the batch rows ``rows`` from dL/dF of their predictions (R, H, 72), through
        :func:`ttnpb.model.kernels.rollout_backward` on the caches of :meth:`_compiled_forward`."""
        w = self._arrays
        grad_rows = np.ascontiguousarray(grad.numpy(), dtype=np.float32)  # (R, H, 72)
        grad_inputs = np.empty((len(rows), grad_rows.shape[1], start.input_weight.shape[0]), np.float32)
        kernels.rollout_backward(grad_rows, np.asarray(rows, np.int64), start.arrays["back_first"],
                                 w["back_encoder"], w["back_lstm"], w["back_decoder"], w["back_out"],
                                 self.predict_change, *caches, grad_inputs)
        return torch.from_numpy(grad_inputs)

    def _forward(self, start: RolloutStart, inputs: torch.Tensor, return_state: bool, keep: bool
                 ) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor], list]:
        """The rollout's forward: per step the prediction (B, 72); the last step's h and c per layer (B, U).
        With ``keep``, per step also what :meth:`_backward` needs (see there)."""
        # the first layer without F: W_u u_k + W_x x_k + W_p p + b, H x (B, E)
        first = (inputs @ start.input_weight + start.held_term).unbind(1)
        horizon = len(first)
        forces, recurrent, cells = start.forces, list(start.recurrent), list(start.cells)
        hidden: list[torch.Tensor] = []
        predictions, cache = [], []
        for k in range(horizon):
            # the first layer's pre-activation (B, E): step 0's force term was computed once per plan
            pre = first[0] + start.forces_term if k == 0 else torch.addmm(first[k], forces, self.w_force)
            encoder_out: list[torch.Tensor] = []
            out = self.encode(pre, encoder_out if keep else None)  # (B, 100)
            hidden, lstm_cache = [], []
            for layer, (w_ih, w_hh, b) in enumerate(self.lstm):
                out, cells[layer] = self._cell(torch.addmm(recurrent[layer], out, w_ih), cells[layer],
                                               lstm_cache if keep else None)  # (B, U) h, c
                hidden.append(out)
                if k < horizon - 1 or return_state:  # the next step's recurrent term
                    recurrent[layer] = torch.addmm(b, out, w_hh)  # (B, 4U)
            decoder_out: list[torch.Tensor] = []
            forces = self.decode(out, forces, decoder_out if keep else None)  # (B, 72) F_{t+k+1}
            predictions.append(forces)
            if keep:
                cache.append((encoder_out, lstm_cache, decoder_out))
        return predictions, hidden, cells, cache

    def _cell(self, pre_activation: torch.Tensor, cell: torch.Tensor, cache: list | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """One LSTM cell: the gates' pre-activation (B, 4U) (the g rows doubled, see the module docstring)
        and c (B, U) -> h, c' (B, U). With ``cache``, appends what :meth:`_backward` needs of it: the gates'
        factors (B, 4U), dh/dc' (B, U) and f (B, U)."""
        units = cell.shape[-1]
        gates = torch.sigmoid(pre_activation)  # (B, 4U)
        i, f, g, o = gates.view(-1, 4, units).unbind(1)  # each (B, U); g = sigmoid(2 z_g)
        if cache is None:  # c' = f c + i tanh(z_g) = f c - i + 2 i g (tanh(z_g) = 2 g - 1)
            cell_next = torch.addcmul(f * cell - i, i, g, value=2.0)  # (B, U)
            return o * torch.tanh(cell_next), cell_next
        tanh_g = torch.add(self._minus_one, g, alpha=2.0)  # (no Python-scalar tensor)
        cell_next = torch.addcmul(f * cell, i, tanh_g)  # (B, U)
        tanh_c = torch.tanh(cell_next)
        # the gates' pre-activation gradient is (dc' dc' dc' dh) * factors: with c' = f c + i tanh_g and
        # h = o tanh(c'), d(i f g o)/dz = s (1 - s) (g's 2 2 in W)
        factors = _sigmoid_backward(torch.cat((tanh_g, cell.expand_as(i), i, tanh_c), 1), gates)  # (B, 4U)
        cache.append((factors, _tanh_backward(o, tanh_c), f))  # dc'/dh = o (1 - tanh² c')
        return o * tanh_c, cell_next

    def advance(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
                state: LSTMState) -> LSTMState:
        """The LSTM state after one step, without the prediction (what the planner's state needs of a real
        transition): forces (B, 72) F_t, position (B, N_x), inputs (B, 3), pb (B, 2), state each
        (layers, B, U) -> each (layers, B, U). :meth:`step`'s state, without running the decoder."""
        h, c = state  # each (layers, B, U)
        # the first layer's terms summed in the order of :meth:`start` + :meth:`rollout_from`, so that the
        # state is that of :meth:`step` to the last bit
        held = torch.addmm(self.pb_term(pb) + self.b_first, position, self.w_position)  # (B, E)
        pre = (inputs @ self.w_input + held) + forces @ self.w_force  # (B, E)
        out = self.encode(pre)  # (B, 100)
        hidden, cells = [], []
        for layer, (w_ih, w_hh, b) in enumerate(self.lstm):
            out, cell = self._cell(torch.addmm(torch.addmm(b, h[layer], w_hh), out, w_ih), c[layer])
            hidden.append(out)
            cells.append(cell)
        return torch.stack(hidden), torch.stack(cells)

    def _backward(self, start: RolloutStart, cache: list, grad: torch.Tensor) -> list[torch.Tensor]:
        """dL/du_k, H x (B, 3), from dL/dF (B, H, 72) of the predictions: the reverse of :meth:`_forward`
        step by step, the weights and ``start`` constants. ``cache`` per step: the encoder's tanh outputs
        (B, E), (B, 200), (B, 100); per LSTM layer the gates' factors (B, 4U), dh/dc' o (1 - tanh² c')
        (B, U) and f (B, U); the decoder's tanh outputs (B, 100), (B, 200), (B, 300).
        tests/test_folded.py proves it equal to autograd's gradient through :meth:`TTNPB.rollout`."""
        horizon, units = grad.shape[1], self.lstm[0][1].shape[0]
        n_force = self.w_force.shape[0]
        grads = grad.unbind(1)  # H x (B, 72)
        grad_inputs = []
        grad_force = None  # dL/dF_{t+k+1} through step k + 1 (its first layer and the residual), (B, 72)
        grad_h: list[torch.Tensor | None] = [None] * len(self.lstm)  # through step k + 1's recurrent term
        grad_c: list[torch.Tensor | None] = [None] * len(self.lstm)  # through step k + 1's f c
        for k in reversed(range(horizon)):
            encoder_out, lstm_cache, decoder_out = cache[k]
            g_force = grads[k] if grad_force is None else grads[k] + grad_force  # (B, 72) dL/dF_{t+k+1}
            g = self.decode_backward(g_force, decoder_out)  # (B, U) dL/dh of the top LSTM layer
            for layer in reversed(range(len(self.lstm))):  # g: dL/dh of this layer (B, U)
                factors, dc_dh, f = lstm_cache[layer]
                if grad_h[layer] is not None:  # plus through step k + 1's recurrent term
                    g = g + grad_h[layer]
                # dL/dc' (B, U): through h, plus through step k + 1's f c
                g_c = g * dc_dh if grad_c[layer] is None else torch.addcmul(grad_c[layer], g, dc_dh)
                g_gates = torch.cat((g_c, g_c, g_c, g), 1).mul_(factors)  # (B, 4U) dL/dz
                if k > 0:
                    both = g_gates.mm(self._back_lstm[layer])  # (B, in + U): [dL/d input | dL/dh_prev]
                    grad_h[layer], grad_c[layer] = both[:, -units:], g_c * f
                    g = both[:, :-units]  # (B, in) dL/d(the layer's input)
                else:  # the state before step 0 is a constant: the input's gradient only
                    g = g_gates.mm(self._back_lstm_input[layer])  # (B, in)
            both = self.encode_backward(g, encoder_out).mm(start.first_back)  # (B, 72 + 3)
            grad_inputs.append(both[:, n_force:])  # (B, 3) dL/du_k
            if k > 0:  # F_{t+k} of step k is the prediction of step k - 1 (F_t is a constant)
                grad_force = both[:, :n_force] + g_force if self.predict_change else both[:, :n_force]
        return grad_inputs[::-1]

    def rollout(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
                state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """:meth:`TTNPB.rollout`'s signature and result: forces (B, 72), position (B, H, N_x) or (B, N_x)
        held, inputs (B, H, 3), pb (B, 2). Returns (B, H, 72) and the LSTM state after the last step."""
        predictions, state = self.rollout_from(self.start(forces, position, pb, state), inputs,
                                               return_state=True)
        assert state is not None
        return predictions, state

    def step(self, forces: torch.Tensor, position: torch.Tensor, inputs: torch.Tensor, pb: torch.Tensor,
             state: LSTMState | None = None) -> tuple[torch.Tensor, LSTMState]:
        """One step: forces (B, 72) F_t, position (B, N_x), inputs (B, 3), pb (B, 2) -> (B, 72) F_{t+1} and
        the LSTM state after it (each (layers, B, U))."""
        predictions, state = self.rollout(forces, position, inputs[:, None], pb, state)
        return predictions[:, 0], state


class _Rollout(torch.autograd.Function):
    """:meth:`FoldedTTNPB.rollout_from` as one autograd node: the forward without recording, the backward
    written out (compiled where :attr:`FoldedTTNPB.compiled`, else :meth:`FoldedTTNPB._backward`);
    gradients to the inputs only. The PyTorch forms run in inference mode inside (cheaper per op); their
    results are stacked outside it, so they are ordinary tensors."""

    @staticmethod
    def forward(ctx, inputs: torch.Tensor, model: FoldedTTNPB, start: RolloutStart) -> torch.Tensor:
        ctx.model, ctx.start = model, start
        if model._uses_kernels(inputs):
            predictions, ctx.cache = model._compiled_forward(start, inputs)
            ctx.compiled = True
            return torch.from_numpy(predictions)  # (B, H, 72)
        with torch.inference_mode():
            predictions, _, _, cache = model._forward(start, inputs, False, True)
        ctx.cache, ctx.compiled = cache, False
        return torch.stack(predictions, dim=1)  # (B, H, 72)

    @staticmethod
    @once_differentiable  # a second derivative through it is refused (not written out)
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        batch, horizon = grad.shape[:2]
        # rows with a zero output gradient have a zero input gradient (a row's backward depends on its own
        # row only): the planner backpropagates the kept candidate alone
        rows = grad.flatten(1).any(1).nonzero()[:, 0].tolist() if batch > 1 else [0]
        if not rows:
            return grad.new_zeros(batch, horizon, ctx.start.input_weight.shape[0]), None, None
        if ctx.compiled:  # each row on its own
            grad_rows = ctx.model._compiled_backward(ctx.start, ctx.cache, grad[rows], rows)  # (R, H, 3)
        else:  # one row alone, or all rows in one batch
            if len(rows) > 1 or batch == 1:
                cache, rows = ctx.cache, list(range(batch))
            else:
                cache, grad = _rows(ctx.cache, rows[0]), grad[rows[0] : rows[0] + 1]
            with torch.inference_mode():
                grad_inputs = ctx.model._backward(ctx.start, cache, grad)  # H x (R, 3)
            grad_rows = torch.stack(grad_inputs, dim=1)  # (R, H, 3)
        if len(rows) == batch:
            return grad_rows, None, None
        result = grad.new_zeros(batch, horizon, grad_rows.shape[2])  # (B, H, 3)
        result[rows] = grad_rows
        return result, None, None


def _rows(cache, row: int):
    """The cache of :meth:`FoldedTTNPB._forward` for batch row ``row`` alone (nested lists and tuples of
    (B, ...) tensors)."""
    if isinstance(cache, torch.Tensor):
        return cache[row : row + 1]
    return type(cache)(_rows(item, row) for item in cache)

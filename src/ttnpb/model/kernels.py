"""Compiled kernels (numba) for the parts of a control step that PyTorch runs as many tiny operations:
the planner's rollout with its written-out gradient to u, the PB update's buffer loss with its gradient
to p, the change detector's prediction of the newest transition, and the PB encoder's MLPs.

Why: in a control step the batch is 1-4 and the layers 100-400 wide, so each PyTorch operation costs its
fixed dispatch (1-5 µs) more than its arithmetic, and a rollout of 4 steps with its backward is ~600 of
them. Here one call runs a whole rollout, its backward, one epoch of the PB update, or the detector's
prediction for all its PBs as plain loops,
compiled by numba at the first call and cached on disk (``__pycache__`` next to this file; the times in
benchmarks/README.md), so what is left is the arithmetic. The functions compute the
same function as :class:`~ttnpb.model.folded.FoldedTTNPB`'s PyTorch code, to float32 round-off
(tests/test_kernels.py; timings in benchmarks/README.md, Control step).

Conventions (all float32, C-contiguous):

- products ``x (M, K) @ w (K, N)`` are axpys over w's rows (``_add_product``), which LLVM vectorises over
  N; for the backward, a gradient row times a weight stored (out, in) is the same loop;
- sigmoid(z) = 1 / (1 + exp(-z)) with exp written out (``_exp_into``: 2^n e^r, |r| <= ln 2 / 2, e^r by
  its Taylor polynomial to degree 7, truncation error below 1e-8), so that it vectorises;
  tanh(z) = 2 sigmoid(2z) - 1;
- the LSTM's gate order is i, f, g, o with the g rows of every weight and bias doubled (``FoldedTTNPB``'s
  layout), so all four gates go through one sigmoid and tanh(z_g) = 2 g - 1;
- what a backward needs of an LSTM step (its "cache"): the gates after the sigmoid (B, 4U), the cell state
  before the step (B, U) and tanh of the cell state after it (B, U).

Shapes: B batch, Bc the batch of a rollout's start (1 or B, broadcast), H horizon, E the first layer's width,
U LSTM units, L LSTM layers, N a sequence's length.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numba import njit

_OPTIONS = {"error_model": "numpy", "boundscheck": False}


def _compiled(function):
    """``numba.njit`` with its on-disk cache. Where numba finds no writable place for the cache (next to
    the source, or the user's cache directory: a read-only install without a home, say) it refuses to
    cache at decoration; the kernel is then compiled in each process that calls it instead."""
    try:
        return njit(cache=True, **_OPTIONS)(function)
    except RuntimeError:  # numba's "cannot cache function ...: no locator available"
        return njit(cache=False, **_OPTIONS)(function)


_PREPARED: set[str] = set()  # the users whose kernels :func:`prepare_once` has loaded in this process


def prepare_once(user: str, prepare: Callable[[], None]) -> bool:
    """Run ``prepare``, a throwaway call of the kernels that ``user`` (e.g. ``"planner"``) calls, the first
    time ``user`` asks in this process; returns whether it ran. The first call of a kernel in a process
    loads it from numba's on-disk cache (about a second, holding the GIL) or compiles it; a caller that
    must not stall once the arm moves (a hardware watchdog checks every control step) pays that here,
    before. The kernels are the process's, so once per user is enough."""
    if user in _PREPARED:
        return False
    prepare()
    _PREPARED.add(user)
    return True


_LOG2E = np.float32(1.4426950408889634)
_LN2 = np.float32(0.6931471805599453)
_EXP_LIMIT = np.float32(87.0)  # e^87 ~ 6e37 < float32's largest; beyond it sigmoid is 0 or 1 anyway
_ONE = np.float32(1.0)
_TWO = np.float32(2.0)
_HALF = np.float32(0.5)


# -- elementwise ---------------------------------------------------------------------------------------------
@_compiled
def _exp_into(values: np.ndarray, out: np.ndarray, exponent_bits: np.ndarray) -> None:
    """out = exp(values) for 1-D float32 arrays, values clamped to ±87: exp(x) = 2^n e^r with n the nearest
    integer to x / ln 2 and e^r (|r| <= ln 2 / 2) by Horner's scheme on 1/k!, k = 0..7; 2^n built from its
    float32 bits in ``exponent_bits`` (int32, same length). Two plain loops, both vectorised by LLVM (a
    library exp is one call per element)."""
    for i in range(values.size):
        x = min(max(values[i], -_EXP_LIMIT), _EXP_LIMIT)
        n = np.floor(x * _LOG2E + _HALF)
        r = x - n * _LN2
        p = np.float32(1.0 / 5040.0)
        p = p * r + np.float32(1.0 / 720.0)
        p = p * r + np.float32(1.0 / 120.0)
        p = p * r + np.float32(1.0 / 24.0)
        p = p * r + np.float32(1.0 / 6.0)
        p = p * r + _HALF
        p = p * r + _ONE
        out[i] = p * r + _ONE
        exponent_bits[i] = (np.int32(n) + np.int32(127)) << 23
    scale = exponent_bits.view(np.float32)
    for i in range(values.size):
        out[i] *= scale[i]


@_compiled
def _sigmoid_rows(z: np.ndarray, out: np.ndarray, scale: float) -> None:
    """out = sigmoid(scale z) for 2-D arrays (M, N) (out may be z)."""
    rows, width = z.shape
    negated = np.empty(width, np.float32)
    exps = np.empty(width, np.float32)
    bits = np.empty(width, np.int32)
    factor = np.float32(-scale)
    for m in range(rows):
        for n in range(width):
            negated[n] = factor * z[m, n]
        _exp_into(negated, exps, bits)
        for n in range(width):
            out[m, n] = _ONE / (_ONE + exps[n])


@_compiled
def _tanh_rows(z: np.ndarray, out: np.ndarray) -> None:
    """out = tanh(z) = 2 sigmoid(2 z) - 1 for 2-D arrays (M, N) (out may be z)."""
    _sigmoid_rows(z, out, 2.0)
    rows, width = z.shape
    for m in range(rows):
        for n in range(width):
            out[m, n] = _TWO * out[m, n] - _ONE


# -- products ------------------------------------------------------------------------------------------------
@_compiled
def _add_product(out: np.ndarray, x: np.ndarray, w: np.ndarray) -> None:
    """out (M, N) += x (M, K) @ w (K, N). Eight rows of w at a time, each used for every row of x while it
    is in L1, the eight products summed before the one load and store of out per element."""
    rows, inner = x.shape
    width = w.shape[1]
    blocked = inner - inner % 8
    for k in range(0, blocked, 8):
        w0, w1, w2, w3 = w[k], w[k + 1], w[k + 2], w[k + 3]
        w4, w5, w6, w7 = w[k + 4], w[k + 5], w[k + 6], w[k + 7]
        for m in range(rows):
            xm, o = x[m], out[m]
            a0, a1, a2, a3 = xm[k], xm[k + 1], xm[k + 2], xm[k + 3]
            a4, a5, a6, a7 = xm[k + 4], xm[k + 5], xm[k + 6], xm[k + 7]
            for n in range(width):
                o[n] += (((a0 * w0[n] + a1 * w1[n]) + (a2 * w2[n] + a3 * w3[n]))
                         + ((a4 * w4[n] + a5 * w5[n]) + (a6 * w6[n] + a7 * w7[n])))
    for k in range(blocked, inner):
        wk = w[k]
        for m in range(rows):
            a, o = x[m, k], out[m]
            for n in range(width):
                o[n] += a * wk[n]


@_compiled
def _affine(out: np.ndarray, x: np.ndarray, w: np.ndarray, b: np.ndarray) -> None:
    """out (M, N) = b (N,) + x (M, K) @ w (K, N)."""
    for m in range(out.shape[0]):
        out[m] = b
    _add_product(out, x, w)


# -- one LSTM step -------------------------------------------------------------------------------------------
@_compiled
def _lstm_step(pre_gates, cell, gates, cell_before, tanh_cell, hidden):
    """One LSTM step of B rows from the gates' pre-activation (B, 4U) (input and recurrent terms and bias,
    g rows doubled): fills gates (B, 4U), cell_before (B, U), tanh_cell (B, U) and the output h (B, U);
    ``cell`` (B, U) goes from c to c' = f c + i tanh(z_g) in place."""
    rows, units = cell.shape
    _sigmoid_rows(pre_gates, gates, 1.0)
    for b in range(rows):
        for n in range(units):
            i, f, g = gates[b, n], gates[b, units + n], gates[b, 2 * units + n]
            cell_before[b, n] = cell[b, n]
            cell[b, n] = f * cell[b, n] + i * (_TWO * g - _ONE)  # tanh(z_g) = 2 g - 1
    _tanh_rows(cell, tanh_cell)
    for b in range(rows):
        for n in range(units):
            hidden[b, n] = gates[b, 3 * units + n] * tanh_cell[b, n]


@_compiled
def _lstm_step_backward(grad_hidden, grad_cell, gates, cell_before, tanh_cell, gate_grads):
    """The backward of one LSTM step for one row: from dL/dh (U,) (through the step's output and the next
    step's recurrent term) and dL/dc' (U,) through the next step's f c (``grad_cell``, replaced in place by
    dL/dc for the step before), fills gate_grads (4U,) dL/d(the gates' pre-activation), the g part for the
    doubled rows with the factor 4 left to the weights (FoldedTTNPB's layout). h = o tanh(c'),
    c' = f c + i tanh(z_g); d(i f g o)/dz = s (1 - s)."""
    units = grad_cell.size
    for n in range(units):
        i, f = gates[n], gates[units + n]
        g, o = gates[2 * units + n], gates[3 * units + n]
        dh, tanh_c = grad_hidden[n], tanh_cell[n]
        dc = dh * o * (_ONE - tanh_c * tanh_c) + grad_cell[n]
        gate_grads[n] = dc * (_TWO * g - _ONE) * i * (_ONE - i)
        gate_grads[units + n] = dc * cell_before[n] * f * (_ONE - f)
        gate_grads[2 * units + n] = dc * i * g * (_ONE - g)
        gate_grads[3 * units + n] = dh * tanh_c * o * (_ONE - o)
        grad_cell[n] = dc * f


@_compiled
def _tanh_layer_backward(g, out, weight):
    """dL/d(a tanh layer's input) (M, in) from dL/d(its output) g (M, out) (overwritten), its outputs
    ``out`` (M, out) and its weight (out, in)."""
    rows, width = g.shape
    for m in range(rows):
        for n in range(width):
            g[m, n] *= _ONE - out[m, n] * out[m, n]
    below = np.zeros((rows, weight.shape[1]), np.float32)
    _add_product(below, g, weight)
    return below


# -- the rollout ---------------------------------------------------------------------------------------------
@_compiled
def rollout_forward(inputs, input_weight, held, start_forces, forces_term, w_force, encoder_w, encoder_b,
                    lstm_ih, lstm_hh, lstm_b, recurrent, cells, decoder_w, decoder_b, w_out, b_out,
                    predict_change, predictions, encoder_cache, gates_cache, cell_cache, tanh_cell_cache,
                    decoder_cache):
    """FoldedTTNPB's rollout from its start on its own predictions, filling ``predictions`` (B, H, 72)
    F_{t+1}..F_{t+H} [sensor unit] and the caches :func:`rollout_backward` needs.

    inputs (B, H, 3) as the start's ``input_weight`` (3, E) expects them; held (Bc, 1 or H, E) the first
    layer's x, p and bias term; start_forces (Bc, 72) F_t and forces_term (Bc, E) W_F F_t; w_force (72, E);
    encoder_w, encoder_b: the encoder's layers after the first, (in, out) and (out,); lstm_ih (in, 4U),
    lstm_hh (U, 4U), lstm_b (4U,) per layer; recurrent (L, Bc, 4U) the step-0 recurrent terms h W_hh + b;
    cells (L, Bc, U); decoder_w, decoder_b: the decoder's tanh layers; w_out (D, 72), b_out (72,) the
    de-normalising last layer; predict_change: F_{t+1} = F_t + the last layer's output.
    Caches: encoder_cache, decoder_cache, per tanh layer (H, B, width): its outputs; gates_cache
    (L, H, B, 4U), cell_cache (L, H, B, U), tanh_cell_cache (L, H, B, U): each LSTM step's."""
    batch, horizon = inputs.shape[0], inputs.shape[1]
    n_force, n_input, first = w_force.shape[0], input_weight.shape[0], w_force.shape[1]
    n_layers, units = len(lstm_hh), lstm_hh[0].shape[0]
    start_batch = start_forces.shape[0]
    forces = np.empty((batch, n_force), np.float32)  # F_{t+k}
    step_recurrent = np.empty((n_layers, batch, 4 * units), np.float32)  # h_{k-1} W_hh + b
    step_cells = np.empty((n_layers, batch, units), np.float32)
    for b in range(batch):
        s = b if start_batch > 1 else 0
        forces[b] = start_forces[s]
        for layer in range(n_layers):
            step_recurrent[layer, b] = recurrent[layer, s]
            step_cells[layer, b] = cells[layer, s]
    pre_gates = np.empty((batch, 4 * units), np.float32)
    prediction = np.empty((batch, n_force), np.float32)
    for k in range(horizon):
        # the first layer: held + W_u u_k + W_F F (step 0's W_F F_t computed once per plan)
        pre = encoder_cache[0][k]  # (B, E)
        for b in range(batch):
            s = b if start_batch > 1 else 0
            pre[b] = held[s, k if held.shape[1] > 1 else 0]
            for j in range(n_input):
                a = inputs[b, k, j]
                for n in range(first):
                    pre[b, n] += a * input_weight[j, n]
            if k == 0:
                for n in range(first):
                    pre[b, n] += forces_term[s, n]
        if k > 0:
            _add_product(pre, forces, w_force)
        _tanh_rows(pre, pre)
        out = pre
        for j in range(len(encoder_w)):
            layer_out = encoder_cache[j + 1][k]
            _affine(layer_out, out, encoder_w[j], encoder_b[j])
            _tanh_rows(layer_out, layer_out)
            out = layer_out
        for layer in range(n_layers):
            pre_gates[:] = step_recurrent[layer]
            _add_product(pre_gates, out, lstm_ih[layer])
            hidden = np.empty((batch, units), np.float32)
            _lstm_step(pre_gates, step_cells[layer], gates_cache[layer, k], cell_cache[layer, k],
                       tanh_cell_cache[layer, k], hidden)
            if k < horizon - 1:  # the next step's recurrent term
                _affine(step_recurrent[layer], hidden, lstm_hh[layer], lstm_b[layer])
            out = hidden
        for j in range(len(decoder_w)):
            layer_out = decoder_cache[j][k]
            _affine(layer_out, out, decoder_w[j], decoder_b[j])
            _tanh_rows(layer_out, layer_out)
            out = layer_out
        _affine(prediction, out, w_out, b_out)
        if predict_change:
            prediction += forces
        forces[:] = prediction
        predictions[:, k] = prediction


@_compiled
def rollout_backward(grad, rows, back_first, back_encoder, back_lstm, back_decoder, back_out, predict_change,
                     encoder_cache, gates_cache, cell_cache, tanh_cell_cache, decoder_cache, grad_inputs):
    """dL/du, filling ``grad_inputs`` (R, H, 3), for the batch rows ``rows`` (R,) of a rollout whose caches
    :func:`rollout_forward` filled, from dL/dF of their predictions ``grad`` (R, H, 72); the reverse of the
    forward step by step, each row on its own (a row's gradient depends on that row alone).

    back_first (E, 72 + 3) [W_F | W_u]^T; back_encoder, back_decoder: the tanh layers' weights (out, in) in
    the forward's order (the encoder's without the first); back_lstm (4U, in + U) per layer [W_ih | W_hh]
    with the g rows scaled by 4 (FoldedTTNPB's layout); back_out (72, D) the last layer (out, in)."""
    horizon, n_force = grad.shape[1], grad.shape[2]
    n_layers, units = len(back_lstm), cell_cache.shape[3]
    for r in range(rows.size):
        row = rows[r]
        grad_force = np.zeros((1, n_force), np.float32)  # dL/dF_{t+k+1} through step k + 1
        grad_h = np.zeros((n_layers, units), np.float32)  # through step k + 1's recurrent term
        grad_c = np.zeros((n_layers, units), np.float32)  # through step k + 1's f c
        gate_grads = np.empty((1, 4 * units), np.float32)
        for k in range(horizon - 1, -1, -1):
            g_force = grad[r, k].reshape((1, n_force)) + grad_force  # (1, 72) dL/dF_{t+k+1}
            g = np.zeros((1, back_out.shape[1]), np.float32)
            _add_product(g, g_force, back_out)
            for j in range(len(back_decoder) - 1, -1, -1):
                g = _tanh_layer_backward(g, decoder_cache[j][k, row:row + 1], back_decoder[j])
            for layer in range(n_layers - 1, -1, -1):  # g: dL/dh of this layer (1, U)
                grad_h[layer] += g[0]
                _lstm_step_backward(grad_h[layer], grad_c[layer], gates_cache[layer, k, row],
                                    cell_cache[layer, k, row], tanh_cell_cache[layer, k, row], gate_grads[0])
                both = np.zeros((1, back_lstm[layer].shape[1]), np.float32)  # [dL/d input | dL/dh_prev]
                _add_product(both, gate_grads, back_lstm[layer])
                width_in = both.shape[1] - units
                grad_h[layer] = both[0, width_in:]
                g = both[:, :width_in].copy()
            for j in range(len(back_encoder) - 1, -1, -1):
                g = _tanh_layer_backward(g, encoder_cache[j + 1][k, row:row + 1], back_encoder[j])
            both = _tanh_layer_backward(g, encoder_cache[0][k, row:row + 1], back_first)  # (1, 72 + 3)
            grad_inputs[r, k] = both[0, n_force:]
            grad_force[:] = both[:, :n_force]  # F_{t+k} of step k is the prediction of step k - 1
            if predict_change:
                grad_force += g_force


# -- a sequence's forward, shared by the PB update and the change detector ---------------------------------
@_compiled
def _encode_sequences(fixed, pbs, w_pb, encoder_w, encoder_b):
    """The encoder over a sequence for each of K PBs side by side: tanh(fixed + p W_p), then each Linear +
    tanh. fixed (N, E) the first layer's pre-activation without the PB term, pbs (K, 2), w_pb (2, E).
    Returns every layer's tanh output, (N K, E) first and the LSTM input (N K, 100) last (a backward needs
    them all), row t K + k for step t with PB k: the K sequences' step t are adjacent, so one product of K
    rows serves them all. Each row's arithmetic is the same whatever K is (the products' sums run in one
    order per row), so a sequence's outputs do not depend on the PBs beside it."""
    steps, first = fixed.shape
    batch = pbs.shape[0]
    encoded = [np.empty((steps * batch, first), np.float32)]
    for j in range(len(encoder_w)):
        encoded.append(np.empty((steps * batch, encoder_w[j].shape[1]), np.float32))
    pre = encoded[0]
    for t in range(steps):
        for k in range(batch):
            row = t * batch + k
            for n in range(first):
                pre[row, n] = fixed[t, n]
            for i in range(pbs.shape[1]):
                for n in range(first):
                    pre[row, n] += pbs[k, i] * w_pb[i, n]
    _tanh_rows(pre, pre)
    for j in range(len(encoder_w)):
        _affine(encoded[j + 1], encoded[j], encoder_w[j], encoder_b[j])
        _tanh_rows(encoded[j + 1], encoded[j + 1])
    return encoded


@_compiled
def _decode_rows(hidden, decoder_w, decoder_b):
    """The decoder's hidden layers (Linear + tanh) over rows of LSTM output hidden (M, U); returns each
    layer's output, the last (M, U_dec) the input of the de-normalising output layer."""
    decoded = []
    out = hidden
    for j in range(len(decoder_w)):
        layer_out = np.empty((hidden.shape[0], decoder_w[j].shape[1]), np.float32)
        _affine(layer_out, out, decoder_w[j], decoder_b[j])
        _tanh_rows(layer_out, layer_out)
        decoded.append(layer_out)
        out = layer_out
    return decoded


# -- the PB update's loss and gradient -----------------------------------------------------------------------
@_compiled
def _lstm_sequences(x, batch, lstm_ih, lstm_hh, lstm_b, gates_cache, cell_cache, tanh_cell_cache):
    """The LSTM over ``batch`` = K sequences side by side, each from the zero state: x (N K, in) in
    :func:`_encode_sequences`'s row order -> h (N K, U) of the top layer, filling each step's cache,
    (L, N K, 4U), (L, N K, U), (L, N K, U). The input terms are one product per layer, the recurrent term
    one product of K rows per step (a sequence's rows are computed alike whatever K is)."""
    steps = x.shape[0] // batch
    n_layers, units = len(lstm_hh), lstm_hh[0].shape[0]
    layer_in = x
    cell = np.empty((batch, units), np.float32)
    for layer in range(n_layers):
        pre = np.empty((steps * batch, 4 * units), np.float32)
        _affine(pre, layer_in, lstm_ih[layer], lstm_b[layer])  # (N K, 4U) the input terms and biases
        hidden = np.empty((steps * batch, units), np.float32)
        cell[:] = 0.0
        for t in range(steps):
            now, before = t * batch, (t - 1) * batch
            if t > 0:  # h_{-1} = 0
                _add_product(pre[now:now + batch], hidden[before:now], lstm_hh[layer])
            _lstm_step(pre[now:now + batch], cell, gates_cache[layer, now:now + batch],
                       cell_cache[layer, now:now + batch], tanh_cell_cache[layer, now:now + batch],
                       hidden[now:now + batch])
        layer_in = hidden
    return layer_in


@_compiled
def _lstm_sequence_backward(grad_hidden, back_lstm_input, back_lstm_recurrent, gates_cache, cell_cache,
                            tanh_cell_cache):
    """dL/dx (N, in) of :func:`_lstm_sequences`'s input (one sequence) from dL/dh (N, U) of its output,
    the weights constants; per layer back_lstm_input (4U, in) W_ih and back_lstm_recurrent (4U, U) W_hh,
    the g rows scaled by 4. The recurrent part runs step by step backwards, the input part is one product
    per layer."""
    steps = grad_hidden.shape[0]
    n_layers, units = len(back_lstm_input), cell_cache.shape[2]
    grad_out = grad_hidden
    for layer in range(n_layers - 1, -1, -1):
        gate_grads = np.empty((steps, 4 * units), np.float32)
        grad_h = np.zeros((1, units), np.float32)  # through step t + 1's recurrent term
        grad_c = np.zeros(units, np.float32)  # through step t + 1's f c
        for t in range(steps - 1, -1, -1):
            grad_h[0] += grad_out[t]
            _lstm_step_backward(grad_h[0], grad_c, gates_cache[layer, t], cell_cache[layer, t],
                                tanh_cell_cache[layer, t], gate_grads[t])
            if t > 0:
                grad_h[:] = 0.0
                _add_product(grad_h, gate_grads[t:t + 1], back_lstm_recurrent[layer])
        grad_out = np.zeros((steps, back_lstm_input[layer].shape[1]), np.float32)
        _add_product(grad_out, gate_grads, back_lstm_input[layer])
    return grad_out


@_compiled
def buffer_loss_and_grad(fixed, pb, w_pb, encoder_w, encoder_b, lstm_ih, lstm_hh, lstm_b, decoder_w,
                         decoder_b, w_out, b_out, predict_change, forces, targets, inverse_std,
                         back_encoder, back_lstm_input, back_lstm_recurrent, back_decoder, back_out):
    """The PB update's buffer loss and its gradient to p (the weights constants), in one call: the network's
    one-step predictions over the buffer as one sequence from the zero LSTM state, the mean of
    ((F̂ - F) / s)² over it, and the backward through the decoder, the LSTM and the encoder.

    fixed (N, E) the first layer's pre-activation without the PB term; pb (2,); w_pb (2, E); forces (N, 72)
    F_t and targets (N, 72) F_{t+1} [sensor unit]; inverse_std (72,) 1 / s; the weights as
    :func:`rollout_forward` and :func:`_lstm_sequence_backward` take them. Returns (loss, dL/dp (2,))."""
    steps, first = fixed.shape
    n_force = w_out.shape[1]
    n_layers, units = len(lstm_hh), lstm_hh[0].shape[0]
    # forward: the encoder's and decoder's tanh outputs are kept per layer for the backward
    encoded = _encode_sequences(fixed, pb.reshape((1, pb.size)), w_pb, encoder_w, encoder_b)
    gates = np.empty((n_layers, steps, 4 * units), np.float32)
    cells = np.empty((n_layers, steps, units), np.float32)
    tanh_cells = np.empty((n_layers, steps, units), np.float32)
    hidden = _lstm_sequences(encoded[-1], 1, lstm_ih, lstm_hh, lstm_b, gates, cells, tanh_cells)  # (N, U)
    decoded = _decode_rows(hidden, decoder_w, decoder_b)
    predicted = np.empty((steps, n_force), np.float32)
    _affine(predicted, decoded[-1], w_out, b_out)
    # the loss and dL/dF̂ = 2 (F̂ - F) / (N 72 s²)
    total = 0.0
    scale = np.float32(2.0 / (steps * n_force))
    grad = np.empty((steps, n_force), np.float32)
    for t in range(steps):
        for n in range(n_force):
            value = predicted[t, n] + forces[t, n] if predict_change else predicted[t, n]
            scaled = (value - targets[t, n]) * inverse_std[n]
            total += scaled * scaled
            grad[t, n] = scale * scaled * inverse_std[n]
    # backward
    g = np.zeros((steps, back_out.shape[1]), np.float32)
    _add_product(g, grad, back_out)
    for j in range(len(back_decoder) - 1, -1, -1):
        g = _tanh_layer_backward(g, decoded[j], back_decoder[j])
    g = _lstm_sequence_backward(g, back_lstm_input, back_lstm_recurrent, gates, cells, tanh_cells)
    for j in range(len(back_encoder) - 1, -1, -1):
        g = _tanh_layer_backward(g, encoded[j + 1], back_encoder[j])
    column_sums = np.zeros(first, np.float32)  # p enters every row
    first_out = encoded[0]
    for t in range(steps):
        for n in range(first):
            column_sums[n] += g[t, n] * (_ONE - first_out[t, n] * first_out[t, n])
    grad_pb = np.zeros(w_pb.shape[0], np.float32)
    for i in range(w_pb.shape[0]):
        for n in range(first):
            grad_pb[i] += column_sums[n] * w_pb[i, n]
    return total / (steps * n_force), grad_pb


# -- the change detector's prediction ------------------------------------------------------------------------
@_compiled
def newest_errors(fixed, pbs, w_pb, encoder_w, encoder_b, lstm_ih, lstm_hh, lstm_b, decoder_w, decoder_b,
                  w_out, b_out, predict_change, newest_forces, newest_target, inverse_std):
    """The change detector's error of the newest transition for each of K PBs, in one call: per PB the
    network's forward over the newest transitions as one sequence from the zero LSTM state (as
    :func:`buffer_loss_and_grad`'s forward), decoded at the last step only, and the mean over the forces of
    ((F̂ - F) / s)². The K sequences run side by side (:func:`_encode_sequences`), so each weight is read
    once per step for all of them; each PB's error is the one it would have alone, to the last bit.

    fixed (N, E) the first layer's pre-activation without the PB term; pbs (K, 2); newest_forces (72,) F_t
    and newest_target (72,) F_{t+1} of the newest transition [sensor unit]; inverse_std (72,) 1 / s; the
    weights as :func:`buffer_loss_and_grad` takes them. Returns (K,) float32."""
    steps, batch = fixed.shape[0], pbs.shape[0]
    n_force = w_out.shape[1]
    n_layers, units = len(lstm_hh), lstm_hh[0].shape[0]
    gates = np.empty((n_layers, steps * batch, 4 * units), np.float32)  # the LSTM's caches, unused here
    cells = np.empty((n_layers, steps * batch, units), np.float32)
    tanh_cells = np.empty((n_layers, steps * batch, units), np.float32)
    encoded = _encode_sequences(fixed, pbs, w_pb, encoder_w, encoder_b)  # the K sequences side by side
    hidden = _lstm_sequences(encoded[-1], batch, lstm_ih, lstm_hh, lstm_b, gates, cells, tanh_cells)
    newest = np.ascontiguousarray(hidden[(steps - 1) * batch:])  # (K, U): the newest step alone
    predicted = np.empty((batch, n_force), np.float32)
    _affine(predicted, _decode_rows(newest, decoder_w, decoder_b)[-1], w_out, b_out)
    errors = np.empty(batch, np.float32)
    for k in range(batch):
        total = 0.0
        for n in range(n_force):
            value = predicted[k, n] + newest_forces[n] if predict_change else predicted[k, n]
            scaled = (value - newest_target[n]) * inverse_std[n]
            total += scaled * scaled
        errors[k] = total / n_force
    return errors


# -- the PB encoder's MLPs -----------------------------------------------------------------------------------
@_compiled
def mean_of_rows(x):
    """(M, K) -> (1, K): the mean of x's rows, summed in row order."""
    rows, width = x.shape
    out = np.zeros((1, width), np.float32)
    for m in range(rows):
        for n in range(width):
            out[0, n] += x[m, n]
    for n in range(width):
        out[0, n] /= np.float32(rows)
    return out


@_compiled
def tanh_mlp(x, weights, biases, tanh_last):
    """x (M, K) through Linear layers, weights (in, out) and biases (out,) per layer, each followed by tanh
    but the last unless ``tanh_last``: (M, K) -> (M, out of the last). Each row's arithmetic is its own
    (:func:`_add_product`), so a row gives the same output alone or with others."""
    out = x
    for j in range(len(weights)):
        layer_out = np.empty((x.shape[0], weights[j].shape[1]), np.float32)
        _affine(layer_out, out, weights[j], biases[j])
        if j < len(weights) - 1 or tanh_last:
            _tanh_rows(layer_out, layer_out)
        out = layer_out
    return out

"""The PB update's LSTM: forward + backward to its input over the 30-step buffer, seven ways, on one thread.

The PB update (``ttnpb.model.recognition``) needs dL/d(input) of the network's 2-layer, 100-unit
``nn.LSTM`` over the buffer (batch 1, 30 steps), 3 times per control step; the weights are frozen. This
times, with the same random weights and gradients, and checks against the first:

* ``autograd, oneDNN``: what the update does (autograd through ``nn.LSTM``, weights requiring grad);
* ``autograd, oneDNN, weights detached``: ``torch._VF.lstm`` with detached weights, so that autograd
  does not ask for the weights' gradients;
* ``autograd, oneDNN, functional_call``: the public way to the same, :func:`torch.func.functional_call`
  with the module's parameters detached;
* ``autograd, oneDNN, weights frozen``: a copy of the module with ``requires_grad_(False)``;
* ``autograd, native``: the same with oneDNN switched off (ATen's cell-by-cell LSTM);
* ``written out``: the forward cell by cell in inference mode (the input products of all steps in one
  product per layer) and a hand-written backward to the input only;
* ``oneDNN forward, written-out backward``: the forward by oneDNN in inference mode, one layer at a time;
  the gates of all steps recomputed from its outputs in one product per layer, the cell states in one
  ``addcmul`` per step; the backward to the input written out, 6 operations per cell and step.

    taskset -c 0 .venv/bin/python benchmarks/bench_lstm_backward.py [--repeats 50] [--smoke]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
import warnings
from collections.abc import Callable

import torch

UNITS, LAYERS, STEPS = 100, 2, 30  # the paper's LSTM and the PB update's buffer


def written_out(lstm: torch.nn.LSTM) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """dL/dx (1, N, in) of the LSTM from the zero state, given x (1, N, in) and dL/dh (1, N, U)."""
    weights = []
    for k in range(lstm.num_layers):
        w_ih, w_hh = getattr(lstm, f"weight_ih_l{k}").detach(), getattr(lstm, f"weight_hh_l{k}").detach()
        bias = (getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}")).detach()
        weights.append((w_ih.T.contiguous(), w_hh.T.contiguous(), bias, w_ih.contiguous(), w_hh.contiguous()))
    units = lstm.hidden_size

    @torch.inference_mode()
    def run(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        layer_input, caches = x[0], []
        for w_ih_t, w_hh_t, bias, _, _ in weights:
            pre = torch.addmm(bias, layer_input, w_ih_t)  # (N, 4U) the input term of every step
            h, c = torch.zeros(1, units), torch.zeros(1, units)
            steps = []
            for t in range(pre.shape[0]):
                i, f, g, o = torch.addmm(pre[t : t + 1], h, w_hh_t).chunk(4, 1)  # each (1, U)
                i, f, g, o = torch.sigmoid(i), torch.sigmoid(f), torch.tanh(g), torch.sigmoid(o)
                previous = c
                c = f * c + i * g
                tanh_c = torch.tanh(c)
                h = o * tanh_c
                steps.append((i, f, g, o, previous, tanh_c, h))
            caches.append(steps)
            layer_input = torch.cat([s[-1] for s in steps])  # (N, U)
        g_out = grad[0]  # (N, U) dL/dh of the top layer
        for (_, _, _, w_ih, w_hh), steps in zip(reversed(weights), reversed(caches), strict=True):
            dh, dc = torch.zeros(1, units), torch.zeros(1, units)
            gate_grads = [torch.empty(0)] * len(steps)
            for t in reversed(range(len(steps))):
                i, f, g, o, previous, tanh_c, _ = steps[t]
                dh_t = g_out[t : t + 1] + dh
                dc_t = dc + dh_t * o * (1 - tanh_c * tanh_c)
                gate_grads[t] = torch.cat([dc_t * g * i * (1 - i), dc_t * previous * f * (1 - f),
                                           dc_t * i * (1 - g * g), dh_t * tanh_c * o * (1 - o)], 1)  # (1, 4U)
                dh, dc = gate_grads[t].mm(w_hh), dc_t * f
            g_out = torch.cat(gate_grads).mm(w_ih)  # (N, in) dL/d(this layer's input)
        return g_out[None]

    return run


def onednn_forward_written_backward(lstm: torch.nn.LSTM
                                    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """dL/dx (1, N, in) as :func:`written_out`, the forward by oneDNN (one single-layer ``nn.LSTM`` per layer,
    weights frozen), the per-step factors of the backward computed for all steps at once."""
    units, layers = lstm.hidden_size, []
    for k in range(lstm.num_layers):
        single = torch.nn.LSTM(lstm.input_size if k == 0 else units, units, batch_first=True)
        w_ih, w_hh = getattr(lstm, f"weight_ih_l{k}").detach(), getattr(lstm, f"weight_hh_l{k}").detach()
        b_ih, b_hh = getattr(lstm, f"bias_ih_l{k}").detach(), getattr(lstm, f"bias_hh_l{k}").detach()
        with torch.no_grad():
            for name, value in (("weight_ih_l0", w_ih), ("weight_hh_l0", w_hh), ("bias_ih_l0", b_ih),
                                ("bias_hh_l0", b_hh)):
                getattr(single, name).copy_(value)
        single.requires_grad_(False)
        layers.append((single, w_ih.T.contiguous(), w_hh.T.contiguous(), b_ih + b_hh, w_ih.contiguous(),
                       w_hh.contiguous()))

    @torch.inference_mode()
    def run(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        layer_input, caches = x[0], []  # (N, in)
        for single, w_ih_t, w_hh_t, bias, _, _ in layers:
            out = single(layer_input[None])[0][0]  # (N, U) h of every step
            zero = out.new_zeros(1, units)
            gates = torch.addmm(torch.addmm(bias, layer_input, w_ih_t), torch.cat((zero, out[:-1])), w_hh_t)
            i, f, g, o = gates.view(-1, 4, units).unbind(1)  # each (N, U) pre-activations
            i, f, g, o = torch.sigmoid(i), torch.sigmoid(f), torch.tanh(g), torch.sigmoid(o)
            cell, cells = zero[0], []
            for ig, f_t in zip((i * g).unbind(0), f.unbind(0), strict=True):  # c_t = f_t c_{t-1} + i_t g_t
                cell = torch.addcmul(ig, f_t, cell)
                cells.append(cell)
            c = torch.stack(cells)  # (N, U)
            tanh_c = torch.tanh(c)
            previous = torch.cat((zero, c[:-1]))
            factors = torch.cat((g * i * (1 - i), previous * f * (1 - f), i * (1 - g * g),
                                 tanh_c * o * (1 - o)), 1)  # (N, 4U): dL/dz = (dc dc dc dh) * factors
            caches.append((factors.unbind(0), (o * (1 - tanh_c * tanh_c)).unbind(0), f.unbind(0)))
            layer_input = out
        g_out = grad[0]  # (N, U) dL/dh of the top layer
        for (*_, w_ih, w_hh), (factors, dc_dh, f) in zip(reversed(layers), reversed(caches), strict=True):
            grads, steps = g_out.unbind(0), len(factors)
            gate_grads: list[torch.Tensor] = [torch.empty(0)] * steps
            recurrent = dc = None
            for t in reversed(range(steps)):
                dh = grads[t] if recurrent is None else grads[t] + recurrent  # (U,)
                dc = dh * dc_dh[t] if dc is None else torch.addcmul(dh * dc_dh[t], dc, f[t + 1])
                gate_grads[t] = torch.cat((dc, dc, dc, dh)).mul_(factors[t])  # (4U,)
                if t:
                    recurrent = gate_grads[t][None].mm(w_hh)[0]  # (U,)
            g_out = torch.stack(gate_grads).mm(w_ih)  # (N, in) dL/d(this layer's input)
        return g_out[None]

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=50, help="timed calls of each (the median is printed)")
    parser.add_argument("--smoke", action="store_true", help="3 calls of each, to check the script runs")
    args = parser.parse_args()
    repeats = 3 if args.smoke else args.repeats
    torch.set_num_threads(1)
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(UNITS, UNITS, num_layers=LAYERS, batch_first=True)
    x, grad = torch.randn(1, STEPS, UNITS), torch.randn(1, STEPS, UNITS)
    zero_state = (torch.zeros(LAYERS, 1, UNITS), torch.zeros(LAYERS, 1, UNITS))
    detached = [w.detach() for w in lstm._flat_weights]

    def through_autograd() -> torch.Tensor:
        leaf = x.clone().requires_grad_(True)
        with torch.enable_grad():
            hidden, _ = lstm(leaf)
        return torch.autograd.grad(hidden, leaf, grad)[0]

    def weights_detached() -> torch.Tensor:
        leaf = x.clone().requires_grad_(True)
        with torch.enable_grad():
            hidden, _, _ = torch._VF.lstm(leaf, zero_state, detached, True, LAYERS, 0.0, False, False, True)
        return torch.autograd.grad(hidden, leaf, grad)[0]

    def native() -> torch.Tensor:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch's note on TF32, which does not apply on CPU
            with torch.backends.mkldnn.flags(enabled=False):
                return through_autograd()

    parameters = {name: p.detach() for name, p in lstm.named_parameters()}

    def functional() -> torch.Tensor:
        leaf = x.clone().requires_grad_(True)
        with torch.enable_grad():
            hidden, _ = torch.func.functional_call(lstm, parameters, (leaf,))
        return torch.autograd.grad(hidden, leaf, grad)[0]

    frozen_lstm = copy.deepcopy(lstm).requires_grad_(False)

    def frozen() -> torch.Tensor:
        leaf = x.clone().requires_grad_(True)
        with torch.enable_grad():
            hidden, _ = frozen_lstm(leaf)
        return torch.autograd.grad(hidden, leaf, grad)[0]

    hand, mixed = written_out(lstm), onednn_forward_written_backward(lstm)
    ways = {"autograd, oneDNN": through_autograd, "autograd, oneDNN, weights detached": weights_detached,
            "autograd, oneDNN, functional_call": functional, "autograd, oneDNN, weights frozen": frozen,
            "autograd, native": native, "written out": lambda: hand(x, grad),
            "oneDNN forward, written-out backward": lambda: mixed(x, grad)}
    reference = through_autograd()
    print(f"LSTM {LAYERS} x {UNITS} units, batch 1, {STEPS} steps: forward + backward to the input, "
          f"1 thread, median of {repeats}")
    differences = {name: float((way() - reference).abs().max()) for name, way in ways.items()}
    samples: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(repeats):  # in turn, so that all see the same machine load
        for name, way in ways.items():
            started = time.perf_counter()
            way()
            samples[name].append(time.perf_counter() - started)
    medians = {name: statistics.median(times) for name, times in samples.items()}
    for name, difference in differences.items():
        print(f"  {name:<40}{medians[name] * 1e3:8.3f} ms  "
              f"({medians[name] / medians['autograd, oneDNN']:.2f}x the first; largest difference "
              f"{difference:.1e})")


if __name__ == "__main__":
    main()

"""Which kernels the network's fully connected layers run on: ATen's (``nn.Linear``, ``nn.Tanh``) or
oneDNN's matmul with the tanh as a post-op of the same primitive.

Both compute the same function; only the round-off differs (a few float32 ulps, the order of the sums
in each matrix product). Why there is a choice: on x86 torch's CPU ``nn.Linear`` calls MKL's sgemm, which
on AMD processors runs code far slower than oneDNN's matmul on the same products, and torch 2.13's CPU
tanh is not vectorised on every processor, while oneDNN applies the tanh inside its matmul
(benchmarks/README.md, *Training*, has the figures). Training (``TrainConfig.mlp_kernels``, default
``onednn``) runs its forward and backward passes through :class:`LinearTanh`; everything else
(inference, the planner, the folded network) keeps ATen's.

The kernels in effect are a context variable (:func:`mlp_kernels`), not a module attribute, so that a
network copied inside the block (the weight average, a snapshot of the best epoch) does not carry the
choice out of it. :class:`~ttnpb.model.network.MLP` reads it in its forward.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache

import torch
from torch import nn

from ttnpb.config import ConfigError

MLP_KERNELS = ("onednn", "aten")  # TrainConfig.mlp_kernels's values

_KERNELS: contextvars.ContextVar[str] = contextvars.ContextVar("ttnpb_mlp_kernels", default="aten")


@cache
def onednn_available() -> bool:
    """Whether this torch build has oneDNN's fused linear (``torch.ops.mkldnn._linear_pointwise``)."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        torch.ops.mkldnn._linear_pointwise(torch.ones(1, 1), torch.ones(1, 1), None, "tanh", [], "")
    except (AttributeError, RuntimeError, NotImplementedError):
        return False
    return True


@contextmanager
def mlp_kernels(kernels: str) -> Iterator[str]:
    """Run every :class:`~ttnpb.model.network.MLP` in this thread on ``kernels`` (one of
    :data:`MLP_KERNELS`) inside the block; yields the kernels in effect: ``aten`` where oneDNN's fused
    linear is missing from this torch build."""
    if kernels not in MLP_KERNELS:
        raise ConfigError(f"mlp_kernels = {kernels!r}: expected one of {MLP_KERNELS}")
    in_effect = "onednn" if kernels == "onednn" and onednn_available() else "aten"
    token = _KERNELS.set(in_effect)
    try:
        yield in_effect
    finally:
        _KERNELS.reset(token)


def kernels_in_effect() -> str:
    """``onednn`` or ``aten``: what an MLP's forward runs on now."""
    return _KERNELS.get()


def _onednn_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
                   activation: str) -> torch.Tensor:
    """x (N, in) @ weight (out, in)ᵀ + bias (out,), then ``activation`` ("tanh" or "none"): (N, out).
    oneDNN reads any strides, so transposed views go in as they are."""
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, activation, [], "")


class LinearTanh(torch.autograd.Function):
    """y = tanh(x Wᵀ + b) (``activate``) or x Wᵀ + b, on oneDNN. x (N, in), W (out, in), b (out,) ->
    (N, out). The backward: g' = g (1 - y²) (ATen's ``tanh_backward``, as torch.tanh's backward), then
    dx = g' W and dW = g'ᵀ x as oneDNN matmuls, db = Σ_N g'; each only where it is needed."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,  # noqa: ANN001
                activate: bool) -> torch.Tensor:
        y = _onednn_linear(x, weight, bias, "tanh" if activate else "none")
        ctx.activate = activate
        ctx.save_for_backward(x, weight, y if activate else None)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # noqa: ANN001, ANN205 - autograd's signature
        x, weight, y = ctx.saved_tensors
        if ctx.activate:
            grad = torch.ops.aten.tanh_backward(grad, y)  # (N, out) d/d(x Wᵀ + b)
        grad_x = _onednn_linear(grad, weight.t(), None, "none") if ctx.needs_input_grad[0] else None
        grad_weight = _onednn_linear(grad.t(), x.t(), None, "none") if ctx.needs_input_grad[1] else None
        grad_bias = grad.sum(0) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias, None


def onednn_mlp_forward(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``layers`` (nn.Linear, each optionally followed by nn.Tanh) applied to x (..., in) on oneDNN:
    each Linear and its Tanh one :class:`LinearTanh`. Returns (..., out)."""
    modules = list(layers)
    lead = x.shape[:-1]
    h = x.reshape(-1, x.shape[-1])  # (N, in)
    i = 0
    while i < len(modules):
        linear = modules[i]
        if not isinstance(linear, nn.Linear):
            raise TypeError(f"onednn_mlp_forward: expected nn.Linear at layer {i}, got "
                            f"{type(linear).__name__}")
        activate = i + 1 < len(modules) and isinstance(modules[i + 1], nn.Tanh)
        h = LinearTanh.apply(h, linear.weight, linear.bias, activate)
        i += 2 if activate else 1
    return h.reshape(*lead, h.shape[-1])

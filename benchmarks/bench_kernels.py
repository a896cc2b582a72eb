"""The compiled kernels' building blocks against the ways they replaced or could have been written, on one
core: the matrix product loop of :mod:`ttnpb.model.kernels` (``_add_product``: eight rows of w at a time,
each used for every row of x) against the plain loop (one row of x at a time, one k at a time), numpy's
``np.dot`` inside numba (OpenBLAS) and ``torch.addmm``, on the control step's shapes; and its sigmoid and
tanh (exp written out so that LLVM vectorises it) against loops calling ``math.exp`` and ``math.tanh``,
and ``torch.sigmoid`` / ``torch.tanh``, on the elements one batch-4 rollout of 4 steps computes.

    taskset -c 0 .venv/bin/python benchmarks/bench_kernels.py [--repeats 2000] [--smoke]

Prints each way's median time [µs] per call and its ratio to the kept kernel's, timed in turn (rounds of 50
calls per way), and the largest difference from the kept kernel's result. Figures: benchmarks/README.md
(Control step).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np
import torch
from numba import njit

from bench_compile import _medians_us  # the same timer: rounds of 50 calls per way in turn
from ttnpb.model import kernels

# (M, K, N): the step's products, batch 1 and 4 (the planner), 30 (the PB update's buffer)
SHAPES = [(1, 100, 400), (4, 100, 400), (4, 300, 200), (4, 72, 300), (1, 400, 100), (30, 100, 400),
          (30, 300, 200), (30, 400, 100)]
ELEMENTS = 35_000  # tanh and sigmoid inputs of one batch-4 rollout of 4 steps (~2200 per row and step)


@njit(cache=True, error_model="numpy", boundscheck=False)
def _plain_product(out, x, w):
    """out += x @ w, one row of x and one k at a time (the first way written)."""
    rows, inner = x.shape
    for m in range(rows):
        for k in range(inner):
            a = x[m, k]
            for n in range(w.shape[1]):
                out[m, n] += a * w[k, n]


@njit(cache=True)
def _blas_product(out, x, w):
    """out += x @ w through numpy's dot in numba (OpenBLAS's sgemm)."""
    out += np.dot(x, w)


@njit(cache=True, error_model="numpy", boundscheck=False)
def _library_sigmoid(z, out):
    for i in range(z.size):
        out[i] = 1.0 / (1.0 + math.exp(-z[i]))


@njit(cache=True, error_model="numpy", boundscheck=False)
def _library_tanh(z, out):
    for i in range(z.size):
        out[i] = math.tanh(z[i])


def _report(title: str, ways: dict[str, Callable[[], object]], results: dict[str, Callable[[], np.ndarray]],
            repeats: int) -> None:
    medians = _medians_us(ways, repeats)
    kept = next(iter(ways))
    expected = results[kept]()
    parts = []
    for name, median in medians.items():
        difference = float(np.abs(results[name]() - expected).max())
        parts.append(f"{name} {median:.2f} µs ({median / medians[kept]:.2f}x, diff {difference:.1g})")
    print(f"{title}: " + "; ".join(parts))


def _time_products(shape: tuple[int, int, int], rng: np.random.Generator, repeats: int) -> None:
    m, k, n = shape
    x = rng.standard_normal((m, k)).astype(np.float32)
    w = rng.standard_normal((k, n)).astype(np.float32)
    out = np.zeros((m, n), np.float32)
    xt, wt, zeros = torch.from_numpy(x), torch.from_numpy(w), torch.zeros(n)

    def run(product: Callable) -> Callable[[], np.ndarray]:
        def call() -> np.ndarray:
            out[:] = 0.0
            product(out, x, w)
            return out.copy()
        return call

    ways = {"kept": run(kernels._add_product), "plain loop": run(_plain_product),
            "np.dot (OpenBLAS)": run(_blas_product), "torch.addmm": lambda: torch.addmm(zeros, xt, wt)}
    results = {**ways, "torch.addmm": lambda: torch.addmm(zeros, xt, wt).numpy()}
    _report(f"product ({m}, {k}) @ ({k}, {n})", ways, results, repeats)


def _time_activation(name: str, rng: np.random.Generator, repeats: int) -> None:
    z = (4.0 * rng.standard_normal(ELEMENTS)).astype(np.float32)
    zt, row, out = torch.from_numpy(z), z.reshape(1, -1), np.empty((1, ELEMENTS), np.float32)
    flat = out.reshape(-1)
    if name == "sigmoid":
        kept, library, library_name, torch_way = (lambda: kernels._sigmoid_rows(row, out, 1.0),
                                                  lambda: _library_sigmoid(z, flat), "math.exp loop",
                                                  torch.sigmoid)
    else:
        kept, library, library_name, torch_way = (lambda: kernels._tanh_rows(row, out),
                                                  lambda: _library_tanh(z, flat), "math.tanh loop",
                                                  torch.tanh)

    def result(way: Callable[[], object]) -> Callable[[], np.ndarray]:
        def call() -> np.ndarray:
            way()
            return flat.copy()
        return call

    ways = {"kept": kept, library_name: library, f"torch.{name}": lambda: torch_way(zt)}
    results = {"kept": result(kept), library_name: result(library),
               f"torch.{name}": lambda: torch_way(zt).numpy()}
    _report(f"{name} of {ELEMENTS} elements", ways, results, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=2000, help="timed calls per way")
    parser.add_argument("--smoke", action="store_true", help="two shapes, few calls")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats {args.repeats}: expected at least 1")
    torch.set_num_threads(1)
    repeats = 20 if args.smoke else args.repeats
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, 1 thread; medians of {repeats} calls, ratios to the kept kernel's")
    for shape in SHAPES[:2] if args.smoke else SHAPES:
        _time_products(shape, rng, repeats)
    for name in ("sigmoid", "tanh"):
        _time_activation(name, rng, repeats)


if __name__ == "__main__":
    main()

"""One control step at the paper's settings on one core, as the MPC policy runs it: the PB update on a full
buffer (N_max = 30, 3 epochs of MomentumSGD) plus the gradient MPC (N_step = 4, 5 step sizes: γ = 0 known, the
other 4 as one batch; 3 iterations) and the LSTM state advance.

    taskset -c 0 .venv/bin/python benchmarks/bench_control_step.py --threads 1 [--steps 100]
        [--model runs/demo/replica0/model/ttnpb.pt] [--smoke]

Runs three policies on the same observations, step by step in turn, so that all see the same machine
state: the reference path (``MPCPolicy(..., folded=False)`` with ``PBEstimator(..., folded=False)``: the
network's own ``TTNPB.rollout`` and ``forward``), the folded network's PyTorch code alone
(``FoldedTTNPB(network, compiled=False)``) and the default folded path with its compiled kernels
(:mod:`ttnpb.model.folded`, :mod:`ttnpb.model.kernels`). Prints the median and p99 [ms] of the whole step
and of its two parts for each, the ratios of the medians to the reference's and the compiled path's to the
PyTorch code's, and the largest difference of the applied inputs from the reference's (absolute, and
relative to |u| there: u is of order 1 to 300). Without --model the paper-size TTNPB with random weights is
used (the cost does not depend on the weights). The 5 Hz budget is 200 ms; the aim is a median under 10 ms.

It also prints the **arithmetic floor**: the matrix products one control step needs at the least
(:func:`_products`: the PB update's 3 x (forward + input-gradient backward) over the 30-step buffer at
batch 1, the first layer's F, x, u part once, the LSTM's recurrent products one step at a time; the MPC's
rollouts of 4 steps, one at B = 1 with backward, two at B = 4 with the kept candidate's backward, one at
B = 4 without, plus the state advance; no weight gradients) and the time they take at this core's
measured sgemm speed for each shape (``torch.mm``, one thread).

The figures, the levers tried and where the time goes: benchmarks/README.md (Control step).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ttnpb.arm.pose import PoseTarget
from ttnpb.model.folded import FoldedTTNPB
from ttnpb.model.network import TTNPB
from ttnpb.model.recognition import PBEstimator
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.tasks import TASK1
from ttnpb.robot.base import Observation

WARM_UP = 40  # the buffer is full (30 transitions) from step 31 on; skip these steps

Product = tuple[int, int, int, int]  # (M, K, N, count): count products (M, K) @ (K, N) per control step


def _products(network: TTNPB, buffer: int, epochs: int, horizon: int, batch: int, iterations: int
              ) -> tuple[list[Product], list[Product]]:
    """The matrix products one control step needs at the least (the arithmetic floor): the PB update's
    ``epochs`` x (forward + input-gradient backward) over the buffer at batch 1 (the first layer's F, x, u
    part once, the LSTM's recurrent products one step at a time), and the MPC's rollouts of ``horizon``
    steps (one at B = 1 with backward, ``iterations`` - 1 at B = ``batch`` with the backward of the kept
    candidate only, one at B = batch without) plus the LSTM state advance (one step at B = 1). Weight
    gradients are not needed.
    Returns the PB update's products and the MPC's."""
    c = network.config
    n_in = c.n_force + c.x_width + c.n_input + c.n_pb
    units, layers = c.lstm_units, c.lstm_layers
    encoder = list(zip(c.encoder_units[:-1], c.encoder_units[1:], strict=True))  # after the first
    decoder_sizes = (c.lstm_units, *c.decoder_units, c.n_force)
    decoder = list(zip(decoder_sizes[:-1], decoder_sizes[1:], strict=True))
    lstm_in = [c.encoder_units[-1]] + [units] * (layers - 1)

    def forward(m: int, count: int, first_in: int) -> list[Product]:
        """One model step for m rows, ``count`` times; the first layer with ``first_in`` inputs."""
        out = [(m, first_in, c.encoder_units[0], count)] + [(m, k, n, count) for k, n in encoder]
        out += [(m, k, 4 * units, count) for k in lstm_in] + [(m, units, 4 * units, count)] * layers
        return out + [(m, k, n, count) for k, n in decoder]

    def backward(m: int, count: int, first_in: int) -> list[Product]:
        """The input gradients of :func:`forward`'s products: the same products transposed."""
        return [(rows, n, k, times) for rows, k, n, times in forward(m, count, first_in)]

    n = buffer
    # PB update: the first layer's F, x, u part once; per epoch all layers but the first at M = N, except
    # the LSTM's recurrent products, one per step at M = 1 (the p term and its gradient are negligible)
    pb = [(n, n_in - c.n_pb, c.encoder_units[0], 1)]
    per_epoch = [(n, k, nn, epochs) for k, nn in encoder]
    per_epoch += [(n, k, 4 * units, epochs) for k in lstm_in] + [(1, units, 4 * units, n * epochs)] * layers
    per_epoch += [(n, k, nn, epochs) for k, nn in decoder]
    pb += per_epoch + [(m, nn, k, count) for m, k, nn, count in per_epoch]
    # MPC: per rollout step the first layer's F and u columns (x, p once per plan)
    first_in = c.n_force + c.n_input
    searched = horizon * (iterations - 1)  # rollout steps of the batches with a gradient (kept row only)
    mpc = forward(1, horizon, first_in) + backward(1, horizon, first_in)
    mpc += forward(batch, searched, first_in) + backward(1, searched, first_in)
    mpc += forward(batch, horizon, first_in) + forward(1, 1, n_in)
    return pb, mpc


def _gemm_floor(products: list[Product], repeats: int = 300) -> tuple[float, float, float, float]:
    """(GFLOP of the products, [ms] their time at this core's measured sgemm speed for each shape (torch.mm,
    one thread, median of ``repeats``), the sgemm rate [GFLOP/s] over them, the best rate over the shapes)."""
    times: dict[tuple[int, int, int], float] = {}
    for m, k, n, _ in products:
        if (m, k, n) in times:
            continue
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(20):
            torch.mm(a, b)
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            torch.mm(a, b)
            samples.append(time.perf_counter() - start)
        times[(m, k, n)] = float(np.median(samples))
    flops = sum(2.0 * m * k * n * count for m, k, n, count in products)
    seconds = sum(times[(m, k, n)] * count for m, k, n, count in products)
    best = max(2.0 * m * k * n / t for (m, k, n), t in times.items())
    return flops / 1e9, seconds * 1e3, flops / seconds / 1e9, best / 1e9


def _observation(rng: np.random.Generator) -> Observation:
    return Observation(forces=rng.normal(150.0, 40.0, size=(24, 3)), joint_angles=np.zeros(6),
                       hand_position=np.array([190.0, rng.uniform(-40, 40), -8.0]), joint_targets=np.zeros(6),
                       pose_target=PoseTarget(190.0, 0.0, -8.0), time=0.0)


class _TimedPolicy:
    """An adaptive MPC policy whose PB update is timed apart from the rest of the step."""

    def __init__(self, network: TTNPB, folded: bool, compiled: bool = True) -> None:
        self.estimator = PBEstimator(network, folded=folded)
        if folded and not compiled:  # the folded network's PyTorch code alone (the planner shares it)
            self.estimator.folded = FoldedTTNPB(network, compiled=False)
        self.policy = MPCPolicy(network, TASK1, estimator=self.estimator, folded=folded)
        self.total: list[float] = []
        self.update: list[float] = []
        self.first = self.first_update = 0.0
        original_update = self.estimator.update

        def timed_update() -> None:
            start = time.perf_counter()
            original_update()
            self.update.append(time.perf_counter() - start)
            if len(self.update) == 1:
                self.first_update = self.update[0]  # [s] the PB update's kernel is compiled (or loaded) here

        self.estimator.update = timed_update  # type: ignore[method-assign]

    def __call__(self, step: int, obs: Observation) -> np.ndarray:
        start = time.perf_counter()
        u = self.policy(step, obs)
        elapsed = time.perf_counter() - start
        if step == 0:
            self.first = elapsed  # [s] with the kernels: numba compiles them (or loads its cache) here
        if step >= WARM_UP:
            self.total.append(elapsed)
        return u

    def parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """[ms] the whole step, the PB update, the rest (MPC + LSTM state advance), for the timed steps."""
        total = np.asarray(self.total) * 1e3
        update = np.asarray(self.update[-len(total):]) * 1e3
        return total, update, total - update


def _summary(name: str, ms: np.ndarray) -> str:
    return f"{name:<30} median {np.median(ms):7.2f} ms   p99 {np.percentile(ms, 99):7.2f} ms   (n={len(ms)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default=None, help="a model file (default: random paper-size TTNPB)")
    parser.add_argument("--steps", type=int, default=200, help="timed control steps")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: one core)")
    parser.add_argument("--smoke", action="store_true",
                        help="3 timed steps and a short floor measurement, to check the script runs "
                             "(the test suite runs this)")
    args = parser.parse_args()
    if args.smoke:
        args.steps = 3
    repeats = 5 if args.smoke else 300
    torch.set_num_threads(args.threads)
    if args.model:
        from ttnpb.model.checkpoint import load_model

        network = load_model(args.model).network
    else:
        torch.manual_seed(0)
        network = TTNPB().eval()
    runs = {"reference": _TimedPolicy(network, folded=False),
            "folded, PyTorch": _TimedPolicy(network, folded=True, compiled=False),
            "folded": _TimedPolicy(network, folded=True)}
    rng = np.random.default_rng(0)
    observations = [_observation(rng) for _ in range(args.steps + WARM_UP)]
    for run in runs.values():
        run.policy.reset(observations[0])
    # per path: the largest |u - u_reference| and that difference relative to |u_reference| there
    differences = {name: (0.0, 0.0) for name in list(runs)[1:]}
    for step, obs in enumerate(observations):
        inputs = {name: run(step, obs) for name, run in runs.items()}  # in turn: the same machine state
        for name in differences:
            gap = np.abs(inputs[name] - inputs["reference"])  # (3,)
            worst = int(np.argmax(gap))
            if gap[worst] > differences[name][0]:
                magnitude = max(abs(float(inputs["reference"][worst])), 1.0)
                differences[name] = (float(gap[worst]), float(gap[worst]) / magnitude)

    planner = runs["folded"].policy.planner
    buffer = runs["folded"].estimator.n_transitions
    print(f"torch {torch.__version__}, {args.threads} thread(s), buffer {buffer}, "
          f"horizon {planner.horizon}, {planner.n_step_sizes} step sizes x {planner.iterations} iterations")
    medians = {}
    for name, run in runs.items():
        total, update, plan = run.parts()
        medians[name] = (np.median(total), np.median(update), np.median(plan))
        print(f"{name}:")
        print(_summary("  control step (PB + MPC)", total))
        print(_summary("    PB update (3 epochs)", update))
        print(_summary("    MPC + LSTM state", plan))
    for name, (gap, relative) in differences.items():
        ratios = np.asarray(medians[name]) / np.asarray(medians["reference"])
        print(f"{name} / reference (medians): step {ratios[0]:.3f}, PB update {ratios[1]:.3f}, "
              f"MPC {ratios[2]:.3f}; largest difference of the applied inputs u from the reference's "
              f"{gap:.3g} ({relative:.2g} of |u| there)")
    print("first control step and first PB update (numba compiles the kernels there, or loads them from its "
          "cache): " + ", ".join(f"{name} {run.first:.2f} and {run.first_update:.2f} s"
                                 for name, run in runs.items()))
    ratios = np.asarray(medians["folded"]) / np.asarray(medians["folded, PyTorch"])
    print(f"folded / folded, PyTorch (medians, what the compiled kernels give): step {ratios[0]:.3f}, "
          f"PB update {ratios[1]:.3f}, MPC {ratios[2]:.3f}")
    config = runs["folded"].estimator.config
    pb, mpc = _products(network, buffer, config.epochs, planner.horizon, planner.n_step_sizes - 1,
                        planner.iterations)
    folded = medians["folded"]
    for name, products, measured in (("PB update", pb, folded[1]), ("MPC", mpc, folded[2]),
                                     ("control step", pb + mpc, folded[0])):
        gflop, floor_ms, rate, best = _gemm_floor(products, repeats)
        print(f"arithmetic floor, {name}: {gflop * 1e3:.0f} MFLOP of matrix products; at this core's sgemm "
              f"speed per shape ({rate:.1f} GFLOP/s over them, best shape {best:.1f}) {floor_ms:.2f} ms; "
              f"folded median / floor {measured / floor_ms:.1f}")


if __name__ == "__main__":
    main()

"""One control step at the paper's settings on one core, as the MPC policy runs it: the PB update on a full
buffer (N_max = 30, 3 epochs of MomentumSGD) plus the gradient MPC (N_step = 4, 5 step sizes as one batch,
3 iterations) and the LSTM state advance.

    taskset -c 0 .venv/bin/python benchmarks/bench_control_step.py --threads 1 [--steps 100]
        [--model runs/demo/model/ttnpb.pt]

Runs two policies on the same observations, step by step in turn, so that both see the same machine state:
the reference path (``MPCPolicy(..., folded=False)`` with ``PBEstimator(..., folded=False)``: the network's
own ``TTNPB.rollout`` and ``forward``) and the default folded path (:mod:`ttnpb.model.folded`). Prints the
median and p99 [ms] of the whole step and of its two parts for each, and the ratio of the medians
(folded / reference) and the largest difference of the applied inputs between the two. Without --model
the paper-size TTNPB with random weights is used (the cost does not depend on the weights). The 5 Hz budget
is 200 ms; the aim is a median under 10 ms. On one core of a 2-core AMD EPYC VM (torch 2.13, MKL) the
folded step took 32.7 ms against the reference's 56.6 ms (ratio 0.58; PB update 13.8 vs 15.9 ms, MPC 18.9
vs 40.6 ms). The PB update's nn.LSTM forward and backward over the buffer alone costs about 7 ms there.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ttnpb.model.network import TTNPB
from ttnpb.model.recognition import PBEstimator
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.tasks import TASK1
from ttnpb.robot.base import Observation, PoseTarget

WARM_UP = 40  # the buffer is full (30 transitions) from step 31 on; skip these steps


def _observation(rng: np.random.Generator) -> Observation:
    return Observation(forces=rng.normal(150.0, 40.0, size=(24, 3)), joint_angles=np.zeros(6),
                       hand_position=np.array([190.0, rng.uniform(-40, 40), -8.0]), joint_targets=np.zeros(6),
                       pose_target=PoseTarget(190.0, 0.0, -8.0), time=0.0)


class _TimedPolicy:
    """An adaptive MPC policy whose PB update is timed apart from the rest of the step."""

    def __init__(self, network: TTNPB, folded: bool) -> None:
        self.estimator = PBEstimator(network, folded=folded)
        self.policy = MPCPolicy(network, TASK1, estimator=self.estimator, folded=folded)
        self.total: list[float] = []
        self.update: list[float] = []
        original_update = self.estimator.update

        def timed_update() -> None:
            start = time.perf_counter()
            original_update()
            self.update.append(time.perf_counter() - start)

        self.estimator.update = timed_update  # type: ignore[method-assign]

    def __call__(self, step: int, obs: Observation) -> np.ndarray:
        start = time.perf_counter()
        u = self.policy(step, obs)
        elapsed = time.perf_counter() - start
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
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.model:
        from ttnpb.model.checkpoint import load_model

        network = load_model(args.model).network
    else:
        torch.manual_seed(0)
        network = TTNPB().eval()
    runs = {"reference": _TimedPolicy(network, folded=False), "folded": _TimedPolicy(network, folded=True)}
    rng = np.random.default_rng(0)
    observations = [_observation(rng) for _ in range(args.steps + WARM_UP)]
    for run in runs.values():
        run.policy.reset(observations[0])
    largest_difference = 0.0
    for step, obs in enumerate(observations):
        inputs = [run(step, obs) for run in runs.values()]  # in turn: the same machine state for both
        largest_difference = max(largest_difference, float(np.abs(inputs[0] - inputs[1]).max()))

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
    ratios = np.asarray(medians["folded"]) / np.asarray(medians["reference"])
    print(f"folded / reference (medians): step {ratios[0]:.3f}, PB update {ratios[1]:.3f}, "
          f"MPC {ratios[2]:.3f}")
    print(f"largest difference of the applied inputs u between the two paths: {largest_difference:.3g}")


if __name__ == "__main__":
    main()

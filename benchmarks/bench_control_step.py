"""One control step at the paper's settings on one core: the PB update on a full buffer (N_max = 30,
3 epochs of MomentumSGD) plus the gradient MPC (N_step = 4, 5 step sizes as one batch, 3 iterations).

    .venv/bin/python benchmarks/bench_control_step.py [--model models/ttnpb.pt] [--steps 200]

Prints the median and p99 [ms] of the whole step and of its two parts. Without --model the paper-size
TTNPB with random weights is used (the cost does not depend on the weights). The 5 Hz budget is 200 ms;
the aim is a median under 10 ms.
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


def _observation(rng: np.random.Generator) -> Observation:
    return Observation(forces=rng.normal(150.0, 40.0, size=(24, 3)), joint_angles=np.zeros(6),
                       hand_position=np.array([190.0, rng.uniform(-40, 40), -8.0]), joint_targets=np.zeros(6),
                       pose_target=PoseTarget(190.0, 0.0, -8.0), time=0.0)


def _summary(name: str, samples: list[float]) -> str:
    ms = np.asarray(samples) * 1e3
    return f"{name:<28} median {np.median(ms):7.2f} ms   p99 {np.percentile(ms, 99):7.2f} ms   (n={len(ms)})"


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
    estimator = PBEstimator(network)
    policy = MPCPolicy(network, TASK1, estimator=estimator)
    rng = np.random.default_rng(0)
    observations = [_observation(rng) for _ in range(args.steps + 40)]
    policy.reset(observations[0])

    total, update, plan = [], [], []
    original_update = estimator.update

    def timed_update() -> None:
        start = time.perf_counter()
        original_update()
        update.append(time.perf_counter() - start)

    estimator.update = timed_update  # type: ignore[method-assign]
    for step, obs in enumerate(observations):
        start = time.perf_counter()
        policy(step, obs)
        elapsed = time.perf_counter() - start
        if step >= 40:  # the buffer is full (30 transitions) from step 31 on; skip warm-up steps
            total.append(elapsed)
    update = update[-len(total):]
    plan = [t - u for t, u in zip(total, update, strict=True)]
    print(f"torch {torch.__version__}, {args.threads} thread(s), buffer {estimator.n_transitions}, "
          f"horizon {policy.planner.horizon}, {policy.planner.n_step_sizes} step sizes x "
          f"{policy.planner.iterations} iterations")
    print(_summary("control step (PB + MPC)", total))
    print(_summary("  PB update (3 epochs)", update))
    print(_summary("  MPC + LSTM state", plan))


if __name__ == "__main__":
    main()

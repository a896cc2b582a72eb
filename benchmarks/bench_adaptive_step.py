"""The Adaptive control step of this checkout against that of another checkout (the code before a change).

    git worktree add ../ttnpb-before COMMIT
    taskset -c 0 .venv/bin/python benchmarks/bench_adaptive_step.py --before-src ../ttnpb-before/src
        [--estimator hybrid] [--before-estimator paper] [--rounds 3] [--steps 100] [--warmup 15]
        [--threads 1] [--smoke]

``bench_estimators.py`` compares the estimators of one checkout with each other; this compares a step of
this checkout with a step of an older one, for a claim such as "the control step does not grow" made
against the code as it was. Each round runs two fresh processes, one after the other: the older
checkout's package (``--before-src`` first on ``PYTHONPATH``, its ``--before-estimator``) and this
checkout's (``--estimator``). Each process builds the paper-size TTNPB with the same random weights (the
cost does not depend on the weights), runs Adaptive's MPC policy for task 1 at the paper's planner settings
on the same random observations as ``bench_estimators.py``, and times each whole step (the estimator's
work on the new transition, the LSTM state advance and the MPC) after ``--warmup`` untimed steps (the
buffer filling). The hybrid's and the encoder's change detector is reset before each step, as in
``bench_estimators.py``: random observations would otherwise raise an alarm every few steps and keep
the buffer short. Prints each round's medians [ms] and the ratio of this checkout's to the older one's;
the rounds' ratios are the figures, since the machine's speed drifts between rounds. Only APIs both
checkouts have are used on the older side (``TTNPB``, ``PBEstimator``, ``MPCPolicy``, ``load_task``,
``Observation``); ``hybrid`` and ``encoder`` use this checkout's encoder API, which an older package may
lack (the worker's error is then printed in one line). ``--smoke`` runs
both sides from this checkout for a few steps (checks that it runs). Measured figures: docs/recognition.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ESTIMATORS = ("paper", "hybrid", "encoder")
SRC = Path(__file__).resolve().parent.parent / "src"  # this checkout's package


def _step_times(estimator: str, steps: int, warmup: int, threads: int) -> tuple[str, list[float]]:
    """Run ``warmup + steps`` Adaptive steps with ``estimator`` in this process; the package's path and the
    timed steps' durations [ms]."""
    import time

    import numpy as np
    import torch

    import ttnpb
    from ttnpb.arm.pose import PoseTarget
    from ttnpb.model.network import TTNPB, NetworkConfig
    from ttnpb.model.recognition import PBEstimator
    from ttnpb.planning.mpc import MPCPolicy
    from ttnpb.planning.tasks import load_task
    from ttnpb.robot.base import Observation

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    network = TTNPB(NetworkConfig()).eval()
    if estimator == "paper":
        online = PBEstimator(network)
    else:
        from ttnpb.model.encoder import EncoderConfig, FittedEncoder, PBEncoder
        from ttnpb.model.recognition import make_estimator

        # a nominal held-out RMSE sizes hybrid's refinement radius (the cost does not depend on it)
        encoder = FittedEncoder(PBEncoder(EncoderConfig()).eval(), network, torch.zeros(1, 2),
                                {"validation_rmse": 0.05})
        online = make_estimator(estimator, network, encoder)
    policy = MPCPolicy(network, load_task(1), estimator=online)
    rng = np.random.default_rng(0)
    times = []
    for step in range(warmup + steps):
        # bench_estimators.py's _observation, written out: that module imports names an older checkout lacks
        obs = Observation(forces=rng.normal(150.0, 40.0, size=(24, 3)), joint_angles=np.zeros(6),
                          hand_position=np.array([190.0, rng.uniform(-40, 40), -8.0]),
                          joint_targets=np.zeros(6), pose_target=PoseTarget(190.0, 0.0, -8.0), time=0.0)
        if hasattr(online, "detector"):  # a change every step would keep the buffer short
            online.detector.reset()
        started = time.perf_counter()
        policy(step, obs)
        if step >= warmup:
            times.append(1e3 * (time.perf_counter() - started))
    return str(Path(ttnpb.__file__).resolve().parent), times


def _run_side(src: Path, estimator: str, args: argparse.Namespace) -> tuple[str, list[float]]:
    """One fresh process with ``src`` first on the path: (its package's path, its step times [ms])."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")])
    command = [sys.executable, __file__, "--worker", estimator, "--steps", str(args.steps),
               "--warmup", str(args.warmup), "--threads", str(args.threads)]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        sys.exit(f"bench_adaptive_step: the {estimator} step with {src} failed "
                 f"(status {done.returncode}): {last}")
    result = json.loads(done.stdout.splitlines()[-1])
    return result["package"], result["times_ms"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before-src", type=Path, default=None,
                        help="the older checkout's src folder (its ttnpb package)")
    parser.add_argument("--estimator", choices=ESTIMATORS, default="hybrid", help="this checkout's estimator")
    parser.add_argument("--before-estimator", choices=ESTIMATORS, default="paper",
                        help="the older checkout's estimator")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the two processes")
    parser.add_argument("--steps", type=int, default=100, help="timed steps per process")
    parser.add_argument("--warmup", type=int, default=15, help="untimed first steps (buffer filling)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--smoke", action="store_true",
                        help="both sides from this checkout, a few steps (checks that it runs)")
    parser.add_argument("--worker", choices=ESTIMATORS, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    for name in ("rounds", "steps", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)}: expected at least 1")
    if args.warmup < 0:
        parser.error(f"--warmup {args.warmup}: expected 0 or more")
    if args.worker is not None:
        package, times = _step_times(args.worker, args.steps, args.warmup, args.threads)
        print(json.dumps({"package": package, "times_ms": times}))
        return
    if args.smoke:
        args.before_src, args.rounds, args.steps, args.warmup = SRC, 1, 3, 12
    if args.before_src is None:
        parser.error("--before-src is required (the older checkout's src folder), or --smoke")
    if not (args.before_src / "ttnpb" / "__init__.py").is_file():
        parser.error(f"--before-src {args.before_src}: no ttnpb package there (expected its src folder, "
                     "holding ttnpb/__init__.py)")
    import numpy as np

    ratios = []
    for round_index in range(args.rounds):
        before_package, before = _run_side(args.before_src.resolve(), args.before_estimator, args)
        after_package, after = _run_side(SRC, args.estimator, args)
        if round_index == 0:
            print(f"before: {args.before_estimator} with {before_package}")
            print(f"after:  {args.estimator} with {after_package}")
        ratio = float(np.median(after) / np.median(before))
        ratios.append(ratio)
        print(f"round {round_index + 1}: before median {np.median(before):6.2f} ms  p90 "
              f"{np.percentile(before, 90):6.2f} ms; after median {np.median(after):6.2f} ms  p90 "
              f"{np.percentile(after, 90):6.2f} ms; after / before {ratio:.3f}")
    print(f"after / before, median step, per round: {', '.join(f'{r:.3f}' for r in ratios)}")


if __name__ == "__main__":
    main()

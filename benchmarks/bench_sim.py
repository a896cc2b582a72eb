"""Real-time factor of the closed 5 Hz wiping loop on the simulator (IK, physics and sensor included).

Runs the Basic controller (``run_wipe`` with ``ConstantInput``) on one core and prints, for each surface,
the median over several runs of the time per 0.2 s control step and the real-time factor. Both wall-clock
and process CPU time are shown (CPU time is the fairer figure on a shared machine). Pin it to one core:

    taskset -c 0 .venv/bin/python benchmarks/bench_sim.py [--steps 200] [--runs 5] [--surfaces desk cardboard]
        [--smoke]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from ttnpb.config import WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig


def time_run(surface: str, steps: int, seed: int) -> tuple[float, float, int]:
    """(wall s, cpu s, steps done) of one trial of ``steps`` control steps, after connecting."""
    wipe = WipeConfig()
    with SimRobot(surface=surface, wipe=wipe) as robot:
        wall, cpu = time.perf_counter(), time.process_time()
        result = run_wipe(robot, ConstantInput(), steps, wipe, seed=seed, keep_records=False)
        return time.perf_counter() - wall, time.process_time() - cpu, result.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200, help="control steps per run (default 200)")
    parser.add_argument("--runs", type=int, default=5, help="runs per surface; the median is printed")
    parser.add_argument("--surfaces", nargs="+", default=["desk", "foam", "cardboard"])
    parser.add_argument("--smoke", action="store_true",
                        help="a few steps on one surface, to check the script runs (the tests run it)")
    args = parser.parse_args()
    if args.smoke:
        args.steps, args.runs, args.surfaces = 3, 1, ["desk"]
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    period = SimConfig().control_period  # [s] the simulator's control period
    print(f"closed 5 Hz loop, {args.steps} steps x {args.runs} runs, cores {cores}")
    print(f"{'surface':<15}{'wall ms/step':>14}{'cpu ms/step':>13}{'RTF (wall)':>12}{'RTF (cpu)':>11}")
    for surface in args.surfaces:
        walls, cpus = [], []
        for run in range(args.runs):
            wall, cpu, done = time_run(surface, args.steps, seed=run)
            if done < args.steps:
                print(f"  note: {surface} run {run} stopped early after {done} steps")
            walls.append(wall / max(done, 1))
            cpus.append(cpu / max(done, 1))
        wall_step, cpu_step = statistics.median(walls), statistics.median(cpus)
        print(f"{surface:<15}{wall_step * 1e3:>14.2f}{cpu_step * 1e3:>13.2f}"
              f"{period / wall_step:>11.1f}x{period / cpu_step:>10.1f}x")


if __name__ == "__main__":
    main()

"""Local processes against Ray on this machine: collection trials per minute for 1 and 2 workers, Ray's
overhead per unit of work, and the paper's set on a local Ray instance of 2 CPUs against ``--workers 2``.

For each worker count a local Ray instance of that many CPUs is started once (its start is timed apart),
then the same collection runs ``--repeats`` times alternately on local processes
(:class:`~ttnpb.execution.LocalExecutor`) and on Ray (:class:`~ttnpb.execution.RayExecutor`), so both see
the same load; the figures are medians, and the ratio Ray / local is taken between runs of the same round.
Both include the workers' start (a spawned process, a Ray worker) and their first import of the simulator.
The overhead per unit is the wall time per unit of one call with ``--units`` no-op units (median over
the rounds): what an empty unit of work costs (submission, pickling, the result's way back; for local
processes also the start of the pool, which every call makes afresh).

    .venv/bin/python benchmarks/bench_ray.py [--trials 6 --steps 200 --repeats 3] [--paper] [--smoke]

``--paper`` adds the paper's set (5 surfaces x 2 σ settings x 1000 steps) with 2 workers each way;
``--smoke`` is a quick check that everything runs (2 trials of 10 steps, 1 repeat).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from ttnpb.data.collection import collect_dataset
from ttnpb.execution import Executor, LocalExecutor, RayExecutor
from ttnpb.sim.materials import TRAINING_SURFACES


def _noop(x: int) -> int:
    return x


def _collect_s(executor: Executor, surfaces: list[str], sigmas: str, steps: int, seed: int) -> float:
    """[s] wall time of one collection on ``executor``."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        collect_dataset(Path(tmp) / "set.h5", surfaces, sigmas, steps, seed=seed, executor=executor,
                        progress=False)
        return time.perf_counter() - start


def _per_unit_ms(executor: Executor, units: int) -> float:
    start = time.perf_counter()
    executor.map(_noop, list(range(units)))
    return 1000.0 * (time.perf_counter() - start) / units


def _alternate(executors: dict[str, Executor], repeats: int, surfaces: list[str], sigmas: str, steps: int,
               ) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {name: [] for name in executors}
    for repeat in range(repeats):
        for name, executor in executors.items():
            times[name].append(_collect_s(executor, surfaces, sigmas, steps, seed=repeat))
            print(f"  round {repeat}: {name} {times[name][-1]:.1f} s", flush=True)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=6, help="trials of the trials-per-minute runs")
    parser.add_argument("--steps", type=int, default=200, help="steps per trial of those runs")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--units", type=int, default=200, help="no-op units of the overhead measure")
    parser.add_argument("--paper", action="store_true", help="also the paper's set with 2 workers each way")
    parser.add_argument("--smoke", action="store_true", help="2 trials of 10 steps, 1 repeat: does it run")
    args = parser.parse_args()
    if args.smoke:
        args.trials, args.steps, args.repeats, args.units = 2, 10, 1, 20
    surfaces = [TRAINING_SURFACES[i % len(TRAINING_SURFACES)] for i in range(args.trials)]
    if len(set(surfaces)) < len(surfaces):  # one trial per (surface, σ): two σ settings per surface
        surfaces, sigmas = surfaces[:(args.trials + 1) // 2], "both"
    else:
        sigmas = "large"
    rows = []
    for workers in (1, 2):
        start = time.perf_counter()
        ray = RayExecutor(workers=workers)
        ray.map(_noop, list(range(workers)))  # the workers exist
        started = time.perf_counter() - start
        print(f"{workers} worker(s): local Ray instance up in {started:.1f} s", flush=True)
        try:
            executors: dict[str, Executor] = {"local": LocalExecutor(workers), "ray": ray}
            times = _alternate(executors, args.repeats, surfaces, sigmas, args.steps)
            overhead = {name: statistics.median(_per_unit_ms(e, args.units) for _ in range(args.repeats))
                        for name, e in executors.items()}
            ratios = [r / loc for r, loc in zip(times["ray"], times["local"], strict=True)]
            rows.append((workers, times, overhead, statistics.median(ratios)))
            if args.paper and workers == 2:
                print("the paper's set (5 surfaces x 2 σ x 1000 steps), 2 workers:", flush=True)
                paper = _alternate(executors, max(1, args.repeats // 2), list(TRAINING_SURFACES), "both",
                                   10 if args.smoke else 1000)
                paper_ratios = [r / loc for r, loc in zip(paper["ray"], paper["local"], strict=True)]
        finally:
            ray.shutdown()
    trials = len(surfaces) * (2 if sigmas == "both" else 1)
    print(f"\n{trials} trials x {args.steps} steps, medians of {args.repeats} alternating rounds\n")
    print("| workers | local processes [trials/min] | Ray [trials/min] | Ray / local time | "
          "overhead per unit: local [ms] | Ray [ms] |")
    print("|---|---|---|---|---|---|")
    for workers, times, overhead, ratio in rows:
        print(f"| {workers} | {60 * trials / statistics.median(times['local']):.1f} | "
              f"{60 * trials / statistics.median(times['ray']):.1f} | {ratio:.3f} | "
              f"{overhead['local']:.2f} | {overhead['ray']:.2f} |")
    if args.paper:
        print(f"\npaper's set, 2 workers: local {statistics.median(paper['local']):.1f} s, "
              f"Ray {statistics.median(paper['ray']):.1f} s, "
              f"Ray / local {statistics.median(paper_ratios):.3f} (aim: <= 1.10)")


if __name__ == "__main__":
    main()

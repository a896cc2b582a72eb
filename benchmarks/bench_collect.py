"""Wall time to collect the paper-scale training set on the simulator.

Default: 5 training surfaces x 2 sigma settings x 1000 steps (10 trials, 10 000 steps) with 2 worker
processes, the same call as ``ttnpb collect --workers 2``. Prints the median over ``--repeats`` runs, the
time per step and the real-time factor (5 Hz steps of simulated time per second of wall time), and the CPU
time of the workers (the simulation) and of this process (the HDF5 writer), which on a busy machine say
more than the wall time: on N free cores the wall time is about max(worker CPU / N, writer CPU).

    .venv/bin/python benchmarks/bench_collect.py [--steps 1000] [--workers 2] [--repeats 1] [--wipe-config Y]
        [--smoke]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from ttnpb.config import WipeConfig
from ttnpb.data.collection import collect_dataset
from ttnpb.data.dataset import summarize
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import TRAINING_SURFACES


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="steps per trial")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--surfaces", default=",".join(TRAINING_SURFACES))
    parser.add_argument("--wipe-config", type=Path, default=None, help="YAML (default: the paper's config)")
    parser.add_argument("--smoke", action="store_true",
                        help="two short trials on one worker, to check the script runs (the tests run it)")
    args = parser.parse_args()
    if args.smoke:
        args.steps, args.workers, args.repeats, args.surfaces = 5, 1, 1, "desk"
    wipe_config = WipeConfig.from_yaml(args.wipe_config) if args.wipe_config else WipeConfig()
    period = SimConfig().control_period  # [s] the simulator's control period
    times, stored, worker_cpu, writer_cpu = [], 0, [], []
    for repeat in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "train.h5"
            start = time.perf_counter()
            self_before = resource.getrusage(resource.RUSAGE_SELF)
            children_before = resource.getrusage(resource.RUSAGE_CHILDREN)
            collect_dataset(out, args.surfaces, "both", args.steps, seed=repeat, workers=args.workers,
                            wipe_config=wipe_config, progress=False)
            times.append(time.perf_counter() - start)
            self_after = resource.getrusage(resource.RUSAGE_SELF)
            children_after = resource.getrusage(resource.RUSAGE_CHILDREN)
            writer_cpu.append(_cpu(self_after) - _cpu(self_before))
            worker_cpu.append(_cpu(children_after) - _cpu(children_before))
            rows = summarize(out)
            stored = sum(r.steps for r in rows)
            stopped = [r.name for r in rows if r.status != "complete"]
        print(f"run {repeat}: {times[-1]:.1f} s wall, {stored} steps stored, "
              f"CPU: workers {worker_cpu[-1]:.1f} s, this process {writer_cpu[-1]:.1f} s"
              + (f", ended early: {stopped}" if stopped else ""))
    median = statistics.median(times)
    print(f"collect {len(rows)} trials x {args.steps} steps, workers={args.workers}: "
          f"median {median:.1f} s wall "
          f"({1000 * median / max(stored, 1):.2f} ms per stored step, "
          f"{stored * period / median:.0f}x real time); median CPU per step: workers "
          f"{1000 * statistics.median(worker_cpu) / max(stored, 1):.2f} ms, this process "
          f"{1000 * statistics.median(writer_cpu) / max(stored, 1):.2f} ms")


def _cpu(usage: resource.struct_rusage) -> float:
    return usage.ru_utime + usage.ru_stime  # [s]


if __name__ == "__main__":
    main()

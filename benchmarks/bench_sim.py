"""Real-time factor of the closed 5 Hz wiping loop on the simulator (IK, physics and sensor included), against
the reference settings, and the fidelity figures of both.

Runs the Basic controller (``run_wipe`` with ``ConstantInput``) on one core and prints, for each surface,
the median over several runs of the time per 0.2 s control step and the real-time factor, for the
candidate settings (``SimConfig()``'s defaults, or ``--sim-config``) and for :data:`REFERENCE` (the
settings the speed work started from), timed in turn in the same run, and the ratio of the two. Both
wall-clock and process CPU time are shown (CPU time is the fairer figure on a shared machine). Pin it to
one core:

    taskset -c 0 .venv/bin/python benchmarks/bench_sim.py [--steps 150] [--runs 5]
        [--surfaces desk foam cardboard] [--sim-config Y] [--fidelity] [--smoke]

``--fidelity`` also measures, for both settings, what the simulator must keep whatever its speed: the
arm's compliance (``ttnpb compliance``'s rows on the Desk: true pad pose minus FK of the measured angles),
every preset's surface proxies (``ttnpb surfaces``) and whether their orderings hold, and where the Basic
controller settles on the Desk (mean F^ave_z over the last 15 of 45 steps; 200 ± 3), and prints them side
by side with their differences.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path

import numpy as np

from ttnpb.arm.kinematics import ArmKinematics
from ttnpb.commands.sim import compliance_rows
from ttnpb.config import WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.experiments.surface_proxies import check_orderings, measure_surface_proxies
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import PRESETS

# the settings the speed work started from, kept so that every run times and checks against them
REFERENCE = SimConfig(physics_timestep=0.002)


def time_run(surface: str, config: SimConfig, steps: int, seed: int) -> tuple[float, float, int]:
    """(wall s, cpu s, steps done) of one trial of ``steps`` control steps, after connecting."""
    wipe = WipeConfig()
    with SimRobot(surface=surface, config=config, wipe=wipe) as robot:
        wall, cpu = time.perf_counter(), time.process_time()
        result = run_wipe(robot, ConstantInput(), steps, wipe, seed=seed, keep_records=False)
        return time.perf_counter() - wall, time.process_time() - cpu, result.steps


def speed(configs: dict[str, SimConfig], surfaces: list[str], steps: int, runs: int) -> None:
    """Print ms per control step and real-time factor of each config on each surface, and their ratio."""
    print(f"closed 5 Hz loop, {steps} steps x {runs} runs per surface and setting (in turn)")
    print(f"{'surface':<11}{'setting':<11}{'wall ms/step':>13}{'cpu ms/step':>12}{'RTF (wall)':>12}"
          f"{'RTF (cpu)':>11}")
    for surface in surfaces:
        samples: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in configs}
        for run in range(runs):
            for name, config in configs.items():
                wall, cpu, done = time_run(surface, config, steps, seed=run)
                if done < steps:
                    print(f"  note: {surface} ({name}) run {run} stopped early after {done} steps")
                samples[name][0].append(wall / max(done, 1))
                samples[name][1].append(cpu / max(done, 1))
        cpu_medians = {}
        for name, config in configs.items():
            wall_step, cpu_step = (statistics.median(s) for s in samples[name])
            cpu_medians[name] = cpu_step
            period = config.control_period
            print(f"{surface:<11}{name:<11}{wall_step * 1e3:>13.2f}{cpu_step * 1e3:>12.2f}"
                  f"{period / wall_step:>11.1f}x{period / cpu_step:>10.1f}x")
        print(f"{surface:<11}{'speed-up':<11}{cpu_medians['reference'] / cpu_medians['candidate']:>36.2f}x "
              "(reference / candidate, CPU medians)")


def compliance_figures(config: SimConfig, steps: int = 60) -> dict[str, np.ndarray]:
    """``ttnpb compliance``'s rows on the Desk: label -> (|dxyz| [mm], droll, dpitch [deg])."""
    wipe = WipeConfig()
    with SimRobot("desk", config=config, wipe=wipe) as robot:
        result = run_wipe(robot, ConstantInput(), steps, wipe, seed=0)
    kinematics = ArmKinematics()
    out = {}
    for label, i in compliance_rows(result.records, wipe):
        record = result.records[i]
        error = record.true_pad_pose - kinematics.pad_pose(record.joint_angles)  # (6,) [mm, deg]
        out[label] = np.array([np.linalg.norm(error[:3]), error[3], error[4]])
    return out


def settle_figure(config: SimConfig, steps: int = 45) -> float:
    """Mean F^ave_z [sensor unit] of the Basic controller on the Desk over the last 15 of ``steps`` steps."""
    with SimRobot("desk", config=config) as robot:
        result = run_wipe(robot, ConstantInput(), steps, seed=0)
    return float(np.mean([r.forces[:, 2].mean() for r in result.records[-15:]]))


def fidelity(configs: dict[str, SimConfig], proxy_steps: int, smoke: bool) -> None:
    """Print the fidelity figures of each config side by side (see the module docstring)."""
    names = list(configs)
    print("\nfidelity (reference | candidate | difference)")
    settle = {name: settle_figure(config) for name, config in configs.items()}
    print(f"Basic on the Desk settles at F^ave_z {settle['reference']:.2f} | {settle['candidate']:.2f} | "
          f"{settle['candidate'] - settle['reference']:+.2f} (aim 200 ± 3)")
    if smoke:
        return
    rows = {name: compliance_figures(config) for name, config in configs.items()}
    print("compliance on the Desk, true pad pose minus FK(measured): |dxyz| [mm], droll, dpitch [deg]")
    for label in rows["reference"]:
        values = [rows[name].get(label, np.full(3, np.nan)) for name in names]
        print(f"  {label:<24}" + " | ".join(" ".join(f"{v:6.2f}" for v in row) for row in values)
              + " | " + " ".join(f"{v:+6.2f}" for v in values[1] - values[0]))
    proxies = {name: {spec: measure_surface_proxies(spec, proxy_steps, sim_config=config, seed=0)
                      for spec in PRESETS} for name, config in configs.items()}
    fields = ("friction", "softness", "texture", "commanded_travel", "mean_fz")
    print(f"surface proxies ({proxy_steps} steps, seed 0): " + ", ".join(fields))
    for spec in PRESETS:
        values = [np.array([getattr(proxies[name][spec], f) for f in fields]) for name in names]
        print(f"  {spec:<15}" + " | ".join(" ".join(f"{v:7.3f}" for v in row) for row in values)
              + " | " + " ".join(f"{v:+7.3f}" for v in values[1] - values[0]))
    for name in names:
        checks = check_orderings(proxies[name])
        failed = [statement for statement, holds in checks if not holds]
        print(f"orderings, {name}: " + ("all hold" if not failed else f"do NOT hold: {failed}"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150, help="control steps per run (default 150)")
    parser.add_argument("--runs", type=int, default=5, help="runs per surface; the median is printed")
    parser.add_argument("--surfaces", nargs="+", default=["desk", "foam", "cardboard"])
    parser.add_argument("--sim-config", type=Path, default=None,
                        help="candidate simulator settings (YAML; default: SimConfig's defaults)")
    parser.add_argument("--fidelity", action="store_true", help="also measure the fidelity figures of both")
    parser.add_argument("--proxy-steps", type=int, default=150, help="steps per surface for the proxies")
    parser.add_argument("--smoke", action="store_true",
                        help="a few steps on one surface, to check the script runs (the tests run it)")
    args = parser.parse_args()
    if args.smoke:
        args.steps, args.runs, args.surfaces, args.fidelity = 3, 1, ["desk"], True
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    candidate = SimConfig.from_yaml(args.sim_config) if args.sim_config else SimConfig()
    configs = {"reference": REFERENCE, "candidate": candidate}
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    changed = {f.name: getattr(candidate, f.name) for f in dataclasses.fields(SimConfig)
               if getattr(candidate, f.name) != getattr(REFERENCE, f.name)}
    print(f"cores {cores}; candidate differs from the reference in: {changed or 'nothing'}")
    speed(configs, args.surfaces, args.steps, args.runs)
    if args.fidelity:
        fidelity(configs, args.proxy_steps, args.smoke)


if __name__ == "__main__":
    main()

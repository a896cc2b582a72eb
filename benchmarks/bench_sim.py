"""Real-time factor of the closed 5 Hz wiping loop on the simulator (IK, physics and sensor included), against
the reference settings, where the time goes, and the fidelity figures of both.

Runs the Basic controller (``run_wipe`` with ``ConstantInput``) on one core and prints, for each surface,
the median over several runs of the time per 0.2 s control step and the real-time factor, for the
candidate (``SimConfig()``'s defaults and today's stepping, or ``--sim-config`` / ``--option``) and for
:data:`REFERENCE` (the settings and stepping the speed work started from), timed in turn in the same run,
and their ratio (of the CPU medians, and the median of the per-run ratios). Both wall-clock and process
CPU time are shown (CPU time is the fairer figure on a shared machine). Pin it to one core:

    taskset -c 0 .venv/bin/python benchmarks/bench_sim.py [--steps 150] [--runs 5]
        [--surfaces desk foam cardboard] [--sim-config Y] [--option NAME=VALUE ...] [--profile]
        [--fidelity] [--reference-python PY] [--smoke]

``--option NAME=VALUE`` sets a MuJoCo solver option on the candidate's built model (``cone=pyramidal``,
``tolerance=1e-6``, ``solver=CG``, ``noslip_iterations=1``, ``disable=refsafe``, ...): the levers that are
not :class:`SimConfig` fields, so that every figure of the benchmarks' README can be reproduced.

``--profile`` prints where a control step's time goes for both settings: physics (``mj_step``) against the
rest (IK, skin model, controller, Python), and per physics step MuJoCo's own stage timers (collision,
constraint construction, the constraint solver), the contacts, constraint rows and solver iterations.

``--fidelity`` also measures, for both settings, what the simulator must keep whatever its speed: the
arm's compliance (``ttnpb compliance``'s rows on the Desk: true pad pose minus FK of the measured angles),
every preset's surface proxies (``ttnpb surfaces``) and whether their orderings hold, and where the Basic
controller settles on the Desk (mean F^ave_z over the last 15 of 45 steps; 200 ± 3), and prints them side
by side with their differences.

``--reference-python PY`` runs the reference under another Python environment, one with other packages
(the MuJoCo version the speed work started from, 4.0.1, where this one has today's): a worker process of
``PY`` with this checkout's ``src`` first on its path runs the reference's trials and fidelity figures when
asked (one JSON line per request and reply on its stdin and stdout), in turn with the candidate's here,
so the ratio and the fidelity columns compare the two MuJoCo versions (and settings) in one run. The
profile's reference stays in this environment. ``--smoke`` runs its reference through such a worker of
this interpreter, so that the path is tested.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from ttnpb.arm.kinematics import ArmKinematics
from ttnpb.commands.sim import compliance_rows
from ttnpb.config import WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.experiments.surface_proxies import ProxyMeasurementError, check_orderings, proxies_from_records
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import PRESETS, get_surface

# MuJoCo options --option may set: those taken by name (the enum and its members' prefix), numbers, flags
_ENUM_OPTIONS = {"cone": (mujoco.mjtCone, "mjCONE_"), "solver": (mujoco.mjtSolver, "mjSOL_"),
                 "integrator": (mujoco.mjtIntegrator, "mjINT_"), "jacobian": (mujoco.mjtJacobian, "mjJAC_")}
_NUMBER_OPTIONS = ("iterations", "tolerance", "ls_iterations", "ls_tolerance", "noslip_iterations",
                   "noslip_tolerance", "impratio")
_FLAG_OPTIONS = {"disable": ("disableflags", mujoco.mjtDisableBit, "mjDSBL_"),
                 "enable": ("enableflags", mujoco.mjtEnableBit, "mjENBL_")}


@dataclasses.dataclass(frozen=True)
class Setting:
    """A simulator setting to time and check: the config, MuJoCo options set on the built model (the
    levers that are not :class:`SimConfig` fields) and how the physics is stepped."""

    config: SimConfig
    options: tuple[tuple[str, Any], ...] = ()  # (MjOption field, value) set after each model build
    # the stepping the speed work started from: the skin's contact sensors computed in every physics step
    # (today's backend computes them only in the step whose reading is taken; the physics is the same)
    sensors_every_step: bool = False

    def robot(self, surface: Any, wipe: WipeConfig | None = None) -> SimRobot:
        return _BenchRobot(self, surface=surface, config=self.config, wipe=wipe)


class _BenchRobot(SimRobot):
    """The simulator backend with a :class:`Setting`'s model options and stepping."""

    def __init__(self, setting: Setting, **kwargs: Any) -> None:
        self.setting = setting
        super().__init__(**kwargs)

    def _load(self, surface: Any) -> None:
        super()._load(surface)
        assert self.model is not None
        for name, value in self.setting.options:
            setattr(self.model.opt, name, value)

    def _step_physics(self, nstep: int) -> None:
        if not self.setting.sensors_every_step:
            super()._step_physics(nstep)
            return
        assert self.model is not None and self.data is not None
        if self.placed_shape is not None:
            self._place_tangent_planes()
        mujoco.mj_step(self.model, self.data, nstep=nstep)


# the settings and stepping the speed work started from, kept so that every run times and checks against them
REFERENCE = Setting(SimConfig(physics_timestep=0.002), sensors_every_step=True)


def parse_option(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` -> (MjOption field, value); a bad name or value is a one-line error (argparse)."""
    name, sep, value = text.partition("=")
    name, value = name.strip(), value.strip()
    if not sep or not value:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE, e.g. cone=pyramidal")
    if name in _ENUM_OPTIONS:
        enum, prefix = _ENUM_OPTIONS[name]
        members = {key[len(prefix):].lower(): member for key, member in enum.__members__.items()}
        if value.lower() not in members:
            raise argparse.ArgumentTypeError(f"{name}={value!r}: expected one of "
                                             f"{', '.join(sorted(members))}")
        return name, int(members[value.lower()])
    if name in _FLAG_OPTIONS:
        field, enum, prefix = _FLAG_OPTIONS[name]
        members = {key[len(prefix):].lower(): int(member) for key, member in enum.__members__.items()
                   if key.startswith(prefix)}
        if value.lower() not in members:
            raise argparse.ArgumentTypeError(f"{name}={value!r}: expected one of "
                                             f"{', '.join(sorted(members))}")
        return field, members[value.lower()]
    if name in _NUMBER_OPTIONS:
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}={value!r}: expected a number") from None
        if not number >= 0:
            raise argparse.ArgumentTypeError(f"{name}={value!r}: expected a number >= 0")
        return name, int(number) if name.endswith("iterations") else number
    valid = sorted([*_ENUM_OPTIONS, *_NUMBER_OPTIONS, *_FLAG_OPTIONS])
    raise argparse.ArgumentTypeError(f"unknown option {name!r}; valid names are {', '.join(valid)}")


def _merge_options(options: list[tuple[str, Any]]) -> tuple[tuple[str, Any], ...]:
    """Options as (field, value), the disable/enable flags of several --option combined into one mask."""
    merged: dict[str, Any] = {}
    for field, value in options:
        merged[field] = merged.get(field, 0) | value if field.endswith("flags") else value
    return tuple(merged.items())


def time_run(surface: str, setting: Setting, steps: int, seed: int) -> tuple[float, float, int]:
    """(wall s, cpu s, steps done) of one trial of ``steps`` control steps, after connecting."""
    wipe = WipeConfig()
    with setting.robot(surface, wipe) as robot:
        wall, cpu = time.perf_counter(), time.process_time()
        result = run_wipe(robot, ConstantInput(), steps, wipe, seed=seed, keep_records=False)
        return time.perf_counter() - wall, time.process_time() - cpu, result.steps


# (surface, steps, seed) -> (wall s, cpu s, steps done) of one timed trial, here or in a worker process
Runner = Callable[[str, int, int], tuple[float, float, int]]


def local_runner(setting: Setting) -> Runner:
    """A runner that times ``setting``'s trials in this process."""
    return lambda surface, steps, seed: time_run(surface, setting, steps, seed)


def speed(runners: dict[str, Runner], periods: dict[str, float], surfaces: list[str], steps: int,
          runs: int) -> None:
    """Print ms per control step and real-time factor of each runner ("reference", "candidate") on each
    surface, and their ratio; ``periods`` [s] the control period of each."""
    print(f"closed 5 Hz loop, {steps} steps x {runs} runs per surface and setting (in turn)")
    print(f"{'surface':<11}{'setting':<11}{'wall ms/step':>13}{'cpu ms/step':>12}{'RTF (wall)':>12}"
          f"{'RTF (cpu)':>11}")
    for surface in surfaces:
        samples: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in runners}
        for run in range(runs):
            for name, runner in runners.items():
                wall, cpu, done = runner(surface, steps, run)
                if done < steps:
                    print(f"  note: {surface} ({name}) run {run} stopped early after {done} steps")
                samples[name][0].append(wall / max(done, 1))
                samples[name][1].append(cpu / max(done, 1))
        cpu_medians = {}
        for name in runners:
            wall_step, cpu_step = (statistics.median(s) for s in samples[name])
            cpu_medians[name] = cpu_step
            print(f"{surface:<11}{name:<11}{wall_step * 1e3:>13.2f}{cpu_step * 1e3:>12.2f}"
                  f"{periods[name] / wall_step:>11.1f}x{periods[name] / cpu_step:>10.1f}x")
        pair_ratio = statistics.median(r / c for r, c in zip(samples["reference"][1], samples["candidate"][1],
                                                             strict=True))
        print(f"{surface:<11}{'speed-up':<11}{cpu_medians['reference'] / cpu_medians['candidate']:>36.2f}x "
              f"(reference / candidate, CPU medians; median of the per-run ratios {pair_ratio:.2f}x)")


_STAGES = (("collision", mujoco.mjtTimer.mjTIMER_POS_COLLISION),
           ("constraint build", mujoco.mjtTimer.mjTIMER_POS_MAKE),
           ("solver", mujoco.mjtTimer.mjTIMER_CONSTRAINT))


def profile(settings: dict[str, Setting], surfaces: list[str], steps: int) -> None:
    """Print where a control step's time goes (see the module docstring), one trial per surface and
    setting: the first times it as it runs, the second steps the physics one step at a time to count.
    Wall time, as MuJoCo's timers measure; the trial's start (settling, offset) is included."""
    wipe = WipeConfig()
    print(f"\nwhere a control step's time goes ({steps} steps, one trial each; wall time, MuJoCo's timers)")
    print(f"{'surface':<11}{'setting':<11}{'ms/step':>8}{'physics':>9}{'rest':>7} |{'phys/step':>10}"
          f"{'us each':>8}" + "".join(f"{label:>18}" for label, _ in _STAGES)
          + f"{'other':>7} |{'contacts':>9}{'rows':>6}{'iter':>6}{'iter first / others':>21}")
    for surface in surfaces:
        for name, setting in settings.items():
            with setting.robot(surface, wipe) as robot:
                assert robot.data is not None
                before = {timer: (robot.data.timer[timer].duration, robot.data.timer[timer].number)
                          for timer in (mujoco.mjtTimer.mjTIMER_STEP, *(t for _, t in _STAGES))}
                wall = time.perf_counter()
                run_wipe(robot, ConstantInput(), steps, wipe, seed=0, keep_records=False)
                wall = time.perf_counter() - wall
                spent = {timer: (robot.data.timer[timer].duration - d0, robot.data.timer[timer].number - n0)
                         for timer, (d0, n0) in before.items()}  # [s], calls
            physics, count = spent[mujoco.mjtTimer.mjTIMER_STEP]
            count = max(count, 1)  # physics steps
            per_step = physics / count  # [s]
            stages = [spent[timer][0] / count for _, timer in _STAGES]  # [s] per physics step
            contacts, rows, iterations, first, others = _count_per_step(setting, surface, steps, wipe)
            print(f"{surface:<11}{name:<11}{wall / steps * 1e3:>8.2f}{physics / steps * 1e3:>9.2f}"
                  f"{(wall - physics) / steps * 1e3:>7.2f} |{count / steps:>10.0f}{per_step * 1e6:>8.1f}"
                  + "".join(f"{t * 1e6:>8.1f} us ({t / per_step:4.0%})" for t in stages)
                  + f"{1 - sum(stages) / per_step:>7.0%} |{contacts:>9.1f}{rows:>6.1f}{iterations:>6.2f}"
                  f"{first:>13.2f} / {others:4.2f}")


def _count_per_step(setting: Setting, surface: str, steps: int,
                    wipe: WipeConfig) -> tuple[float, float, float, float, float]:
    """Means over a trial, per physics step: (contacts, constraint rows, solver iterations, iterations in
    the first step after the servo set points change (every sensor sample), iterations in the others)."""
    tally: list[tuple[int, int, int, int]] = []
    with setting.robot(surface, wipe) as robot:
        model, data = robot.model, robot.data

        def one_at_a_time(nstep: int) -> None:
            if robot.placed_shape is not None:
                robot._place_tangent_planes()
            for k in range(nstep):
                mujoco.mj_step(model, data)
                tally.append((data.ncon, data.nefc, int(data.solver_niter[0]), k))

        robot._step_physics = one_at_a_time  # type: ignore[method-assign]
        run_wipe(robot, ConstantInput(), steps, wipe, seed=0, keep_records=False)
    counts = np.array(tally, dtype=float)  # (physics steps, 4)
    first = counts[:, 3] == 0
    return (*(float(v) for v in counts[:, :3].mean(axis=0)), float(counts[first, 2].mean()),
            float(counts[~first, 2].mean()) if np.any(~first) else float("nan"))


def compliance_figures(setting: Setting, steps: int = 60) -> dict[str, np.ndarray]:
    """``ttnpb compliance``'s rows on the Desk: label -> (|dxyz| [mm], droll, dpitch [deg])."""
    wipe = WipeConfig()
    with setting.robot("desk", wipe) as robot:
        result = run_wipe(robot, ConstantInput(), steps, wipe, seed=0)
    kinematics = ArmKinematics()
    out = {}
    for label, i in compliance_rows(result.records, wipe):
        record = result.records[i]
        error = record.true_pad_pose - kinematics.pad_pose(record.joint_angles)  # (6,) [mm, deg]
        out[label] = np.array([np.linalg.norm(error[:3]), error[3], error[4]])
    return out


def settle_figure(setting: Setting, steps: int = 45) -> float:
    """Mean F^ave_z [sensor unit] of the Basic controller on the Desk over the last 15 of ``steps`` steps."""
    with setting.robot("desk") as robot:
        result = run_wipe(robot, ConstantInput(), steps, seed=0)
    return float(np.mean([r.forces[:, 2].mean() for r in result.records[-15:]]))


def proxy_figures(setting: Setting, surface: str, steps: int) -> Any:
    """``ttnpb surfaces``' proxies of one preset under ``setting`` (as ``measure_surface_proxies``)."""
    spec = get_surface(surface)
    wipe = WipeConfig()
    policy = ConstantInput()
    with setting.robot(spec, wipe) as robot:
        result = run_wipe(robot, policy, steps, wipe, seed=0)
        top = robot.surface_top
    if result.violation is not None:
        raise ProxyMeasurementError(f"surface {spec.name!r}: the wipe stopped: {result.violation}")
    return proxies_from_records(spec.name, result.records, f_ref=float(policy.u[2]),
                                contact_threshold=wipe.safety.contact_threshold, surface_top=top)


_PROXY_FIELDS = ("friction", "softness", "texture", "commanded_travel", "mean_fz")


def fidelity_figures(setting: Setting, proxy_steps: int, smoke: bool) -> dict[str, Any]:
    """The fidelity figures of ``setting`` as plain numbers (a worker sends them as JSON): ``settle``
    [sensor unit]; unless ``smoke``, ``compliance`` {row label: [|dxyz| mm, droll, dpitch deg]},
    ``proxies`` {preset: the _PROXY_FIELDS} and ``failed`` (the orderings that do not hold)."""
    figures: dict[str, Any] = {"settle": settle_figure(setting)}
    if smoke:
        return figures
    figures["compliance"] = {label: row.tolist() for label, row in compliance_figures(setting).items()}
    proxies = {spec: proxy_figures(setting, spec, proxy_steps) for spec in PRESETS}
    figures["proxies"] = {spec: [float(getattr(p, f)) for f in _PROXY_FIELDS] for spec, p in proxies.items()}
    figures["failed"] = [statement for statement, holds in check_orderings(proxies) if not holds]
    return figures


def print_fidelity(figures: dict[str, dict[str, Any]], proxy_steps: int) -> None:
    """Print the reference's and the candidate's fidelity figures side by side with their differences."""
    reference, candidate = figures["reference"], figures["candidate"]
    print("\nfidelity (reference | candidate | difference)")
    print(f"Basic on the Desk settles at F^ave_z {reference['settle']:.2f} | {candidate['settle']:.2f} | "
          f"{candidate['settle'] - reference['settle']:+.2f} (aim 200 ± 3)")
    if "compliance" not in reference:  # smoke
        return
    print("compliance on the Desk, true pad pose minus FK(measured): |dxyz| [mm], droll, dpitch [deg]")
    for label in reference["compliance"]:
        values = [np.asarray(f["compliance"].get(label, [np.nan] * 3)) for f in (reference, candidate)]
        print(f"  {label:<24}" + " | ".join(" ".join(f"{v:6.2f}" for v in row) for row in values)
              + " | " + " ".join(f"{v:+6.2f}" for v in values[1] - values[0]))
    print(f"surface proxies ({proxy_steps} steps, seed 0): " + ", ".join(_PROXY_FIELDS))
    for spec in reference["proxies"]:
        values = [np.asarray(f["proxies"][spec]) for f in (reference, candidate)]
        print(f"  {spec:<15}" + " | ".join(" ".join(f"{v:7.3f}" for v in row) for row in values)
              + " | " + " ".join(f"{v:+7.3f}" for v in values[1] - values[0]))
    for name, f in figures.items():
        print(f"orderings, {name}: " + ("all hold" if not f["failed"] else f"do NOT hold: {f['failed']}"))


# -- the reference in another Python environment ---------------------------------------------------------
_SRC = Path(__file__).resolve().parent.parent / "src"  # this checkout's package, first on the worker's path


class ReferenceWorker:
    """:data:`REFERENCE` run by another Python interpreter (an environment with other packages, such as
    an older MuJoCo) with this checkout's ``src`` first on its path: one worker process (this script with
    ``--serve``) that answers one JSON request per line on its stdin with one JSON line on its stdout."""

    def __init__(self, python: str) -> None:
        self.python = python
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_SRC), env.get("PYTHONPATH", "")) if p)
        self._stderr = tempfile.TemporaryFile(mode="w+")  # the worker's messages, shown if it fails
        try:
            self._process = subprocess.Popen([python, str(Path(__file__).resolve()), "--serve"], env=env,
                                             stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                             stderr=self._stderr, text=True)
        except OSError as error:
            raise SystemExit(f"bench_sim.py: --reference-python {python}: cannot run it "
                             f"({error.strerror})") from None
        # {"mujoco": version, "package": where its ttnpb was imported from}
        self.versions = self.ask({"task": "versions"})

    def ask(self, request: dict[str, Any]) -> Any:
        """Send one request, return the worker's reply; its last message line if it died."""
        assert self._process.stdin is not None and self._process.stdout is not None
        try:
            self._process.stdin.write(json.dumps(request) + "\n")
            self._process.stdin.flush()
        except BrokenPipeError:
            pass  # it has exited; readline returns "" and the message below says why
        line = self._process.stdout.readline()
        if not line:
            self._process.wait()
            self._stderr.seek(0)
            said = [text for text in self._stderr.read().splitlines() if text.strip()]
            raise SystemExit(f"bench_sim.py: the reference worker ({self.python}) exited with status "
                             f"{self._process.returncode}: {said[-1] if said else 'no message'}")
        return json.loads(line)

    def runner(self) -> Runner:
        def run(surface: str, steps: int, seed: int) -> tuple[float, float, int]:
            wall, cpu, done = self.ask({"task": "time", "surface": surface, "steps": steps, "seed": seed})
            return float(wall), float(cpu), int(done)
        return run

    def fidelity(self, proxy_steps: int, smoke: bool) -> dict[str, Any]:
        return self.ask({"task": "fidelity", "proxy_steps": proxy_steps, "smoke": smoke})

    def close(self) -> None:
        if self._process.stdin is not None:
            self._process.stdin.close()
        self._process.wait(timeout=60)
        self._stderr.close()


def serve() -> None:
    """The worker's loop (``--serve``): answer each JSON request on stdin with one JSON line on stdout,
    for :data:`REFERENCE`; everything else the process prints goes to stderr."""
    import ttnpb

    replies, sys.stdout = sys.stdout, sys.stderr
    for line in sys.stdin:
        request = json.loads(line)
        task = request["task"]
        if task == "versions":
            reply: Any = {"mujoco": mujoco.__version__, "package": str(Path(ttnpb.__file__).parent)}
        elif task == "time":
            reply = time_run(request["surface"], REFERENCE, request["steps"], request["seed"])
        elif task == "fidelity":
            reply = fidelity_figures(REFERENCE, request["proxy_steps"], request["smoke"])
        else:
            raise ValueError(f"unknown request {task!r}")
        replies.write(json.dumps(reply) + "\n")
        replies.flush()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150, help="control steps per run (default 150)")
    parser.add_argument("--runs", type=int, default=5, help="runs per surface; the median is printed")
    parser.add_argument("--surfaces", nargs="+", default=["desk", "foam", "cardboard"])
    parser.add_argument("--sim-config", type=Path, default=None,
                        help="candidate simulator settings (YAML; default: SimConfig's defaults)")
    parser.add_argument("--option", type=parse_option, action="append", default=[], metavar="NAME=VALUE",
                        help="a MuJoCo option set on the candidate's model (cone, solver, integrator, "
                             "jacobian, iterations, tolerance, ls_iterations, ls_tolerance, "
                             "noslip_iterations, noslip_tolerance, impratio, disable=FLAG, enable=FLAG); "
                             "repeatable")
    parser.add_argument("--profile", action="store_true", help="also print where a control step's time goes")
    parser.add_argument("--fidelity", action="store_true", help="also measure the fidelity figures of both")
    parser.add_argument("--proxy-steps", type=int, default=150, help="steps per surface for the proxies")
    parser.add_argument("--reference-python", default=None, metavar="PY",
                        help="run the reference under this Python interpreter (another environment, e.g. "
                             "with MuJoCo 4.0.1), with this checkout's src first on its path")
    parser.add_argument("--smoke", action="store_true",
                        help="a few steps on one surface, to check the script runs (the tests run it)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)  # the reference worker
    args = parser.parse_args()
    if args.serve:
        serve()
        return
    if args.smoke:
        args.steps, args.runs, args.surfaces, args.fidelity, args.profile = 3, 1, ["desk"], True, True
        args.reference_python = args.reference_python or sys.executable
    for name in ("steps", "runs", "proxy_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: expected at least 1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    config = SimConfig.from_yaml(args.sim_config) if args.sim_config else SimConfig()
    candidate = Setting(config, _merge_options(args.option))
    settings = {"reference": REFERENCE, "candidate": candidate}
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    changed: dict[str, Any] = {f.name: getattr(config, f.name) for f in dataclasses.fields(SimConfig)
                               if getattr(config, f.name) != getattr(REFERENCE.config, f.name)}
    changed.update(dict(candidate.options))
    changed["stepping"] = "contact sensors in the sampled physics step only (reference: in every step)"
    worker = ReferenceWorker(args.reference_python) if args.reference_python else None
    runners = {"reference": worker.runner() if worker is not None else local_runner(REFERENCE),
               "candidate": local_runner(candidate)}
    if worker is not None and worker.versions["mujoco"] != mujoco.__version__:
        changed["MuJoCo"] = f"{mujoco.__version__} (reference: {worker.versions['mujoco']})"
    print(f"cores {cores}; candidate differs from the reference in: {changed}")
    print(f"candidate: {sys.executable}, MuJoCo {mujoco.__version__}; reference: "
          + (f"{args.reference_python}, MuJoCo {worker.versions['mujoco']}, ttnpb from "
             f"{worker.versions['package']}" if worker is not None else "the same"))
    periods = {name: setting.config.control_period for name, setting in settings.items()}
    try:
        speed(runners, periods, args.surfaces, args.steps, args.runs)
        if args.profile:
            profile(settings, args.surfaces, args.steps)
        if args.fidelity:
            figures = {"reference": worker.fidelity(args.proxy_steps, args.smoke) if worker is not None
                       else fidelity_figures(REFERENCE, args.proxy_steps, args.smoke),
                       "candidate": fidelity_figures(candidate, args.proxy_steps, args.smoke)}
            print_fidelity(figures, args.proxy_steps)
    finally:
        if worker is not None:
            worker.close()


if __name__ == "__main__":
    main()

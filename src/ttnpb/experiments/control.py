"""Contact-control experiments: the closed loop with the MPC for a task, and the paper's
comparison of controllers.

Controllers: **basic** (constant u: τ_ref = 0, f_ref_z = 200), **correct** (MPC with the PB learned for the
surface under the pad), **wrong** (MPC with the PB learned for another surface), **adaptive** (MPC with
the PB estimator running during control from p = 0, beyond the paper). A run's PB may also be given as a
surface name, ``online`` or a pair ``x,y`` (:func:`resolve_pb`).

E_ave is the mean of the task's evaluation value E over the steps after ``warmup`` (**choice**: 20 steps,
the approach from the start height takes about 16 steps at the 5 mm/step limit of the P-controller, and is
the same for every controller). Beside it each run keeps L_ave, the mean of the task's own loss on the
measured forces over the same steps: what the planner minimises, measured rather than predicted. The
paper's E2 is not its task-2 loss (E2 divides the shear spread by mean |F_y|; the loss, Variance(F_y), is
lowered by pressing less), so a controller can win on one and lose on the other, and the report shows
both. Every run keeps its per-step log (forces, u, E, the loss, PB), so a report can draw taxel heat maps
of any run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import WipeConfig, check_count, check_seed, config_or_default, is_integer
from ttnpb.control.loop import StepRecord, prepare_policy, run_wipe
from ttnpb.execution import Executor
from ttnpb.model.recognition import RecognitionConfig
from ttnpb.planning.mpc import MPCPolicy, PlannerConfig
from ttnpb.planning.policies import ControllerError, make_policy, resolve_pb
from ttnpb.planning.tasks import INPUT_NAMES, Task, TaskError, load_task
from ttnpb.plotting import pyplot, save_figure
from ttnpb.robot.base import Robot
from ttnpb.robot.surface import SurfaceLike, surface_ref

CONTROLLERS = ("basic", "correct", "wrong", "adaptive")
WARMUP_STEPS = 20  # [steps] excluded from E_ave (the approach to the surface)


@dataclass
class ControlRun:
    """The per-step log of one closed-loop run and its evaluation."""

    surface: str
    task: str
    controller: str  # basic | correct | wrong | adaptive | the --pb text
    seed: int
    errors: np.ndarray  # (T,) E_t of the task on the measured forces
    losses: np.ndarray  # (T,) the task's loss (no smoothing term) on the measured forces
    inputs: np.ndarray  # (T, 3) u_t applied
    forces: np.ndarray  # (T, 24, 3) F_t [sensor unit]
    positions: np.ndarray  # (T, 3) x_t [mm]
    pbs: np.ndarray | None  # (T, 2) PB used at each step (None for basic)
    warmup: int
    key_input: int  # index of u that matters most for the task
    stopped: str | None = None

    def _after_warmup(self, values: np.ndarray) -> np.ndarray:
        """The steps after the warm-up (all of them in a run no longer than the warm-up)."""
        tail = values[self.warmup:]
        return tail if len(tail) else values

    @property
    def e_ave(self) -> float:
        """Mean E over the steps after the warm-up."""
        return float(np.mean(self._after_warmup(self.errors)))

    @property
    def e_median(self) -> float:
        """E of the median frame after the warm-up: unlike the mean, not carried by a few frames (task 2's
        E2 is a ratio whose denominator falls towards 0 where the stroke reverses)."""
        return float(np.median(self._after_warmup(self.errors)))

    @property
    def loss_ave(self) -> float:
        """Mean of the task's loss on the measured forces over the steps after the warm-up."""
        return float(np.mean(self._after_warmup(self.losses)))

    @property
    def input_ave(self) -> list[float]:
        """Mean applied u = (τ_ref_roll, τ_ref_pitch, f_ref_z) over the steps after the warm-up."""
        return [float(v) for v in np.mean(self._after_warmup(self.inputs), axis=0)]

    def save(self, path: str | Path) -> Path:
        """The per-step log as .npz (forces, inputs, errors, positions, pbs) with the run's attributes."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, forces=self.forces, inputs=self.inputs, errors=self.errors,
                            losses=self.losses, positions=self.positions,
                            pbs=self.pbs if self.pbs is not None else np.zeros((0, 2)),
                            attrs=json.dumps({"surface": self.surface, "task": self.task,
                                              "controller": self.controller, "seed": self.seed,
                                              "warmup": self.warmup, "e_ave": self.e_ave,
                                              "loss_ave": self.loss_ave,
                                              "key_input": INPUT_NAMES[self.key_input],
                                              "stopped": self.stopped}))
        return path


def resolve_estimator(model_path: str | Path, model, estimator: str | None,
                      encoder_path: str | Path | None = None) -> tuple[str, Any]:
    """(estimator name, FittedEncoder or None) for Adaptive: ``None`` picks ``hybrid`` when the model
    has an encoder (``encoder_path``, or the file beside the model), else ``paper``; an estimator that
    needs the encoder fails here, before the robot moves, when there is none."""
    from ttnpb.model.encoder import load_encoder_for

    estimator = estimator_name(model_path, estimator, encoder_path)
    if estimator == "paper":
        return estimator, None
    return estimator, load_encoder_for(model_path, model, encoder_path)


def estimator_name(model_path: str | Path, estimator: str | None, encoder_path: str | Path | None = None
                   ) -> str:
    """The estimator Adaptive runs: ``estimator``, or for ``None`` ``hybrid`` when an encoder is named
    (``encoder_path``: a missing file then fails where it is loaded, never falls back to ``paper``) or lies
    beside the model, and ``paper`` when not. It opens no file, so a command checks its flags against it
    before it loads anything."""
    from ttnpb.model.encoder import encoder_path_for

    if estimator is not None:
        return estimator
    return "hybrid" if encoder_path is not None or encoder_path_for(model_path).is_file() else "paper"


def check_warmup(warmup: Any, where: str = "warmup") -> int:
    """``warmup`` (the first steps left out of E_ave) if it is an integer >= 0, else ControllerError
    naming ``where`` (the argument, or the command's flag)."""
    if not is_integer(warmup) or warmup < 0:
        raise ControllerError(f"{where} = {warmup!r}: expected an integer >= 0 (steps left out of E_ave)")
    return int(warmup)


def run_control(model, surface: SurfaceLike, task: Task | int | str, controller: str = "correct",
                steps: int = 100, seed: int = 0, *, pb_surface: str | None = None,
                wrong_surface: str | None = None, warmup: int = WARMUP_STEPS,
                planner: PlannerConfig | None = None, recognition: RecognitionConfig | None = None,
                wipe_config: WipeConfig | None = None, sim_config: Any = None, backend: str = "sim",
                robot: Robot | None = None, progress: Any = None, shape: Any = None,
                surface_path: Any = None, estimator: str = "paper", encoder: Any = None,
                on_step: Callable[[StepRecord, float, np.ndarray | None], None] | None = None) -> ControlRun:
    """One closed-loop run (MPC or Basic → u → P-controller → IK → robot) on ``surface``.

    ``model``: a :class:`~ttnpb.model.checkpoint.TrainedModel` or the path of its file. ``controller``
    is a controller or PB spec (:func:`~ttnpb.planning.policies.resolve_pb`); ``correct``
    uses the trained PB of ``pb_surface`` (default: the trained surface of ``surface``'s name).
    ``robot``: an already connected robot (e.g. hardware); otherwise one is made by the factory.
    ``shape`` curves the simulated sheet and ``surface_path`` (a
    :class:`ttnpb.control.surface_path.SurfacePath`) wipes along a fitted surface (None: the flat-plane
    path); ``estimator`` and ``encoder``: the online PB estimator of Adaptive (see :func:`make_policy`).
    ``on_step(record, error, pb)`` is called as soon as each step is recorded, with the loop's
    :class:`~ttnpb.control.loop.StepRecord`, the step's E and the PB the planner used (None for Basic):
    the values the returned run holds for that step, so a caller can write them out while the run goes on.
    """
    from ttnpb.model.checkpoint import load_model
    from ttnpb.robot.factory import create_robot

    check_count("steps", steps, ControllerError)
    check_seed("seed", seed, ControllerError)
    check_warmup(warmup)
    if isinstance(model, (str, Path)):
        model = load_model(model)
    task = load_task(task)
    wipe_config = config_or_default("wipe_config", wipe_config, WipeConfig, ControllerError)
    on_simulator = robot.backend == "sim" if robot is not None else backend == "sim"
    ref = surface_ref(surface, simulated=on_simulator)
    surface_name = ref.name
    pb = resolve_pb(model, controller, pb_surface or surface_name, wrong_surface, what="controller")
    policy = make_policy(model, task, pb, planner, recognition, wipe_config, estimator, encoder)
    prepare_policy(policy)  # before a robot of its own connects (run_wipe would, after)
    errors: list[float] = []
    losses: list[float] = []
    pbs: list[np.ndarray] = []

    def record_step(record: StepRecord) -> None:
        errors.append(task.evaluate(record.forces))
        losses.append(task.frame_loss(record.forces))
        if not math.isfinite(errors[-1]):  # a NaN E would average into a NaN E_ave and break the plots
            value = errors.pop()
            losses.pop()
            raise TaskError(f"task {task.name!r}: its evaluation of the measured frame is {value}, "
                            "expected a finite number")
        if isinstance(policy, MPCPolicy):
            pbs.append(policy.pb)
        if on_step is not None:
            on_step(record, errors[-1], pbs[-1] if isinstance(policy, MPCPolicy) else None)

    own_robot = robot is None
    if own_robot:
        robot = create_robot(backend, surface=ref, sim_config=sim_config, shape=shape)
        robot.connect()
    try:
        result = run_wipe(robot, policy, steps, wipe_config, seed=seed, on_step=record_step,
                          progress=progress, surface_path=surface_path)
    except TaskError as err:  # the user's task failed during the run: say at which step
        raise TaskError(f"{err} (at step {len(losses)})") from None
    finally:
        if own_robot:
            robot.disconnect()
    records = result.records
    if not records:
        raise ControllerError(f"control on {surface_name!r} recorded no step ({result.violation})")
    return ControlRun(
        surface=surface_name, task=task.name, controller=str(controller), seed=seed,
        errors=np.asarray(errors), losses=np.asarray(losses), inputs=np.stack([r.u for r in records]),
        forces=np.stack([r.forces for r in records]), positions=np.stack([r.hand_position for r in records]),
        pbs=np.stack(pbs) if pbs else None, warmup=warmup, key_input=task.key_input,
        stopped=_stop_reason(result),
    )


def _stop_reason(result) -> str | None:
    if result.violation is not None:
        return str(result.violation)
    return "interrupted" if result.interrupted else None


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


def plot_errors(runs: Sequence[ControlRun], path: str | Path, title: str = "") -> Path:
    """E over time, mean over seeds (band: min..max) per controller."""
    plt = pyplot()
    figure, axes = plt.subplots(figsize=(7.0, 3.8), constrained_layout=True)
    for controller in dict.fromkeys(r.controller for r in runs):
        group = [r.errors for r in runs if r.controller == controller]
        length = min(len(g) for g in group)
        stack = np.stack([g[:length] for g in group])  # (seeds, T)
        line, = axes.plot(stack.mean(0), label=controller)
        axes.fill_between(np.arange(length), stack.min(0), stack.max(0), color=line.get_color(), alpha=0.15)
    warmup = runs[0].warmup
    axes.axvline(warmup, color="grey", linestyle=":", linewidth=1)
    tail = np.concatenate([r.errors[warmup:] for r in runs])
    tail = tail[np.isfinite(tail)]  # a NaN or inf E (a run of another writer) leaves the limits alone
    if len(tail):
        axes.set_ylim(0, float(np.percentile(tail, 99)) * 1.3 + 1e-9)
    axes.set_xlabel("step (5 Hz)")
    axes.set_ylabel(f"E ({runs[0].task})")
    axes.set_title(title, fontsize=9)
    axes.legend(fontsize=8)
    axes.grid(alpha=0.3)
    return save_figure(figure, path)


def plot_key_input(runs: Sequence[ControlRun], path: str | Path, title: str = "") -> Path:
    """The most important input of the task over time (f_ref_z for task 1, τ_ref_roll for 2 and 3)."""
    plt = pyplot()
    figure, axes = plt.subplots(figsize=(7.0, 3.4), constrained_layout=True)
    index = runs[0].key_input
    for run in runs:
        axes.plot(run.inputs[:, index], label=f"{run.controller} (seed {run.seed})", linewidth=1.2)
    axes.set_xlabel("step (5 Hz)")
    axes.set_ylabel(INPUT_NAMES[index])
    axes.set_title(title, fontsize=9)
    axes.legend(fontsize=8)
    axes.grid(alpha=0.3)
    return save_figure(figure, path)


def plot_e_ave_bars(results: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """E_ave per task and controller, mean with the spread over seeds (std) as error bars."""
    plt = pyplot()
    tasks = [k for k in results if k != "settings"]
    figure, axes_list = plt.subplots(1, len(tasks), figsize=(3.4 * len(tasks), 3.4), constrained_layout=True,
                                     squeeze=False)
    for axes, task in zip(axes_list[0], tasks, strict=True):
        controllers = list(results[task])
        means = [results[task][c]["mean"] for c in controllers]
        stds = [results[task][c]["std"] for c in controllers]
        axes.bar(controllers, means, yerr=stds, capsize=4, color=[f"C{i}" for i in range(len(controllers))])
        axes.set_title(task, fontsize=9)
        axes.set_ylabel("E_ave")
        axes.tick_params(axis="x", labelsize=8)
        axes.grid(alpha=0.3, axis="y")
    figure.suptitle(title, fontsize=9)
    return save_figure(figure, path)


# --------------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------------


def run_control_study(model_path: str | Path, out_dir: str | Path, surface: SurfaceLike = "foam",
                      wrong_surface: str = "desk", pb_surface: str | None = None,
                      tasks: Sequence[int | str | Task] = (1, 2, 3),
                      controllers: Sequence[str] = CONTROLLERS, seeds: int = 3, steps: int = 100,
                      warmup: int = WARMUP_STEPS, planner: PlannerConfig | None = None,
                      recognition: RecognitionConfig | None = None, wipe_config: WipeConfig | None = None,
                      sim_config: Any = None, progress: bool = True, first_seed: int = 0,
                      executor: Executor | None = None, estimator: str | None = None,
                      encoder_path: str | Path | None = None) -> dict[str, Any]:
    """The paper's experiment on ``surface``: E_ave mean and std over ``seeds`` for each task and controller
    (run seeds ``first_seed`` .. ``first_seed + seeds - 1``). Correct is the trained PB of ``pb_surface``
    (default: the trained surface of ``surface``'s name), Wrong that of ``wrong_surface``.

    ``estimator``: Adaptive's online PB estimator (paper | encoder | hybrid); default (None): ``hybrid``
    when the model has an encoder (``encoder_path`` or the file beside the model), else ``paper``.

    Returns ``{"task1": {"basic": {"mean", "std", "per_seed", "loss_mean", "loss_std", "loss_per_seed",
    "median_per_seed", "input_per_seed"}, ...}, ..., "settings": {...}}`` (E_ave; L_ave, the task's loss
    on the measured forces; each run's median-frame E and mean u after the warm-up) and writes
    into ``out_dir``: ``e_ave.png``, per task ``<task>_errors.png`` and ``<task>_input.png``, every run's
    log as ``runs/<task>_<controller>_seed<k>.npz``, and ``control.json``. Each run is a unit of work on
    ``executor`` (default: one after the other in this process); this process writes every file.
    """
    from ttnpb.experiments.recognition import (
        FinishedRuns,
        StudyUnit,
        _json_default,
        _progress_bar,
        run_study_units,
        unit_key,
    )
    from ttnpb.model.checkpoint import load_model

    check_count("seeds", seeds, ControllerError)
    check_seed("first_seed", first_seed, ControllerError)
    check_count("steps", steps, ControllerError)
    check_warmup(warmup)
    model = load_model(model_path)
    estimator, encoder = resolve_estimator(model_path, model, estimator, encoder_path)
    ref = surface_ref(surface)
    surface, correct = ref.name, pb_surface or ref.name
    for controller in controllers:  # a bad one (or 'correct' without a trained PB) fails before any write
        resolve_pb(model, controller, correct, wrong_surface, what="controller")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bar = _progress_bar(len(tasks) * len(controllers) * seeds * steps, f"control on {surface}", progress)
    results: dict[str, Any] = {}
    loaded = [load_task(task_spec) for task_spec in tasks]
    common = {"pb_surface": correct, "wrong_surface": wrong_surface, "warmup": warmup, "planner": planner,
              "recognition": recognition, "wipe_config": wipe_config, "sim_config": sim_config,
              "estimator": estimator, "encoder": encoder}
    seed_range = range(first_seed, first_seed + seeds)
    arguments = [{"surface": ref, "task": task, "controller": controller, "steps": steps, "seed": seed,
                  **common} for task in loaded for controller in controllers for seed in seed_range]
    units = [StudyUnit(run_control, str(model_path), a, steps, unit_key("control run", model_path, a))
             for a in arguments]
    try:
        done_runs = iter(run_study_units(model, units, executor, bar, FinishedRuns(out, ControlRun)))
        for task in loaded:
            runs: list[ControlRun] = []
            table: dict[str, Any] = {}
            for controller in controllers:
                group = []
                for seed in range(first_seed, first_seed + seeds):
                    run = next(done_runs)
                    run.save(out / "runs" / f"{task.name}_{controller}_seed{seed}.npz")
                    group.append(run)
                runs.extend(group)
                values = np.array([r.e_ave for r in group])
                losses = np.array([r.loss_ave for r in group])
                table[controller] = {"mean": float(values.mean()), "std": float(values.std()),
                                     "per_seed": values.tolist(),
                                     "loss_mean": float(losses.mean()), "loss_std": float(losses.std()),
                                     "loss_per_seed": losses.tolist(),
                                     "median_per_seed": [r.e_median for r in group],
                                     "input_per_seed": [r.input_ave for r in group],
                                     "stopped": [r.stopped for r in group if r.stopped]}
            results[task.name] = table
            label = f"{task.name} on {surface} (wrong PB: {wrong_surface})"
            plot_errors(runs, out / f"{task.name}_errors.png", title=label)
            plot_key_input([r for r in runs if r.seed == first_seed], out / f"{task.name}_input.png",
                           title=label)
    finally:
        bar.close()
    plot_e_ave_bars(results, out / "e_ave.png", title=f"E_ave on {surface}, mean ± std over {seeds} seeds")
    results["settings"] = {"surface": surface, "pb_surface": correct, "wrong_surface": wrong_surface,
                           "seeds": seeds, "first_seed": first_seed, "steps": steps,
                           "warmup": warmup, "planner": vars(planner or PlannerConfig()),
                           "smoothing": {task.name: task.smoothing_weight for task in map(load_task, tasks)},
                           "recognition": vars(recognition or RecognitionConfig()), "estimator": estimator}
    (out / "control.json").write_text(json.dumps(results, indent=2, default=_json_default))
    return results


def format_control_table(results: dict[str, Any]) -> str:
    """E_ave mean ± std per task (rows) and controller (columns)."""
    tasks = [k for k, v in results.items() if k != "settings" and isinstance(v, dict)]
    if not tasks:
        return "(no results)"
    controllers = list(results[tasks[0]])
    header = f"{'task':<8}" + "".join(f"{c:>20}" for c in controllers)
    lines = [header, "-" * len(header)]
    for task in tasks:
        cells = [f"{results[task][c]['mean']:.3g} ± {results[task][c]['std']:.2g}" for c in controllers]
        lines.append(f"{task:<8}" + "".join(f"{cell:>20}" for cell in cells))
    return "\n".join(lines)

"""Online surface recognition experiments (issue 5): random motion on a surface with the PB estimator
running, the PB trajectory over the trained PB map, and the measured-recognition table.

The motion is the data-collection random walk (:class:`ttnpb.data.exploration.RandomWalkInput`) through
the one closed loop (:func:`ttnpb.control.loop.run_wipe`); the estimator is fed every step from the loop's
``on_step`` record. "Nearest surface" means the trained surface with the nearest trained PB (the nearest of
its trials' PBs, as the PB map's nearest-neighbour metric counts), Euclidean in the PB plane.
"""

from __future__ import annotations

import functools
import json
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import PAPER_SIGMAS, ExplorationConfig, WipeConfig
from ttnpb.control.loop import StepRecord, run_wipe
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor
from ttnpb.model.recognition import PBEstimator, RecognitionConfig
from ttnpb.plotting import pyplot, save_figure
from ttnpb.robot.base import Robot

DEFAULT_SURFACES = ("desk", "foam", "cardboard", "thin_cardboard")


class RecognitionError(TTNPBError, ValueError):
    """A bad setting of a recognition run (steps, change of surface)."""


@dataclass
class RecognitionRun:
    """One run of random motion with online recognition."""

    surface: str  # the surface at the start
    seed: int
    pb_history: np.ndarray  # (T, 2) the PB after each step's record was fed
    nearest: list[str]  # (T,) the nearest trained surface at each step
    distances: dict[str, float]  # final distance to each trained surface
    change: dict[str, Any] | None = None  # {"to", "at"} for a change of surface mid-run
    forces: np.ndarray = field(default_factory=lambda: np.zeros((0, 24, 3)))  # (T, 24, 3)
    inputs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (T, 3)
    stopped: str | None = None  # why the run stopped early (safety), if it did

    @property
    def final_pb(self) -> np.ndarray:
        return self.pb_history[-1]

    @property
    def final_nearest(self) -> str:
        return self.nearest[-1]

    def steps_to_switch(self) -> int | None:
        """Steps after the change until the nearest surface is the new one and stays so to the end."""
        if self.change is None:
            return None
        at, to = int(self.change["at"]), self.change["to"]
        after = self.nearest[at:]
        for k in range(len(after)):
            if all(name == to for name in after[k:]):
                return k
        return None


def surface_distances(model, pb: np.ndarray) -> dict[str, float]:
    """Distance from ``pb`` (2,) to each trained surface: to the nearest of that surface's trained PBs."""
    pbs = model.pbs_numpy()  # (K, 2)
    distance = np.linalg.norm(pbs - np.asarray(pb, dtype=np.float64)[None], axis=1)  # (K,)
    result: dict[str, float] = {}
    for trial, d in zip(model.trials, distance, strict=True):
        result[trial.surface] = min(result.get(trial.surface, np.inf), float(d))
    return result


def nearest_surface(model, pb: np.ndarray) -> str:
    distances = surface_distances(model, pb)
    return min(distances, key=distances.get)


def run_recognition(model, surface: Any, steps: int = 100, seed: int = 0, *,
                    change_to: Any = None, change_at: int | None = None,
                    recognition: RecognitionConfig | None = None, sigma: str | tuple[float, float] = "large",
                    wipe_config: WipeConfig | None = None, sim_config: Any = None, backend: str = "sim",
                    robot: Robot | None = None, progress: Any = None) -> RecognitionRun:
    """Random motion for ``steps`` on ``surface`` with the PB estimator fed every step.

    ``change_to``/``change_at``: swap the simulated surface after step ``change_at`` (``set_surface``).
    ``robot``: an already connected robot (e.g. hardware); otherwise one is made by the factory.
    ``sigma``: the random walk's (σ_θ, σ_z), a name of ``PAPER_SIGMAS`` or a pair.
    """
    from ttnpb.data.exploration import RandomWalkInput
    from ttnpb.robot.factory import create_robot

    sigmas = PAPER_SIGMAS[sigma] if isinstance(sigma, str) else tuple(sigma)
    wipe_config = wipe_config or WipeConfig()
    walk = RandomWalkInput(ExplorationConfig(sigma_theta=sigmas[0], sigma_z=sigmas[1]),
                           wipe_config.input_range, seed=seed)
    estimator = PBEstimator(model.network, recognition)
    history: list[np.ndarray] = []
    nearest: list[str] = []
    forces: list[np.ndarray] = []
    inputs: list[np.ndarray] = []
    own_robot = robot is None
    if own_robot:
        robot = create_robot(backend, surface=surface, sim_config=sim_config)
        robot.connect()

    def on_step(record: StepRecord) -> None:
        estimator.observe(record.forces, record.hand_position, record.u)
        pb = estimator.pb
        history.append(pb)
        nearest.append(nearest_surface(model, pb))
        forces.append(record.forces)
        inputs.append(record.u)
        if change_to is not None and change_at is not None and record.step == change_at - 1:
            robot.set_surface(change_to)

    try:
        result = run_wipe(robot, walk, steps, wipe_config, seed=seed, on_step=on_step, keep_records=False,
                          progress=progress)
    finally:
        if own_robot:
            robot.disconnect()
    if not history:
        raise RecognitionError(f"recognition on {surface!r} recorded no step ({result.violation})")
    final = history[-1]
    return RecognitionRun(
        surface=_name(surface), seed=seed, pb_history=np.stack(history), nearest=nearest,
        distances=surface_distances(model, final),
        change=None if change_to is None else {"to": _name(change_to), "at": int(change_at or 0)},
        forces=np.stack(forces), inputs=np.stack(inputs),
        stopped=_stop_reason(result),
    )


def _stop_reason(result) -> str | None:
    if result.violation is not None:
        return str(result.violation)
    return "interrupted" if result.interrupted else None


def _name(surface: Any) -> str:
    return str(getattr(surface, "name", surface))


# --------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------


def plot_pb_trajectories(model, runs: Sequence[RecognitionRun], path: str | Path, title: str = "") -> Path:
    """Online PB trajectories drawn over the trained PBs, in the PCA plane of the trained PBs."""
    plt = pyplot()

    from ttnpb.experiments.evaluation import pb_pca, project_pbs

    mean, components = pb_pca(model)
    trained = project_pbs(model.pbs_numpy(), mean, components)  # (K, 2)
    colours = plt.get_cmap("tab10")
    names = list(model.surfaces) + sorted({r.surface for r in runs} - set(model.surfaces))
    colour = {name: colours(i % 10) for i, name in enumerate(names)}
    figure, axes = plt.subplots(figsize=(6.6, 5.4), constrained_layout=True)
    for point, trial in zip(trained, model.trials, strict=True):
        axes.scatter(*point, color=colour[trial.surface], marker="o", s=90, edgecolor="black", zorder=3)
        axes.annotate(trial.surface, point, textcoords="offset points", xytext=(5, 5), fontsize=8)
    labelled: set[str] = set()
    for run in runs:
        xy = project_pbs(run.pb_history, mean, components)  # (T, 2)
        label = run.surface if run.change is None else f"{run.surface} -> {run.change['to']}"
        c = colour.get(run.surface, "grey")
        axes.plot(xy[:, 0], xy[:, 1], color=c, alpha=0.6, linewidth=1.0,
                  label=None if label in labelled else f"online: {label}")
        axes.scatter(*xy[-1], color=c, marker="x", s=50, zorder=4)
        labelled.add(label)
    axes.scatter(*project_pbs(np.zeros(2), mean, components), color="black", marker="+", s=80,
                 label="start (p = 0)")
    axes.set_xlabel("PC1 of the trained PBs")
    axes.set_ylabel("PC2 of the trained PBs")
    axes.set_title(title or "Online PB over the trained PB map (o trained, x final)", fontsize=9)
    axes.legend(fontsize=7, loc="best")
    axes.grid(alpha=0.3)
    return save_figure(figure, path)


def plot_surface_change(model, run: RecognitionRun, path: str | Path) -> Path:
    """Distance to each trained surface over time for a run with a change of surface."""
    plt = pyplot()

    figure, axes = plt.subplots(figsize=(7.0, 3.8), constrained_layout=True)
    distances = [surface_distances(model, pb) for pb in run.pb_history]
    for name in model.surfaces:
        axes.plot([d[name] for d in distances], label=name, linewidth=1.5 if name in
                  (run.surface, (run.change or {}).get("to")) else 0.8)
    if run.change is not None:
        axes.axvline(run.change["at"], color="black", linestyle="--", linewidth=1)
        axes.set_title(f"{run.surface} -> {run.change['to']} at step {run.change['at']}; nearest after "
                       f"{run.steps_to_switch()} steps", fontsize=9)
    axes.set_xlabel("step")
    axes.set_ylabel("distance of the online PB to the surface's trained PB")
    axes.legend(fontsize=7)
    axes.grid(alpha=0.3)
    return save_figure(figure, path)


def write_trajectory_csv(model, run: RecognitionRun, path: str | Path) -> Path:
    """step, pb_1, pb_2, pc_1, pc_2, nearest: the PB trajectory with the nearest surface at each step."""
    from ttnpb.experiments.evaluation import pb_pca, project_pbs

    mean, components = pb_pca(model)
    pcs = project_pbs(run.pb_history, mean, components)
    lines = ["step,pb_1,pb_2,pc_1,pc_2,nearest"]
    for step, (pb, pc, name) in enumerate(zip(run.pb_history, pcs, run.nearest, strict=True)):
        lines.append(f"{step},{pb[0]:.6g},{pb[1]:.6g},{pc[0]:.6g},{pc[1]:.6g},{name}")
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _model_at(path: str, modified_ns: int) -> Any:
    from ttnpb.model.checkpoint import load_model

    return load_model(path)


def cached_model(path: str | Path) -> Any:
    """The model in ``path``, read once per process (a worker runs many study runs of one model)."""
    return _model_at(str(path), os.stat(path).st_mtime_ns)


@dataclass(frozen=True)
class StudyUnit:
    """One run of a study as a unit of work: ``runner(model, **arguments)`` with the model read from
    ``model_path`` (a file on shared storage; the run itself, a few arrays, comes back as the result)."""

    runner: Callable[..., Any]
    model_path: str
    arguments: dict[str, Any]
    steps: int  # control steps the run takes (for the progress bar)


def _run_study_unit(unit: StudyUnit) -> Any:
    return unit.runner(cached_model(unit.model_path), **unit.arguments)


def run_study_units(model: Any, units: Sequence[StudyUnit], executor: Executor | None, bar: Any) -> list[Any]:
    """The runs of a study in the order of ``units``: in this process with ``model`` (progress every step)
    when there is no executor or it has one worker, else as units of work on ``executor``."""
    if executor is None or executor.workers == 1 or len(units) <= 1:
        return [unit.runner(model, **unit.arguments, progress=bar.update) for unit in units]
    runs: dict[int, Any] = {}
    for index, run in executor.as_completed(_run_study_unit, list(units)):
        runs[index] = run
        bar.update(units[index].steps)
    return [runs[i] for i in range(len(units))]


def run_recognition_study(model_path: str | Path, out_dir: str | Path,
                          surfaces: Sequence[str] = DEFAULT_SURFACES, seeds: int = 5, steps: int = 100,
                          change: tuple[str, str] | None = ("desk", "foam"), change_steps: int = 100,
                          recognition: RecognitionConfig | None = None, sigma: str = "large",
                          wipe_config: WipeConfig | None = None, sim_config: Any = None,
                          progress: bool = True, first_seed: int = 0,
                          executor: Executor | None = None) -> dict[str, Any]:
    """The measured-recognition table and its figures (run seeds ``first_seed`` onwards).

    For each surface, ``seeds`` runs of ``steps`` steps of random motion; ``correct_fraction`` is the
    fraction of seeds whose final PB is nearest to that surface (None for a surface the model was not
    trained on), ``nearest`` the most common final nearest surface, ``distances`` the mean final distance
    to each trained surface. ``surface_change``: a run on ``change[0]`` for ``change_steps`` steps, then on
    ``change[1]`` for as many, one per seed; ``steps_to_switch`` per seed and their median.
    Writes ``pb_trajectories.png``, ``surface_change.png`` and ``recognition.json`` into ``out_dir``.
    Each run is a unit of work on ``executor`` (default: one after the other in this process).
    """
    from ttnpb.model.checkpoint import load_model

    model = load_model(model_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = len(surfaces) * seeds * steps + (seeds * 2 * change_steps if change else 0)
    bar = _progress_bar(total, "recognition", progress)
    results: dict[str, Any] = {}
    all_runs: list[RecognitionRun] = []
    common = {"recognition": recognition, "sigma": sigma, "wipe_config": wipe_config,
              "sim_config": sim_config}
    units = [StudyUnit(run_recognition, str(model_path),
                       {"surface": surface, "steps": steps, "seed": seed, **common}, steps)
             for surface in surfaces for seed in range(first_seed, first_seed + seeds)]
    if change:
        source, target = change
        units += [StudyUnit(run_recognition, str(model_path),
                            {"surface": source, "steps": 2 * change_steps, "seed": seed, "change_to": target,
                             "change_at": change_steps, **common}, 2 * change_steps)
                  for seed in range(first_seed, first_seed + seeds)]
    try:
        done_runs = run_study_units(model, units, executor, bar)
        for position, surface in enumerate(surfaces):
            runs = done_runs[position * seeds:(position + 1) * seeds]
            all_runs.extend(runs)
            finals = [r.final_nearest for r in runs]
            trained = surface in model.surfaces
            results[surface] = {
                "trained": trained,
                "correct_fraction": (sum(f == surface for f in finals) / len(finals)) if trained else None,
                "nearest": Counter(finals).most_common(1)[0][0],
                "nearest_counts": dict(Counter(finals)),
                "distances": {name: float(np.mean([r.distances[name] for r in runs]))
                              for name in model.surfaces},
                "final_pbs": [r.final_pb.tolist() for r in runs],
                "stopped": [r.stopped for r in runs if r.stopped],
            }
        if change:
            change_runs = done_runs[len(surfaces) * seeds:]
            switches = [r.steps_to_switch() for r in change_runs]
            done = [s for s in switches if s is not None]
            results["surface_change"] = {
                "from": source, "to": target, "change_at": change_steps,
                "steps_to_switch": float(np.median(done)) if done else None,
                "steps_to_switch_per_seed": switches,
                "switched_fraction": len(done) / len(switches),
            }
            plot_surface_change(model, change_runs[0], out / "surface_change.png")
            write_trajectory_csv(model, change_runs[0], out / "surface_change_trajectory.csv")
    finally:
        bar.close()
    plot_pb_trajectories(model, all_runs, out / "pb_trajectories.png",
                         title=f"Online PB after random motion ({steps} steps, {seeds} seeds per surface)")
    results["settings"] = {"seeds": seeds, "steps": steps, "sigma": sigma,
                           "recognition": vars(recognition or RecognitionConfig())}
    (out / "recognition.json").write_text(json.dumps(results, indent=2, default=_json_default))
    return results


def format_recognition_table(results: dict[str, Any]) -> str:
    """The measured-recognition table as text."""
    surfaces = [k for k, v in results.items() if isinstance(v, dict) and "nearest" in v]
    trained = sorted(next(iter(results[s]["distances"] for s in surfaces)).keys()) if surfaces else []
    header = f"{'surface':<16}{'correct':>9}  {'nearest':<12}" + "".join(f"{'d_' + t:>12}" for t in trained)
    lines = [header, "-" * len(header)]
    for surface in surfaces:
        row = results[surface]
        fraction = "unseen" if row["correct_fraction"] is None else f"{row['correct_fraction']:.2f}"
        lines.append(f"{surface:<16}{fraction:>9}  {row['nearest']:<12}"
                     + "".join(f"{row['distances'][t]:>12.3f}" for t in trained))
    change = results.get("surface_change")
    if change:
        lines.append(f"change {change['from']} -> {change['to']} at step {change['change_at']}: nearest to "
                     f"{change['to']} after {change['steps_to_switch']} steps (median; per seed "
                     f"{change['steps_to_switch_per_seed']})")
    return "\n".join(lines)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _progress_bar(total: int, description: str, enabled: bool):
    """A tqdm bar over ``total`` steps; a disabled one (that draws nothing) when not ``enabled``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=description, unit="step", dynamic_ncols=True, disable=not enabled)

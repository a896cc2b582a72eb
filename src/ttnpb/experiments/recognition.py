"""Online surface recognition experiments: random motion on a surface with the PB estimator
running, the PB trajectory over the trained PB map, and the measured-recognition table.

The motion is the data-collection random walk (:class:`ttnpb.data.exploration.RandomWalkInput`) through
the one closed loop (:func:`ttnpb.control.loop.run_wipe`); the estimator is fed every step from the loop's
``on_step`` record. "Nearest surface" means the trained surface with the nearest trained PB (the nearest of
its trials' PBs, as the PB map's nearest-neighbour metric counts), Euclidean in the PB plane.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import (
    PAPER_SIGMAS,
    ExplorationConfig,
    WipeConfig,
    check_count,
    check_seed,
    config_or_default,
    is_integer,
)
from ttnpb.control.loop import StepRecord, interruption_ends_the_study, run_wipe
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor, finished_units
from ttnpb.files import atomic_write_text
from ttnpb.model.features import RecordFeatures
from ttnpb.model.recognition import RecognitionConfig, make_estimator, nearest_surface, surface_distances
from ttnpb.plotting import pyplot, save_figure
from ttnpb.robot.base import Robot
from ttnpb.robot.surface import SurfaceLike, surface_ref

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
    estimator: str = "paper"  # paper | encoder | hybrid
    alarms: list[int] = field(default_factory=list)  # steps at which the change detector fired
    # steps at which it fired but the alarm was set aside as the same surface (confirm_change = disc)
    recentred: list[int] = field(default_factory=list)
    evidence: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (T - 1,) the detector's z_t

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


def check_change_step(change_at: Any, steps: int, where: str = "change_at") -> None:
    """Refuse a change of surface after step ``change_at`` that does not fall inside a run of ``steps``
    steps with a step on each surface (1 to ``steps`` - 1): outside, the run would record a change that
    never happened. ``where`` names the setting in the message."""
    if steps < 2:
        raise RecognitionError(f"{where} = {change_at!r}: a change of surface needs a run of at least 2 "
                               f"steps (this one has {steps})")
    if not is_integer(change_at) or not 1 <= change_at < steps:
        raise RecognitionError(f"{where} = {change_at!r}: expected a step from 1 to {steps - 1}, inside the "
                               f"run of {steps} steps")


def run_recognition(model, surface: SurfaceLike, steps: int = 100, seed: int = 0, *,
                    change_to: SurfaceLike | None = None, change_at: int | None = None,
                    recognition: RecognitionConfig | None = None, sigma: str | tuple[float, float] = "large",
                    wipe_config: WipeConfig | None = None, sim_config: Any = None, backend: str = "sim",
                    robot: Robot | None = None, progress: Any = None, estimator: str = "paper",
                    encoder: Any = None, detector: Any = None,
                    on_step: Callable[[StepRecord, np.ndarray, str], None] | None = None) -> RecognitionRun:
    """Random motion for ``steps`` on ``surface`` with the PB estimator fed every step.

    ``estimator``: ``paper``, ``encoder`` or ``hybrid`` (:func:`ttnpb.model.recognition.make_estimator`;
    the last two need ``encoder``, a FittedEncoder, and take ``detector``, a ChangeDetectorConfig).
    ``change_to``/``change_at``: swap the simulated surface after step ``change_at`` (``set_surface``), a
    step from 1 to ``steps`` - 1 (:func:`check_change_step`); ``change_at`` without ``change_to`` is refused.
    ``robot``: an already connected robot (e.g. hardware); otherwise one is made by the factory.
    ``sigma``: the random walk's (σ_θ, σ_z), a name of ``PAPER_SIGMAS`` or a pair.
    ``on_step(record, pb, nearest)`` is called as soon as each step has been fed to the estimator, with
    the loop's :class:`~ttnpb.control.loop.StepRecord`, the PB after it and the nearest trained surface:
    the values the returned run holds for that step, so a caller can write them out while the run goes on.
    """
    fed = None if on_step is None else lambda record, estimates: on_step(record, *estimates[0])
    return run_recognitions(model, surface, steps, seed, estimators=(estimator,), change_to=change_to,
                            change_at=change_at, recognition=recognition, sigma=sigma,
                            wipe_config=wipe_config, sim_config=sim_config, backend=backend, robot=robot,
                            progress=progress, encoder=encoder, detector=detector, on_step=fed)[0]


def run_recognitions(model, surface: SurfaceLike, steps: int = 100, seed: int = 0, *,
                     estimators: Sequence[str] = ("paper",), change_to: SurfaceLike | None = None,
                     change_at: int | None = None, recognition: RecognitionConfig | None = None,
                     sigma: str | tuple[float, float] = "large", wipe_config: WipeConfig | None = None,
                     sim_config: Any = None, backend: str = "sim", robot: Robot | None = None,
                     progress: Any = None, encoder: Any = None, detector: Any = None,
                     on_step: Callable[[StepRecord, list[tuple[np.ndarray, str]]], None] | None = None
                     ) -> list[RecognitionRun]:
    """:func:`run_recognition` for several estimators at once, on one run of the robot: one
    :class:`RecognitionRun` per name in ``estimators``, in that order.

    The motion is open loop with respect to the PB: the random walk draws u from its own seed and the
    P-controller reads the measured forces, never the estimate, so every estimator fed the same steps
    gets what it would have got on a run of its own (an estimator draws no random numbers), for the
    cost of one run of the simulator (or of the arm) instead of one per estimator. ``on_step(record,
    estimates)``: called each step with (PB, nearest trained surface) of each estimator, in that order.
    """
    from ttnpb.data.exploration import RandomWalkInput
    from ttnpb.robot.factory import create_robot

    if not estimators:
        raise RecognitionError("no estimator to run")
    if change_to is not None:
        check_change_step(change_at, steps)
    elif change_at is not None:
        raise RecognitionError(f"change_at = {change_at!r}: no change_to surface to change to")
    on_simulator = robot.backend == "sim" if robot is not None else backend == "sim"
    surface = surface_ref(surface, simulated=on_simulator)
    change_to = None if change_to is None else surface_ref(change_to, simulated=on_simulator)
    sigmas = PAPER_SIGMAS[sigma] if isinstance(sigma, str) else tuple(sigma)
    wipe_config = config_or_default("wipe_config", wipe_config, WipeConfig, RecognitionError)
    walk = RandomWalkInput(ExplorationConfig(sigma_theta=sigmas[0], sigma_z=sigmas[1]),
                           wipe_config.input_range, seed=seed)
    fed = [_FedEstimator(kind, make_estimator(kind, model.network, encoder, recognition, detector),
                         RecordFeatures(model.network.config)) for kind in estimators]
    for one in fed:  # before the arm moves: their first updates would load compiled kernels mid-run
        one.estimator.prepare()
    forces: list[np.ndarray] = []
    inputs: list[np.ndarray] = []
    own_robot = robot is None
    if own_robot:
        robot = create_robot(backend, surface=surface, sim_config=sim_config)
        robot.connect()

    def record_step(record: StepRecord) -> None:
        for one in fed:
            one.observe(model, record)
        forces.append(record.forces)
        inputs.append(record.u)
        if on_step is not None:
            on_step(record, [(one.history[-1], one.nearest[-1]) for one in fed])
        if change_to is not None and record.step == change_at - 1:
            robot.set_surface(change_to)

    try:
        result = run_wipe(robot, walk, steps, wipe_config, seed=seed, on_step=record_step, keep_records=False,
                          progress=progress)
    finally:
        if own_robot:
            robot.disconnect()
    if not forces:
        raise RecognitionError(f"recognition on {surface.name!r} recorded no step ({result.violation})")
    change = None if change_to is None else {"to": change_to.name, "at": int(change_at)}
    return [RecognitionRun(
        surface=surface.name, seed=seed, pb_history=np.stack(one.history), nearest=one.nearest,
        distances=surface_distances(model, one.history[-1]), change=change,
        forces=np.stack(forces), inputs=np.stack(inputs), stopped=_stop_reason(result), estimator=one.kind,
        alarms=one.alarms, recentred=one.recentred,
        evidence=np.asarray(getattr(one.estimator, "evidence", ()), dtype=np.float64),
    ) for one in fed]


@dataclass
class _FedEstimator:
    """One estimator of :func:`run_recognitions` and what it gave at each step."""

    kind: str
    estimator: Any  # PBEstimator | SwitchingEstimator
    features: RecordFeatures  # x_t of each record, as the model takes it
    history: list[np.ndarray] = field(default_factory=list)  # (2,) per step
    nearest: list[str] = field(default_factory=list)
    alarms: list[int] = field(default_factory=list)
    recentred: list[int] = field(default_factory=list)  # steps of alarms set aside (confirm_change = disc)

    def observe(self, model, record: StepRecord) -> None:
        fired = len(getattr(self.estimator, "alarms", ()))
        set_aside = len(getattr(self.estimator, "recentred", ()))
        x = self.features(record.hand_position, record.pose_target, where=f"recognition step {record.step}")
        self.estimator.observe(record.forces, x, record.u)
        if len(getattr(self.estimator, "alarms", ())) > fired:
            self.alarms.append(int(record.step))
        if len(getattr(self.estimator, "recentred", ())) > set_aside:
            self.recentred.append(int(record.step))
        pb = self.estimator.pb
        self.history.append(pb)
        self.nearest.append(nearest_surface(model, pb))


def _stop_reason(result) -> str | None:
    if result.violation is not None:
        return str(result.violation)
    return "interrupted" if result.interrupted else None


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


TRAJECTORY_HEADER = "step,pb_1,pb_2,pc_1,pc_2,nearest"  # of pb_trajectory.csv


def trajectory_row(step: int, pb: np.ndarray, pc: np.ndarray, nearest: str) -> str:
    """The line of pb_trajectory.csv for one step: its index, the PB (2,), its coordinates (2,) on the PB
    map (:func:`ttnpb.experiments.evaluation.project_pbs`) and the nearest trained surface."""
    return f"{step},{pb[0]:.6g},{pb[1]:.6g},{pc[0]:.6g},{pc[1]:.6g},{nearest}"


def write_trajectory_csv(model, run: RecognitionRun, path: str | Path) -> Path:
    """step, pb_1, pb_2, pc_1, pc_2, nearest: the PB trajectory with the nearest surface at each step."""
    from ttnpb.experiments.evaluation import pb_pca, project_pbs

    mean, components = pb_pca(model)
    pcs = project_pbs(run.pb_history, mean, components)
    lines = [TRAJECTORY_HEADER]
    for step, (pb, pc, name) in enumerate(zip(run.pb_history, pcs, run.nearest, strict=True)):
        lines.append(trajectory_row(step, pb, pc, name))
    path = Path(path)
    atomic_write_text(path, "\n".join(lines) + "\n")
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
    key: str | None = None  # what the run is found by among the study's finished runs (None: not kept)


def unit_key(kind: str, model_path: str | Path, arguments: dict[str, Any]) -> str:
    """The key of one study run among the finished runs a rerun may take (:class:`FinishedRuns`): the
    model file's content (SHA-256) and every argument of the run, each setting with its defaults filled
    in (None stands for a default, which a later version may change). A task is known by its name, its
    settings and the source code of its loss and evaluation functions (an edited task is another task), an
    encoder by the SHA-256 of its weights."""
    import hashlib
    import inspect

    def source(function: Any) -> str | None:
        try:
            return hashlib.sha256(inspect.getsource(function).encode()).hexdigest()
        except (OSError, TypeError):  # no source on disk (built in a session): its name stands for it
            return getattr(function, "__qualname__", repr(function))

    def described(name: str, value: Any) -> Any:
        if name == "task":
            return (value.name, value.key_input, value.smoothing_weight, source(value.loss),
                    None if value.evaluate_fn is None else source(value.evaluate_fn))
        if name == "encoder":
            if value is None:
                return None
            digest = hashlib.sha256()
            for tensor in value.encoder.state_dict().values():
                digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
            return digest.hexdigest()
        if value is None and name in _SETTING_DEFAULTS:
            return repr(_SETTING_DEFAULTS[name]())
        return repr(value)

    return repr((kind, _file_key(model_path), sorted((k, described(k, v)) for k, v in arguments.items())))


@functools.lru_cache(maxsize=8)
def _file_digest(path: str, size: int, modified_ns: int) -> str:
    """SHA-256 of the file at ``path``, read once per (size, modification time): a study keys all its
    units by one model file."""
    from ttnpb.pipeline import hash_output

    del size, modified_ns  # part of the cache key only: a rewritten file is read again
    return hash_output(Path(path))


def _planner_defaults() -> Any:
    from ttnpb.planning.mpc import PlannerConfig

    return PlannerConfig()


def _sim_defaults() -> Any:
    from ttnpb.sim.config import SimConfig

    return SimConfig()


_SETTING_DEFAULTS: dict[str, Callable[[], Any]] = {
    "planner": _planner_defaults, "recognition": RecognitionConfig, "wipe_config": WipeConfig,
    "sim_config": _sim_defaults}


class FinishedRuns:
    """The finished runs of a study, kept in ``folder`` the moment each one ends: the run as
    ``units/<n>.npz`` (its arrays as they are, its other fields as JSON: read back bit for bit) and a line
    of ``units.jsonl`` naming the file under the run's key (:func:`unit_key`). An interrupted study keeps
    them, and a rerun into the same folder runs only the runs missing here. ``run_type``: the dataclass of
    the runs (:class:`RecognitionRun`, :class:`ttnpb.experiments.control.ControlRun`)."""

    def __init__(self, folder: str | Path, run_type: type) -> None:
        self.folder = Path(folder)
        self.log = self.folder / "units.jsonl"
        self.run_type = run_type
        self._files: dict[str, str] = {key: record["file"] for key, record in finished_units(self.log).items()
                                       if isinstance(record, dict) and isinstance(record.get("file"), str)}

    def get(self, key: str) -> Any | None:
        """The run finished under ``key``, or None (never run, or its file lost or unreadable: it runs
        again)."""
        name = self._files.get(key)
        if name is None:
            return None
        try:
            with np.load(self.folder / "units" / name, allow_pickle=False) as stored:
                values = {k: stored[k] for k in stored.files if k != "_fields"}
                values.update(json.loads(str(stored["_fields"])))
            return self.run_type(**values)
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def add(self, key: str, run: Any) -> None:
        """Keep ``run`` under ``key``: its file first, then the line that names it (a line cut by an
        interruption is skipped on reading, and its run runs again)."""
        import hashlib

        name = hashlib.sha256(key.encode()).hexdigest()[:20] + ".npz"
        arrays = {f.name: getattr(run, f.name) for f in dataclasses.fields(run)
                  if isinstance(getattr(run, f.name), np.ndarray)}
        others = {f.name: getattr(run, f.name) for f in dataclasses.fields(run) if f.name not in arrays}
        (self.folder / "units").mkdir(parents=True, exist_ok=True)
        with open(self.folder / "units" / name, "wb") as handle:
            np.savez_compressed(handle, **arrays, _fields=json.dumps(others, default=_json_default))
        with self.log.open("a") as handle:
            handle.write(json.dumps({"unit": key, "record": {"file": name}}) + "\n")
        self._files[key] = name


def _run_study_unit(unit: StudyUnit) -> Any:
    with interruption_ends_the_study():
        return unit.runner(cached_model(unit.model_path), **unit.arguments)


def run_study_units(model: Any, units: Sequence[StudyUnit], executor: Executor | None, bar: Any,
                    finished: FinishedRuns | None = None) -> list[Any]:
    """The runs of a study in the order of ``units``: in this process with ``model`` (progress every step)
    when there is no executor or it has one worker, else as units of work on ``executor``. Ctrl-C during
    a run ends the study with ``KeyboardInterrupt`` (:func:`~ttnpb.control.loop.interruption_ends_the_study`):
    no partial run is returned as a finished one. With ``finished``, a unit with a key whose run is kept
    there is not run again, and each run that ends is kept there at once."""
    runs: dict[int, Any] = {}
    for index, unit in enumerate(units):
        kept = finished.get(unit.key) if finished is not None and unit.key is not None else None
        if kept is not None:
            runs[index] = kept
            bar.update(unit.steps)
    todo = [index for index in range(len(units)) if index not in runs]

    def keep(index: int, run: Any) -> None:
        runs[index] = run
        if finished is not None and units[index].key is not None:
            finished.add(units[index].key, run)

    if executor is None or executor.workers == 1 or len(todo) <= 1:
        with interruption_ends_the_study():
            for index in todo:
                keep(index, units[index].runner(model, **units[index].arguments, progress=bar.update))
    else:
        for position, run in executor.as_completed(_run_study_unit, [units[i] for i in todo]):
            keep(todo[position], run)
            bar.update(units[todo[position]].steps)
    return [runs[i] for i in range(len(units))]


def run_recognition_study(model_path: str | Path, out_dir: str | Path,
                          surfaces: Sequence[SurfaceLike] = DEFAULT_SURFACES, seeds: int = 5,
                          steps: int = 100, change: tuple[SurfaceLike, SurfaceLike] | None = ("desk", "foam"),
                          change_steps: int = 100,
                          recognition: RecognitionConfig | None = None, sigma: str = "large",
                          wipe_config: WipeConfig | None = None, sim_config: Any = None,
                          progress: bool = True, first_seed: int = 0,
                          executor: Executor | None = None, estimator: str = "paper",
                          encoder_path: str | Path | None = None) -> dict[str, Any]:
    """The measured-recognition table and its figures (run seeds ``first_seed`` onwards), with the online
    ``estimator`` (paper, encoder or hybrid; the last two read the encoder beside the model or at
    ``encoder_path``).

    For each surface, ``seeds`` runs of ``steps`` steps of random motion; ``correct_fraction`` is the
    fraction of seeds whose final PB is nearest to that surface (None for a surface the model was not
    trained on), ``nearest`` the most common final nearest surface, ``distances`` the mean final distance
    to each trained surface. ``surface_change``: a run on ``change[0]`` for ``change_steps`` steps, then on
    ``change[1]`` for as many, one per seed; ``steps_to_switch`` per seed and their median.
    Writes ``pb_trajectories.png``, ``surface_change.png`` and ``recognition.json`` into ``out_dir``.
    Each run is a unit of work on ``executor`` (default: one after the other in this process).
    """
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.encoder import load_encoder_for

    check_count("seeds", seeds, RecognitionError)
    check_seed("first_seed", first_seed, RecognitionError)
    model = load_model(model_path)
    encoder = None if estimator == "paper" else load_encoder_for(model_path, model, encoder_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    total = len(surfaces) * seeds * steps + (seeds * 2 * change_steps if change else 0)
    bar = _progress_bar(total, "recognition", progress)
    results: dict[str, Any] = {}
    all_runs: list[RecognitionRun] = []
    common = {"recognition": recognition, "sigma": sigma, "wipe_config": wipe_config,
              "sim_config": sim_config, "estimator": estimator, "encoder": encoder}
    refs = [surface_ref(s) for s in surfaces]  # results are keyed by each surface's own name, not a path
    arguments = [{"surface": ref, "steps": steps, "seed": seed, **common}
                 for ref in refs for seed in range(first_seed, first_seed + seeds)]
    if change:
        source, target = (surface_ref(s) for s in change)
        arguments += [{"surface": source, "steps": 2 * change_steps, "seed": seed, "change_to": target,
                       "change_at": change_steps, **common} for seed in range(first_seed, first_seed + seeds)]
    units = [StudyUnit(run_recognition, str(model_path), a, a["steps"],
                       unit_key("recognition run", model_path, a)) for a in arguments]
    try:
        done_runs = run_study_units(model, units, executor, bar, FinishedRuns(out, RecognitionRun))
        for position, surface in enumerate(ref.name for ref in refs):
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
                "from": source.name, "to": target.name, "change_at": change_steps,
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
    results["settings"] = {"seeds": seeds, "steps": steps, "sigma": sigma, "estimator": estimator,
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


# --------------------------------------------------------------------------------------------------
# The comparison of estimators: the paper's update, the encoder, the encoder refined by the update
# --------------------------------------------------------------------------------------------------

COMPARISON_UNSEEN = ("thin_cardboard",)  # surfaces without a trained PB compared by default (add YAMLs)


@dataclass(frozen=True)
class _ComparisonUnit:
    """One simulated run of the comparison and the estimators fed its steps (picklable, for the
    executor)."""

    model_path: str
    encoder_path: str | None
    estimators: tuple[str, ...]
    kind: str  # change | constant
    surface: SurfaceLike  # a preset name, a YAML path or a reference
    seed: int
    steps: int
    change_to: SurfaceLike | None = None
    change_at: int | None = None
    recognition: RecognitionConfig | None = None  # None: the defaults

    def record_key(self, estimator: str) -> str:
        """The key of one estimator's record in runs.jsonl (what a rerun looks for). The model file's
        content (SHA-256), the encoder file's for an estimator that reads it, each surface's material and
        the estimator's settings, defaults included, are part of it, so a rerun into the same folder with
        another model or encoder, an edited surface YAML or other settings, or after a default changed,
        does not reuse these records."""
        from ttnpb.model.encoder import encoder_path_for

        settings = tuple(sorted(vars(self.recognition or RecognitionConfig()).items()))
        encoder = (None if estimator == "paper"
                   else _file_key(self.encoder_path or encoder_path_for(self.model_path)))
        return repr(("comparison run", estimator, _file_key(self.model_path), encoder, self.kind,
                     repr(surface_ref(self.surface)), self.seed, self.steps,
                     None if self.change_to is None else repr(surface_ref(self.change_to)), self.change_at,
                     settings))


def _file_key(path: str | Path) -> str:
    """The SHA-256 of the file at ``path`` (read once per size and modification time)."""
    stat = os.stat(path)
    return _file_digest(str(path), stat.st_size, stat.st_mtime_ns)


def _run_comparison_unit(unit: _ComparisonUnit) -> list[dict[str, Any]]:
    """The records of one simulated run, one per estimator of ``unit`` (:func:`run_recognitions`)."""
    from ttnpb.model.encoder import load_encoder_for

    model = cached_model(unit.model_path)
    encoder = (None if all(e == "paper" for e in unit.estimators)
               else load_encoder_for(unit.model_path, model, unit.encoder_path))
    with interruption_ends_the_study():  # a run cut short is never written to runs.jsonl
        runs = run_recognitions(model, unit.surface, unit.steps, unit.seed, estimators=unit.estimators,
                                change_to=unit.change_to, change_at=unit.change_at, encoder=encoder,
                                recognition=unit.recognition)
    return [_comparison_record(unit, run) for run in runs]


def _comparison_record(unit: _ComparisonUnit, run: RecognitionRun) -> dict[str, Any]:
    tail = run.pb_history[-min(100, len(run.pb_history)):]  # (<=100, 2) the last 100 steps
    last_nearest = run.nearest[-100:]
    return {"estimator": run.estimator, "kind": unit.kind, "surface": run.surface, "seed": unit.seed,
            "steps_to_switch": run.steps_to_switch(), "alarms": run.alarms, "recentred": run.recentred,
            "final_nearest": run.final_nearest, "distances": run.distances,
            "final_pb": run.final_pb.tolist(), "wander": float(np.linalg.norm(tail.std(0))),
            "nearest_changes_last_100": int(sum(a != b for a, b in zip(last_nearest[:-1], last_nearest[1:],
                                                                       strict=True))),
            "stopped": run.stopped, "pb_history": run.pb_history.tolist(), "nearest": run.nearest}


def compare_estimators(model_path: str | Path, out_dir: str | Path, *, encoder_path: str | Path | None = None,
                       estimators: Sequence[str] = ("paper", "encoder", "hybrid"), seeds: int = 5,
                       change: tuple[str, str] | None = ("desk", "foam"), change_at: int = 100,
                       change_steps: int = 100, constant_steps: int = 300, unseen_steps: int | None = None,
                       trained_surfaces: Sequence[str] | None = None,
                       unseen_surfaces: Sequence[SurfaceLike] = COMPARISON_UNSEEN, workers: int = 1,
                       progress: bool = True, first_seed: int = 0, constant_seeds: int | None = None,
                       executor: Executor | None = None,
                       recognition: RecognitionConfig | None = None) -> dict[str, Any]:
    """The three online estimators side by side, ``seeds`` runs each of random motion (seeds
    ``first_seed`` onwards; the constant-surface runs below use the first ``constant_seeds`` of them,
    default all):

    - ``switch``: ``change[0]`` for ``change_at`` steps, then ``change[1]`` for ``change_steps``: steps
      until the PB is nearest ``change[1]`` for good (per seed, median, how many seeds switched);
    - ``false_alarms``: ``constant_steps`` on each trained surface (default: all of the model's), the
      change detector's alarms after the first 20 steps (the approach to the surface and the first
      contact are a real change), per surface and seed; None for ``paper``, which has no detector;
    - ``final_distance``: on each trained surface, the final distance to its own trained PB, and the
      fraction of seeds that end nearest it;
    - ``unseen``: runs of ``unseen_steps`` (default ``constant_steps``) on surfaces without a trained PB
      (Thin Cardboard, user YAML surfaces), their alarms counted as on the trained surfaces: the final
      nearest surface per seed, the distance to it and the PB's wander (the norm of its std
      over the last 100 steps) with how often the nearest surface changes in them.

    ``recognition``: the estimators' settings (default :class:`RecognitionConfig`'s), the same for all.

    Writes ``comparison.json`` and ``comparison.png`` (the switch, per estimator and seed) into
    ``out_dir``, and each run's record to ``runs.jsonl`` the moment it finishes (an interrupted comparison
    keeps them, and a rerun into the same folder runs only the missing ones). Returns the metrics dict
    (without the per-step trajectories, which the JSON keeps). The runs are units of work on
    ``executor`` (default: ``workers`` local processes).
    """
    from ttnpb.execution import make_executor
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.encoder import load_encoder_for
    from ttnpb.model.recognition import ESTIMATORS

    constant_seeds = seeds if constant_seeds is None else constant_seeds
    unseen_steps = constant_steps if unseen_steps is None else unseen_steps
    problems = [f"estimator {name!r}: expected one of {', '.join(ESTIMATORS)}"
                for name in dict.fromkeys(estimators) if name not in ESTIMATORS]
    problems += [f"estimator {name!r}: named {list(estimators).count(name)} times (each runs once)"
                 for name in dict.fromkeys(estimators) if list(estimators).count(name) > 1]
    problems += [f"{name} {value}: expected at least 1" for name, value in
                 (("seeds", seeds), ("change_at", change_at), ("change_steps", change_steps)) if value < 1]
    problems += [f"{name} {value}: expected more than {APPROACH_STEPS} (the approach's steps count no alarms)"
                 for name, value in (("constant_steps", constant_steps), ("unseen_steps", unseen_steps))
                 if value <= APPROACH_STEPS]
    if seeds >= 1 and not 1 <= constant_seeds <= seeds:
        problems.append(f"constant_seeds {constant_seeds}: expected 1 to seeds ({seeds})")
    if first_seed < 0:
        problems.append(f"first_seed {first_seed}: expected >= 0")
    if problems:  # every bad setting in one line, before the model loads
        raise RecognitionError("; ".join(problems))
    model = load_model(model_path)
    if any(e != "paper" for e in estimators):
        load_encoder_for(model_path, model, encoder_path)  # fail before any run
    trained = list(trained_surfaces) if trained_surfaces is not None else list(model.surfaces)
    encoder_file = None if encoder_path is None else str(encoder_path)
    runs = []  # (kind, surface, seed, steps, change_to, change_at): every estimator is fed each run
    for seed in range(first_seed, first_seed + seeds):
        if change is not None:
            runs.append(("change", change[0], seed, change_at + change_steps, change[1], change_at))
        if seed < first_seed + constant_seeds:
            runs += [("constant", str(surface), seed, steps, None, None)
                     for surface, steps in [*((s, constant_steps) for s in trained),
                                            *((s, unseen_steps) for s in unseen_surfaces)]]
    every = [_ComparisonUnit(str(model_path), encoder_file, tuple(estimators), *run, recognition=recognition)
             for run in runs]
    # the records in the order of before: per estimator, then per run
    keys = [unit.record_key(estimator) for estimator in estimators for unit in every]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # each finished run's records are appended to runs.jsonl at once; a rerun into the same folder runs
    # only the estimators whose record a run lacks
    log = out / "runs.jsonl"
    done: dict[str, dict[str, Any]] = finished_units(log)
    todo = [dataclasses.replace(unit, estimators=missing) for unit in every
            if (missing := tuple(e for e in estimators if unit.record_key(e) not in done))]
    bar = _progress_bar(len(todo), "estimator comparison (runs)", progress)
    try:
        with log.open("a") as handle:
            runner = executor if executor is not None else make_executor(workers)
            for index, unit_records in runner.as_completed(_run_comparison_unit, todo):
                for record in unit_records:
                    key = todo[index].record_key(record["estimator"])
                    done[key] = record
                    handle.write(json.dumps({"unit": key, "record": record}, default=_json_default) + "\n")
                handle.flush()
                bar.update(1)
    finally:
        bar.close()
    records = [done[key] for key in keys]
    metrics = summarize_comparison(model, records, trained, change, change_at)
    metrics["settings"] = {"seeds": seeds, "first_seed": first_seed, "constant_seeds": constant_seeds,
                           "change": list(change) if change else None, "change_at": change_at,
                           "change_steps": change_steps, "constant_steps": constant_steps,
                           "unseen_steps": unseen_steps, "approach_steps": APPROACH_STEPS,
                           "estimators": list(estimators),
                           "recognition": vars(recognition or RecognitionConfig())}
    (out / "comparison.json").write_text(json.dumps({**metrics, "runs": records}, default=_json_default))
    if change is not None:
        plot_comparison(model, records, out / "comparison.png", change)
    return metrics


APPROACH_STEPS = 20  # [steps] alarms before this are the first contact, not false (as WARMUP_STEPS)


def switch_counts(per_seed: Sequence[int | None]) -> dict[str, Any]:
    """Steps to switch per seed (None: never) -> their median over the seeds that switched, how many
    switched, out of how many, and how many within 10 steps."""
    done = [s for s in per_seed if s is not None]
    return {"median": float(np.median(done)) if done else None, "switched": len(done),
            "seeds": len(per_seed), "within_10": sum(s <= 10 for s in done)}


def summarize_comparison(model, records: Sequence[dict[str, Any]], trained: Sequence[str],
                         change: tuple[str, str] | None, change_at: int) -> dict[str, Any]:
    """The comparison's metrics dict from its run records (see :func:`compare_estimators`)."""
    metrics: dict[str, Any] = {}
    for estimator in dict.fromkeys(r["estimator"] for r in records):
        mine = [r for r in records if r["estimator"] == estimator]
        switches = [r["steps_to_switch"] for r in mine if r["kind"] == "change"]
        has_detector = estimator != "paper"
        false_alarms: dict[str, list[int]] = {}
        final: dict[str, Any] = {}
        unseen: dict[str, Any] = {}
        for surface in dict.fromkeys(r["surface"] for r in mine if r["kind"] == "constant"):
            runs = [r for r in mine if r["kind"] == "constant" and r["surface"] == surface]
            if has_detector:
                false_alarms[surface] = [sum(a >= APPROACH_STEPS for a in r["alarms"]) for r in runs]
            if surface in trained:
                final[surface] = {"distance": float(np.mean([r["distances"][surface] for r in runs])),
                                  "nearest_own": sum(r["final_nearest"] == surface for r in runs) / len(runs),
                                  "runs": len(runs)}
            else:
                unseen[surface] = {"runs": len(runs),
                    "nearest_counts": dict(Counter(r["final_nearest"] for r in runs)),
                    "distance_to_nearest": float(np.mean([r["distances"][r["final_nearest"]] for r in runs])),
                    "wander": float(np.mean([r["wander"] for r in runs])),
                    "nearest_changes_last_100": [r["nearest_changes_last_100"] for r in runs]}
        change_alarms = [[a - change_at for a in r["alarms"] if a >= change_at]
                         for r in mine if r["kind"] == "change"]
        metrics[estimator] = {
            "switch": None if change is None else {
                       "from": change[0], "to": change[1], "per_seed": switches, **switch_counts(switches),
                       "alarm_delays": change_alarms if has_detector else None},
            "false_alarms": false_alarms if has_detector else None,
            "false_alarms_total": sum(map(sum, false_alarms.values())) if has_detector else None,
            # alarms set aside as the same surface (confirm_change = disc), in all runs, approach included
            "recentred_total": sum(len(r.get("recentred", ())) for r in mine) if has_detector else None,
            "final_distance": final, "unseen": unseen,
            "stopped": [f"{r['surface']} seed {r['seed']}: {r['stopped']}" for r in mine if r["stopped"]],
        }
    return metrics


def _weighted_mean(entries: Sequence[dict[str, Any]], key: str) -> float | None:
    """The mean of ``key`` over runs, each entry weighted by its ``runs`` (entries without it count 1)."""
    pairs = [(e[key], int(e.get("runs", 1))) for e in entries if e.get(key) is not None]
    total = sum(n for _, n in pairs)
    return float(sum(v * n for v, n in pairs) / total) if total else None


def pool_comparisons(per_replica: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Comparisons of several replicas (each :func:`compare_estimators`'s metrics, their own seeds) as one
    over all their runs: the per-seed lists are joined and the median, the counts of seeds that switched
    and switched within 10 steps recomputed from them; false alarms are joined per surface and summed;
    the final distances and the unseen surfaces' figures are means over all runs (each replica weighted
    by its runs), the nearest-surface counts summed. ``settings`` are the first replica's, with the seeds
    of every replica under ``seeds_per_replica``."""
    pooled: dict[str, Any] = {}
    estimators = list(dict.fromkeys(e for m in per_replica for e in m if e != "settings"))
    for estimator in estimators:
        rows = [m[estimator] for m in per_replica if isinstance(m.get(estimator), dict)]
        switches = [r["switch"] for r in rows if r.get("switch")]
        switch = None
        if switches:
            per_seed = [s for sw in switches for s in sw["per_seed"]]
            switch = {"from": switches[0]["from"], "to": switches[0]["to"], "per_seed": per_seed,
                      **switch_counts(per_seed),
                      "alarm_delays": (None if any(sw.get("alarm_delays") is None for sw in switches)
                                       else [d for sw in switches for d in sw["alarm_delays"]])}
        has_detector = all(r.get("false_alarms") is not None for r in rows)
        false_alarms: dict[str, list[int]] = {}
        final: dict[str, Any] = {}
        unseen: dict[str, Any] = {}
        for r in rows:
            for surface, counts in (r.get("false_alarms") or {}).items():
                false_alarms.setdefault(surface, []).extend(counts)
        for surface in dict.fromkeys(s for r in rows for s in r.get("final_distance", {})):
            entries = [r["final_distance"][surface] for r in rows if surface in r.get("final_distance", {})]
            final[surface] = {"distance": _weighted_mean(entries, "distance"),
                              "nearest_own": _weighted_mean(entries, "nearest_own"),
                              "runs": sum(int(e.get("runs", 1)) for e in entries)}
        for surface in dict.fromkeys(s for r in rows for s in r.get("unseen", {})):
            entries = [r["unseen"][surface] for r in rows if surface in r.get("unseen", {})]
            counts: Counter[str] = Counter()
            for e in entries:
                counts.update(e["nearest_counts"])
            unseen[surface] = {"runs": sum(int(e.get("runs", 1)) for e in entries),
                               "nearest_counts": dict(counts),
                               "distance_to_nearest": _weighted_mean(entries, "distance_to_nearest"),
                               "wander": _weighted_mean(entries, "wander"),
                               "nearest_changes_last_100": [c for e in entries
                                                            for c in e["nearest_changes_last_100"]]}
        pooled[estimator] = {
            "switch": switch, "false_alarms": false_alarms if has_detector else None,
            "false_alarms_total": sum(map(sum, false_alarms.values())) if has_detector else None,
            "recentred_total": (sum(r.get("recentred_total") or 0 for r in rows) if has_detector else None),
            "final_distance": final, "unseen": unseen,
            "stopped": [s for r in rows for s in r.get("stopped", [])]}
    settings = [m.get("settings") for m in per_replica if isinstance(m.get("settings"), dict)]
    if settings:
        pooled["settings"] = {**settings[0], "seeds_per_replica": [
            list(range(s.get("first_seed", 0), s.get("first_seed", 0) + s["seeds"])) for s in settings]}
    return pooled


def plot_comparison(model, records: Sequence[dict[str, Any]], path: str | Path,
                    change: tuple[str, str]) -> Path:
    """Distance of the online PB to ``change[1]``'s trained PB over the change run, one panel per
    estimator, one line per seed."""
    plt = pyplot()
    estimators = list(dict.fromkeys(r["estimator"] for r in records))
    figure, axes_list = plt.subplots(1, len(estimators), figsize=(3.6 * len(estimators), 3.4), sharey=True,
                                     constrained_layout=True, squeeze=False)
    for axes, estimator in zip(axes_list[0], estimators, strict=True):
        for r in (r for r in records if r["estimator"] == estimator and r["kind"] == "change"):
            distance = [surface_distances(model, np.asarray(pb))[change[1]] for pb in r["pb_history"]]
            axes.plot(distance, linewidth=1.0, label=f"seed {r['seed']}: {r['steps_to_switch']}")
        axes.set_title(f"{estimator}: {change[0]} -> {change[1]}", fontsize=9)
        axes.set_xlabel("step (5 Hz)")
        axes.legend(fontsize=7, title="steps to switch", title_fontsize=7)
        axes.grid(alpha=0.3)
    axes_list[0][0].set_ylabel(f"distance to {change[1]}'s trained PB")
    return save_figure(figure, path)


def format_comparison_table(metrics: dict[str, Any]) -> str:
    """The comparison as text: one row per estimator."""
    lines = [f"{'estimator':<10}{'switch median':>14}{'within 10':>11}{'per seed':>28}{'false alarms':>14}"
             f"  final distance to own PB (nearest own)"]
    for estimator, row in metrics.items():
        if estimator == "settings":
            continue
        switch = row["switch"] or {"median": None, "per_seed": [], "within_10": 0, "seeds": 0}
        median = ("n/a" if row["switch"] is None else "never" if switch["median"] is None
                  else f"{switch['median']:.1f}")
        per_seed = ",".join("-" if s is None else str(s) for s in switch["per_seed"])
        alarms = "n/a" if row["false_alarms_total"] is None else str(row["false_alarms_total"])
        final = ", ".join(f"{s} {v['distance']:.3f} ({v['nearest_own']:.0%})"
                          for s, v in row["final_distance"].items())
        lines.append(f"{estimator:<10}{median:>14}{switch['within_10']:>7}/{switch['seeds']:<3}{per_seed:>28}"
                     f"{alarms:>14}  {final}")
        for surface, u in row["unseen"].items():
            lines.append(f"{'':<10}unseen {surface}: nearest {u['nearest_counts']}, distance "
                         f"{u['distance_to_nearest']:.3f}, wander {u['wander']:.3f}, nearest changes in the "
                         f"last 100 steps {u['nearest_changes_last_100']}")
    return "\n".join(lines)

"""Data collection: the paper's random-walk trials on each surface, recorded into one HDF5 file.

:func:`collect_dataset` is what ``ttnpb collect`` and the paper-reproduction pipeline call. One trial per
(surface, σ setting), in that order (surfaces outer), named ``trial_000``, ``trial_001``, ... Each trial
runs :func:`ttnpb.control.loop.run_wipe` (the P-controller, the safety layer, offset removal at the start)
on a fresh robot with the :class:`~ttnpb.data.exploration.RandomWalkInput`, seeded with
:func:`~ttnpb.data.exploration.trial_seed` of the collection seed and the trial index.

Processes: with ``workers=1`` the trials run in this process; with ``workers=N`` they run in N worker
processes which send their steps to this process, the file's only writer, every ``flush_interval``. With
any other :class:`~ttnpb.execution.Executor` (a Ray cluster: ``executor=RayExecutor(...)``) each trial is
one unit of work whose steps come back, through Ray's object store, when the trial ends, and this process
writes the trial the moment it arrives; a worker killed in the middle of a trial makes Ray rerun that
trial from its start (the simulator is deterministic, so the rerun gives the same steps). A trial's arrays
depend only on its seed and settings, so every way gives the same file contents.

Nothing lost (see :mod:`ttnpb.data.dataset`): steps reach the file at least every ``flush_interval``
seconds. Ctrl-C stops every running trial after its current step (the pad lifts off) and raises
:class:`CollectionInterrupted`; a second Ctrl-C stops at once. ``resume=True`` continues a file to the
requested length: on the simulator (deterministic) an unfinished trial is replayed from its start, each
stored step is checked to be bit-identical and only the missing steps are added, so a resumed file equals
an uninterrupted one; on hardware the trial goes on from its last stored step as a new *segment*
(``segment_starts``): the arm starts again from the start pose with a fresh offset removal, and u continues
the same random walk.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from tqdm.auto import tqdm

from ttnpb.config import PAPER_SIGMAS, ExplorationConfig, WipeConfig, check_count, check_seed, to_dict
from ttnpb.control.loop import StepRecord, run_wipe
from ttnpb.data.dataset import (
    STATUS_COMPLETE,
    STATUS_INTERRUPTED,
    STATUS_RECORDING,
    STATUS_STOPPED,
    DatasetError,
    DatasetWriter,
    TrialHeader,
    batch_from_records,
    trial_name,
)
from ttnpb.data.exploration import RandomWalkInput, trial_seed
from ttnpb.errors import TTNPBError
from ttnpb.execution import Executor, LocalExecutor
from ttnpb.robot.base import Robot
from ttnpb.robot.factory import create_robot
from ttnpb.robot.surface import SurfaceLike, SurfaceRef, surface_ref

if TYPE_CHECKING:
    from ttnpb.sim.config import SimConfig

DEFAULT_FLUSH_INTERVAL = 0.5  # [s] wall time between writes of a running trial's steps


class CollectionError(TTNPBError, RuntimeError):
    """A collection could not run: bad settings, a plan that does not match the file, a failed worker."""


class CollectionLost(CollectionError):
    """The workers of an executor went away (a Ray cluster lost, a unit failing on every retry); every
    trial written so far is kept and ``resume=True`` records the rest."""


class CollectionInterrupted(TTNPBError):
    """Ctrl-C stopped the collection; every recorded step is in the file and ``resume=True`` continues it."""

    def __init__(self, path: Path, stored: int, requested: int) -> None:
        super().__init__(f"interrupted: {stored} of {requested} steps are stored in {path}")
        self.path = path
        self.stored = stored
        self.requested = requested


@dataclass(frozen=True)
class CurvedSurface:
    """A material on a curved sheet, wiped along its fitted surface (picklable, for a worker)."""

    spec: Any  # SurfaceSpec
    shape: Any  # ttnpb.sim.shapes.SurfaceShape
    fitted: Any  # ttnpb.perception.FittedSurface, from the simulated depth camera


def _curved_surface(item: str, sim_config: SimConfig | None, wipe_config: WipeConfig,
                    seed: int) -> tuple[str, Any, dict[str, Any]]:
    """``material@shape``: the sheet scanned by the simulated depth camera and fitted over the path."""
    import dataclasses as dc

    from ttnpb.perception import fit_surface, path_footprint, scan_surface
    from ttnpb.sim.materials import get_surface
    from ttnpb.sim.shapes import get_shape

    material, _, shape_name = item.partition("@")
    spec, shape = get_surface(material), get_shape(shape_name)
    assert shape is not None
    _, points = scan_surface(spec, shape, sim_config=sim_config, seed=seed)
    fitted = fit_surface(points, path_footprint(wipe_config.path))
    shape_params = ({f.name: getattr(shape, f.name) for f in dc.fields(shape)} if dc.is_dataclass(shape)
                    else {"heightfield": repr(shape)})
    params = {**to_dict(spec), "shape": {"type": type(shape).kind, **shape_params}}
    return f"{spec.name}@{shape.name}", CurvedSurface(spec, shape, fitted), params


@dataclass(frozen=True)
class TrialJob:
    """One trial to record (picklable: it travels to a worker process)."""

    header: TrialHeader
    surface: SurfaceRef | CurvedSurface  # the material (maybe on a curved sheet); a label on hardware
    exploration: ExplorationConfig
    committed: int  # steps already stored
    replay: bool  # re-run from step 0 and check the stored steps (deterministic backend)


@dataclass(frozen=True)
class _Settings:
    """What every worker needs besides the job."""

    backend: str
    wipe_config: WipeConfig
    sim_config: SimConfig | None
    hardware_config: Any  # a YAML path or a config object (hardware only)
    flush_interval: float  # [s]


def resolve_sigmas(sigmas: str | Sequence[str] | Mapping[str, Sequence[float]],
                   ) -> dict[str, tuple[float, float]]:
    """``"both"``, ``"large"``, ``"small"``, a list of those names, or a mapping name -> (σ_θ, σ_z)."""
    if isinstance(sigmas, Mapping):
        resolved = {}
        for name, pair in sigmas.items():
            values = tuple(float(v) for v in pair)
            if len(values) != 2 or not all(np.isfinite(values)) or min(values) < 0:
                raise CollectionError(f"sigma setting {name!r} = {pair!r}: expected (σ_θ, σ_z), both >= 0")
            resolved[str(name)] = (values[0], values[1])
        return resolved
    names = [sigmas] if isinstance(sigmas, str) else list(sigmas)
    resolved = {}
    for name in names:
        for part in name.split(","):
            part = part.strip()
            if part == "both":
                resolved.update(PAPER_SIGMAS)
            elif part in PAPER_SIGMAS:
                resolved[part] = PAPER_SIGMAS[part]
            else:
                raise CollectionError(f"unknown sigma setting {part!r}; valid settings are both, "
                                      f"{', '.join(PAPER_SIGMAS)}")
    if not resolved:
        raise CollectionError("no sigma setting given")
    return resolved


# (name, what the robot factory gets: a reference or a curved sheet, the spec's parameters)
ResolvedSurface = tuple[str, SurfaceRef | CurvedSurface, dict[str, Any]]
PlannedTrial = tuple[TrialHeader, SurfaceRef | CurvedSurface, ExplorationConfig]  # header, surface, walk


def _resolve_surfaces(surfaces: Sequence[SurfaceLike] | str, backend: str,
                      sim_config: SimConfig | None = None, wipe_config: WipeConfig | None = None,
                      seed: int = 0) -> list[ResolvedSurface]:
    """(name, what the robot factory gets, parameters) per surface. On the simulator every surface must be
    a preset, a YAML file or a SurfaceSpec, or ``material@shape`` (a shape preset or YAML,
    :mod:`ttnpb.sim.shapes`): that sheet is scanned by the simulated depth camera, and its trials wipe
    along the fitted surface. On hardware a surface is the name of what lies under the arm."""
    items = surfaces.split(",") if isinstance(surfaces, str) else list(surfaces)
    resolved: list[ResolvedSurface] = []
    for item in items:
        if isinstance(item, str):
            item = item.strip()
            if not item:
                continue
        if backend == "sim" and isinstance(item, str) and "@" in item:
            resolved.append(_curved_surface(item, sim_config, wipe_config or WipeConfig(), seed))
            continue
        if backend != "sim" and not isinstance(item, (str, SurfaceRef)):
            raise CollectionError(f"surface {item!r}: on hardware a surface is a name")
        ref = surface_ref(item, simulated=backend == "sim")  # UnknownSurfaceError lists the valid names
        resolved.append((ref.name, ref, to_dict(ref.spec) if ref.spec is not None else {}))
    if not resolved:
        raise CollectionError("no surface given")
    names = [name for name, _, _ in resolved]
    if len(set(names)) != len(names):
        raise CollectionError(f"surfaces {names}: each surface may appear once")
    return resolved


def _config_text(config: Any) -> str:
    return "" if config is None else yaml.safe_dump(to_dict(config), sort_keys=True)


def _hardware_config_text(config: Any) -> str:
    """A hardware config as stored: the YAML text of a config object, or the path it was read from."""
    if config is None:
        return ""
    return _config_text(config) if dataclasses.is_dataclass(config) else str(config)


def _plan(surfaces: list[ResolvedSurface], sigmas: dict[str, tuple[float, float]], seed: int,
          backend: str, split: str) -> dict[str, Any]:
    return {"surfaces": [name for name, _, _ in surfaces],
            "surface_params": {name: params for name, _, params in surfaces},
            "sigmas": {name: list(pair) for name, pair in sigmas.items()},
            "seed": seed, "backend": backend, "split": split}


# --------------------------------------------------------------------------------------------------
# One trial (runs in this process or in a worker)
# --------------------------------------------------------------------------------------------------

Emit = Callable[[tuple], None]


def _record_trial(job: TrialJob, settings: _Settings, emit: Emit, stop_requested: Callable[[], bool],
                  worker: int) -> None:
    """Run one trial and emit ("segment", ...), ("steps", ...) batches and ("end", ...) messages."""
    header = job.header
    first_step = 0 if job.replay else job.committed
    steps = header.steps_requested - first_step  # run by the loop, from first_step on
    surface_path = None
    if isinstance(job.surface, CurvedSurface):
        from ttnpb.control.surface_path import SurfacePath

        surface_path = SurfacePath(job.surface.fitted)
        robot = create_robot(settings.backend, surface=job.surface.spec, sim_config=settings.sim_config,
                             shape=job.surface.shape)
    else:
        robot = create_robot(settings.backend, surface=job.surface, sim_config=settings.sim_config,
                             hardware_config=settings.hardware_config)
    policy = RandomWalkInput(job.exploration, settings.wipe_config.input_range, seed=header.seed,
                             first_step=first_step)
    buffer: list[StepRecord] = []
    last_flush = time.monotonic()
    started = False

    def flush() -> None:
        nonlocal last_flush
        if buffer:
            emit(("steps", worker, header.name, batch_from_records(buffer)))
            buffer.clear()
        last_flush = time.monotonic()

    def on_step(record: StepRecord) -> None:
        nonlocal started
        if not started:  # start_trial has run: the offset it removed is known
            started = True
            emit(("segment", worker, header.name, first_step, _sensor_offset(robot)))
        buffer.append(dataclasses.replace(record, step=record.step + first_step))
        if time.monotonic() - last_flush >= settings.flush_interval:
            flush()
        if stop_requested() and record.step + 1 < steps:
            raise KeyboardInterrupt  # caught by run_wipe: the pad lifts off and the trial ends cleanly

    with robot:
        try:
            result = run_wipe(robot, policy, steps, settings.wipe_config, seed=header.seed, on_step=on_step,
                              keep_records=False, surface_path=surface_path)
        except KeyboardInterrupt:  # a second Ctrl-C (during the lift-off): stop at once, keep every step
            with contextlib.suppress(Exception):
                flush()
                if started:
                    emit(("end", worker, header.name, STATUS_INTERRUPTED))
            raise
        except Exception:  # a backend or writer failure: take the pad off the surface, keep what we can
            try:
                robot.lift_off(settings.wipe_config.safety.lift_off_distance)
            finally:
                with contextlib.suppress(Exception):
                    flush()
            raise
        flush()
    if result.violation is not None:
        status = f"{STATUS_STOPPED}: {result.violation}"
    elif result.steps < steps:  # Ctrl-C (a stop after the last step still completes the trial)
        status = STATUS_INTERRUPTED
    else:
        status = STATUS_COMPLETE
    emit(("end", worker, header.name, status))


def _trial_unit(unit: tuple[TrialJob, _Settings]) -> list[tuple]:
    """One trial as a unit of work for an :class:`~ttnpb.execution.Executor`: its messages, in order."""
    job, settings = unit
    messages: list[tuple] = []
    _record_trial(job, settings, messages.append, lambda: False, worker=0)
    return messages


def _sensor_offset(robot: Robot) -> np.ndarray | None:
    """(24, 3) the no-contact reading the backend removed at start_trial, where it reports one."""
    offset = robot.sensor_offset
    return None if offset is None else np.asarray(offset, dtype=np.float64).copy()


def _worker_main(worker: int, jobs: Any, results: Any, stop: Any, settings: _Settings, parent: int) -> None:
    """A worker process: record trials from ``jobs`` until a None, sending every message to ``results``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent turns Ctrl-C into ``stop``

    def stop_requested() -> bool:
        return stop.is_set() or os.getppid() != parent  # the parent died (SIGKILL): stop, lift off

    try:
        while not stop_requested():
            job = jobs.get()
            if job is None:
                break
            try:
                _record_trial(job, settings, results.put, stop_requested, worker)
            except BaseException as err:  # report it; the parent stops the collection
                detail = "" if isinstance(err, TTNPBError) else "\n" + traceback.format_exc()
                results.put(("error", worker, job.header.name, f"{err}{detail}"))
                break
    finally:
        results.put(("exit", worker))


# --------------------------------------------------------------------------------------------------
# The collection
# --------------------------------------------------------------------------------------------------


class _Recorder:
    """This process's side: writes every message into the file and keeps the progress bars."""

    def __init__(self, writer: DatasetWriter, jobs: list[TrialJob], progress: bool) -> None:
        self.writer = writer
        self.jobs = {job.header.name: job for job in jobs}
        self.outcome: dict[str, str] = {}
        total = sum(job.header.steps_requested - (0 if job.replay else job.committed) for job in jobs)
        self.overall = tqdm(total=total, desc="collect", unit="step", position=0, disable=not progress,
                            dynamic_ncols=True)
        self.bars: dict[str, Any] = {}
        self.progress = progress

    def handle(self, message: tuple) -> None:
        kind, worker, *rest = message
        if kind == "segment":
            name, first_step, offset = rest
            self.writer.begin_segment(name, first_step, offset)
            self.writer.set_status(name, STATUS_RECORDING)
            job = self.jobs[name]
            header = job.header
            self.bars[name] = tqdm(total=header.steps_requested, initial=first_step, position=worker + 1,
                                   desc=f"{name} {header.surface} σ={header.sigma_name}", unit="step",
                                   leave=False, disable=not self.progress, dynamic_ncols=True)
        elif kind == "steps":
            name, batch = rest
            self.writer.append(name, batch)
            n = len(batch["step"])
            self.overall.update(n)
            if name in self.bars:
                self.bars[name].update(n)
        elif kind == "end":
            name, status = rest
            self.writer.set_status(name, status)
            self.outcome[name] = status
            bar = self.bars.pop(name, None)
            if bar is not None:
                bar.close()
            if status.startswith(STATUS_STOPPED):
                self.say(f"{name} ({self.jobs[name].header.surface}): {status} after "
                         f"{self.writer.committed_steps(name)} steps")

    def say(self, text: str) -> None:
        if self.progress:
            tqdm.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.overall.close()


class _StopFlag:
    """Ctrl-C -> a flag the trials check after each step; a second Ctrl-C raises at once."""

    def __init__(self, event: Any, say: Callable[[str], None]) -> None:
        self.event = event
        self.say = say
        self.pressed = False  # Ctrl-C was pressed (not: the flag was set because of an error)
        self._previous: Any = None

    def __enter__(self) -> _StopFlag:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.pressed:
            raise KeyboardInterrupt
        self.pressed = True
        self.event.set()
        self.say("stopping: each running trial ends after its current step and lifts off "
                 "(Ctrl-C again to stop at once)")

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def collect_dataset(
    out: str | Path,
    surfaces: Sequence[SurfaceLike] | str,
    sigmas: str | Sequence[str] | Mapping[str, Sequence[float]],
    steps: int,
    seed: int = 0,
    workers: int = 1,
    resume: bool = False,
    wipe_config: WipeConfig | None = None,
    sim_config: SimConfig | None = None,
    progress: bool = True,
    *,
    backend: str = "sim",
    hardware_config: Any = None,
    split: str = "train",
    flush_interval: float = DEFAULT_FLUSH_INTERVAL,
    before_trial: Callable[[TrialHeader], None] | None = None,
    replay: bool | None = None,
    executor: Executor | None = None,
    overwrite: bool = False,
) -> Path:
    """Collect one trial of ``steps`` control steps per (surface, σ setting) into ``out``; returns its path.

    ``surfaces``: preset names, surface YAML paths or :class:`~ttnpb.sim.materials.SurfaceSpec` objects
    (``material@shape`` for a curved sheet, wiped along its fitted surface)
    (a comma-separated string also works). ``sigmas``: ``"both"``, ``"large"`` (10, 30), ``"small"``
    (3, 10), a list of them or a mapping name -> (σ_θ, σ_z). ``workers``: processes recording trials in
    parallel (the simulator only). ``resume``: continue ``out`` if it exists (see the module docstring);
    without it an existing ``out`` is an error, unless ``overwrite``, which records it afresh (the old file
    is deleted once the new writer holds the file's lock). ``before_trial`` is called in this process
    before each trial starts (hardware: ask the person to put the surface in place). ``split`` names the
    mask that lists every trial of this collection. ``replay`` chooses how ``resume`` continues an
    unfinished trial: replay it from its start and check the stored steps (default on the simulator), or go
    on from its last stored step as a new segment (default on hardware, where a replay is impossible).
    ``executor``: where the trials run instead of ``workers`` local processes (a
    :class:`~ttnpb.execution.RayExecutor`, or a pooled :class:`~ttnpb.execution.LocalExecutor` shared with
    other callers: each trial a unit, written as it comes back); an unpooled ``LocalExecutor`` means its
    number of workers (which stream their steps to the file as they go).

    Raises :class:`CollectionInterrupted` after Ctrl-C (every recorded step kept), :class:`CollectionError`
    or :class:`~ttnpb.data.dataset.DatasetError` for bad settings or files.
    """
    out = Path(out)
    wipe_config = wipe_config or WipeConfig()
    if isinstance(executor, LocalExecutor) and not executor.pooled:
        workers, executor = executor.workers, None
    check_count("steps", steps, CollectionError)
    check_count("workers", workers, CollectionError)
    check_seed("seed", seed, CollectionError)
    # finite too: with ``inf`` no step would reach the file before the collection ends, and a kill lost all
    if (isinstance(flush_interval, bool) or not isinstance(flush_interval, (int, float, np.floating))
            or not 0 < flush_interval < float("inf")):
        raise CollectionError(f"flush_interval = {flush_interval!r}: expected a positive, finite number of "
                              "seconds")
    if resume and overwrite:
        raise CollectionError("resume and overwrite exclude each other: continue the file or record afresh")
    if backend != "sim" and (workers > 1 or executor is not None):
        raise CollectionError(f"workers = {workers}: backend {backend!r} is one real arm; use workers=1")
    if backend == "sim":
        if sim_config is None:
            from ttnpb.sim.config import SimConfig

            sim_config = SimConfig()
        # a path the surface patch does not cover fails here, before the output file exists
        sim_config.check_path_on_patch(wipe_config.path)
    else:
        # a missing or bad hardware config fails here, before the output file exists
        create_robot(backend, hardware_config=hardware_config)
    resolved_surfaces = _resolve_surfaces(surfaces, backend, sim_config, wipe_config, int(seed))
    resolved_sigmas = resolve_sigmas(sigmas)
    if not split or split in {name for name, _, _ in resolved_surfaces} or split.startswith("sigma_"):
        raise CollectionError(f"split = {split!r}: expected a name that is neither a surface nor 'sigma_...' "
                              "(the masks share one namespace)")
    if "/" in split:  # HDF5 would make it a group of groups, and the file would fail validation
        raise CollectionError(f"split = {split!r}: expected a name without '/' (it names a mask in the file)")
    plan = _plan(resolved_surfaces, resolved_sigmas, int(seed), backend, split)
    trials = _plan_trials(resolved_surfaces, resolved_sigmas, int(seed), int(steps), backend)
    headers = [header for header, _, _ in trials]
    root_attrs = {"backend": backend, "split": split, "collection_seed": int(seed),
                  "steps_requested": int(steps),
                  "wipe_config": _config_text(wipe_config), "sim_config": _config_text(sim_config),
                  "hardware_config": _hardware_config_text(hardware_config),
                  "plan": json.dumps(plan, sort_keys=True)}

    if out.exists() and resume:
        writer = DatasetWriter.resume(out)
        try:
            _check_resumable(writer, plan, root_attrs, headers)
            writer.update_attrs({"steps_requested": int(steps)},
                                {h.name: {"steps_requested": int(steps)} for h in headers})
        except BaseException:
            writer.close()
            raise
    else:
        writer = DatasetWriter.create(out, headers, root_attrs, _masks(headers, split), overwrite=overwrite)

    with writer:
        jobs = []
        for header, robot_surface, exploration in trials:
            committed = writer.committed_steps(header.name)
            if writer.status(header.name).startswith(STATUS_STOPPED):
                continue  # the safety layer ended it; replaying would stop it again
            if committed >= header.steps_requested:
                continue
            jobs.append(TrialJob(header=header, surface=robot_surface, exploration=exploration,
                                 committed=committed,
                                 replay=(backend == "sim") if replay is None else bool(replay)))
        writer.start_recording()
        settings = _Settings(backend=backend, wipe_config=wipe_config, sim_config=sim_config,
                             hardware_config=hardware_config, flush_interval=float(flush_interval))
        recorder = _Recorder(writer, jobs, progress)
        try:
            if executor is not None:
                interrupted = _run_on_executor(jobs, settings, recorder, executor)
            elif workers == 1 or len(jobs) <= 1:
                interrupted = _run_here(jobs, settings, recorder, before_trial)
            else:
                interrupted = _run_in_workers(jobs, settings, recorder, min(int(workers), len(jobs)))
        finally:
            recorder.close()
        stored = sum(writer.committed_steps(h.name) for h in headers)
        requested = sum(h.steps_requested for h in headers)
    stopped = [name for name, status in recorder.outcome.items() if status.startswith(STATUS_STOPPED)]
    if interrupted:
        raise CollectionInterrupted(out, stored, requested)
    if stopped:
        recorder.say(f"{len(stopped)} trial(s) ended early by the safety layer: {', '.join(stopped)} "
                     "(see `ttnpb data info`)")
    return out


def _plan_trials(surfaces: list[ResolvedSurface], sigmas: dict[str, tuple[float, float]], seed: int,
                 steps: int, backend: str) -> list[PlannedTrial]:
    """(header, what the robot factory gets as the surface, the walk's config) per trial, surfaces outer."""
    trials: list[PlannedTrial] = []
    for surface_name, robot_surface, params in surfaces:
        for sigma_name, sigma in sigmas.items():
            index = len(trials)
            header = TrialHeader(name=trial_name(index), index=index, surface=surface_name,
                                 surface_params=params, sigma_name=sigma_name, sigma=sigma,
                                 seed=trial_seed(seed, index), steps_requested=steps, backend=backend)
            trials.append((header, robot_surface, ExplorationConfig(sigma_theta=sigma[0], sigma_z=sigma[1])))
    return trials


def _masks(headers: list[TrialHeader], split: str) -> dict[str, list[str]]:
    """mask/<split> with every trial, mask/<surface> and mask/sigma_<name> (robomimic's filter keys)."""
    masks: dict[str, list[str]] = {split: [h.name for h in headers]}
    for h in headers:
        masks.setdefault(h.surface, []).append(h.name)
    for h in headers:
        masks.setdefault(f"sigma_{h.sigma_name}", []).append(h.name)
    return masks


def _check_resumable(writer: DatasetWriter, plan: dict[str, Any], root_attrs: dict[str, Any],
                     headers: list[TrialHeader]) -> None:
    stored = writer.root_attrs()
    where = f"{writer.path}"
    try:
        stored_plan = json.loads(stored.get("plan", ""))
    except json.JSONDecodeError:
        raise DatasetError(f"{where}: attribute 'plan' is missing or not JSON; cannot resume") from None
    for key in ("surfaces", "sigmas", "seed", "backend", "split", "surface_params"):
        if stored_plan.get(key) != plan[key]:
            raise CollectionError(f"{where}: cannot resume with {key} = {plan[key]!r}: the file was "
                                  f"collected with {key} = {stored_plan.get(key)!r}")
    for key in ("wipe_config", "sim_config"):
        if stored.get(key, "") != root_attrs[key]:
            raise CollectionError(f"{where}: cannot resume: {key} differs from the one the file was "
                                  "collected with (stored as the root attribute of the same name)")
    if int(stored.get("steps_requested", 0)) > root_attrs["steps_requested"]:
        raise CollectionError(f"{where}: the file asks for {stored['steps_requested']} steps per trial; "
                              f"resume with at least that many (got {root_attrs['steps_requested']})")
    if sorted(writer.trial_names()) != sorted(h.name for h in headers):
        raise CollectionError(f"{where}: its trials {writer.trial_names()} do not match the plan")


def _run_here(jobs: list[TrialJob], settings: _Settings, recorder: _Recorder,
              before_trial: Callable[[TrialHeader], None] | None) -> bool:
    """Record the jobs one after the other in this process; True when Ctrl-C stopped them."""
    stop = threading.Event()
    with _StopFlag(stop, recorder.say) as flag:
        try:
            for job in jobs:
                if stop.is_set():
                    break
                if before_trial is not None:
                    before_trial(job.header)
                _record_trial(job, settings, recorder.handle, stop.is_set, worker=0)
        except KeyboardInterrupt:  # the second Ctrl-C, or one while waiting for before_trial
            flag.pressed = True
    return flag.pressed


def _run_on_executor(jobs: list[TrialJob], settings: _Settings, recorder: _Recorder,
                     executor: Executor) -> bool:
    """Record each job as one unit of work on ``executor``; this process writes each trial as it arrives.
    True when Ctrl-C stopped the collection (the trials not yet written are recorded again on resume)."""
    from ttnpb.execution import ExecutionError

    try:
        for _, messages in executor.as_completed(_trial_unit, [(job, settings) for job in jobs]):
            for message in messages:
                recorder.handle(message)
    except KeyboardInterrupt:
        return True
    except ExecutionError as err:
        raise CollectionLost(f"collection stopped: {err}; every trial written so far is kept") from None
    return False


def _run_in_workers(jobs: list[TrialJob], settings: _Settings, recorder: _Recorder, workers: int) -> bool:
    """Record the jobs in ``workers`` processes; this process writes. True when Ctrl-C stopped them."""
    context = multiprocessing.get_context("spawn")  # a clean interpreter: no inherited MuJoCo or threads
    job_queue = context.Queue()
    results = context.Queue()
    stop = context.Event()
    for job in jobs:
        job_queue.put(job)
    for _ in range(workers):
        job_queue.put(None)
    processes = [context.Process(target=_worker_main, name=f"ttnpb-collect-{i}", daemon=True,
                                 args=(i, job_queue, results, stop, settings, os.getpid()))
                 for i in range(workers)]
    error: str | None = None
    with _StopFlag(stop, recorder.say) as flag:
        for process in processes:
            process.start()
        running = set(range(workers))
        last_check = time.monotonic()
        try:
            while running:
                try:
                    message = results.get(timeout=0.5)
                except queue.Empty:
                    message = None
                if time.monotonic() - last_check > 0.5 or message is None:
                    last_check = time.monotonic()
                    for i in sorted(running):
                        code = processes[i].exitcode
                        if code not in (None, 0):  # killed or crashed before it could say so
                            running.discard(i)
                            error = error or f"worker {i} died (exit code {code}); its stored steps are kept"
                            stop.set()
                if message is None:
                    continue
                kind = message[0]
                if kind == "exit":
                    running.discard(message[1])
                elif kind == "error":
                    _, worker, name, text = message
                    error = error or f"{name} (worker {worker}): {text}"
                    stop.set()
                else:
                    try:
                        recorder.handle(message)
                    except TTNPBError as err:
                        error = error or str(err)
                        stop.set()
        except KeyboardInterrupt:  # the second Ctrl-C: stop waiting for the trials to end cleanly
            flag.pressed = True
        finally:  # also after a second Ctrl-C: keep writing what the workers still send, briefly
            stop.set()
            deadline = time.monotonic() + 5.0
            while any(p.is_alive() for p in processes) and time.monotonic() < deadline:
                try:
                    message = results.get(timeout=0.1)
                except queue.Empty:
                    continue
                if message[0] in ("segment", "steps", "end"):
                    with contextlib.suppress(TTNPBError):
                        recorder.handle(message)
            for process in processes:
                if process.is_alive():
                    process.terminate()
                process.join(timeout=5)
    if error is not None:
        raise CollectionError(f"collection stopped: {error}")
    return flag.pressed

"""The paper's study as one cached, resumable pipeline (what ``ttnpb reproduce`` and ``make demo`` run).

Stages, in order: ``collect`` (the training set: surfaces x σ settings), ``train`` (TTNPB and its PBs,
and the no-PB baseline), ``seeds`` (both networks again with other training seeds), ``evaluate``
(prediction errors with baselines, also over the seeds; the PB map), ``recognition`` (online PB on Desk, Foam,
Cardboard, Thin Cardboard), ``control`` (tasks 1–3 x Basic, Correct, Wrong, Adaptive over seeds),
``render`` (a picture of the arm wiping, where offscreen OpenGL exists) and ``report`` (report.html,
report.md, metrics.json).

Caching: every stage has a *key*, the SHA-256 of (its part of the config, the source of the code it runs,
the keys and output-file hashes of the stages it reads). A finished stage's record lives in
``<run>/.stages/<name>.json``; a later run skips the stage when the key is the same and its output files
are unchanged. A stage that was running when the process died is *resumed*: its function is called with
``ctx.resume = True`` (collection and training continue their partial files). A stage whose key changed
starts afresh: its outputs are deleted first. A lock file keeps two runs out of one folder.

The stage functions are plain callables ``run(ctx: StageContext) -> dict`` (a JSON-serialisable result);
:func:`run_pipeline` runs any list of :class:`Stage` s, which is how the tests check the machinery with
small stages of their own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import inspect
import json
import os
import resource
import shutil
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ttnpb.config import ConfigError, from_dict, load_yaml, to_dict
from ttnpb.errors import TTNPBError
from ttnpb.version import __version__

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # src/ttnpb
STAGE_DIR = ".stages"  # under the run folder: one JSON record per stage


class PipelineError(TTNPBError, RuntimeError):
    """The run folder is unusable (locked by another run, damaged records) or a stage failed."""


# --------------------------------------------------------------------------------------------------
# Configuration and presets
# --------------------------------------------------------------------------------------------------


def _check_names(where: str, values: Sequence[Any], allowed: Sequence[Any] | None = None) -> None:
    if len(values) == 0:
        raise ConfigError(f"{where} = {list(values)!r}: expected at least one value")
    if len(set(values)) != len(values):
        raise ConfigError(f"{where} = {list(values)!r}: values repeat")
    if allowed is not None:
        bad = [v for v in values if v not in allowed]
        if bad:
            raise ConfigError(f"{where} = {list(values)!r}: unknown {bad}; valid values are {list(allowed)}")


def _check_positive(where: str, value: int) -> None:
    if value <= 0:
        raise ConfigError(f"{where} = {value!r}: expected a positive integer")


@dataclass(frozen=True)
class CollectSettings:
    """The training set: every surface with every σ setting (``ttnpb.config.PAPER_SIGMAS``)."""

    surfaces: tuple[str, ...] = ("desk", "foam", "plastic", "paper", "cardboard")
    sigmas: tuple[str, ...] = ("large", "small")  # (σ_θ, σ_z) = (10, 30) and (3, 10)
    steps: int = 1000  # control steps per trial (0.2 s each)
    seed: int = 0
    workers: int = 2  # processes collecting trials in parallel (also: the train stage's two trainings)

    def __post_init__(self) -> None:
        _check_names("collect.surfaces", self.surfaces)
        _check_names("collect.sigmas", self.sigmas, ("large", "small"))
        _check_positive("collect.steps", self.steps)
        _check_positive("collect.workers", self.workers)


@dataclass(frozen=True)
class RecognitionSettings:
    """Online PB estimation from random motion on each surface (Thin Cardboard is not trained on)."""

    surfaces: tuple[str, ...] = ("desk", "foam", "cardboard", "thin_cardboard")
    seeds: int = 5  # runs per surface
    steps: int = 100  # control steps per run
    change_from: str = "desk"  # the change-of-surface run: change_steps on this surface,
    change_to: str = "foam"  # then change_steps on this one
    change_steps: int = 100

    def __post_init__(self) -> None:
        _check_names("recognition.surfaces", self.surfaces)
        _check_positive("recognition.seeds", self.seeds)
        _check_positive("recognition.steps", self.steps)
        _check_positive("recognition.change_steps", self.change_steps)


CONTROLLERS = ("basic", "correct", "wrong", "adaptive")
TASKS = (1, 2, 3)


@dataclass(frozen=True)
class ControlSettings:
    """The paper's control experiment: Basic, Correct (the PB of ``surface``), Wrong (the PB of
    ``wrong_surface``) and, beyond the paper, Adaptive (PB estimated online from 0)."""

    surface: str = "foam"
    wrong_surface: str = "desk"
    tasks: tuple[int, ...] = TASKS
    controllers: tuple[str, ...] = CONTROLLERS
    seeds: int = 3
    steps: int = 150  # control steps per run
    warmup: int = 20  # first steps left out of E_ave (the approach to the surface takes about 16)

    def __post_init__(self) -> None:
        _check_names("control.tasks", self.tasks, TASKS)
        if not 0 <= self.warmup < self.steps:
            raise ConfigError(f"control.warmup = {self.warmup!r}: expected 0 <= warmup < control.steps "
                              f"({self.steps})")
        _check_names("control.controllers", self.controllers, CONTROLLERS)
        _check_positive("control.seeds", self.seeds)
        _check_positive("control.steps", self.steps)
        if self.surface == self.wrong_surface:
            raise ConfigError(f"control.wrong_surface = {self.wrong_surface!r}: must differ from "
                              "control.surface")


@dataclass(frozen=True)
class RenderSettings:
    """The picture of the arm wiping (MuJoCo offscreen, software OpenGL)."""

    enabled: bool = True
    surface: str = "foam"
    steps: int = 40  # control steps wiped before the frames are taken
    frames: int = 4  # frames side by side in the picture
    width: int = 480  # [px] per frame
    height: int = 360  # [px]

    def __post_init__(self) -> None:
        for name in ("steps", "frames", "width", "height"):
            _check_positive(f"render.{name}", getattr(self, name))


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything the reproduction depends on; stored in metrics.json as ``config``.

    ``train`` holds overrides of :class:`ttnpb.model.config.TrainConfig` fields (checked against it
    when the train stage runs). ``estimates_s`` are rough stage durations on 2 cores, used only for the
    time-left figure of the progress lines.
    """

    preset: str = "full"
    collect: CollectSettings = field(default_factory=CollectSettings)
    train: dict[str, Any] = field(default_factory=dict)
    recognition: RecognitionSettings = field(default_factory=RecognitionSettings)
    control: ControlSettings = field(default_factory=ControlSettings)
    render: RenderSettings = field(default_factory=RenderSettings)
    # training seeds of the evaluation's TTNPB vs no-PB comparison (the model's own and the next ones;
    # each other seed trains both networks once more)
    prediction_seeds: int = 3
    estimates_s: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_positive("prediction_seeds", self.prediction_seeds)
        trained = set(self.collect.surfaces)
        for where, name in (("control.surface", self.control.surface),
                            ("control.wrong_surface", self.control.wrong_surface)):
            if name not in trained:
                raise ConfigError(f"{where} = {name!r}: the model must be trained on it; collect.surfaces "
                                  f"is {list(self.collect.surfaces)}")

    @classmethod
    def from_yaml(cls, path: str | Path, base: ReproduceConfig | None = None) -> ReproduceConfig:
        """A config file holds a subset of the fields; the rest comes from ``base`` (the preset)."""
        data = load_yaml(path)
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of reproduce fields, got {type(data).__name__}")
        return from_dict(cls, _deep_merge(to_dict(base or cls()), data), where=str(path))


def _deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "train":
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


PRESETS: dict[str, ReproduceConfig] = {
    # the paper's scale: 5 surfaces x 2 σ x 1000 steps, recognition over 5 seeds, control over 3 seeds
    "full": ReproduceConfig(
        preset="full",
        estimates_s={"collect": 120, "train": 210, "seeds": 420, "evaluate": 30, "recognition": 130,
                     "control": 300, "render": 15, "report": 10},
    ),
    # the same report on less data (aim: < 3 min on 2 cores)
    "quick": ReproduceConfig(
        preset="quick",
        collect=CollectSettings(steps=200),
        # 20 epochs took 4 s on this set and left the held-out loss at 0.73 of persistence's, still falling.
        # The summary term of F_z's modes alone: on these 2000 steps the all-axes term ("xyz", the full
        # preset's) gave 0 of 9 claims with 80 epochs and 1 with 200 (the PB map unordered; task 1 Correct
        # E_ave 122 and 80 against Basic's 61), "z" 2 of 9 (PC1, PC2) with task 1 Correct 82
        train={"epochs": 80, "summary_axes": "z"},
        recognition=RecognitionSettings(seeds=2, steps=50, change_steps=50),
        control=ControlSettings(seeds=2, steps=60),
        render=RenderSettings(steps=25),
        prediction_seeds=1,
        estimates_s={"collect": 25, "train": 40, "seeds": 0, "evaluate": 10, "recognition": 15, "control": 35,
                     "render": 10, "report": 5},
    ),
    # the CI end-to-end test: every stage and every figure on the smallest data that still has them
    "tiny": ReproduceConfig(
        preset="tiny",
        collect=CollectSettings(surfaces=("desk", "foam", "cardboard"), steps=60, workers=1),
        train={"epochs": 3},
        recognition=RecognitionSettings(surfaces=("desk", "foam", "thin_cardboard"), seeds=1, steps=30,
                                        change_steps=20),
        control=ControlSettings(seeds=1, steps=30),
        render=RenderSettings(steps=10, frames=2, width=240, height=180),
        prediction_seeds=2,
        estimates_s={"collect": 6, "train": 10, "seeds": 10, "evaluate": 4, "recognition": 6, "control": 10,
                     "render": 5, "report": 6},
    ),
}


def preset(name: str) -> ReproduceConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown reproduce preset {name!r}; valid presets are {sorted(PRESETS)}") from None


# --------------------------------------------------------------------------------------------------
# The pipeline machinery
# --------------------------------------------------------------------------------------------------


@dataclass
class StageContext:
    """What a stage function gets: where to write, the config, whether to resume, earlier results."""

    run_dir: Path
    config: Any  # the pipeline's config object (ReproduceConfig for the paper's pipeline)
    resume: bool  # True: an earlier attempt with the same inputs was interrupted; continue its files
    results: dict[str, dict[str, Any]]  # results of the stages before this one
    progress: bool = True  # stage functions may show their own tqdm bars
    records: dict[str, StageRecord] = field(default_factory=dict)  # records of the stages before this one
    executor: Any = None  # where independent units of work run (an Executor); None: the config's workers

    def workers_executor(self, workers: int) -> Any:
        """``executor`` when one was given, else ``workers`` local processes."""
        from ttnpb.execution import make_executor

        return self.executor if self.executor is not None else make_executor(workers)

    def path(self, relative: str) -> Path:
        """A path in the run folder; its parent folder exists."""
        out = self.run_dir / relative
        out.parent.mkdir(parents=True, exist_ok=True)
        return out


@dataclass(frozen=True)
class Stage:
    """One step of a pipeline.

    ``params`` picks the part of the config the stage depends on (JSON-serialisable); ``after`` names
    the earlier stages whose outputs it reads; ``outputs`` are files or folders (relative to the run
    folder) it writes, hashed for the stages after it and deleted when it must start afresh; ``code``
    are paths relative to the ``ttnpb`` package whose source is part of the key.
    """

    name: str
    run: Callable[[StageContext], dict[str, Any]]
    params: Callable[[Any], Any] = lambda config: None
    after: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    code: tuple[str, ...] = ()


@dataclass
class StageRecord:
    """The JSON record of one stage in ``<run>/.stages/<name>.json``."""

    name: str
    key: str
    status: str  # "running" or "done"
    started: str  # ISO time (UTC)
    finished: str | None = None
    seconds: float | None = None  # [s] wall time of the attempt that finished it
    resumed: bool = False  # that attempt continued an interrupted one
    peak_rss_mb: float | None = None  # [MiB] peak resident memory of the process or its largest child
    peak_total_rss_mb: float | None = None  # [MiB] peak of the process and its children together (sampled)
    outputs: dict[str, str] = field(default_factory=dict)  # relative path -> SHA-256
    result: dict[str, Any] = field(default_factory=dict)
    key_parts: dict[str, str] = field(default_factory=dict)  # "params", "code", "input <stage>" -> SHA-256


@dataclass
class StageOutcome:
    name: str
    ran: bool  # False: skipped, the cached result is used
    resumed: bool
    record: StageRecord


@dataclass
class PipelineResult:
    run_dir: Path
    outcomes: list[StageOutcome]

    @property
    def results(self) -> dict[str, dict[str, Any]]:
        return {o.name: o.record.result for o in self.outcomes}

    @property
    def ran(self) -> list[str]:
        return [o.name for o in self.outcomes if o.ran]

    @property
    def skipped(self) -> list[str]:
        return [o.name for o in self.outcomes if not o.ran]


def _sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def hash_output(path: Path) -> str:
    """SHA-256 of a file, or of a folder (its files' relative names and contents, in sorted order)."""
    if path.is_file():
        return _sha256_file(path)
    if path.is_dir():
        digest = hashlib.sha256()
        for item in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(str(item.relative_to(path)).encode())
            digest.update(_sha256_file(item).encode())
        return digest.hexdigest()
    return "missing"


def hash_code(paths: Sequence[str], package_dir: Path = PACKAGE_DIR) -> str:
    """SHA-256 of the package version and the ``.py`` source under ``paths`` (relative to the package)."""
    digest = hashlib.sha256(__version__.encode())
    for relative in sorted(paths):
        root = package_dir / relative
        files = [root] if root.is_file() else sorted(root.rglob("*.py"))
        for source in files:
            digest.update(str(source.relative_to(package_dir)).encode())
            digest.update(source.read_bytes())
    return digest.hexdigest()


def function_fingerprint(function: Callable[..., Any]) -> str:
    """SHA-256 of a stage function's source (its bytecode and constants where the source is not on disk),
    so that editing the stage function itself also reruns the stage."""
    def code_text(code: Any) -> str:  # nested code objects' reprs hold addresses: recurse instead
        consts = [code_text(c) if inspect.iscode(c) else repr(c) for c in code.co_consts]
        return code.co_code.hex() + "|" + "|".join(consts) + "|" + ",".join(code.co_names)

    try:
        text = inspect.getsource(function)
    except (OSError, TypeError):
        code = getattr(function, "__code__", None)
        text = code_text(code) if code is not None else getattr(function, "__qualname__", repr(function))
    return _sha256_text(text)


def _json_default(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def stable_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=_json_default, allow_nan=True)


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n")
    os.replace(tmp, path)


def peak_rss_mb() -> float:
    """[MiB] the larger of this process's and its largest child's peak resident memory (Linux: KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    scale = 1.0 / 1024.0 if sys.platform != "darwin" else 1.0 / (1024.0 * 1024.0)
    return max(own, children) * scale


def _tree_rss_mb(root: int) -> float:
    """[MiB] resident memory of process ``root`` and all its descendants now (Linux /proc; 0 elsewhere)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    proc = Path("/proc")
    if not proc.is_dir():
        return 0.0
    for entry in proc.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # the process ended while we looked
        pid, ppid, pages = int(entry.name), int(fields[1]), int(fields[21])  # fields after "(comm)"
        children.setdefault(ppid, []).append(pid)
        rss[pid] = pages
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, []))
    return total * os.sysconf("SC_PAGE_SIZE") / 2**20


class MemorySampler:
    """Samples the resident memory of this process and its children (workers, renderers) together every
    ``interval`` seconds on a background thread; ``peak_mb`` is the largest total seen."""

    def __init__(self, interval: float = 0.5) -> None:
        import threading

        self.interval = interval
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ttnpb-memory-sampler", daemon=True)

    def _run(self) -> None:
        while True:
            self.peak_mb = max(self.peak_mb, _tree_rss_mb(os.getpid()))
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak_mb = max(self.peak_mb, _tree_rss_mb(os.getpid()))


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _read_record(path: Path) -> StageRecord | None:
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
        return StageRecord(**data)
    except (json.JSONDecodeError, TypeError) as err:
        # a damaged record only costs a rerun of its stage
        print(f"ttnpb reproduce: ignoring damaged stage record {path} ({err})", file=sys.stderr)
        return None


@contextlib.contextmanager
def _run_lock(run_dir: Path) -> Iterator[None]:
    """One run per folder; the lock dies with its process, so a killed run never blocks the next."""
    lock_path = run_dir / ".lock"
    with lock_path.open("a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "?"
            raise PipelineError(f"{run_dir} is in use by another ttnpb reproduce run "
                                f"(process {holder})") from None
        handle.seek(0)
        handle.truncate()
        handle.write(str(os.getpid()))
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def _format_s(seconds: float) -> str:
    seconds = max(0.0, seconds)
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


def run_pipeline(
    stages: Sequence[Stage],
    run_dir: str | Path,
    config: Any,
    *,
    progress: bool = True,
    estimates_s: dict[str, float] | None = None,
    log: Callable[[str], None] | None = None,
    executor: Any = None,
) -> PipelineResult:
    """Run ``stages`` in order in ``run_dir``, skipping the ones whose key and outputs are unchanged.

    ``executor`` (an :class:`~ttnpb.execution.Executor`) is handed to every stage, which runs its
    independent units of work on it; it is not part of any stage's key (a run started on local processes
    resumes on a Ray cluster, with the same results).

    ``log`` receives one line per stage (what runs, what is skipped, the time left); by default it
    prints to stderr. Returns every stage's record (fresh or cached).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / STAGE_DIR).mkdir(exist_ok=True)
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    estimates = {s.name: float((estimates_s or {}).get(s.name, 1.0)) for s in stages}
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise PipelineError(f"stage names repeat: {names}")
    outcomes: list[StageOutcome] = []
    records: dict[str, StageRecord] = {}
    spent = estimated_done = 0.0  # [s] actual and estimated time of the stages run so far
    with _run_lock(run_dir):
        for index, stage in enumerate(stages, start=1):
            missing = [name for name in stage.after if name not in records]
            if missing:
                raise PipelineError(f"stage {stage.name!r} reads {missing}, which do not run before it")
            upstream = {name: {"key": records[name].key, "outputs": records[name].outputs}
                        for name in stage.after}
            parts = {  # what the key is made of, each hashed, kept in the record to say why a stage reruns
                "params": _sha256_text(stable_json(stage.params(config))),
                "code": _sha256_text(hash_code(stage.code) + function_fingerprint(stage.run)),
                **{f"input {name}": _sha256_text(stable_json(value)) for name, value in upstream.items()},
            }
            key = _sha256_text(stable_json({"stage": stage.name, **parts}))
            record_path = run_dir / STAGE_DIR / f"{stage.name}.json"
            previous = _read_record(record_path)
            header = f"[{index}/{len(stages)}] {stage.name}"
            if (previous is not None and previous.status == "done" and previous.key == key
                    and all(hash_output(run_dir / rel) == digest
                            for rel, digest in previous.outputs.items())):
                log(f"{header}: cached, inputs unchanged (took {_format_s(previous.seconds or 0.0)} "
                    f"on {previous.finished})")
                records[stage.name] = previous
                outcomes.append(StageOutcome(stage.name, ran=False, resumed=False, record=previous))
                continue
            resume = previous is not None and previous.status == "running" and previous.key == key
            if not resume:
                for relative in stage.outputs:
                    _remove(run_dir / relative)
            if previous is not None and previous.key != key:
                changed = [name for name, digest in parts.items() if previous.key_parts.get(name) != digest]
                log(f"{header}: inputs changed since the last run ({', '.join(changed) or 'stage'})")
            elif previous is not None and previous.status == "done":
                log(f"{header}: its output files changed since the last run")
            remaining = sum(estimates[s.name] for s in stages[index - 1:])
            scale = spent / estimated_done if estimated_done > 0 else 1.0
            log(f"{header}: {'resuming' if resume else 'running'} "
                f"(about {_format_s(estimates[stage.name] * scale)}; "
                f"about {_format_s(remaining * scale)} left in the run)")
            record = StageRecord(name=stage.name, key=key, status="running", started=_now(), resumed=resume,
                                 key_parts=parts)
            _write_json_atomic(record_path, dataclasses.asdict(record))
            ctx = StageContext(run_dir=run_dir, config=config, resume=resume, executor=executor,
                               results={name: records[name].result for name in records}, progress=progress,
                               records=dict(records))
            t0 = time.perf_counter()
            with MemorySampler() as memory:
                result = stage.run(ctx)
            seconds = time.perf_counter() - t0
            if not isinstance(result, dict):
                raise PipelineError(f"stage {stage.name!r} returned {type(result).__name__}, expected a dict")
            record.status = "done"
            record.finished = _now()
            record.seconds = seconds
            record.peak_rss_mb = peak_rss_mb()
            record.peak_total_rss_mb = memory.peak_mb
            record.outputs = {rel: hash_output(run_dir / rel) for rel in stage.outputs}
            record.result = json.loads(stable_json(result))
            _write_json_atomic(record_path, dataclasses.asdict(record))
            records[stage.name] = record
            outcomes.append(StageOutcome(stage.name, ran=True, resumed=resume, record=record))
            spent += seconds
            estimated_done += estimates[stage.name]
            log(f"{header}: done in {_format_s(seconds)}")
    return PipelineResult(run_dir=run_dir, outcomes=outcomes)


# --------------------------------------------------------------------------------------------------
# The paper's stages
# --------------------------------------------------------------------------------------------------

DATASET = "data/train.h5"
MODEL = "model/ttnpb.pt"
NO_PB_MODEL = "model/no_pb.pt"  # the same network trained with p fixed to 0 (the evaluation's baseline)
SEEDS_DIR = "seeds"  # both networks trained with the other seeds of the comparison over seeds
EVALUATION_DIR = "evaluate"
RECOGNITION_DIR = "recognition"
CONTROL_DIR = "control"
RENDER_DIR = "render"
ARM_PICTURE = f"{RENDER_DIR}/arm_wiping.png"

# the package source each stage runs (relative to src/ttnpb); a change there reruns the stage
_MOVING_CODE = ("config.py", "errors.py", "arm", "sim", "robot", "control", "sensor")
_MODEL_CODE = ("config.py", "errors.py", "model", "data/trial.py", "data/dataset.py")


def _collect(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.data.collection import collect_dataset

    c: CollectSettings = ctx.config.collect
    path = collect_dataset(ctx.path(DATASET), list(c.surfaces), list(c.sigmas), c.steps, seed=c.seed,
                           executor=ctx.workers_executor(c.workers), resume=ctx.resume, progress=ctx.progress)
    return {"dataset": str(Path(path).relative_to(ctx.run_dir)), "trials": len(c.surfaces) * len(c.sigmas),
            "steps_per_trial": c.steps}


def _train_config(overrides: dict[str, Any]) -> Any:
    from ttnpb.model.config import TrainConfig

    return from_dict(TrainConfig, dict(overrides), where="reproduce.train")


def _model_record(model: Any) -> dict[str, Any]:
    """What a stage records of a trained model."""
    return {"surfaces": model.surfaces, "trials": len(model.trials),
            "metadata": {k: v for k, v in model.metadata.items() if isinstance(v, (int, float, str))}}


def _train(ctx: StageContext) -> dict[str, Any]:
    """TTNPB and, for the evaluation, the same network without PB (``no_pb_config``); with
    ``collect.workers`` >= 2 both at once (:func:`ttnpb.model.training.train_models`)."""
    from ttnpb.model.training import no_pb_config, train_models

    config = _train_config(ctx.config.train)
    jobs = {"ttnpb": (ctx.path(MODEL), config), "no_pb": (ctx.path(NO_PB_MODEL), no_pb_config(config))}
    trained = train_models(ctx.run_dir / DATASET, jobs, resume=ctx.resume, progress=ctx.progress,
                           executor=ctx.workers_executor(ctx.config.collect.workers))
    return {"model": MODEL, "no_pb_model": NO_PB_MODEL, **_model_record(trained["ttnpb"]),
            "no_pb_metadata": _model_record(trained["no_pb"])["metadata"]}


def _other_seeds(config: ReproduceConfig) -> list[int]:
    """The training seeds of the over-seeds comparison besides the model's own."""
    first = int(_train_config(config.train).seed)
    return list(range(first + 1, first + config.prediction_seeds))


def _seeds(ctx: StageContext) -> dict[str, Any]:
    """TTNPB and no-PB networks of the other training seeds (``prediction_seeds`` - 1 pairs), for the
    evaluation's comparison over seeds; in their own folder, so the train stage's outputs stay as they
    are."""
    from ttnpb.experiments.evaluation import seed_pairs
    from ttnpb.model.checkpoint import load_model

    seeds = _other_seeds(ctx.config)
    if not seeds:
        return {"seeds": []}
    folder = ctx.path(f"{SEEDS_DIR}/x").parent
    pairs = seed_pairs(load_model(ctx.run_dir / MODEL), ctx.run_dir / DATASET, folder, seeds,
                       progress=ctx.progress, executor=ctx.workers_executor(ctx.config.collect.workers))
    return {"seeds": seeds, "validation_loss": {str(seed): [pair[0].metadata.get("validation_loss"),
                                                            pair[1].metadata.get("validation_loss")]
                                                for seed, pair in pairs.items()}}


def _evaluate(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.evaluation import evaluate

    return dict(evaluate(ctx.run_dir / MODEL, ctx.run_dir / DATASET, ctx.path(f"{EVALUATION_DIR}/x").parent,
                         no_pb_model_path=ctx.run_dir / NO_PB_MODEL, progress=ctx.progress,
                         seeds=ctx.config.prediction_seeds, seed_folder=ctx.run_dir / SEEDS_DIR,
                         executor=ctx.workers_executor(ctx.config.collect.workers)))


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    """Recognition and control run the network on batches of 1 to 5 sequences, where one thread is
    fastest; several threads also spin against each other on a busy machine (an MPC step measured 220 ms
    with one thread and 1.7 s with two on a loaded 2-core machine)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _recognition(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.recognition import run_recognition_study

    r: RecognitionSettings = ctx.config.recognition
    with _one_torch_thread():
        return dict(run_recognition_study(ctx.run_dir / MODEL, ctx.path(f"{RECOGNITION_DIR}/x").parent,
                                          surfaces=tuple(r.surfaces), seeds=r.seeds, steps=r.steps,
                                          change=(r.change_from, r.change_to), change_steps=r.change_steps,
                                          progress=ctx.progress, executor=ctx.executor))


def _control(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.control import run_control_study

    c: ControlSettings = ctx.config.control
    with _one_torch_thread():
        return dict(run_control_study(ctx.run_dir / MODEL, ctx.path(f"{CONTROL_DIR}/x").parent,
                                      surface=c.surface, wrong_surface=c.wrong_surface, tasks=tuple(c.tasks),
                                      controllers=tuple(c.controllers), seeds=c.seeds, steps=c.steps,
                                      warmup=c.warmup, progress=ctx.progress, executor=ctx.executor))


_RENDER_SCRIPT = """
import json, sys
from ttnpb.experiments.reproduce import RenderSettings, render_wiping_picture
render_wiping_picture(sys.argv[1], RenderSettings(**json.loads(sys.argv[2])))
"""


def render_wiping_picture(out_path: str | Path, settings: RenderSettings) -> Path:
    """Wipe ``settings.steps`` steps with the Basic input on the simulator and save ``settings.frames``
    offscreen frames, side by side, as one PNG. Needs OpenGL (``MUJOCO_GL`` set before mujoco loads)."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    import numpy as np

    from ttnpb.envs.wipe import SimCamera, WipeEnv, basic_agent

    env = WipeEnv(surface=settings.surface, max_steps=settings.steps)
    try:
        observation, _ = env.reset(seed=0)
        camera = SimCamera(env.robot, settings.width, settings.height, follow=False)
        agent = basic_agent(env)
        every = max(1, settings.steps // settings.frames)
        frames, times = [], []
        for step in range(1, settings.steps + 1):
            observation, _, terminated, truncated, info = env.step(agent(observation))
            if step % every == 0 and len(frames) < settings.frames:
                frames.append(camera.render())
                times.append(step * env.robot.control_period)
            if terminated or truncated:
                break
        if not frames:
            frames.append(camera.render())
            times.append(env.elapsed_steps * env.robot.control_period)
        camera.close()
    finally:
        env.close()
    aspect = settings.height / settings.width
    fig, axes = plt.subplots(1, len(frames), figsize=(3.2 * len(frames), 3.2 * aspect), squeeze=False)
    for ax, frame, t in zip(axes[0], frames, times, strict=True):
        ax.imshow(np.asarray(frame))
        ax.set_title(f"t = {t:.1f} s", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return save_figure(fig, out_path, dpi=110)


def _render(ctx: StageContext) -> dict[str, Any]:
    """The arm picture in a subprocess per OpenGL backend (MUJOCO_GL is read when mujoco loads): EGL
    (Mesa), then OSMesa. Absent, with the reason, where neither works."""
    import subprocess

    settings: RenderSettings = ctx.config.render
    if not settings.enabled:
        return {"picture": None, "reason": "disabled in the config (render.enabled: false)"}
    out = ctx.path(ARM_PICTURE)
    reasons = []
    for backend in ("egl", "osmesa"):
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        try:
            done = subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, str(out),
                                   json.dumps(dataclasses.asdict(settings))],
                                  env=env, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            reasons.append(f"{backend}: timed out")
            continue
        if done.returncode == 0 and out.is_file():
            return {"picture": ARM_PICTURE, "gl": backend, "reason": None}
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        reasons.append(f"{backend}: {last[:200]}")
    return {"picture": None, "reason": "no offscreen OpenGL for MuJoCo (" + "; ".join(reasons) + "); install "
            "Mesa's EGL (libegl-mesa0) or libosmesa6"}


def _report(ctx: StageContext) -> dict[str, Any]:
    from ttnpb.experiments.report import build_metrics, collect_figures, write_report

    t0 = time.perf_counter()
    timing = {name: float(record.seconds or 0.0) for name, record in ctx.records.items()}
    peak = max([peak_rss_mb(), *(r.peak_rss_mb or 0.0 for r in ctx.records.values())])
    peak_total = max([0.0, *(r.peak_total_rss_mb or 0.0 for r in ctx.records.values())])
    figures = collect_figures(ctx.run_dir, ctx.results)
    names = [*ctx.records, "report"]
    timing["report"] = time.perf_counter() - t0  # figures drawn; writing the files takes a moment more
    metrics = build_metrics(to_dict(ctx.config), ctx.results, timing, peak, names,
                            extra={"ttnpb_version": __version__, "created": _now(),
                                   "render": ctx.results.get("render", {})})
    metrics["resources"]["peak_total_rss_mb"] = peak_total
    paths = write_report(ctx.run_dir, metrics, figures)
    return {name: str(path.relative_to(ctx.run_dir)) for name, path in paths.items()}


def paper_stages() -> list[Stage]:
    """The reproduction's stages in order (see the module docstring)."""
    return [
        Stage("collect", _collect, params=lambda c: to_dict(c.collect), outputs=(DATASET,),
              code=(*_MOVING_CODE, "data")),
        Stage("train", _train, params=lambda c: dict(c.train), after=("collect",),
              outputs=(str(Path(MODEL).parent),), code=_MODEL_CODE),
        Stage("seeds", _seeds, params=lambda c: {"train": dict(c.train), "seeds": _other_seeds(c)},
              after=("collect", "train"), outputs=(SEEDS_DIR,),
              code=(*_MODEL_CODE, "experiments/evaluation.py")),
        Stage("evaluate", _evaluate, params=lambda c: {"prediction_seeds": c.prediction_seeds},
              after=("collect", "train", "seeds"), outputs=(EVALUATION_DIR,),
              code=(*_MODEL_CODE, "sensor", "experiments/evaluation.py")),
        Stage("recognition", _recognition, params=lambda c: to_dict(c.recognition), after=("train",),
              outputs=(RECOGNITION_DIR,),
              code=(*_MOVING_CODE, *_MODEL_CODE, "data", "experiments/recognition.py")),
        Stage("control", _control, params=lambda c: to_dict(c.control), after=("train",),
              outputs=(CONTROL_DIR,),
              code=(*_MOVING_CODE, *_MODEL_CODE, "data", "planning", "experiments/control.py")),
        Stage("render", _render, params=lambda c: to_dict(c.render), outputs=(RENDER_DIR,),
              code=(*_MOVING_CODE, "envs", "experiments/reproduce.py")),
        Stage("report", _report, params=lambda c: {k: v for k, v in to_dict(c).items() if k != "estimates_s"},
              after=("collect", "train", "seeds", "evaluate", "recognition", "control", "render"),
              outputs=("figures", "report.md", "report.html", "metrics.json"),
              code=("experiments/report.py", "experiments/reproduce.py")),
    ]


def reproduce(out: str | Path, config: ReproduceConfig | None = None, *, progress: bool = True,
              log: Callable[[str], None] | None = None, executor: Any = None) -> PipelineResult:
    """Run the whole study into ``out`` (cached, resumable); returns the stages' records. ``executor``:
    where the units of work run (collection trials, trainings, study runs); default: ``collect.workers``
    local processes for the collection and the trainings, the studies in this process."""
    config = config or PRESETS["full"]
    _train_config(config.train)  # a bad training field fails now, not after the collection
    return run_pipeline(paper_stages(), out, config, progress=progress, estimates_s=config.estimates_s,
                        log=log, executor=executor)

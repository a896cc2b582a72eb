"""A small, generic pipeline of cached, resumable stages (what ``ttnpb reproduce`` is built on).

A :class:`Stage` is a plain callable ``run(ctx: StageContext) -> dict`` (a JSON-serialisable result) with
the part of the config it depends on, the earlier stages it reads and the files it writes.
:func:`run_pipeline` runs a list of stages in one run folder:

- every stage has a *key*, the SHA-256 of its part of the config, its code and the keys and output-file
  hashes of the stages it reads. A finished stage's record lives in ``<run>/.stages/<name>.json``; a later
  run skips the stage when the key is the same and its output files are unchanged.
- the *code* of a stage is found, not listed: the source of the stage function, of the functions and
  constants of its own module that it uses (recursively), and of every module of the package it imports,
  directly or through other modules (:func:`code_closure`, a static walk over ``import`` statements,
  including those inside functions). Editing any module a stage can reach reruns the stage; editing one it
  cannot reach leaves it cached. Where a function's source is not on disk, the whole package counts.
- a stage that was running when the process died is *resumed*: its function is called with
  ``ctx.resume = True``. A stage whose key changed starts afresh: its outputs are deleted first (unless
  ``keep_outputs``: outputs that are another pipeline's cached folders, which decides itself what reruns).
- a lock file keeps two runs out of one folder; it dies with its process.

Nothing here knows the paper: its stages are in :mod:`ttnpb.experiments.reproduce`.
"""

from __future__ import annotations

import ast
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
import textwrap
import threading
import time
import types
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ttnpb.config import to_dict
from ttnpb.errors import TTNPBError
from ttnpb.execution import counting_cpu
from ttnpb.files import atomic_write_text
from ttnpb.version import __version__

PACKAGE = "ttnpb"
PACKAGE_DIR = Path(__file__).resolve().parent  # src/ttnpb
STAGE_DIR = ".stages"  # under the run folder: one JSON record per stage
LOCK_FILE = ".lock"  # under the run folder; not part of any output hash (it holds the running process id)


class PipelineError(TTNPBError, RuntimeError):
    """The run folder is unusable (locked by another run, damaged records) or a stage failed."""


@dataclass
class StageContext:
    """What a stage function gets: where to write, the config, whether to resume, earlier results."""

    run_dir: Path
    config: Any  # the pipeline's config object (ReproduceConfig for the paper's pipeline)
    resume: bool  # True: an earlier attempt with the same inputs was interrupted; continue its files
    results: dict[str, dict[str, Any]]  # results of the stages before this one
    progress: bool = True  # stage functions may show their own tqdm bars
    records: dict[str, StageRecord] = field(default_factory=dict)  # records of the stages before this one
    log: Callable[[str], None] | None = None  # the run's line log (for a stage that runs a pipeline itself)
    executor: Any = None  # where a stage's independent units of work run (an Executor); None: its default

    def path(self, relative: str) -> Path:
        """A path in the run folder; its parent folder exists."""
        out = self.run_dir / relative
        out.parent.mkdir(parents=True, exist_ok=True)
        return out

    def folder(self, relative: str) -> Path:
        """A folder in the run folder, created if missing."""
        out = self.run_dir / relative
        out.mkdir(parents=True, exist_ok=True)
        return out


@dataclass(frozen=True)
class Stage:
    """One step of a pipeline.

    ``params`` picks the part of the config the stage depends on (JSON-serialisable); ``after`` names
    the earlier stages whose outputs it reads; ``outputs`` are files or folders (relative to the run
    folder) it writes, hashed for the stages after it and deleted when it must start afresh (kept with
    ``keep_outputs``); the code the stage runs is found by :func:`code_closure`; ``code`` adds paths
    relative to the package (files the closure cannot see, such as data files read at run time).
    """

    name: str
    run: Callable[[StageContext], dict[str, Any]]
    params: Callable[[Any], Any] = lambda config: None
    after: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    code: tuple[str, ...] = ()
    keep_outputs: bool = False


@dataclass
class StageRecord:
    """The JSON record of one stage in ``<run>/.stages/<name>.json``."""

    name: str
    key: str
    status: str  # "running" or "done"
    started: str  # ISO time (UTC)
    finished: str | None = None
    seconds: float | None = None  # [s] wall time of the attempt that finished it
    cpu_seconds: float | None = None  # [s] CPU time of that attempt (its thread and its units' processes)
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
    """SHA-256 of a file, or of a folder (its files' relative names and contents, in sorted order; a run
    folder's lock file left out)."""
    if path.is_file():
        return _sha256_file(path)
    if path.is_dir():
        digest = hashlib.sha256()
        for item in sorted(p for p in path.rglob("*") if p.is_file() and p.name != LOCK_FILE):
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


def _module_file(module: str, package_dir: Path) -> Path | None:
    """The source file of ``module`` (a dotted name inside the package), or None."""
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    base = package_dir.joinpath(*parts[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imported_modules(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Dotted names of the package's modules that ``import`` statements anywhere in ``tree`` (functions
    included) may load: ``from a import b`` counts both ``a`` and ``a.b``."""
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolved against this module's package
                anchor = module.split(".") if is_package else module.split(".")[:-1]
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    names: set[str] = set()
    for name in found:  # importing a.b.c also runs a/__init__ and a/b/__init__
        parts = name.split(".")
        if parts[0] == PACKAGE:
            names.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
    return names


# CPython 3.11's compiler keeps a recursion-depth counter that is not safe across threads: two threads
# parsing at once (the replicas of a reproduction hashing their stages' code) can fail with "SystemError:
# AST constructor recursion depth mismatch". Every parse of this module holds this lock, and so does every
# ``inspect.getsource``, which parses the whole module to find a class.
_PARSE_LOCK = threading.Lock()


def _parse(source: str | bytes, filename: str = "<unknown>") -> ast.Module:
    with _PARSE_LOCK:
        return ast.parse(source, filename=filename)


def module_closure(modules: Iterable[str], package_dir: Path = PACKAGE_DIR) -> list[Path]:
    """Source files of ``modules`` and of every package module they import, transitively (sorted)."""
    files: dict[str, Path] = {}
    stack = list(modules)
    while stack:
        name = stack.pop()
        if name in files:
            continue
        path = _module_file(name, package_dir)
        if path is None:
            continue
        files[name] = path
        tree = _parse(path.read_bytes(), str(path))
        stack.extend(_imported_modules(tree, name, path.name == "__init__.py") - set(files))
    return sorted(set(files.values()))


def _function_source(function: Any) -> str | None:
    try:
        with _PARSE_LOCK:
            source = inspect.getsource(function)
    except (OSError, TypeError):
        return None
    return textwrap.dedent(source)


def code_closure(function: Callable[..., Any],
                 package_dir: Path = PACKAGE_DIR) -> tuple[list[str], list[Path]] | None:
    """What a stage function runs: (the source of the function and of the functions, classes and constants
    of its own module that it uses, recursively; the package files it can import, transitively).

    None where a function's source is not on disk (then the caller counts the whole package)."""
    texts: list[str] = []
    modules: set[str] = set()
    seen: set[int] = set()
    stack: list[Any] = [function]
    while stack:
        item = stack.pop()
        if id(item) in seen:
            continue
        seen.add(id(item))
        source = _function_source(item)
        if source is None:
            return None
        texts.append(source)
        module_name = getattr(item, "__module__", "") or ""
        module = sys.modules.get(module_name)
        namespace = vars(module) if module is not None else getattr(item, "__globals__", {})
        tree = _parse(source)
        modules |= _imported_modules(tree, module_name, False)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Name) or node.id not in namespace:
                continue
            value = namespace[node.id]
            if isinstance(value, types.ModuleType):
                modules.add(value.__name__)
            elif inspect.isfunction(value) or inspect.isclass(value):
                owner = getattr(value, "__module__", "") or ""
                if owner == module_name:
                    stack.append(value)
                elif owner.split(".")[0] == PACKAGE:
                    modules.add(owner)
            elif isinstance(value, (str, int, float, bool, tuple, frozenset)) or value is None:
                texts.append(f"{node.id} = {value!r}")
    texts = sorted(set(texts))
    return texts, module_closure(modules, package_dir)


def hash_stage_code(function: Callable[..., Any], extra: Sequence[str] = (),
                    package_dir: Path = PACKAGE_DIR) -> str:
    """SHA-256 of everything :func:`code_closure` finds for ``function`` and of the ``extra`` paths; the
    whole package's source where the closure cannot be found."""
    closure = code_closure(function, package_dir)
    if closure is None:
        return _sha256_text(hash_code(["."], package_dir) + function_fingerprint(function)
                            + hash_code(extra, package_dir))
    texts, files = closure
    digest = hashlib.sha256(__version__.encode())
    for text in texts:
        digest.update(text.encode())
    for path in files:
        digest.update(str(path.relative_to(package_dir)).encode())
        digest.update(path.read_bytes())
    digest.update(hash_code(extra, package_dir).encode())
    return digest.hexdigest()


def function_fingerprint(function: Callable[..., Any]) -> str:
    """SHA-256 of a stage function's source (its bytecode and constants where the source is not on disk),
    so that editing the stage function itself also reruns the stage."""
    def code_text(code: Any) -> str:  # nested code objects' reprs hold addresses: recurse instead
        consts = [code_text(c) if inspect.iscode(c) else repr(c) for c in code.co_consts]
        return code.co_code.hex() + "|" + "|".join(consts) + "|" + ",".join(code.co_names)

    try:
        with _PARSE_LOCK:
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
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n")


def peak_rss_mb() -> float:
    """[MiB] the larger of this process's and its largest child's peak resident memory (Linux: KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    scale = 1.0 / 1024.0 if sys.platform != "darwin" else 1.0 / (1024.0 * 1024.0)
    return max(own, children) * scale


def _tree_rss_mb(root: int) -> float:
    """[MiB] resident memory of process ``root`` and all its descendants now (psutil)."""
    import psutil

    try:
        process = psutil.Process(root)
        members = [process, *process.children(recursive=True)]
    except psutil.Error:
        return 0.0
    total = 0
    for member in members:
        try:
            total += member.memory_info().rss
        except psutil.Error:  # the process ended while we looked
            continue
    return total / 2**20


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
    lock_path = run_dir / LOCK_FILE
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
    package_dir: Path = PACKAGE_DIR,
    executor: Any = None,
) -> PipelineResult:
    """Run ``stages`` in order in ``run_dir``, skipping the ones whose key and outputs are unchanged.

    ``executor`` (an :class:`~ttnpb.execution.Executor`) is handed to every stage, which may run its
    independent units of work on it; it is not part of any stage's key, so a run started on local
    processes resumes on a Ray cluster with the same results.

    ``log`` receives one line per stage (what runs, what is skipped, the time left); by default it
    prints to stderr. ``package_dir`` is where the package's source is read for the code keys. Returns
    every stage's record (fresh or cached).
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
                "code": hash_stage_code(stage.run, stage.code, package_dir),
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
            if not resume and not stage.keep_outputs:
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
            ctx = StageContext(run_dir=run_dir, config=config, resume=resume,
                               results={name: records[name].result for name in records}, progress=progress,
                               records=dict(records), log=log, executor=executor)
            t0 = time.perf_counter()
            with MemorySampler() as memory, counting_cpu() as cpu:
                result = stage.run(ctx)
            seconds = time.perf_counter() - t0
            if not isinstance(result, dict):
                raise PipelineError(f"stage {stage.name!r} returned {type(result).__name__}, expected a dict")
            record.status = "done"
            record.finished = _now()
            record.seconds = seconds
            record.cpu_seconds = cpu.total_s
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



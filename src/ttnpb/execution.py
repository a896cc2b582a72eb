"""Where independent units of work run: one executor interface for every parallel part of the project.

A *unit of work* is one call ``fn(item)`` whose inputs and result pickle: one collection trial, one
training run, one study run, one replica of the reproduction, one sweep trial. Callers hand a list of
units to an :class:`Executor` and get the results back, either in submission order (:meth:`Executor.map`)
or as each unit finishes (:meth:`Executor.as_completed`), which lets a caller write each result to disk
the moment it exists, so an interrupted run keeps every finished unit.

``LocalExecutor(workers=1)`` runs the units in this process, one after another (no pickling, the easiest
to debug). ``LocalExecutor(workers=N)`` runs them in N ``spawn``-ed processes: a clean interpreter per
worker, with no inherited MuJoCo state or thread pools. Every worker pins torch to one thread, so N
workers use N cores and a result does not depend on how many workers computed it. Used as a context
manager (``with LocalExecutor(N) as pool:``) it keeps one pool of N processes open until the block ends:
every call, from any thread, then queues its units into that one pool, so several callers working at
once (the replicas of a reproduction) share N cores without starting processes of their own.

``RayExecutor(address=None, workers=N)`` runs the same units as Ray tasks (the optional extra ``cluster``):
without an address on a local Ray instance of N CPUs, with one on a running cluster (``ray start --head``
on one machine, ``ray start --address HEAD:6379`` on the others). Each task asks for one CPU and pins
torch to one thread, so a unit computes the same numbers on Ray as in a local worker. A task whose worker
process dies (killed, out of memory, its node lost) is retried by Ray (``max_retries``); units are pure
functions of their inputs, so a retry gives the same result. A cluster that stops answering raises
:class:`ClusterLost`, which callers turn into the command that resumes. An address at which nothing
answers is refused within seconds (:func:`check_ray_address`), where ``ray.init`` would retry it for
minutes.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import contextvars
import json
import multiprocessing
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

from ttnpb.errors import TTNPBError

Item = TypeVar("Item")
Result = TypeVar("Result")


class ExecutionError(TTNPBError):
    """Bad executor settings, or a unit of work that could not run (a worker process died)."""


class ClusterLost(ExecutionError):
    """The Ray cluster stopped answering (its head node went away, or this driver lost it)."""


def pin_torch_to_one_thread() -> None:
    """One torch thread (intra- and inter-op): each unit of work uses one core."""
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process (it can only be set once, before any parallel work)
        pass


class Executor(Protocol):
    """Runs independent units of work; ``workers`` is how many run at once."""

    workers: int

    def as_completed(self, fn: Callable[[Item], Result],
                     items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
        """Yield ``(index into items, fn(items[index]))`` as each unit finishes. A unit that raises
        re-raises its exception here; units not yet started are then cancelled."""
        ...

    def map(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> list[Result]:
        """``[fn(item) for item in items]``, in the order of ``items``."""
        ...


def _ordered(executor: Executor, fn: Callable[[Item], Result], items: Sequence[Item]) -> list[Result]:
    results: dict[int, Result] = dict(executor.as_completed(fn, items))
    return [results[i] for i in range(len(items))]


def finished_units(log: Path) -> dict[str, Any]:
    """``{unit key: record}`` of an append-only JSON-lines log of finished units of work, one
    ``{"unit": key, "record": record}`` per line, written as each unit finishes (so an interrupted run
    keeps them, and a rerun runs only the units missing here). A line cut by an interruption, or one that
    is no such entry, is skipped: its unit runs again. {} where the log does not exist."""
    done: dict[str, Any] = {}
    if not log.is_file():
        return done
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(entry, dict) and isinstance(entry.get("unit"), str) and "record" in entry:
            done[entry["unit"]] = entry["record"]
    return done


class LocalExecutor:
    """Units of work on this machine: in this process (``workers=1``) or in ``workers`` spawned processes
    of one torch thread each; inside ``with`` one pool of them, shared by every call (see the module
    docstring)."""

    def __init__(self, workers: int = 1):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ExecutionError(f"workers = {workers!r}: expected a positive integer")
        self.workers = workers
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._stopped = threading.Event()  # set by stop(): every caller of the open pool gives up

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers}{', pooled' if self.pooled else ''})"

    @property
    def pooled(self) -> bool:
        """True inside ``with``: every unit goes to the one open pool of processes."""
        return self._pool is not None

    def __enter__(self) -> LocalExecutor:
        if self._pool is not None:
            raise ExecutionError("this LocalExecutor's pool is already open")
        self._stopped.clear()
        self._pool = _process_pool(self.workers)
        return self

    def __exit__(self, *exc_info: object) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    def stop(self) -> None:
        """Inside ``with``: every caller waiting on the pool raises :class:`ExecutionError` within half a
        second, cancelling its queued units, and new calls are refused (units already running finish), so
        that the other callers stop soon after one of them failed."""
        self._stopped.set()

    def as_completed(self, fn: Callable[[Item], Result],
                     items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
        items = list(items)
        if self._pool is not None:
            yield from _pool_as_completed(self._pool, fn, items, self._stopped)
            return
        if self.workers == 1 or len(items) <= 1:
            for index, item in enumerate(items):
                yield index, fn(item)
            return
        with _process_pool(min(self.workers, len(items))) as pool:
            yield from _pool_as_completed(pool, fn, items)

    def map(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> list[Result]:
        return _ordered(self, fn, items)


def _process_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """``workers`` spawned processes (a clean interpreter each) of one torch thread each."""
    return concurrent.futures.ProcessPoolExecutor(max_workers=workers,
                                                  mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=pin_torch_to_one_thread)


@dataclass
class CPUCount:
    """CPU time [s] that one piece of work cost: ``thread_s`` in the thread that ran it (its own code and
    any unit it ran in that thread) and ``units_s`` in the processes of a pool that ran its units. Wall
    time says how long a caller waited; with callers sharing a pool, only CPU time says what its work
    cost the machine."""

    thread_s: float = 0.0
    units_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.thread_s + self.units_s


_CPU_COUNT: contextvars.ContextVar[CPUCount | None] = contextvars.ContextVar("ttnpb_cpu_count", default=None)


@contextlib.contextmanager
def counting_cpu() -> Iterator[CPUCount]:
    """Count the CPU time of the work inside the block: this thread's (``time.thread_time``) and that of
    every unit a :class:`LocalExecutor` runs in its processes for this thread meanwhile. Units on Ray are
    not counted. The count is filled in as units finish and complete when the block ends."""
    count = CPUCount()
    token = _CPU_COUNT.set(count)
    start = time.thread_time()
    try:
        yield count
    finally:
        count.thread_s = time.thread_time() - start
        _CPU_COUNT.reset(token)


def _unit_with_cpu_time(fn: Callable[[Item], Result], item: Item) -> tuple[Result, float]:
    """In a pool's process: ``fn(item)`` and the CPU time [s] the process spent on it."""
    start = time.process_time()
    result = fn(item)
    return result, time.process_time() - start


def _pool_as_completed(pool: concurrent.futures.ProcessPoolExecutor, fn: Callable[[Item], Result],
                       items: list[Item], stopped: threading.Event | None = None,
                       poll_s: float = 0.5) -> Iterator[tuple[int, Result]]:
    """Submit every item to ``pool`` and yield (index, result) as each finishes; on an error, an early
    exit or ``stopped`` (checked every ``poll_s``) the units of this call not yet started are cancelled
    (other callers' units stay queued)."""
    def check_stopped() -> None:
        if stopped is not None and stopped.is_set():
            raise ExecutionError(f"{fn.__name__}: the shared pool was stopped (another of its callers "
                                 "failed or was interrupted)")

    check_stopped()
    futures = {pool.submit(_unit_with_cpu_time, fn, item): index for index, item in enumerate(items)}
    count = _CPU_COUNT.get()
    pending = set(futures)
    try:
        while pending:
            done, pending = concurrent.futures.wait(pending, timeout=poll_s,
                                                    return_when=concurrent.futures.FIRST_COMPLETED)
            for future in sorted(done, key=futures.__getitem__):
                try:
                    result, cpu_s = future.result()
                except concurrent.futures.process.BrokenProcessPool as err:
                    raise ExecutionError(f"a worker process died while running {fn.__name__} "
                                         f"(unit {futures[future]} of {len(items)}): {err}") from None
                if count is not None:
                    count.units_s += cpu_s
                yield futures[future], result
            if pending:
                check_stopped()
    finally:
        for future in futures:
            future.cancel()


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ExecutionError("Ray is not installed: install the extra with "
                             "pip install 'ttnpb[cluster]' to use --ray") from None
    return ray


# [s] the TCP connect to a cluster's address before ray.init: enough for a head node across a network
RAY_CONNECT_TIMEOUT_S = 3.0


def _host_port(text: str) -> tuple[str, int] | None:
    """``(host, port)`` of ``HOST:PORT`` (``[IPv6]:PORT`` too); None for anything else."""
    host, sep, port = text.rpartition(":")
    host = host.strip().removeprefix("[").removesuffix("]")
    if not sep or not host or not port.strip().isdigit():
        return None
    return host, int(port)


def _ray_dial_target(address: str) -> tuple[str, int, str] | None:
    """``(host, port, what listens there)`` that ``ray.init(address=address)`` connects to first: the
    Ray client server of ``ray://HOST:PORT``; the GCS of ``HOST:PORT`` (where Ray dials a loopback host
    at this machine's own IP, as Ray does); for ``auto`` the cluster Ray finds (``RAY_ADDRESS``, the last
    ``ray start`` on this machine). None where Ray itself decides at once (``local``, ``auto`` with no
    cluster found, another protocol, an address Ray will refuse as malformed)."""
    text = address.strip()
    if text.startswith("ray://"):
        target = _host_port(text[len("ray://"):].split("/", 1)[0])
        return None if target is None else (*target, "the Ray client server")
    if "://" in text or text == "local":
        return None
    try:
        from ray._private.services import canonicalize_bootstrap_address
    except ImportError:  # another Ray: dial the address as given
        canonicalize_bootstrap_address = None
    if text == "auto":
        if canonicalize_bootstrap_address is None:
            return None
        try:
            found = canonicalize_bootstrap_address("auto")
        except Exception:  # no cluster found: ray.init says so at once
            return None
        return None if not found or found == "auto" else _ray_dial_target(found)
    target = _host_port(text)
    if target is None:
        return None
    if canonicalize_bootstrap_address is not None:
        try:
            target = _host_port(canonicalize_bootstrap_address(text) or "") or target
        except Exception:
            pass
    return (*target, "a Ray head node's GCS")


def check_ray_address(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Refuse, within ``timeout_s`` (plus a name lookup), a cluster address at which nothing accepts a
    TCP connection, with one line naming it and how to start a cluster. ``ray.init`` would retry such an
    address for minutes: Ray 2.60 makes 20 attempts of about 40 s each; its own settings
    (``RAY_gcs_server_port_wait_time_s=1``: one attempt, ``RAY_py_gcs_connect_timeout_s``) bring that
    down to about 14 s only, for the whole process and before Ray first reads them. Forms: ``HOST:PORT``
    (the head node's GCS), ``ray://HOST:PORT`` (its Ray client server), ``auto`` (the cluster Ray finds;
    none found is Ray's own prompt error). Something listening that is not Ray is left to ``ray.init``."""
    target = _ray_dial_target(address)
    if target is None:
        return
    host, port, what = target
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as err:
        reason = (f"no answer within {timeout_s:g} s" if isinstance(err, TimeoutError)
                  else err.strerror or str(err) or type(err).__name__)
        start = ("start one with `ray start --head` (its Ray client server listens on port 10001) and pass "
                 "ray://HEAD:10001" if what.startswith("the Ray client")
                 else "start one with `ray start --head --port 6379` and pass HEAD:6379")
        raise ExecutionError(f"no Ray cluster answers at {address!r} (a connection to {what} at "
                             f"{host}:{port}: {reason}): {start}, or give no address for a local Ray "
                             "instance (docs/cluster.md)") from None


def _run_unit(fn: Callable[[Item], Result], item: Item) -> Result:
    """The body of every Ray task: one torch thread, then the unit."""
    pin_torch_to_one_thread()
    return fn(item)


class RayExecutor:
    """Units of work as Ray tasks of one CPU each, on a local Ray instance or a running cluster.

    ``address=None`` starts a local instance with ``workers`` CPUs (``ray.init(address="local",
    num_cpus=workers)``: never a cluster that happens to run on this machine); an address (``"auto"``,
    ``"HEAD:6379"``, ``"ray://HEAD:10001"``) connects to that cluster, and ``workers`` defaults to its CPU
    count; an address at which nothing answers is refused within seconds (:func:`check_ray_address`). When
    Ray already runs in this process it is used as it is. :meth:`shutdown` stops only an
    instance this executor started. ``max_retries``: how often Ray reruns a unit whose worker died.
    """

    def __init__(self, address: str | None = None, workers: int | None = None, max_retries: int = 3):
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise ExecutionError(f"workers = {workers!r}: expected a positive integer")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ExecutionError(f"max_retries = {max_retries!r}: expected an integer >= 0")
        ray = _import_ray()
        self.address = address
        self.max_retries = max_retries
        self._owned = False
        if not ray.is_initialized():
            try:
                if address is None:
                    ray.init(address="local", num_cpus=workers or 1, include_dashboard=False,
                             log_to_driver=False, configure_logging=False)
                    self._owned = True
                else:
                    check_ray_address(address)  # nothing answering: one line in seconds, not minutes
                    ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as err:
                where = "a local Ray instance" if address is None else f"the Ray cluster at {address!r}"
                raise ExecutionError(f"could not start or reach {where}: {err}") from None
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            raise ExecutionError(f"the Ray cluster at {address or 'local'} has no CPUs")
        self.workers = workers if workers is not None else cpus
        self._task = ray.remote(num_cpus=1, max_retries=max_retries)(_run_unit)

    def __repr__(self) -> str:
        return f"RayExecutor(address={self.address!r}, workers={self.workers})"

    def as_completed(self, fn: Callable[[Item], Result],
                     items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
        ray = _import_ray()
        from ray import exceptions

        try:
            refs = {self._task.remote(fn, item): index for index, item in enumerate(items)}
        except exceptions.RayError as err:
            raise ClusterLost(f"the Ray cluster at {self.address or 'local'} is gone: {err}") from None
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(done[0])
                except exceptions.RayTaskError as err:  # the unit raised: re-raise its own exception
                    raise err.as_instanceof_cause() from None
                except (exceptions.WorkerCrashedError, exceptions.NodeDiedError,
                        exceptions.ObjectLostError, exceptions.OutOfMemoryError) as err:
                    raise ExecutionError(f"{fn.__name__} (unit {refs[done[0]]} of {len(refs)}) failed "
                                         f"{self.max_retries + 1} times on Ray: {err}") from None
                except exceptions.RayError as err:
                    raise ClusterLost(f"the Ray cluster at {self.address or 'local'} stopped answering: "
                                      f"{err}") from None
                yield refs[done[0]], result
        finally:
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def map(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> list[Result]:
        return _ordered(self, fn, items)

    def shutdown(self) -> None:
        """Stop the local Ray instance this executor started (a cluster it joined keeps running)."""
        if self._owned:
            _import_ray().shutdown()
            self._owned = False


def make_executor(workers: int = 1, ray: str | bool | None = None) -> Executor:
    """The executor for ``--workers N`` (local processes) or ``--ray [ADDRESS]``: ``ray=True`` (or ``""``)
    starts a local Ray instance with ``workers`` CPUs, a string connects to the cluster at that address."""
    if ray is None or ray is False:
        return LocalExecutor(workers)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ExecutionError(f"workers = {workers!r}: expected a positive integer")
    address = None if ray is True or ray == "" else str(ray)
    return RayExecutor(address, workers=workers if address is None else None)


def shutdown_executor(executor: Executor) -> None:
    """Release what an executor holds (a local Ray instance it started); a no-op for local processes."""
    shutdown = getattr(executor, "shutdown", None)
    if callable(shutdown):
        shutdown()

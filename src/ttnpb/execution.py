"""Where independent units of work run: one executor interface for every parallel part of the project.

A *unit of work* is one call ``fn(item)`` whose inputs and result pickle: one collection trial, one
training run, one study run, one replica of the reproduction, one sweep trial. Callers hand a list of
units to an :class:`Executor` and get the results back, either in submission order (:meth:`Executor.map`)
or as each unit finishes (:meth:`Executor.as_completed`), which lets a caller write each result to disk
the moment it exists, so an interrupted run keeps every finished unit.

``LocalExecutor(workers=1)`` runs the units in this process, one after another (no pickling, the easiest
to debug). ``LocalExecutor(workers=N)`` runs them in N ``spawn``-ed processes: a clean interpreter per
worker, with no inherited MuJoCo state or thread pools. Every worker pins torch to one thread, so N
workers use N cores and a result does not depend on how many workers computed it.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol, TypeVar

from ttnpb.errors import TTNPBError

Item = TypeVar("Item")
Result = TypeVar("Result")


class ExecutionError(TTNPBError):
    """Bad executor settings, or a unit of work that could not run (a worker process died)."""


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


class LocalExecutor:
    """Units of work on this machine: in this process (``workers=1``) or in ``workers`` spawned processes
    of one torch thread each."""

    def __init__(self, workers: int = 1):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ExecutionError(f"workers = {workers!r}: expected a positive integer")
        self.workers = workers

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers})"

    def as_completed(self, fn: Callable[[Item], Result],
                     items: Sequence[Item]) -> Iterator[tuple[int, Result]]:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for index, item in enumerate(items):
                yield index, fn(item)
            return
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(self.workers, len(items)),
                                                    mp_context=context,
                                                    initializer=pin_torch_to_one_thread) as pool:
            futures = {pool.submit(fn, item): index for index, item in enumerate(items)}
            try:
                for future in concurrent.futures.as_completed(futures):
                    try:
                        result = future.result()
                    except concurrent.futures.process.BrokenProcessPool as err:
                        raise ExecutionError(f"a worker process died while running {fn.__name__} "
                                             f"(unit {futures[future]} of {len(items)}): {err}") from None
                    yield futures[future], result
            finally:
                for future in futures:
                    future.cancel()

    def map(self, fn: Callable[[Item], Result], items: Sequence[Item]) -> list[Result]:
        return _ordered(self, fn, items)


def make_executor(workers: int = 1) -> Executor:
    """The executor for ``--workers N``: local processes."""
    return LocalExecutor(workers)

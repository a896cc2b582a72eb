"""The local executor: results in order or as they finish, the same in one process and in several,
one torch thread per worker, and a clear error for bad settings."""

import os

import pytest

from ttnpb.execution import ExecutionError, LocalExecutor, make_executor


def _square(x: int) -> int:
    return x * x


def _torch_threads(_: int) -> int:
    import torch

    return torch.get_num_threads()


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("unit 2 failed")
    return x


def _pid(_: int) -> int:
    return os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_map_keeps_the_order_of_the_items(workers):
    assert LocalExecutor(workers).map(_square, [3, 1, 2, 5]) == [9, 1, 4, 25]


def test_as_completed_yields_every_index_once():
    pairs = list(LocalExecutor(2).as_completed(_square, list(range(6))))
    assert sorted(pairs) == [(i, i * i) for i in range(6)]


def test_workers_run_in_other_processes_with_one_torch_thread():
    assert set(LocalExecutor(2).map(_pid, [0, 1, 2, 3])).isdisjoint({os.getpid()})
    assert LocalExecutor(2).map(_torch_threads, [0, 1]) == [1, 1]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failing_unit_raises_its_own_error(workers):
    with pytest.raises(ValueError, match="unit 2 failed"):
        LocalExecutor(workers).map(_fails_on_two, [0, 1, 2, 3])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_bad_worker_counts_are_refused(bad):
    with pytest.raises(ExecutionError, match="workers"):
        make_executor(bad)


@pytest.mark.parametrize("command", [
    ["collect", "--out", "x.h5"],
    ["evaluate", "m.pt", "d.h5", "--out", "e", "--seeds", "3"],
    ["recognize", "--model", "m.pt", "--surface", "foam", "--out", "r", "--study"],
    ["control", "--model", "m.pt", "--surface", "foam", "--out", "c", "--study"],
    ["reproduce", "--out", "runs/x"],
    ["sweep", "sweep.yaml", "--out", "s"],
])
def test_every_command_with_units_of_work_takes_workers_and_ray(command):
    from ttnpb.cli import build_parser

    parser = build_parser()
    on_cluster = parser.parse_args([*command, "--workers", "3", "--ray", "head:6379"])
    assert on_cluster.workers == 3 and on_cluster.ray == "head:6379"
    assert parser.parse_args([*command, "--ray"]).ray is True  # a local Ray instance


def test_make_executor_gives_local_processes_without_ray():
    executor = make_executor(3)
    assert isinstance(executor, LocalExecutor) and executor.workers == 3


def _slow_pid(seconds: float) -> int:
    import time

    time.sleep(seconds)
    return os.getpid()


def test_a_pooled_executor_shares_one_pool_of_processes_between_calls_and_threads():
    import concurrent.futures

    with LocalExecutor(2) as pool:
        assert pool.pooled
        first = set(pool.map(_pid, range(4)))
        # two callers at once, from two threads: every unit in the same two processes
        with concurrent.futures.ThreadPoolExecutor(2) as threads:
            calls = [threads.submit(pool.map, _slow_pid, [0.05] * 4) for _ in range(2)]
            later = {pid for call in calls for pid in call.result()}
        assert len(first | later) <= 2  # no call started processes of its own
        assert os.getpid() not in first | later
        # a single unit goes to the pool too (no process of the caller's own)
        assert pool.map(_pid, [0]) != [os.getpid()]
    assert not pool.pooled
    with pytest.raises(ExecutionError, match="already open"), pool, pool:
        pass


def test_a_stopped_pool_cancels_the_queued_units_of_every_caller():
    import concurrent.futures
    import time

    with LocalExecutor(2) as pool:
        pool.map(_square, [1])  # the processes are up
        with concurrent.futures.ThreadPoolExecutor(1) as threads:
            waiting = threads.submit(pool.map, _slow_pid, [0.3] * 20)
            time.sleep(0.2)
            started = time.perf_counter()
            pool.stop()
            with pytest.raises(ExecutionError, match="shared pool was stopped"):
                waiting.result(timeout=30)
            assert time.perf_counter() - started < 5  # not the 3 s the 20 units would take, and no hang
        with pytest.raises(ExecutionError, match="shared pool was stopped"):  # new units are refused
            pool.map(_square, [1, 2])
    with LocalExecutor(2) as pool:  # reopened: works again
        assert pool.map(_square, [2, 3]) == [4, 9]


def _busy(seconds: float) -> int:
    """Spin on the CPU for ``seconds`` of this process's CPU time."""
    import time

    start = time.process_time()
    while time.process_time() - start < seconds:
        pass
    return os.getpid()


def test_counting_cpu_counts_the_units_of_this_thread_wherever_they_ran():
    import concurrent.futures
    import time

    from ttnpb.execution import counting_cpu

    with counting_cpu() as inline:  # in this thread: counted as this thread's time
        LocalExecutor(1).map(_busy, [0.1, 0.1])
    assert inline.units_s == 0.0 and inline.thread_s >= 0.19
    with LocalExecutor(2) as pool:
        pool.map(_square, [1, 2])  # the processes are up

        def caller(seconds: float) -> tuple[float, float]:
            with counting_cpu() as count:
                pool.map(_busy, [seconds] * 2)
                time.sleep(0.2)  # waiting costs wall time, not CPU time
            return count.units_s, count.thread_s

        # two callers share the pool: each is charged for its own units only
        with concurrent.futures.ThreadPoolExecutor(2) as threads:
            light, heavy = threads.map(caller, [0.05, 0.3])
    assert 0.1 <= light[0] < 0.3 and 0.6 <= heavy[0] < 1.0
    assert light[1] < 0.1 and heavy[1] < 0.1


def test_finished_units_skips_cut_and_foreign_lines(tmp_path):
    """The unit log an interrupted run leaves: whole entries count, a line cut mid-write or another
    program's line does not (that unit runs again), and the last entry of a key wins."""
    import json

    from ttnpb.execution import finished_units

    log = tmp_path / "runs.jsonl"
    assert finished_units(log) == {}
    lines = [json.dumps({"unit": "a", "record": {"e": 1}}), json.dumps({"unit": "b", "record": [2]}),
             json.dumps({"note": "not a unit"}), json.dumps({"unit": "a", "record": {"e": 3}}),
             json.dumps({"unit": "c", "record": {"e": 4}})[:15]]
    log.write_text("\n".join(lines))
    assert finished_units(log) == {"a": {"e": 3}, "b": [2]}

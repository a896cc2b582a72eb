"""Every script in benchmarks/ runs in its smoke mode (a few steps), so a benchmark that breaks fails here.

Each script runs in its own process, as ``make bench`` runs it, with this checkout's package first on the
path (and tests/ for the hardware fakes). Only that it runs to the end and prints its figures is checked:
the figures themselves are timings and are never asserted.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from repo_scripts import load_script

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = sorted((ROOT / "benchmarks").glob("bench_*.py"))
# what each script prints once it has measured something (the last line of its output)
EXPECTED = {
    "bench_sim.py": "Basic on the Desk settles",
    "bench_control_step.py": "arithmetic floor, control step",
    "bench_collect.py": "real time",
    "bench_train.py": "held-out one-step loss",
    "bench_hardware.py": "get_angles",
    "bench_lstm_backward.py": "written out",
    "bench_twin.py": "behind real time",
    "bench_estimators.py": "hybrid part: projection onto the disc",
    "bench_adaptive_step.py": "after / before, median step, per round",
    "bench_curved.py": "| max taxel Fz |",
    "bench_ray.py": "overhead per unit",
    "bench_compile.py": "eager rollout: median",
    "bench_kernels.py": "tanh of 35000 elements",
}


def test_every_benchmark_is_covered() -> None:
    assert BENCHMARKS, "no benchmarks found"
    assert sorted(p.name for p in BENCHMARKS) == sorted(EXPECTED)


@pytest.mark.parametrize("script", BENCHMARKS, ids=lambda p: p.name)
def test_benchmark_smoke_mode_runs(script: Path, tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    env["TMPDIR"] = str(tmp_path)
    env["RAY_TMPDIR"] = "/tmp"  # Ray's socket paths under a pytest folder pass the 107-byte AF_UNIX limit
    done = subprocess.run([sys.executable, str(script), "--smoke"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"{script.name} --smoke failed:\n{done.stdout}\n{done.stderr}"
    assert EXPECTED[script.name] in done.stdout, done.stdout


def _load_script(name: str):  # noqa: ANN202 - a module object
    return load_script(f"benchmarks/{name}")


def test_bench_sim_options_reach_the_candidates_model() -> None:
    import mujoco

    bench = _load_script("bench_sim.py")
    options = [bench.parse_option(text) for text in
               ("cone=pyramidal", "tolerance=1e-6", "iterations=4", "disable=refsafe", "disable=sensor")]
    setting = bench.Setting(bench.SimConfig(), bench._merge_options(options))
    with setting.robot("desk") as robot:
        opt = robot.model.opt
        assert opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and opt.tolerance == 1e-6 and opt.iterations == 4
        assert opt.disableflags == mujoco.mjtDisableBit.mjDSBL_REFSAFE | mujoco.mjtDisableBit.mjDSBL_SENSOR
    with bench.REFERENCE.robot("desk") as robot:  # the reference's model keeps MuJoCo's defaults
        assert robot.model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and robot.model.opt.disableflags == 0


@pytest.mark.parametrize(("option", "message"), [
    ("cone=round", "cone='round': expected one of elliptic, pyramidal"),
    ("tolerance=small", "tolerance='small': expected a number"),
    ("iterations=-1", "iterations='-1': expected a number >= 0"),
    ("disable=everything", "disable='everything': expected one of"),
    ("timestep=0.005", "unknown option 'timestep'"),
    ("cone", "'cone': expected NAME=VALUE"),
])
def test_bench_sim_bad_option_is_a_one_line_error(option: str, message: str) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    script = ROOT / "benchmarks" / "bench_sim.py"
    done = subprocess.run([sys.executable, str(script), "--smoke", "--option", option],
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert message in done.stderr.strip().splitlines()[-1]


def test_bench_sim_reference_worker_gives_the_local_figures() -> None:
    """The reference run by a worker process (``--reference-python``; here this interpreter) gives what it
    gives in this process: the same trial length and fidelity figure, so the worker's replies are the
    reference's own and not something else."""
    bench = _load_script("bench_sim.py")
    worker = bench.ReferenceWorker(sys.executable)
    try:
        import mujoco

        assert worker.versions["mujoco"] == mujoco.__version__
        assert Path(worker.versions["package"]) == ROOT / "src" / "ttnpb"  # this checkout's code
        wall, cpu, done = worker.runner()("desk", 2, 0)
        assert done == 2 and wall > 0 and cpu > 0
        assert worker.fidelity(proxy_steps=1, smoke=True) == pytest.approx(
            bench.fidelity_figures(bench.REFERENCE, proxy_steps=1, smoke=True))
    finally:
        worker.close()


@pytest.mark.parametrize(("python", "message"), [
    ("/nonexistent/python", "--reference-python /nonexistent/python: cannot run it (No such file"),
    (None, "the reference worker"),  # an interpreter that dies at once
])
def test_bench_sim_bad_reference_python_is_a_one_line_error(python: str | None, message: str,
                                                            tmp_path: Path) -> None:
    if python is None:  # a "python" that exits at once with a message, as one without MuJoCo would
        python = str(tmp_path / "python")
        Path(python).write_text("#!/bin/sh\necho 'ModuleNotFoundError: No module named mujoco' >&2\nexit 1\n")
        Path(python).chmod(0o755)
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    script = ROOT / "benchmarks" / "bench_sim.py"
    done = subprocess.run([sys.executable, str(script), "--steps", "1", "--runs", "1", "--surfaces", "desk",
                           "--reference-python", python],
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1
    assert "Traceback" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert message in last
    if "worker" in message:
        assert "exited with status 1: ModuleNotFoundError: No module named mujoco" in last


@pytest.mark.parametrize(("options", "message"), [
    (["--compare-tanh", "--rounds", "0"], "--rounds 0: expected at least 1"),
    (["--to-early-stop"], "--to-early-stop and --rounds go with --compare-tanh or --compare-kernels"),
    (["--rounds", "2"], "--to-early-stop and --rounds go with --compare-tanh or --compare-kernels"),
    (["--compare-kernels", "--rounds", "-1"], "--rounds -1: expected at least 1"),
    (["--compare-tanh", "--compare-kernels"],
     "--compare-tanh and --compare-kernels: one comparison at a time"),
])
def test_bench_train_bad_comparison_options_are_a_one_line_error(options: list[str], message: str,
                                                           tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")])
    script = ROOT / "benchmarks" / "bench_train.py"
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "absent.h5"), *options],
                          env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert message in done.stderr.strip().splitlines()[-1]


@pytest.mark.parametrize(("options", "status", "message"), [
    ([], 2, "--before-src is required (the older checkout's src folder), or --smoke"),
    (["--before-src", "EMPTY"], 2, "no ttnpb package there (expected its src folder, holding "
                                   "ttnpb/__init__.py)"),
    (["--smoke", "--rounds", "0"], 2, "--rounds 0: expected at least 1"),
    (["--smoke", "--warmup", "-1"], 2, "--warmup -1: expected 0 or more"),
    # an older checkout whose package does not import: the worker's last line, no traceback
    (["--before-src", "BROKEN"], 1, "failed (status 1): ImportError: this ttnpb does not import"),
])
def test_bench_adaptive_step_bad_input_is_a_one_line_error(options: list[str], status: int, message: str,
                                                            tmp_path: Path) -> None:
    broken = tmp_path / "broken" / "ttnpb"
    broken.mkdir(parents=True)
    (broken / "__init__.py").write_text("raise ImportError('this ttnpb does not import')\n")
    (tmp_path / "empty").mkdir()
    paths = {"EMPTY": str(tmp_path / "empty"), "BROKEN": str(broken.parent)}
    script = ROOT / "benchmarks" / "bench_adaptive_step.py"
    done = subprocess.run([sys.executable, str(script), *(paths.get(o, o) for o in options)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == status
    assert "Traceback" not in done.stderr
    assert message in done.stderr.strip().splitlines()[-1]


def test_bench_estimators_clock_times_each_part_inside_the_step_and_the_rest() -> None:
    """The clock of ``--breakdown``: a wrapped method still returns its result, each kept step sums every
    call of a part, and ``the rest`` is the estimator's work less its timed parts (sleeps of known length,
    so only lower bounds are asserted)."""
    bench = _load_script("bench_estimators.py")

    class Work:
        def part(self) -> str:
            time.sleep(0.002)
            return "done"

        def whole(self) -> str:
            self.part()
            time.sleep(0.001)  # the estimator's own work, outside its timed parts
            return self.part()

    work, clock = Work(), bench.StepClock()
    clock.wrap(work, "whole", bench.ESTIMATOR_STEP)
    clock.wrap(work, "part", "two calls of 2 ms")
    for step in range(4):
        assert work.whole() == "done"
        clock.end_step(keep=step >= 1)  # the first step is warm-up
    assert len(clock.steps) == 3
    medians = clock.medians()
    assert medians["two calls of 2 ms"] >= 4.0
    assert medians[bench.ESTIMATOR_STEP] >= 5.0
    assert 1.0 <= medians["the rest"] <= medians[bench.ESTIMATOR_STEP] - 4.0

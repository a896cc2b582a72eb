"""Every script in benchmarks/ runs in its smoke mode (a few steps), so a benchmark that breaks fails here.

Each script runs in its own process, as ``make bench`` runs it, with this checkout's package first on the
path (and tests/ for the hardware fakes). Only that it runs to the end and prints its figures is checked:
the figures themselves are timings and are never asserted.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    "bench_estimators.py": "ratio to paper",
    "bench_curved.py": "| max taxel Fz |",
    "bench_ray.py": "overhead per unit",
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

"""The reproduction pipeline: stage caching, invalidation (code keys from the import closure: editing
plotting.py reruns the figure stages), resume after a real kill, the run lock, presets and replicas, and
end-to-end runs of the tiny preset (two replicas) whose report and metrics.json are checked against the
schema and repeat exactly on a second run."""

from __future__ import annotations

import base64
import dataclasses
import fcntl
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ttnpb.config import ConfigError
from ttnpb.experiments.report import metrics_differences
from ttnpb.experiments.reproduce import (
    PRESETS,
    ControlSettings,
    ReproduceConfig,
    preset,
    replica_config,
    replica_seeds,
    replica_stages,
    replica_workers,
    run_stages,
)
from ttnpb.pipeline import (
    PACKAGE_DIR,
    STAGE_DIR,
    PipelineError,
    Stage,
    StageContext,
    hash_code,
    hash_output,
    hash_stage_code,
    run_pipeline,
)

# --------------------------------------------------------------------------------------------------
# Small real stages: a "dataset" of numbers, its sum, and a report line
# --------------------------------------------------------------------------------------------------


def _log_call(ctx: StageContext, name: str) -> None:
    with (ctx.run_dir / "calls.log").open("a") as handle:
        handle.write(f"{name} resume={ctx.resume}\n")


def _make_numbers(ctx: StageContext) -> dict:
    _log_call(ctx, "numbers")
    n = ctx.config["n"]
    ctx.path("data/numbers.txt").write_text("\n".join(str(i * i) for i in range(n)))
    return {"count": n}


def _sum_numbers(ctx: StageContext) -> dict:
    _log_call(ctx, "total")
    values = [int(v) for v in (ctx.run_dir / "data/numbers.txt").read_text().split()]
    total = sum(values) * ctx.config["scale"]
    ctx.path("total.txt").write_text(str(total))
    return {"total": total, "count_seen": ctx.results["numbers"]["count"]}


def _describe(ctx: StageContext) -> dict:
    _log_call(ctx, "describe")
    text = f"{ctx.results['total']['count_seen']} numbers sum to {ctx.results['total']['total']}"
    ctx.path("report.txt").write_text(text)
    return {"text": text}


STAGES = [
    Stage("numbers", _make_numbers, params=lambda c: {"n": c["n"]}, outputs=("data/numbers.txt",)),
    Stage("total", _sum_numbers, params=lambda c: {"scale": c["scale"]}, after=("numbers",),
          outputs=("total.txt",)),
    Stage("describe", _describe, after=("total",), outputs=("report.txt",)),
]


def _calls(run_dir: Path) -> list[str]:
    path = run_dir / "calls.log"
    return path.read_text().split("\n")[:-1] if path.exists() else []


def _quiet(line: str) -> None:
    pass


def test_pipeline_runs_stages_in_order_and_passes_results(tmp_path):
    result = run_pipeline(STAGES, tmp_path, {"n": 4, "scale": 2}, log=_quiet)
    assert result.ran == ["numbers", "total", "describe"]
    assert result.results["total"]["total"] == 2 * (0 + 1 + 4 + 9)
    assert (tmp_path / "report.txt").read_text() == "4 numbers sum to 28"
    record = json.loads((tmp_path / STAGE_DIR / "total.json").read_text())
    assert record["status"] == "done" and record["seconds"] >= 0 and record["peak_rss_mb"] > 0


def test_second_run_skips_every_finished_stage(tmp_path):
    config = {"n": 5, "scale": 1}
    run_pipeline(STAGES, tmp_path, config, log=_quiet)
    lines: list[str] = []
    second = run_pipeline(STAGES, tmp_path, config, log=lines.append)
    assert second.ran == [] and second.skipped == ["numbers", "total", "describe"]
    assert _calls(tmp_path) == ["numbers resume=False", "total resume=False", "describe resume=False"]
    assert second.results["describe"]["text"] == "5 numbers sum to 30"  # the cached result
    assert all("cached" in line for line in lines)


def test_a_changed_parameter_reruns_its_stage_and_the_ones_after_it_only(tmp_path):
    run_pipeline(STAGES, tmp_path, {"n": 3, "scale": 1}, log=_quiet)
    lines: list[str] = []
    result = run_pipeline(STAGES, tmp_path, {"n": 3, "scale": 10}, log=lines.append)
    assert result.skipped == ["numbers"] and result.ran == ["total", "describe"]
    assert "[2/3] total: inputs changed since the last run (params)" in lines
    assert "[3/3] describe: inputs changed since the last run (input total)" in lines
    assert (tmp_path / "report.txt").read_text() == "3 numbers sum to 50"


def test_an_edited_output_file_invalidates_its_stage(tmp_path):
    config = {"n": 3, "scale": 1}
    run_pipeline(STAGES, tmp_path, config, log=_quiet)
    (tmp_path / "data/numbers.txt").write_text("100\n200")
    lines: list[str] = []
    result = run_pipeline(STAGES, tmp_path, config, log=lines.append)
    assert "[1/3] numbers: its output files changed since the last run" in lines
    # numbers is regenerated, not trusted; its new output is the same as before, so what reads it is cached
    assert result.ran == ["numbers"] and result.skipped == ["total", "describe"]
    assert (tmp_path / "data/numbers.txt").read_text() == "0\n1\n4"


def test_a_stage_starting_afresh_removes_its_stale_outputs(tmp_path):
    def writes_parts(ctx: StageContext) -> dict:
        folder = ctx.path("parts/x").parent
        existing = sorted(p.name for p in folder.iterdir())
        for i in range(ctx.config["parts"]):
            (folder / f"{i}.txt").write_text(str(i))
        return {"existing_before": existing}

    stage = [Stage("parts", writes_parts, params=lambda c: c, outputs=("parts",))]
    run_pipeline(stage, tmp_path, {"parts": 3}, log=_quiet)
    result = run_pipeline(stage, tmp_path, {"parts": 1}, log=_quiet)
    assert result.results["parts"]["existing_before"] == []
    assert sorted(p.name for p in (tmp_path / "parts").iterdir()) == ["0.txt"]


def test_hashes_follow_content(tmp_path):
    package = tmp_path / "pkg"
    (package / "sub").mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (package / "sub" / "b.py").write_text("y = 2\n")
    before = hash_code(["a.py", "sub"], package_dir=package)
    assert hash_code(["sub", "a.py"], package_dir=package) == before  # order does not matter
    (package / "sub" / "b.py").write_text("y = 3\n")
    assert hash_code(["a.py", "sub"], package_dir=package) != before
    assert hash_output(package) != hash_output(package / "sub")
    assert hash_output(tmp_path / "nothing") == "missing"


def test_an_edited_stage_function_reruns_its_stage(tmp_path):
    def version_one(ctx: StageContext) -> dict:
        return {"v": 1}

    def version_two(ctx: StageContext) -> dict:
        return {"v": 2}

    run_pipeline([Stage("s", version_one)], tmp_path, {}, log=_quiet)
    assert run_pipeline([Stage("s", version_one)], tmp_path, {}, log=_quiet).ran == []
    lines: list[str] = []
    result = run_pipeline([Stage("s", version_two)], tmp_path, {}, log=lines.append)
    assert result.results["s"] == {"v": 2} and "[1/1] s: inputs changed since the last run (code)" in lines


def _package_copy(tmp_path: Path) -> Path:
    copy = tmp_path / "src" / "ttnpb"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


def _draws(ctx: StageContext) -> dict:
    from ttnpb.plotting import save_figure

    return {"drawer": save_figure.__name__}


def _counts(ctx: StageContext) -> dict:
    from ttnpb.data.exploration import trial_seed

    return {"seed": trial_seed(0, 1)}


def test_code_keys_follow_what_a_stage_imports(tmp_path):
    package = _package_copy(tmp_path)
    stages = [Stage("counts", _counts), Stage("draws", _draws)]
    run_dir = tmp_path / "run"
    run_pipeline(stages, run_dir, {}, log=_quiet, package_dir=package)
    with (package / "plotting.py").open("a") as handle:
        handle.write("\n# an edit of the figure code\n")
    lines: list[str] = []
    result = run_pipeline(stages, run_dir, {}, log=lines.append, package_dir=package)
    assert result.ran == ["draws"] and result.skipped == ["counts"]
    assert "[2/2] draws: inputs changed since the last run (code)" in lines
    # a module reached only through another one counts too: exploration imports numpy only, but the
    # package's __init__ is part of every import
    (package / "__init__.py").write_text((package / "__init__.py").read_text() + "\n# edited\n")
    assert run_pipeline(stages, run_dir, {}, log=_quiet, package_dir=package).ran == ["counts", "draws"]


FIGURE_STAGES = {"evaluate", "recognition", "control", "pb_value", "replicas", "render", "report"}


def test_editing_plotting_reruns_the_figure_stages_of_the_paper(tmp_path):
    package = _package_copy(tmp_path)
    stages = replica_stages() + run_stages()
    before = {s.name: hash_stage_code(s.run, s.code, package) for s in stages}
    with (package / "plotting.py").open("a") as handle:
        handle.write("\nDEFAULT_DPI_NOTE = 'edited'\n")
    after = {s.name: hash_stage_code(s.run, s.code, package) for s in stages}
    changed = {name for name in before if before[name] != after[name]}
    assert FIGURE_STAGES <= changed
    assert {"collect", "train"}.isdisjoint(changed)  # they draw nothing: their caches stay
    # the modules a stage imports inside its function count (the control stage's recognition module)
    (package / "experiments" / "recognition.py").write_text(
        (package / "experiments" / "recognition.py").read_text() + "\n# edited\n")
    control = next(s for s in stages if s.name == "control")
    assert hash_stage_code(control.run, control.code, package) != after["control"]


def test_hashing_a_stage_looks_up_no_source_while_another_thread_parses(monkeypatch) -> None:
    """CPython 3.11 fails two threads that parse source at once ("AST constructor recursion depth
    mismatch"), ``inspect.getsource`` parses a class's whole module, and the replicas hash their stages in
    threads. So every source lookup of the hashing, like every parse, holds one lock: while another thread
    holds it, hashing looks up nothing."""
    import inspect
    import threading

    from ttnpb import pipeline

    looked_up: list[object] = []
    getsource = inspect.getsource
    monkeypatch.setattr(inspect, "getsource", lambda item: (looked_up.append(item), getsource(item))[1])
    stage = next(s for s in replica_stages() if s.name == "control")
    hashed = threading.Event()
    worker = threading.Thread(target=lambda: (hash_stage_code(stage.run, stage.code), hashed.set()))
    with pipeline._PARSE_LOCK:
        worker.start()
        assert not hashed.wait(0.5)
        assert looked_up == []  # it waits for the lock before its first lookup
    assert hashed.wait(30.0)
    worker.join()
    assert stage.run in looked_up


def test_a_failing_stage_leaves_a_running_record_and_the_next_run_resumes_it(tmp_path):
    attempts = []

    def flaky(ctx: StageContext) -> dict:
        attempts.append(ctx.resume)
        if len(attempts) == 1:
            raise RuntimeError("power cut")
        return {"attempts": len(attempts)}

    stages = [STAGES[0], Stage("flaky", flaky, after=("numbers",))]
    with pytest.raises(RuntimeError, match="power cut"):
        run_pipeline(stages, tmp_path, {"n": 2, "scale": 1}, log=_quiet)
    result = run_pipeline(stages, tmp_path, {"n": 2, "scale": 1}, log=_quiet)
    assert attempts == [False, True]
    assert result.skipped == ["numbers"] and result.results["flaky"] == {"attempts": 2}


def test_memory_of_child_processes_is_counted_together(tmp_path):
    def with_a_big_child(ctx: StageContext) -> dict:
        hold = "x = bytearray(200 * 2**20); import time; time.sleep(1.5)"  # 200 MiB resident
        subprocess.run([sys.executable, "-c", hold], check=True, timeout=60)
        return {}

    result = run_pipeline([Stage("big", with_a_big_child)], tmp_path, {}, log=_quiet)
    record = result.outcomes[0].record
    assert record.peak_total_rss_mb > 200  # the child's 200 MiB and this process's, together


def test_a_run_folder_in_use_is_refused(tmp_path):
    tmp_path.mkdir(exist_ok=True)
    with (tmp_path / ".lock").open("w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(PipelineError, match="in use by another"):
            run_pipeline(STAGES, tmp_path, {"n": 1, "scale": 1}, log=_quiet)


def test_a_stage_reading_a_later_stage_is_refused(tmp_path):
    with pytest.raises(PipelineError, match="do not run before it"):
        run_pipeline([STAGES[1], STAGES[0]], tmp_path, {"n": 1, "scale": 1}, log=_quiet)


# --------------------------------------------------------------------------------------------------
# Resume after SIGKILL, in a real subprocess
# --------------------------------------------------------------------------------------------------

_KILLABLE_RUN = textwrap.dedent('''
    import sys, time
    from pathlib import Path
    from ttnpb.pipeline import Stage, run_pipeline

    def first(ctx):
        with (ctx.run_dir / "calls.log").open("a") as f:
            f.write(f"first resume={ctx.resume}\\n")
        ctx.path("first.txt").write_text("ok")
        return {"ok": True}

    def slow(ctx):
        with (ctx.run_dir / "calls.log").open("a") as f:
            f.write(f"slow resume={ctx.resume}\\n")
        folder = ctx.path("slow/part").parent
        done = {p.name for p in folder.iterdir()} if ctx.resume else set()
        written = []
        for i in range(8):
            if f"{i}.txt" in done:
                continue
            time.sleep(float(sys.argv[2]))
            (folder / f"{i}.txt").write_text(str(i))
            written.append(i)
        return {"written": written}

    stages = [Stage("first", first, outputs=("first.txt",)),
              Stage("slow", slow, after=("first",), outputs=("slow",))]
    result = run_pipeline(stages, Path(sys.argv[1]), {}, log=lambda line: None)
    print("ran", result.ran)
''')


def test_a_killed_run_resumes_where_it_stopped(tmp_path):
    run_dir = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-c", _KILLABLE_RUN, str(run_dir), "0.3"])
    deadline = time.monotonic() + 60
    while not (run_dir / "slow" / "2.txt").exists():
        assert process.poll() is None, "the run ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait(timeout=10)
    assert json.loads((run_dir / STAGE_DIR / "slow.json").read_text())["status"] == "running"
    parts_before = {p.name for p in (run_dir / "slow").iterdir()}

    done = subprocess.run([sys.executable, "-c", _KILLABLE_RUN, str(run_dir), "0"], capture_output=True,
                          text=True, timeout=60, check=True)
    assert "ran ['slow']" in done.stdout  # first was cached
    assert _calls(run_dir) == ["first resume=False", "slow resume=False", "slow resume=True"]
    record = json.loads((run_dir / STAGE_DIR / "slow.json").read_text())
    assert record["status"] == "done" and record["resumed"] is True
    assert set(record["result"]["written"]).isdisjoint(int(name[:-4]) for name in parts_before)
    assert sorted(p.name for p in (run_dir / "slow").iterdir()) == [f"{i}.txt" for i in range(8)]


# --------------------------------------------------------------------------------------------------
# Presets and the config
# --------------------------------------------------------------------------------------------------


def test_presets_scale_as_documented():
    full, quick, tiny = PRESETS["full"], PRESETS["quick"], PRESETS["tiny"]
    assert full.collect.surfaces == ("desk", "foam", "plastic", "paper", "cardboard")
    assert full.collect.sigmas == ("large", "small") and full.collect.steps == 1000
    assert full.control.seeds >= 3 and full.control.controllers == ("basic", "correct", "wrong", "adaptive")
    assert full.recognition.surfaces == ("desk", "foam", "cardboard", "thin_cardboard")
    assert quick.collect.steps < full.collect.steps and tiny.collect.steps < quick.collect.steps
    for config in (quick, tiny):  # the same report: every task and controller
        assert config.control.tasks == (1, 2, 3) and config.control.controllers == full.control.controllers
    assert (full.replicas, quick.replicas, tiny.replicas) == (3, 1, 2)


def test_replicas_derive_every_seed_from_their_index():
    full = PRESETS["full"]
    first = replica_config(full, 0)
    assert (first.collect.seed, first.control.first_seed, first.recognition.first_seed) == (0, 0, 0)
    assert first.train["seed"] == 0 and first.collect.surfaces == full.collect.surfaces
    seeds = [replica_seeds(replica_config(full, r)) for r in range(full.replicas)]
    for kind in ("train", "recognition", "control"):
        used = [seed for s in seeds for seed in s[kind]]
        assert len(used) == len(set(used)), kind  # no two replicas share a seed
    assert len({s["collect"] for s in seeds}) == full.replicas
    assert seeds[0]["train"] == list(range(full.prediction_seeds))
    assert replica_config(full, 2) == replica_config(full, 2)  # deterministic
    with pytest.raises(ConfigError, match="replica 3"):
        replica_config(full, 3)
    with pytest.raises(ConfigError, match="replicas = 0"):
        dataclasses.replace(full, replicas=0)


def test_replicas_share_the_cores_without_oversubscribing():
    def split(replicas, workers):
        config = dataclasses.replace(PRESETS["full"], replicas=replicas,
                                     collect=dataclasses.replace(PRESETS["full"].collect, workers=workers))
        return replica_workers(config)

    assert split(3, 2) == (2, 1)  # two replicas side by side, one core each
    assert split(1, 2) == (1, 2)  # one replica: its collection and trainings use both
    assert split(2, 4) == (2, 2) and split(3, 1) == (1, 1)


def test_bad_presets_and_configs_name_what_is_wrong(tmp_path):
    with pytest.raises(ConfigError, match="valid presets are"):
        preset("huge")
    with pytest.raises(ConfigError, match="control.controllers"):
        ControlSettings(controllers=("basic", "clever"))
    with pytest.raises(ConfigError, match="control.wrong_surface"):
        ReproduceConfig(control=ControlSettings(wrong_surface="thin_cardboard"))
    path = tmp_path / "bad.yaml"
    path.write_text("collect:\n  steps: -5\n")
    with pytest.raises(ConfigError, match=r"collect.steps = -5"):
        ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])
    path.write_text("- a list\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        ReproduceConfig.from_yaml(path)
    from ttnpb.experiments.reproduce import reproduce

    with pytest.raises(ConfigError, match=r"reproduce.train: unknown key\(s\) \['epoch'\]"):
        reproduce(tmp_path / "run", dataclasses.replace(PRESETS["tiny"], train={"epoch": 3}), log=_quiet)
    assert not (tmp_path / "run").exists()  # failed before anything ran
    path.write_text("control:\n  seeds: 2\n")
    merged = ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])
    assert merged.control.seeds == 2 and merged.collect == PRESETS["tiny"].collect


@pytest.mark.parametrize(("yaml", "message"), [
    ("control: {estimator: fast}", r"control.estimator = 'fast': expected one of paper, encoder, hybrid"),
    ("encoder: {iterations: 0}", r"encoder.iterations = 0: expected a positive integer"),
    ("comparison: {seeds: 1, constant_seeds: 2}", r"comparison.constant_seeds = 2: expected at most "
     r"comparison.seeds \(1\)"),
    ("comparison: {change_to: thin_cardboard}", r"comparison.change_to = 'thin_cardboard': the model must "
     "be trained on it"),
    ("comparison: {constant_steps: 20}", r"comparison.constant_steps = 20: expected more than the 20 steps"),
    ("comparison: {unseen_steps: 5}", r"comparison.unseen_steps = 5: expected more than the 20 steps"),
    ("curved: {shapes: [cylinder, saddle]}",
     r"curved.shapes = \['cylinder', 'saddle'\]: unknown \['saddle'\]"),
    ("curved: {shapes: []}", r"curved.shapes = \[\]: expected at least one shape preset"),
    ("curved: {pictures: [wave, wave]}", r"curved.pictures = \['wave', 'wave'\]: values repeat"),
    ("curved: {basic_steps: 0}", r"curved.basic_steps = 0: expected a positive integer"),
    ("curved: {surface: plastic}", r"curved.surface = 'plastic': the model must be trained on it"),
    ("curved: {surface: velvet}", r"curved.surface = 'velvet': unknown surface 'velvet'; valid names are"),
    ("curved: {colour: red}", r"curved.*colour"),
])
def test_bad_encoder_comparison_and_curved_settings_fail_in_one_line(tmp_path, yaml, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml + "\n")
    with pytest.raises(ConfigError, match=message) as error:
        ReproduceConfig.from_yaml(path, base=PRESETS["tiny"])  # tiny trains desk, foam, cardboard
    assert "\n" not in str(error.value)


def test_a_missing_comparison_surface_fails_before_anything_runs(tmp_path):
    from ttnpb.experiments.reproduce import ComparisonSettings, reproduce

    config = dataclasses.replace(PRESETS["tiny"], comparison=ComparisonSettings(
        unseen=("thin_cardboard", str(tmp_path / "no_such_mat.yaml"))))
    with pytest.raises(ConfigError, match=r"comparison.unseen: .*no_such_mat.yaml") as error:
        reproduce(tmp_path / "run", config, log=_quiet)
    assert "\n" not in str(error.value) and not (tmp_path / "run").exists()


def test_the_control_stage_reads_the_encoder_stage_and_names_the_same_estimators():
    from ttnpb.experiments import recognition
    from ttnpb.experiments.reproduce import COMPARISON_APPROACH_STEPS, ESTIMATORS
    from ttnpb.model.recognition import ESTIMATORS as MODEL_ESTIMATORS

    assert ESTIMATORS == MODEL_ESTIMATORS and COMPARISON_APPROACH_STEPS == recognition.APPROACH_STEPS
    after = {stage.name: stage.after for stage in replica_stages()}
    assert "encoder" in after["control"] and "encoder" in after["comparison"] and "train" in after["encoder"]
    assert PRESETS["full"].control.estimator == "hybrid"
    # the encoder's own folder: the train stage's model/ is not another stage's output
    outputs = {stage.name: stage.outputs for stage in replica_stages()}
    assert outputs["encoder"] == ("encoder",) and outputs["train"] == ("model",)


# --------------------------------------------------------------------------------------------------
# End to end: the tiny preset through every real stage
# --------------------------------------------------------------------------------------------------

ALL_STAGES = ["replicas", "render", "report"]
REPLICA_STAGES = ["collect", "train", "encoder", "seeds", "evaluate", "recognition", "comparison", "control",
                  "pb_value", "curved"]


def _tiny(out: Path, log=_quiet):
    from ttnpb.experiments.reproduce import reproduce

    return reproduce(out, PRESETS["tiny"], progress=False, log=log)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    lines: list[str] = []
    result = _tiny(out, lines.append)
    return out, result, lines


def test_tiny_reproduction_writes_a_report_that_matches_the_schema(tiny_run):
    from ttnpb.experiments.report import load_metrics
    from ttnpb.experiments.results import Metrics, metrics_schema

    out, result, lines = tiny_run
    assert result.ran == ALL_STAGES
    assert any("left in the run" in line for line in lines)  # progress with the time left
    replicas = result.results["replicas"]["replicas"]
    assert [r["folder"] for r in replicas] == ["replica0", "replica1"]
    assert all(set(r["stages"]) == set(REPLICA_STAGES) and all(s["ran"] for s in r["stages"].values())
               for r in replicas)
    metrics = load_metrics(out / "metrics.json")  # raises on any schema problem
    # the typed models read the run's metrics and give them back unchanged, key for key
    text = (out / "metrics.json").read_text()
    raw = json.loads(text)
    assert Metrics.model_validate(raw).as_json() == raw == metrics
    assert json.dumps(Metrics.model_validate(raw).as_json(), indent=2) + "\n" == text
    assert json.loads((out / "metrics.schema.json").read_text()) == metrics_schema()
    tiny = PRESETS["tiny"]
    assert metrics["config"]["preset"] == "tiny" and metrics["replicas"] == 2
    assert [r["seeds"]["collect"] for r in metrics["per_replica"]] == [0, 1]
    assert [r["seeds"]["train"] for r in metrics["per_replica"]] == [[0, 1], [2, 3]]
    assert sorted(metrics["prediction"]) == sorted(tiny.collect.surfaces)
    over_seeds = metrics["per_replica"][0]["prediction_seeds"]  # the model's seed and one more
    assert over_seeds["seeds"] == [0, 1] and sorted(over_seeds["mean"]) == sorted(tiny.collect.surfaces)
    assert metrics["per_replica"][1]["prediction_seeds"]["seeds"] == [2, 3]
    assert sorted(p.name for p in (out / "replica1" / "seeds").glob("*_seed3.pt")) == ["no_pb_seed3.pt",
                                                                                      "ttnpb_seed3.pt"]
    for task in tiny.control.tasks:
        pooled = metrics["control"][f"task{task}"]
        assert set(pooled) >= set(tiny.control.controllers)
        assert len(pooled["basic"]["per_seed"]) == tiny.replicas * tiny.control.seeds
    assert all(metrics["timing"][f"{stage}_s"] > 0 for stage in ALL_STAGES)
    assert set(metrics["timing"]["per_replica_s"]["1"]) == set(REPLICA_STAGES)
    assert 0 < metrics["resources"]["peak_rss_mb"] < 4096
    assert {c["topic"] for c in metrics["claims"]} == {"PB map", "Recognition", "Control", "Beyond the paper"}
    for claim in metrics["claims"]:
        assert len(claim["per_replica"]) == 2 and claim["holds_in"] == sum(
            v["holds"] is True for v in claim["per_replica"])
    cold = metrics["per_replica"][0]["pb_value"]["cold_start"]
    assert cold["warmups"] == [0, 1, 2, 5, 10, 30]
    assert sorted(cold["surfaces"]) == sorted(tiny.collect.surfaces)
    unseen = metrics["per_replica"][1]["pb_value"]["unseen"]["surfaces"]
    assert sorted(unseen) == ["rubber_mat", "thin_cardboard"]
    # the estimators side by side, each replica on its own seeds, pooled over both
    compared = metrics["estimator_comparison"]
    assert [r["seeds"]["comparison"] for r in metrics["per_replica"]] == [[0], [1]]
    for estimator in ("paper", "encoder", "hybrid"):
        switch = compared[estimator]["switch"]
        assert switch["per_seed"] == [r["estimator_comparison"][estimator]["switch"]["per_seed"][0]
                                      for r in metrics["per_replica"]]
        assert (switch["from"], switch["to"], switch["seeds"]) == ("desk", "foam", 2)
        assert sorted(compared[estimator]["final_distance"]) == sorted(tiny.collect.surfaces)
        assert set(compared[estimator]["unseen"]) == {"thin_cardboard"}
    assert compared["paper"]["false_alarms"] is None and compared["hybrid"]["false_alarms_total"] >= 0

    html = (out / "report.html").read_text()
    embedded = re.findall(r'src="data:image/png;base64,([^"]+)"', html)
    pngs = sorted((out / "figures").glob("*.png"))
    assert len(embedded) == len(pngs) >= 11  # replicas, PB map, trajectories, E_ave, inputs, PB value, ...
    assert sorted(base64.b64decode(data) for data in embedded) == sorted(p.read_bytes() for p in pngs)
    for key in ("replicas", "pb_map", "pb_trajectories", "e_ave", "task1_input", "task2_input", "task3_input",
                "taxel_heatmaps", "cold_start", "unseen_surface"):
        assert f'<figure id="{key}"><h3>' in html and (out / "figures" / f"{key}.png").is_file()
    arm = re.search(r'<figure id="arm">.*?</figure>', html, re.S).group(0)
    assert "data:image/png" in arm or "Absent: " in arm  # a picture, or why there is none
    markdown = (out / "report.md").read_text()
    assert "over 2 independent replicas" in markdown and "Rule over replicas" in markdown
    assert "Cold start" in markdown and "A surface never trained on" in markdown
    assert "How well the model predicts the one-step change of what u moves" in markdown
    assert "## Recognising a change of surface: the online PB estimators over 2 replicas" in markdown
    assert "## Recognising a change of surface: each replica" in markdown
    assert "Adaptive: the hybrid estimator" in markdown and '<figure id="estimator_comparison"><h3>' in html
    assert set(metrics["summary_change_r2"]) == {"ttnpb", "no_pb"}
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown)
    assert len(links) == len(pngs) and all((out / link).is_file() for link in links)
    # the curved-surface section: each replica on its first control seed, or the reason it is missing
    curved = metrics["curved"]
    for key in ("curved_shapes", "curved_wiping"):
        figure = re.search(rf'<figure id="{key}">.*?</figure>', html, re.S).group(0)
        assert ("data:image/png" in figure) == ("reason" not in curved)
    if "reason" in curved:
        assert f"Absent: {curved['reason']}" in markdown
    else:
        assert curved["seeds"] == [0, 1] and list(curved["shapes"]) == ["cylinder"]
        assert [a["key"] for a in curved["aims"]] == ["fit", "contact", "e_ave", "flat_path_fails"]
        for replica in (0, 1):  # the flat reference is the control stage's own task-1 Correct run
            reference = metrics["per_replica"][replica]["curved"]["reference"]
            assert reference["e_ave"] == pytest.approx(
                metrics["per_replica"][replica]["control"]["task1"]["correct"]["per_seed"][0])
        assert "## Curved surfaces: the aims (over 2 replicas, seeds 0, 1)" in markdown
        assert "## Curved surfaces: wiping along the fitted surface and along the flat plane" in markdown


def test_adaptive_in_the_control_stage_runs_hybrid_with_the_encoder_stage_s_encoder(tiny_run):
    """The Adaptive run the control stage logged is the run of the hybrid estimator with the encoder the
    encoder stage wrote (replayed here step for step), not the paper's update."""
    from ttnpb.experiments.control import run_control
    from ttnpb.experiments.reproduce import ENCODER, MODEL
    from ttnpb.model.checkpoint import load_model
    from ttnpb.model.encoder import load_encoder

    out, _, _ = tiny_run
    replica = out / "replica1"
    settings = json.loads((replica / "control" / "control.json").read_text())["settings"]
    assert settings["estimator"] == "hybrid"
    assert not (replica / "model" / "ttnpb.encoder.pt").exists() and (replica / ENCODER).is_file()
    model = load_model(replica / MODEL)
    control = PRESETS["tiny"].control
    seed = settings["first_seed"]
    with np.load(replica / "control" / "runs" / f"task1_adaptive_seed{seed}.npz") as logged:
        logged_pbs = np.asarray(logged["pbs"])  # (T, 2)
    kwargs = {"steps": control.steps, "seed": seed, "pb_surface": control.surface,
              "wrong_surface": control.wrong_surface, "warmup": control.warmup}
    torch_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the stage runs
    try:
        hybrid = run_control(model, control.surface, 1, "adaptive", estimator="hybrid",
                             encoder=load_encoder(replica / ENCODER, model), **kwargs)
        paper = run_control(model, control.surface, 1, "adaptive", estimator="paper", **kwargs)
    finally:
        torch.set_num_threads(torch_threads)
    np.testing.assert_allclose(hybrid.pbs, logged_pbs, rtol=0, atol=1e-6)
    assert not np.allclose(paper.pbs, logged_pbs, atol=1e-6)


def test_a_second_tiny_run_skips_every_stage_and_keeps_the_report(tiny_run):
    out, _, _ = tiny_run
    before = (out / "metrics.json").read_bytes()
    again = _tiny(out)
    assert again.ran == [] and again.skipped == ALL_STAGES
    assert (out / "metrics.json").read_bytes() == before


def test_the_tiny_preset_gives_the_same_metrics_twice(tiny_run, tmp_path):
    out, _, _ = tiny_run
    _tiny(tmp_path / "again")
    first = json.loads((out / "metrics.json").read_text())
    second = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert metrics_differences(first, second) == []  # times, dates, memory aside (RUN_FACTS)


def test_the_command_line_refuses_a_bad_replica_count(tmp_path, capsys):
    from ttnpb.cli import main

    assert main(["reproduce", "--out", str(tmp_path / "run"), "--preset", "tiny", "--replicas", "0"]) == 2
    assert "--replicas 0: expected a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_the_command_line_has_help():
    from ttnpb.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["reproduce", "--help"])
    assert exit_info.value.code == 0


def test_a_failing_replica_stops_the_run_with_its_own_error(tmp_path, monkeypatch):
    from ttnpb.errors import TTNPBError
    from ttnpb.experiments import reproduce as module
    from ttnpb.pipeline import StageContext

    started: list[int] = []

    def fake_replica(unit, executor=None):
        started.append(unit.index)
        assert executor is not None and executor.pooled  # every replica shares the one open pool
        if unit.index == 1:
            raise TTNPBError("replica 1 broke")
        return {"replica": unit.index}

    monkeypatch.setattr(module, "run_replica", fake_replica)
    config = dataclasses.replace(PRESETS["tiny"], replicas=3)
    ctx = StageContext(run_dir=tmp_path, config=config, resume=False, results={}, progress=False,
                       records={}, log=_quiet)
    with pytest.raises(TTNPBError, match="replica 1 broke"):
        module._replicas(ctx)
    assert sorted(started) == [0, 1, 2]
    monkeypatch.setattr(module, "run_replica", lambda unit, executor=None: {"replica": unit.index})
    assert [r["replica"] for r in module._replicas(ctx)["replicas"]] == [0, 1, 2]


def test_replica_threads_compute_with_one_torch_thread_and_the_count_comes_back():
    import threading
    import time

    import torch

    from ttnpb.experiments.reproduce import _one_torch_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    seen: list[int] = []

    def replica(pause: float) -> None:
        with _one_torch_thread():
            time.sleep(pause)  # the blocks overlap and leave in another order than they entered
            seen.append(torch.get_num_threads())

    try:
        threads = [threading.Thread(target=replica, args=(pause,)) for pause in (0.2, 0.05, 0.1)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert seen == [1, 1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_replica_dirs_are_the_replica_folders_in_replica_order(tmp_path) -> None:
    from ttnpb.experiments.reproduce import replica_dirs

    for name in ("replica10", "replica2", "replica0", "replica_old"):
        (tmp_path / name).mkdir()
    (tmp_path / "replica3").write_text("a file, not a replica")
    assert [p.name for p in replica_dirs(tmp_path)] == ["replica0", "replica2", "replica10"]
    assert replica_dirs(tmp_path / "replica0") == []  # a one-replica run's own folder has none

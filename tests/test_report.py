"""The report: metrics.json's schema check, the paper's claims and their verdicts, and the files
(report.html self-contained with every figure embedded, report.md linking PNGs that exist)."""

from __future__ import annotations

import base64
import copy
import json
import math
import platform
import re
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

from ttnpb.experiments.report import (  # noqa: E402
    Figure,
    ReportError,
    build_metrics,
    load_metrics,
    machines_differ,
    metrics_differences,
    metrics_schema_errors,
    paper_claims,
    validate_metrics,
    write_report,
)
from ttnpb.experiments.results import Metrics, metrics_schema  # noqa: E402

REPO = Path(__file__).resolve().parents[1]  # the checkout: its docs, scripts and pyproject.toml
# the AVX2 runs kept in docs/ (each page and its metrics.json side by side), by their number of replicas
KEPT_AVX2_RUNS = {3: REPO / "docs" / "results-amd-epyc-avx2",
                  6: REPO / "docs" / "results-6-replicas-amd-epyc-avx2"}
SURFACES = ["desk", "foam", "plastic", "paper", "cardboard"]
CONTROLLERS = ["basic", "correct", "wrong", "adaptive"]


def _config():
    return {"preset": "test", "collect": {"surfaces": SURFACES},
            "recognition": {"surfaces": ["desk", "foam", "thin_cardboard"]},
            "control": {"tasks": [1, 2, 3], "controllers": CONTROLLERS}}


def _results(correct_best=True):
    control = {}
    for k in (1, 2, 3):
        correct = 1.0 if correct_best else 5.0
        # per seed: the paired runs that the verdict over replicas x seeds compares
        control[f"task{k}"] = {
            "basic": {"mean": 3.0, "std": 0.2, "per_seed": [2.8, 3.0, 3.2]},
            "correct": {"mean": correct, "std": 0.1, "per_seed": [correct - 0.1, correct, correct + 0.1]},
            "wrong": {"mean": 2.0, "std": 0.3, "per_seed": [1.7, 2.0, 2.3]},
            "adaptive": {"mean": 1.05, "std": 0.2, "per_seed": [0.95, 1.05, 1.15]}}
    return {
        "evaluate": {
            "prediction": {s: {"ttnpb_1step": 1.0, "ttnpb_4step": 2.0, "no_pb_1step": 1.5, "no_pb_4step": 3.0,
                               "persistence_1step": 2.5, "persistence_4step": 4.0} for s in SURFACES},
            "pb_map": {"nn_same_surface": 1.0, "silhouette": 0.7,
                       "pc1_order": ["desk", "paper", "cardboard", "plastic", "foam"],
                       "pc2_order": ["desk", "plastic", "paper", "foam", "cardboard"],
                       "pc2_softness_spearman": -0.9},
            "units": "RMSE [sensor unit]",
        },
        "recognition": {"desk": {"correct_fraction": 1.0, "nearest": "desk"},
                        "foam": {"correct_fraction": 0.8, "nearest": "foam"},
                        "thin_cardboard": {"correct_fraction": 0.0, "nearest": "cardboard"},
                        "surface_change": {"from": "desk", "to": "foam", "steps_to_switch": 12}},
        "control": control,
    }


STAGES = ["collect", "train", "evaluate", "report"]


def _metrics(**kwargs):
    return build_metrics(_config(), _results(**kwargs), {s: 1.5 for s in STAGES}, 812.0, STAGES)


def test_built_metrics_hold_every_required_key():
    metrics = _metrics()
    validate_metrics(metrics)
    assert metrics["prediction"]["foam"]["ttnpb_4step"] == 2.0
    assert metrics["recognition"]["thin_cardboard"]["nearest"] == "cardboard"
    assert metrics["control"]["task2"]["adaptive"] == {"mean": 1.05, "std": 0.2,
                                                       "per_seed": [0.95, 1.05, 1.15]}
    assert metrics["timing"]["train_s"] == 1.5 and metrics["timing"]["total_s"] == 6.0
    assert metrics["resources"]["peak_rss_mb"] == 812.0
    machine = metrics["resources"]["machine"]  # what the round-off depends on
    assert machine["cpu"] and machine["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert machine["torch"] == torch.__version__ and machine["python"] == platform.python_version()
    assert metrics["config"]["collect"]["surfaces"] == SURFACES
    json.dumps(metrics, allow_nan=False)  # plain JSON


@pytest.mark.parametrize(("path", "message"), [
    (("prediction", "foam", "no_pb_4step"), "missing prediction.foam.no_pb_4step"),
    (("recognition", "desk", "nearest"), "missing recognition.desk.nearest"),
    (("control", "task3", "wrong", "std"), "missing control.task3.wrong.std"),
    (("timing", "evaluate_s"), "missing timing.evaluate_s"),
    (("pb_map", "silhouette"), "missing pb_map.silhouette"),
])
def test_schema_check_names_each_missing_key(path, message):
    metrics = _metrics()
    node = metrics
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    assert message in metrics_schema_errors(metrics)
    with pytest.raises(ReportError, match=re.escape(message)):
        validate_metrics(metrics)


def test_nan_figures_become_null_and_fail_the_check_by_name():
    results = _results()
    results["evaluate"]["pb_map"]["silhouette"] = math.nan
    results["evaluate"]["pb_map"]["pc1_friction_spearman"] = math.nan  # optional: just null
    metrics = build_metrics(_config(), results, {s: 1.0 for s in STAGES}, 100.0, STAGES)
    assert metrics["pb_map"]["pc1_friction_spearman"] is None
    json.dumps(metrics, allow_nan=False)
    assert metrics_schema_errors(metrics) == ["pb_map.silhouette = None: expected a finite number"]


def test_schema_check_rejects_nan_and_wrong_types():
    metrics = _metrics()
    metrics["pb_map"]["silhouette"] = math.nan
    metrics["recognition"]["foam"]["nearest"] = 3
    errors = metrics_schema_errors(metrics)
    assert "pb_map.silhouette = nan: expected a finite number" in errors
    assert "recognition.foam.nearest = 3: expected a non-empty string" in errors
    assert metrics_schema_errors([]) == ["metrics is list, expected a mapping"]


def test_claims_hold_when_the_figures_say_so():
    claims = {(c.topic, c.paper): c for c in paper_claims(_metrics())}
    topics = [c.topic for c in claims.values()]
    assert topics.count("Control") == 3 and topics.count("PB map") == 3 and topics.count("Recognition") == 2
    assert topics.count("Beyond the paper") == 1
    assert all(c.holds is True for c in claims.values()), [(c.paper, c.measured) for c in claims.values()]


def test_claims_fail_when_the_figures_disagree():
    metrics = _metrics(correct_best=False)
    metrics["pb_map"].update(nn_same_surface=0.4, pc1_order=["desk", "foam", "paper", "cardboard", "plastic"])
    metrics["recognition"]["thin_cardboard"]["nearest"] = "foam"
    metrics["recognition"]["foam"]["correct_fraction"] = 0.5  # a coin flip is not recognition
    claims = paper_claims(metrics)
    control = [c for c in claims if c.topic == "Control"]
    assert control and all(c.holds is False for c in control)
    by_paper = {c.paper: c for c in claims}
    assert by_paper["the PBs of the two σ settings of one material lie close together"].holds is False
    assert next(c for c in claims if c.paper.startswith("PC1 follows friction")).holds is False
    assert by_paper["the unseen Thin Cardboard settles near Cardboard"].holds is False
    assert next(c for c in claims if "moves towards their trained PBs" in c.paper).holds is False


def test_claims_that_this_run_cannot_check_say_so():
    metrics = _metrics()
    metrics["config"]["collect"]["surfaces"] = ["desk", "foam"]  # no Cardboard trained
    thin = [c for c in paper_claims(metrics) if "Thin Cardboard" in c.paper]
    assert thin[0].holds is None
    metrics["pb_map"]["pc2_order"] = ["desk", "foam", "cardboard"]  # 3 surfaces: ranks say little
    pc2 = [c for c in paper_claims(metrics) if c.paper == "PC2 follows softness"]
    assert pc2[0].holds is None


def test_adaptive_close_to_correct_is_checked_beyond_the_paper():
    metrics = _metrics()
    beyond = [c for c in paper_claims(metrics) if c.topic == "Beyond the paper"]
    assert beyond[0].holds is True and "task1 1.05" in beyond[0].measured
    metrics["control"]["task2"]["adaptive"]["mean"] = 1.5  # 50% above Correct: not close
    assert [c for c in paper_claims(metrics) if c.topic == "Beyond the paper"][0].holds is False


def test_a_difference_within_the_margin_does_not_count_for_correct():
    metrics = _metrics()
    metrics["control"]["task1"]["correct"]["mean"] = 0.995 * metrics["control"]["task1"]["wrong"]["mean"]
    task1 = next(c for c in paper_claims(metrics) if c.paper.startswith("task1"))
    assert task1.holds is False and "1%" in task1.rule


def _png(path, colour):
    fig, ax = plt.subplots(figsize=(2, 1.5))
    ax.plot([0, 1], [0, 1], color=colour)
    fig.savefig(path)
    plt.close(fig)
    return path


def test_report_files_are_self_contained_and_link_real_pngs(tmp_path):
    metrics = _metrics()
    figures_dir = tmp_path / "figures"
    figures_dir.mkdir()
    figures = [
        Figure("e_ave", "E_ave", "mean ± std", _png(figures_dir / "e_ave.png", "blue")),
        Figure("line", "A line", "a test figure", _png(figures_dir / "line.png", "red")),
        Figure("arm", "The arm wiping", "", absent="no offscreen OpenGL here"),
    ]
    paths = write_report(tmp_path, metrics, figures)
    html = paths["html"].read_text()
    images = re.findall(r'<img alt="[^"]*" src="data:image/png;base64,([^"]+)">', html)
    assert len(images) == 2
    for data, figure in zip(images, figures[:2], strict=True):
        assert base64.b64decode(data) == figure.path.read_bytes()
    assert "Absent: no offscreen OpenGL here" in html
    assert not re.search(r'(src|href)="(?!data:)', html)  # nothing loaded from elsewhere
    assert "does not hold" not in html and html.count('class="holds"') == len(metrics["claims"])
    markdown = paths["markdown"].read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown)
    assert links == ["figures/e_ave.png", "figures/line.png"]
    assert all((tmp_path / link).is_file() for link in links)
    # the prediction table with its baselines, in the documented column order
    assert ("| surface | ttnpb_1step | no_pb_1step | persistence_1step | ttnpb_4step | no_pb_4step | "
            "persistence_4step |") in markdown
    assert "| foam | 1 | 1.5 | 2.5 | 2 | 3 | 4 |" in markdown
    assert load_metrics(paths["metrics"]) == json.loads(json.dumps(metrics))


def test_an_invalid_metrics_or_missing_figure_writes_nothing(tmp_path):
    metrics = copy.deepcopy(_metrics())
    del metrics["control"]["task1"]["basic"]
    with pytest.raises(ReportError, match="control.task1.basic.mean"):
        write_report(tmp_path / "a", metrics, [])
    assert not (tmp_path / "a" / "report.html").exists()
    with pytest.raises(ReportError, match="does not exist"):
        write_report(tmp_path / "b", _metrics(), [Figure("x", "X", "", tmp_path / "nope.png")])


def test_load_metrics_reports_bad_json_with_its_line(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text('{"schema_version": 1,\n oops}')
    with pytest.raises(ReportError, match="line 2"):
        load_metrics(path)


def test_two_runs_differ_where_a_figure_or_verdict_does_and_not_in_their_run_facts():
    first = _metrics()
    second = copy.deepcopy(first)
    second["timing"]["total_s"] += 100.0  # the run facts differ between any two runs
    second["created"] = "2030-01-01T00:00:00+00:00"
    second["resources"]["peak_rss_mb"] += 1.0
    assert metrics_differences(first, second) == []
    second["control"]["task2"]["correct"]["mean"] += 1e-12  # the last digit of one figure
    del second["pb_map"]["silhouette"]
    second["claims"][0]["holds_in"] = 0
    found = metrics_differences(first, second)
    assert len(found) == 3, found
    assert any(line.startswith("control.task2.correct.mean: ") for line in found)
    assert "pb_map.silhouette: only in the first" in found
    assert any(line.startswith("claims[0].holds_in: ") for line in found)


def test_same_as_on_the_command_line_exits_1_on_a_difference(tmp_path):
    first = _metrics()
    second = copy.deepcopy(first)
    (tmp_path / "a.json").write_text(json.dumps(first))
    (tmp_path / "b.json").write_text(json.dumps(second))
    command = [sys.executable, "-m", "ttnpb.experiments.report", str(tmp_path / "a.json"), "--same-as"]
    same = subprocess.run(command + [str(tmp_path / "b.json")], capture_output=True, text=True)
    assert same.returncode == 0 and "the same to the last digit" in same.stdout
    second["control"]["task1"]["basic"]["std"] = 0.25
    (tmp_path / "b.json").write_text(json.dumps(second))
    other = subprocess.run(command + [str(tmp_path / "b.json")], capture_output=True, text=True)
    assert other.returncode == 1 and "control.task1.basic.std: 0.2 != 0.25" in other.stdout
    assert "1 difference(s)" in other.stdout and "note:" not in other.stdout


def test_same_as_says_when_the_two_runs_ran_on_different_cpu_types(tmp_path):
    first = _metrics()
    second = copy.deepcopy(first)
    assert machines_differ(first, second) is None
    second["resources"]["machine"]["torch_cpu_capability"] = "OTHER"
    ours = first["resources"]["machine"]["torch_cpu_capability"]
    assert f"torch_cpu_capability {ours} against OTHER" in machines_differ(first, second)
    older = copy.deepcopy(first)
    del older["resources"]["machine"]  # a run of a version that did not record its machine
    validate_metrics(older)
    assert machines_differ(first, older) is None
    (tmp_path / "a.json").write_text(json.dumps(first))
    (tmp_path / "b.json").write_text(json.dumps(second))
    result = subprocess.run([sys.executable, "-m", "ttnpb.experiments.report", str(tmp_path / "a.json"),
                             "--same-as", str(tmp_path / "b.json")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr  # the machine is a run fact: no figure differs
    assert "note: the two runs ran on different machines (torch_cpu_capability" in result.stdout


CHECK_SCRIPT = REPO / "scripts" / "check_report_browser.py"
needs_chromium = pytest.mark.skipif(shutil.which("chromium") is None,
                                    reason="Debian's chromium is not installed (apt-get install -y chromium)")


@needs_chromium
def test_a_real_browser_decodes_every_figure_and_flags_a_broken_one(tmp_path):
    figures_dir = tmp_path / "figures"
    figures_dir.mkdir()
    figures = [Figure("a", "Figure A", "", _png(figures_dir / "a.png", "red")),
               Figure("b", "Figure B", "", _png(figures_dir / "b.png", "blue"))]
    paths = write_report(tmp_path, _metrics(), figures)
    shot = tmp_path / "shot.png"
    done = subprocess.run([sys.executable, str(CHECK_SCRIPT), str(paths["html"]), "--screenshot", str(shot),
                           "--size", "800x600"], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "2 of 2 images decoded" in done.stdout
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    (figures_dir / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    broken = write_report(tmp_path / "broken", _metrics(), figures)
    done = subprocess.run([sys.executable, str(CHECK_SCRIPT), str(broken["html"])], capture_output=True,
                          text=True, timeout=180)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "FAILED" in done.stdout and "Figure B" in done.stdout and "1 of 2 images decoded" in done.stdout


# --------------------------------------------------------------------------------------------------
# The typed models of metrics.json
# --------------------------------------------------------------------------------------------------


def test_metrics_round_trip_through_the_models_unchanged():
    metrics = json.loads(json.dumps(_metrics()))
    typed = Metrics.model_validate(metrics)
    assert typed.as_json() == metrics
    assert json.dumps(typed.as_json()) == json.dumps(metrics)  # the same keys in the same order
    assert typed.control.tasks()["task2"]["adaptive"].mean == 1.05
    assert typed.recognition.surfaces()["thin_cardboard"].nearest == "cardboard"
    assert typed.recognition.surface_change.from_ == "desk"
    assert [c.holds for c in typed.claims if c.topic == "Control"] == [True, True, True]
    assert all(len(c.per_replica) == typed.replicas for c in typed.claims)
    assert typed.timing.stages() == {f"{s}_s": 1.5 for s in STAGES}


def test_the_schema_beside_metrics_json_is_generated_from_the_models_and_accepts_it(tmp_path):
    paths = write_report(tmp_path, _metrics(), [])
    schema = json.loads(paths["schema"].read_text())
    assert paths["schema"].name == "metrics.schema.json" and schema == metrics_schema()
    assert {"claims", "pb_map", "timing", "resources", "config", "replicas"} <= set(schema["required"])
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.Draft202012Validator.check_schema(schema)
    written = json.loads(paths["metrics"].read_text())
    jsonschema.validate(written, schema)
    written["control"]["task1"]["basic"]["mean"] = "fast"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(written, schema)


@pytest.mark.parametrize(("change", "message"), [
    (lambda m: m.update(schema_version=2), "schema_version = 2: input should be 1"),
    (lambda m: m.update(replicas=0), "replicas = 0: expected a positive integer"),
    (lambda m: m["claims"][0].pop("topic"), "missing claims[0].topic"),
    (lambda m: m["claims"][1].update(holds="yes"), "claims[1].holds = 'yes': expected true, false or null"),
    (lambda m: m["claims"][2]["per_replica"].append(m["claims"][2]["per_replica"][0]),
     "claims[2].per_replica: expected 1 verdicts"),
    (lambda m: m["control"]["task2"]["basic"].update(mean=True), "control.task2.basic.mean = True: expected"),
    (lambda m: m["timing"].update(train_s="slow"), "timing.train_s = 'slow': expected a finite number"),
])
def test_bad_metrics_name_the_field_path(change, message):
    metrics = copy.deepcopy(_metrics())
    change(metrics)
    with pytest.raises(ReportError, match=r"^metrics.json does not match the schema: .*"
                       + re.escape(message)):
        validate_metrics(metrics)


def test_report_html_is_rendered_from_the_packaged_template_with_autoescape(tmp_path):
    import tomllib
    from fnmatch import fnmatch
    from importlib.resources import files

    template = files("ttnpb.experiments") / "templates" / "report.html.j2"
    assert template.is_file()
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert any(fnmatch("experiments/templates/report.html.j2", pattern)
               for pattern in pyproject["tool"]["setuptools"]["package-data"]["ttnpb"])
    paths = write_report(tmp_path, _metrics(), [Figure("x", "<script>alert(1)</script>", "a & b",
                                                       absent="<b>none</b>")],
                         title='Run "<i>" & co')
    html = paths["html"].read_text()
    assert "<script>" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "<title>Run &#34;&lt;i&gt;&#34; &amp; co</title>" in html
    assert "Absent: &lt;b&gt;none&lt;/b&gt;" in html
    assert html.startswith("<!DOCTYPE html>") and html.rstrip().endswith("</body></html>")


def test_a_claim_that_fails_shows_its_measured_cause_and_one_that_holds_does_not(tmp_path):
    from ttnpb.experiments.report import MEASURED_CAUSES

    failing = _metrics(correct_best=False)
    task3_claim = next(c for c in failing["claims"] if c["key"] == "control_task3")
    assert task3_claim["holds"] is False
    cause = MEASURED_CAUSES["control_task3"]
    assert cause[:40] in write_report(tmp_path / "fails", failing, [])["markdown"].read_text()
    holding = _metrics()
    assert next(c for c in holding["claims"] if c["key"] == "control_task3")["holds"] is True
    assert cause[:40] not in write_report(tmp_path / "holds", holding, [])["markdown"].read_text()


def test_the_results_page_is_generated_from_metrics_json_alone(tmp_path):
    from ttnpb.experiments.report import write_results_doc

    paths = write_report(tmp_path / "run", _metrics(), [])
    page = write_results_doc(paths["metrics"], tmp_path / "docs" / "results.md")
    text = page.read_text()
    assert text.startswith("# Results") and "over 1 replica" in text
    assert "Correct has the smallest E_ave" in text and "![" not in text  # tables, no figures
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ReportError, match="missing"):
        write_results_doc(tmp_path / "bad.json", tmp_path / "x.md")
    assert not (tmp_path / "x.md").exists()


@pytest.mark.parametrize("replicas", sorted(KEPT_AVX2_RUNS))
def test_a_kept_run_regenerates_its_page_and_compares_with_itself(tmp_path, replicas):
    """The AVX2 results pages are generated from the metrics.json kept beside each: every line from the
    summary on must be what that file gives today, so a page and the data a user compares a run with
    (`--same-as`) cannot drift apart."""
    from ttnpb.experiments.report import write_results_doc

    kept = KEPT_AVX2_RUNS[replicas].with_suffix(".metrics.json")
    regenerated = write_results_doc(kept, tmp_path / "page.md").read_text()
    page = KEPT_AVX2_RUNS[replicas].with_suffix(".md").read_text()
    summary = "\nPreset **full**"
    assert summary in page and summary in regenerated
    assert page[page.index(summary):] == regenerated[regenerated.index(summary):]
    metrics = load_metrics(kept)
    assert metrics["replicas"] == replicas
    assert metrics["resources"]["machine"]["torch_cpu_capability"] == "AVX2"
    assert metrics_differences(metrics, load_metrics(kept)) == []


def test_the_kept_six_replica_run_extends_the_kept_three_replica_run():
    """The 6-replica AVX2 page says its replicas 0-2 are the 3-replica page's (their stages cached): each
    of those replicas' figures and verdicts must be the same in the two kept files, and the new replicas
    must differ from them (other seeds)."""
    three, six = (load_metrics(KEPT_AVX2_RUNS[k].with_suffix(".metrics.json"))["per_replica"] for k in (3, 6))
    assert len(three) == 3 and len(six) == 6
    assert six[:3] == three
    assert all(new["seeds"] != old["seeds"] for new in six[3:] for old in three)


def test_the_readme_claims_table_gives_the_kept_runs_verdicts():
    """The README's claims table quotes the kept AVX2 runs in its last two columns (3 and 6 replicas):
    each cell must open with the kept file's "k of K", say "does not hold" exactly where the file's
    verdict is that, and the last row must give the file's count of claims that hold."""
    readme = (REPO / "README.md").read_text()
    table = readme[readme.index("| the paper's claim | AVX-512, 3 replicas"):].split("\n\n")[0]
    rows = [[cell.strip() for cell in line.strip("|").split(" | ")] for line in table.splitlines()[2:]]
    kept = [load_metrics(KEPT_AVX2_RUNS[k].with_suffix(".metrics.json"))["claims"] for k in (3, 6)]
    assert len(rows) == 10 and all(len(row) == 5 for row in rows)
    for row, *claims in zip(rows[:9], *kept, strict=True):
        for cell, claim in zip(row[3:], claims, strict=True):
            assert re.match(rf"{claim['holds_in']} of {claim['replicas']}\b", cell), (claim["key"], cell)
            assert ("does not hold" not in cell) == claim["holds"], (claim["key"], cell)
    assert rows[9][0] == "claims that hold"
    for cell, claims in zip(rows[9][3:], kept, strict=True):
        assert cell == f"**{sum(claim['holds'] for claim in claims)} of {len(claims)}**"


def test_counts_over_replicas_are_pooled_runs_not_means():
    def replica(index, wins, counts):
        results = _results()
        results["evaluate"]["prediction_seeds"] = {
            "seeds": [3 * index, 3 * index + 1, 3 * index + 2], "horizon": 4,
            "mean": {s: {"ttnpb_4step": 2.0, "no_pb_4step": 2.1} for s in SURFACES},
            "std": {s: {"ttnpb_4step": 0.1, "no_pb_4step": 0.1} for s in SURFACES},
            "ttnpb_wins": {s: wins for s in SURFACES}}
        results["recognition"]["thin_cardboard"]["nearest_counts"] = counts
        return {"replica": index, "folder": f"replica{index}", "seeds": {}, "results": results}

    replicas = [replica(0, 3, {"cardboard": 5}), replica(1, 1, {"cardboard": 4, "paper": 1}),
                replica(2, 2, {"cardboard": 5})]
    metrics = build_metrics(_config(), replicas, {s: 1.0 for s in STAGES}, 100.0, STAGES)
    validate_metrics(metrics)  # counts stay whole numbers
    over_seeds = metrics["prediction_seeds"]
    assert over_seeds["ttnpb_wins"] == {s: 6 for s in SURFACES} and over_seeds["seeds"] == list(range(9))
    assert metrics["recognition"]["thin_cardboard"]["nearest_counts"] == {"cardboard": 14, "paper": 1}
    assert [r["prediction_seeds"]["ttnpb_wins"]["foam"] for r in metrics["per_replica"]] == [3, 1, 2]

"""The curved-surface section: the study's figures pooled over replicas with the aims judged (from
hand-made per-replica figures), its settings' one-line errors, its tables and figures in the report, and
one real run of the study on a short wipe."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest

from ttnpb.experiments.curved import (
    CurvedSettings,
    contact_figures,
    curved_aims,
    pool_curved,
    run_curved_study,
)
from ttnpb.experiments.report import Figure, build_metrics, validate_metrics, write_report
from ttnpb.experiments.reproduce import ReproduceConfig


def _run(contact=1.0, stopped=None, fz_std=10.0, max_fz=300.0, e_ave=None):
    run = {"steps": 150, "stopped": stopped, "contact_share": contact, "fz_std": fz_std,
           "max_taxel_fz": max_fz}
    return run if e_ave is None else {**run, "e_ave": e_ave}


def _fit(height=0.2, normal=1.0):
    return {"height_max_mm": height, "height_rms_mm": height / 2, "normal_max_deg": normal,
            "normal_rms_deg": normal / 2, "samples": 201}


def _replica(seed, *, flat_e_ave=30.0, follow_e_ave=36.0, follow_contact=1.0, normal=1.0, flat_contact=1.0):
    shape = {"fit": _fit(normal=normal),
             "runs": {"basic_follow": _run(), "basic_flat_path": _run(contact=flat_contact, max_fz=420.0),
                      "mpc_follow": _run(contact=follow_contact, e_ave=follow_e_ave),
                      "mpc_flat_path": _run(max_fz=430.0, e_ave=follow_e_ave * 2)}}
    return {"seed": seed, "shapes": {"cylinder": copy.deepcopy(shape), "wave": copy.deepcopy(shape)},
            "reference": _run(fz_std=4.0, max_fz=290.0, e_ave=flat_e_ave)}


def _aims(pooled):
    return {aim["key"]: aim for aim in pooled["aims"]}


def test_pooled_figures_give_each_figure_s_range_over_replicas():
    replicas = [_replica(0, follow_e_ave=33.0), _replica(3, follow_e_ave=36.0),
                _replica(6, follow_e_ave=39.0)]
    pooled = pool_curved(replicas)
    assert pooled["replicas"] == 3 and pooled["seeds"] == [0, 3, 6]
    e_ave = pooled["shapes"]["wave"]["runs"]["mpc_follow"]["e_ave"]
    assert (e_ave["min"], e_ave["max"], e_ave["per_replica"]) == (33.0, 39.0, [33.0, 36.0, 39.0])
    assert e_ave["mean"] == pytest.approx(36.0)
    assert pooled["shapes"]["cylinder"]["fit"]["normal_max_deg"]["max"] == 1.0
    assert pooled["reference"]["e_ave"]["min"] == 30.0 and pooled["reference"]["runs"] == 3
    assert "e_ave" not in pooled["shapes"]["cylinder"]["runs"]["basic_follow"]  # Basic has no task
    aims = _aims(pooled)
    assert aims["fit"]["holds"] is True and aims["contact"]["holds"] is True
    # 33/30, 36/30 = 1.2 hold, 39/30 = 1.3 holds at the bound: every seed
    assert aims["e_ave"]["holds"] is True and aims["e_ave"]["holds_in"] == 3
    assert aims["flat_path_fails"]["holds"] is False
    assert aims["flat_path_fails"]["measured"] == "0 of 12 flat-plane runs over 3 replicas"


def test_an_aim_missed_on_one_seed_does_not_hold_over_the_replicas():
    replicas = [_replica(0), _replica(1, follow_e_ave=40.0, follow_contact=0.97, normal=2.5), _replica(2)]
    aims = _aims(pool_curved(replicas))
    for key in ("fit", "contact", "e_ave"):
        assert aims[key]["holds"] is False and aims[key]["holds_in"] == 2, key
        assert [v["holds"] for v in aims[key]["per_replica"]] == [True, False, True]
    assert "wave: 97.0%" in aims["contact"]["per_replica"][1]["measured"]
    assert "(1.33x)" in aims["e_ave"]["per_replica"][1]["measured"]


def test_a_safety_stop_fails_contact_and_counts_as_a_flat_path_failure():
    replica = _replica(0, flat_contact=0.5)
    replica["shapes"]["wave"]["runs"]["mpc_follow"]["stopped"] = "max_taxel_force"
    aims = {a["key"]: a for a in curved_aims(replica)}
    assert aims["contact"]["holds"] is False and "stopped: max_taxel_force" in aims["contact"]["measured"]
    assert aims["flat_path_fails"]["holds"] is True and aims["flat_path_fails"]["failures"] == 2
    pooled = pool_curved([replica, _replica(1)])
    assert _aims(pooled)["flat_path_fails"]["measured"] == "2 of 8 flat-plane runs over 2 replicas"
    assert pooled["shapes"]["wave"]["runs"]["mpc_follow"]["stopped"] == 1


def test_without_figures_the_pooled_section_gives_the_reason():
    assert pool_curved([{"reason": "no offscreen OpenGL for MuJoCo (egl: x; osmesa: y)"}] * 2) == {
        "reason": "no offscreen OpenGL for MuJoCo (egl: x; osmesa: y)"}
    assert pool_curved([None]) == {"reason": "the curved stage did not run"}


def test_contact_figures_count_from_the_first_contact():
    forces = np.zeros((30, 24, 3))
    forces[5:, :, 2] = 100.0  # contact from step 5
    forces[20:22, :, 2] = 0.0  # lost for 2 steps
    forces[25, 3, 2] = 900.0
    figures = contact_figures(forces, threshold=20.0)
    assert figures["contact_share"] == pytest.approx(23 / 25)
    assert figures["max_taxel_fz"] == 900.0
    assert contact_figures(np.zeros((10, 24, 3)), 20.0) == {"contact_share": 0.0, "fz_std": None,
                                                            "max_taxel_fz": 0.0}


def test_a_disabled_curved_section_needs_no_trained_surface():
    config = ReproduceConfig(curved=CurvedSettings(enabled=False, surface="rubber"))
    assert config.curved.enabled is False


SURFACES = ["desk", "foam"]


def _report_inputs(curved_sections):
    config = {"preset": "test", "collect": {"surfaces": SURFACES}, "recognition": {"surfaces": ["desk"]},
              "control": {"tasks": [1], "controllers": ["basic"]},
              "curved": {"enabled": True, "surface": "foam", "shapes": ["cylinder", "wave"]}}
    results = []
    for r, curved in enumerate(curved_sections):
        stage_results = {
            "evaluate": {"prediction": {s: {"ttnpb_4step": 2.0, "no_pb_4step": 3.0, "persistence_4step": 4.0}
                                        for s in SURFACES},
                         "pb_map": {"nn_same_surface": 1.0, "silhouette": 0.7}},
            "recognition": {"desk": {"correct_fraction": 1.0, "nearest": "desk"}},
            "control": {"task1": {"basic": {"mean": 3.0, "std": 0.1, "per_seed": [3.0]}}},
            "curved": {**curved, "settings": {"surface": "foam"}, "pictures": "shapes.png"}}
        results.append({"replica": r, "folder": f"replica{r}", "seeds": {}, "results": stage_results})
    return config, results


def test_the_report_has_the_curved_section_with_the_aims_judged(tmp_path):
    config, results = _report_inputs([_replica(0), _replica(3, follow_e_ave=45.0)])
    metrics = build_metrics(config, results, {"report": 1.0}, 100.0, ["report"])
    typed = validate_metrics(metrics)
    assert typed.curved is not None and typed.curved.shapes["wave"].runs["mpc_follow"].e_ave.max == 45.0
    assert metrics["per_replica"][1]["curved"]["seed"] == 3
    figures = [Figure("curved_shapes", "Curved surfaces: the shape presets", "", absent="not rendered here")]
    paths = write_report(tmp_path, metrics, figures)
    markdown = paths["markdown"].read_text()
    assert "## Curved surfaces: the aims (over 2 replicas, seeds 0, 3)" in markdown
    assert re.search(r"\| the surface-following MPC's task-1 E_ave is close to its flat-sheet value \| .*"
                     r"\| 1 of 2 \| holds on 1 of 2 seeds \| .* \| does not hold \|", markdown)
    assert "| cylinder | along the surface | MPC | 1 | 0 of 2 | 10 | 300 | 36–45 |" in markdown
    assert "| flat foam | flat | MPC | 1 | 0 of 2 | 4 | 290 | 30 |" in markdown
    assert "## Curved surfaces: each replica (its seed)" in markdown
    each = markdown.split("## Curved surfaces: each replica (its seed)")[1]
    order = re.findall(r"^\| 1 \| 3 \| cylinder \| [^|]+ \| [^|]+ \| ([^|]+) \| (\w+) \|", each, re.M)
    assert order == [("along the surface", "Basic"), ("flat plane", "Basic"), ("along the surface", "MPC"),
                     ("flat plane", "MPC")]
    html = paths["html"].read_text()
    assert "Curved surfaces: the depth-camera fit on the wiping path" in html and 'class="fails"' in html
    assert json.loads(paths["metrics"].read_text())["curved"]["aims"][0]["key"] == "fit"


def test_the_report_says_why_the_curved_section_is_missing():
    reason = "no offscreen OpenGL for MuJoCo (egl: EGL not found; osmesa: no libOSMesa)"
    config, results = _report_inputs([{"reason": reason}])
    metrics = build_metrics(config, results, {"report": 1.0}, 100.0, ["report"])
    assert metrics["curved"] == {"reason": reason}
    from ttnpb.experiments.report import _markdown_tables

    lines = _markdown_tables(validate_metrics(metrics))
    assert f"| Absent: {reason} |" in lines


def test_an_enabled_curved_section_without_its_shapes_fails_the_schema():
    config, results = _report_inputs([_replica(0)])
    metrics = build_metrics(config, results, {"report": 1.0}, 100.0, ["report"])
    broken = copy.deepcopy(metrics)
    del broken["curved"]["shapes"]["wave"]
    from ttnpb.experiments.results import schema_errors

    assert schema_errors(broken) == ["missing curved.shapes.wave"]
    del broken["curved"]
    assert schema_errors(broken) == ["missing curved"]


def test_the_study_scans_fits_and_wipes_a_shape(tmp_path):
    """One real run of the study (Basic input only, 12 steps); skipped without offscreen OpenGL."""
    settings = CurvedSettings(shapes=("cylinder",), pictures=("cylinder", "tilted"), basic_steps=12)
    result = run_curved_study(tmp_path, settings, seed=1)
    if "reason" in result:
        pytest.skip(result["reason"])
    assert list(result["shapes"]) == ["cylinder"] and result["reference"] is None
    entry = result["shapes"]["cylinder"]
    assert set(entry["runs"]) == {"basic_follow", "basic_flat_path"}
    assert entry["fit"]["height_max_mm"] < 1.0 and entry["fit"]["normal_max_deg"] < 2.0
    assert (tmp_path / "shapes.png").is_file() and (tmp_path / "wiping.png").is_file()
    tilted = tmp_path / "tilted"
    assert (tilted / "depth.npy").is_file() and not (tilted / "surface.npz").exists()
    assert json.loads((tmp_path / "curved.json").read_text())["seed"] == 1


def test_a_rerun_of_the_study_runs_only_the_shapes_an_interrupted_run_did_not_finish(tmp_path, monkeypatch):
    """Each finished shape is in units.jsonl at once; a rerun into the folder takes it from there (the
    same figures), and a record cut by the interruption only costs that shape's rerun."""
    from ttnpb.experiments import curved

    settings = CurvedSettings(shapes=("cylinder",), pictures=("cylinder", "tilted"), basic_steps=8)
    first = run_curved_study(tmp_path, settings, seed=2)
    if "reason" in first:
        pytest.skip(first["reason"])
    log = tmp_path / curved.UNITS_LOG
    assert len(log.read_text().splitlines()) == 2  # the wiped cylinder and the tilted plane's picture
    ran = []
    real_unit = curved._shape_unit

    def counting_unit(job):
        ran.append(job.shape)
        return real_unit(job)

    monkeypatch.setattr(curved, "_shape_unit", counting_unit)
    assert run_curved_study(tmp_path, settings, seed=2) == first and ran == []
    cylinder, tilted = log.read_text().splitlines()
    log.write_text(tilted + "\n" + cylinder[: len(cylinder) // 2])  # the cylinder's record cut short
    assert run_curved_study(tmp_path, settings, seed=2)["shapes"] == first["shapes"] and ran == ["cylinder"]
    assert run_curved_study(tmp_path, settings, seed=3)["seed"] == 3  # another seed: other jobs, run anew
    assert ran == ["cylinder", "cylinder", "tilted"]


def test_without_offscreen_opengl_the_study_gives_the_reason_in_one_line(tmp_path, monkeypatch):
    """A backend mujoco refuses stands for a machine without EGL and OSMesa: no figures, no traceback,
    the reason naming the backend."""
    from ttnpb.perception import depth_camera

    monkeypatch.setattr(depth_camera, "GL_BACKENDS", ("no_such_gl",))
    result = run_curved_study(tmp_path, CurvedSettings(shapes=("wave",), pictures=("wave",), basic_steps=5))
    assert set(result) == {"reason"} and "\n" not in result["reason"]
    assert result["reason"].startswith("no offscreen OpenGL for MuJoCo (no_such_gl: ")
    assert not (tmp_path / "shapes.png").exists()

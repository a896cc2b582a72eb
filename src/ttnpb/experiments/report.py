"""The reproduction's report: ``metrics.json`` (schema-checked), ``report.md`` beside its PNG figures, and
``report.html`` (one self-contained file, figures embedded as data URIs, no external resources).

A run has K independent replicas. Each replica's figures are judged by the paper's claims in
:func:`paper_claims`, and the claims over the replicas in :mod:`ttnpb.experiments.verdicts` (a majority of
replicas, and for a comparison of controllers a paired bootstrap interval over replicas x seeds that
excludes 0). The rules of :func:`paper_claims` are stated with each claim, so a reader sees what "holds"
means in one replica:

- *PB map, σ pairs*: the nearest trained PB of each trial's PB belongs to the same surface for at least
  :data:`NN_SAME_SURFACE_MIN` of the trials (``pb_map.nn_same_surface``), and the surfaces form clusters
  (silhouette at least :data:`SILHOUETTE_MIN`).
- *PB map, PC1 follows friction*: along PC1 the high-friction surfaces (Foam, Plastic) lie at one end,
  apart from the low-friction ones (Desk, Paper, Cardboard).
- *PB map, PC2 follows softness*: the rank correlation between the surfaces' PC2 coordinates and their
  softness in the simulator (``pb_map.pc2_softness_spearman``, judged on its magnitude)
  is at least :data:`SOFTNESS_SPEARMAN_MIN` in magnitude.
- *Recognition*: on Desk, Foam and Cardboard the online PB ends nearest the surface's own trained PB in
  most runs (``correct_fraction`` > 0.5); on the unseen Thin Cardboard it ends nearest Cardboard.
- *Control*: for every task, Correct has a smaller E_ave than Basic and than Wrong, each by more than
  :data:`CLEAR_MARGIN` (relative); a smaller difference is not counted as a result.
- *Beyond the paper*: Adaptive, which estimates the PB during control from 0, has an E_ave
  within :data:`ADAPTIVE_MARGIN` of Correct's and below Basic's for every task.
- A claim this run cannot check (a surface it needs was not trained, too few surfaces for a rank
  correlation: fewer than :data:`MIN_SURFACES_FOR_RANKS`) is listed as "not checked".
"""

from __future__ import annotations

import base64
import copy
import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ttnpb.experiments.results import (
    METRICS_SCHEMA_VERSION,
    PREDICTION_KEYS,
    ClaimOverReplicas,
    Metrics,
    ReportError,
    metrics_schema,
    parse_metrics,
    schema_errors,
)
from ttnpb.files import atomic_write_text
from ttnpb.sensor.layout import SUMMARY_NAMES

__all__ = ["METRICS_SCHEMA_VERSION", "PREDICTION_KEYS", "Claim", "Figure", "Metrics", "ReportError",
           "build_metrics", "load_metrics", "metrics_schema", "metrics_schema_errors", "paper_claims",
           "read_metrics", "validate_metrics", "write_report"]

NN_SAME_SURFACE_MIN = 0.8
SILHOUETTE_MIN = 0.5
CORRECT_FRACTION_MIN = 0.5
SOFTNESS_SPEARMAN_MIN = 0.7
MIN_SURFACES_FOR_RANKS = 4  # with 3, a perfect rank correlation happens by chance 1 time in 3
CLEAR_MARGIN = 0.01  # relative difference of E_ave below which two controllers count as equal
ADAPTIVE_MARGIN = 0.10  # "close to Correct": Adaptive's E_ave at most this much (relative) above Correct's
PAPER_RECOGNISED = ("desk", "foam", "cardboard")  # surfaces whose online PB the paper shows converging
HIGH_FRICTION = ("foam", "plastic")  # the paper's surface table
LOW_FRICTION = ("desk", "paper", "cardboard", "thin_cardboard")
# an untrained surface counts as recognised when its online PB ends nearest this trained one (the paper:
# the unseen Thin Cardboard settles near Cardboard)
EXPECTED_NEAREST = {"thin_cardboard": "cardboard"}
# What was measured about a claim where it fails (docs/findings.md has the ablations and their commands).
# Shown beside a claim that does not hold over the replicas; the verdict itself never reads this.
MEASURED_CAUSES = {
    "pb_map_pc2_softness": "a draw of the training seed (docs/findings.md, section 1): in the documented "
    "run it held for 7 of the 9 TTNPBs of 3 replicas x 3 training seeds (the claim reads each replica's "
    "first), and for 12 of 18 over 6 replicas; no tested PB dimension (3, 4), weight decay of the weights "
    "or the PBs, PB learning rate or loss term changed how often beyond that spread; the order of the three "
    "rigid surfaces on PC2, which the rule also ranks, is noise",
    "control_task2": "E2 = Std(F_y) / mean |F_y| is a ratio of two small numbers where the stroke reverses "
    "and F_y passes through 0, and those few frames carry much of E_ave (up to 60% of Correct's from a "
    "tenth of the frames, scripts/task2_frames.py); the paper's loss, Variance(F_y), is lowered by "
    "pressing less, which E2 discounts; in the documented run it held for 6 of the 9 TTNPBs of 3 replicas "
    "x 3 training seeds, the claim reading each replica's first (docs/findings.md, section 6)",
    "control_task3": "the loss's ideal force lies outside u's range (τ_roll -53.8, mean F_z 50), so the best "
    "reachable input is the corner (-50, 0, 50) for every PB, in the simulator and in the model; the PB "
    "only changes τ_ref_pitch, and Correct and Wrong end within about 1% of each other; in the documented "
    "run it held for 6 of the 9 TTNPBs of 3 replicas x 3 training seeds, the claim reading each replica's "
    "first (docs/findings.md, section 6)",
    "adaptive": "the paper's update fits the last 30 closed-loop steps rather than the surface: on its own "
    "window the online PB fits better than Foam's trained PB, over the whole run about twice as badly, and "
    "it wanders while the planner acts on it",
}
CONTROLLER_LABELS = {"basic": "Basic", "correct": "Correct", "wrong": "Wrong", "adaptive": "Adaptive"}


# --------------------------------------------------------------------------------------------------
# metrics.json
# --------------------------------------------------------------------------------------------------


def metrics_schema_errors(metrics: Any) -> list[str]:
    """Every way ``metrics`` breaks the schema of :class:`ttnpb.experiments.results.Metrics` (empty when
    it is valid), one line each naming the field path.

    Required: ``schema_version``, ``config`` (with ``collect.surfaces``, ``recognition.surfaces``,
    ``control.tasks``, ``control.controllers``, which say which of the keys below must be there);
    ``pb_map.nn_same_surface``, ``pb_map.silhouette``;
    ``prediction.<surface>.<ttnpb|no_pb|persistence>_4step`` for every trained surface;
    ``recognition.<surface>.correct_fraction`` (number; null only for a surface marked ``trained: false``
    that has no expected neighbour) and ``.nearest`` (string) for every recognition surface;
    ``control.task<k>.<controller>.mean|std``; ``timing.<stage>_s`` for every stage and ``timing.total_s``;
    ``resources.peak_rss_mb``; ``replicas`` (K) and ``per_replica`` (K entries); ``claims`` (a list, each
    with ``topic``, ``paper``, ``holds``, ``holds_in``, ``rule`` and ``per_replica``: K verdicts).
    Numbers must be finite (a NaN in a figure is an error, not a value).
    """
    return schema_errors(metrics)


def validate_metrics(metrics: Any, where: str = "metrics.json") -> Metrics:
    """``metrics`` as :class:`~ttnpb.experiments.results.Metrics`; :class:`ReportError` lists every schema
    problem (see :func:`metrics_schema_errors`)."""
    return parse_metrics(metrics, where)


def read_metrics(path: str | Path) -> Metrics:
    """Read a metrics.json into :class:`~ttnpb.experiments.results.Metrics` (validated)."""
    path = Path(path)
    try:
        metrics = json.loads(path.read_text())
    except OSError as err:
        raise ReportError(f"{path}: cannot read ({err.strerror})") from None
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not valid JSON at line {err.lineno}: {err.msg}") from None
    return validate_metrics(metrics, str(path))


def load_metrics(path: str | Path) -> dict[str, Any]:
    """Read and validate a metrics.json; its content as plain JSON values."""
    return read_metrics(path).as_json()


# the top-level keys of metrics.json that differ between two runs of the same code by nature: wall and CPU
# times, the date, memory and the machine (its CPU type, whose round-off moves the figures), and the
# machine's OpenGL back-end for the picture
RUN_FACTS = ("timing", "created", "resources", "render")


def metrics_differences(first: Mapping[str, Any], second: Mapping[str, Any],
                        ignore: Sequence[str] = RUN_FACTS) -> list[str]:
    """Each place where two metrics.json's contents differ, as ``path: first != second`` (``path`` in
    dotted keys and [list indices]), the top-level keys of ``ignore`` aside; empty when every figure,
    verdict and setting is the same to the last digit. Two runs of the same code on one machine give none
    (the reproduction is deterministic); another machine type's round-off gives many."""
    found: list[str] = []

    def walk(a: Any, b: Any, where: str) -> None:
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            for key in sorted(set(a) | set(b), key=str):
                inner = f"{where}.{key}" if where else str(key)
                if key not in a or key not in b:
                    found.append(f"{inner}: only in the {'second' if key not in a else 'first'}")
                else:
                    walk(a[key], b[key], inner)
        elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            for index, (u, v) in enumerate(zip(a, b, strict=True)):
                walk(u, v, f"{where}[{index}]")
        elif a != b or type(a) is not type(b):
            found.append(f"{where}: {json.dumps(a)[:80]} != {json.dumps(b)[:80]}")

    walk({k: v for k, v in first.items() if k not in ignore},
         {k: v for k, v in second.items() if k not in ignore}, "")
    return found


# --------------------------------------------------------------------------------------------------
# The paper's claims
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Claim:
    """One claim judged on one replica's figures."""

    topic: str
    paper: str  # what the paper found
    measured: str  # this replica's figures
    holds: bool | None  # None: this run cannot check it (e.g. the surfaces it needs were not trained)
    rule: str  # what counts as "holds"
    key: str = ""  # stable name of the claim across replicas, e.g. "control_task1"

    def as_dict(self) -> dict[str, Any]:
        return {"key": self.key, "topic": self.topic, "paper": self.paper, "measured": self.measured,
                "holds": self.holds, "rule": self.rule}


def _fmt(value: Any, digits: int = 3) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (int, float)):
        return f"{value:.{digits}g}"
    return str(value)


def _unique(seq: Sequence[str]) -> list[str]:
    seen: list[str] = []
    for item in seq:
        if item not in seen:
            seen.append(item)
    return seen


def _ordered(keys: Sequence[str], preferred: Sequence[str]) -> list[str]:
    """``keys`` with those in ``preferred`` first, in its order (JSON records are stored key-sorted)."""
    keys = list(keys)
    return [k for k in preferred if k in keys] + [k for k in keys if k not in preferred]


PREDICTION_COLUMNS = ("ttnpb_1step", "no_pb_1step", "persistence_1step", "ttnpb_4step", "no_pb_4step",
                      "persistence_4step")


def _surface_order(pb_map: Mapping[str, Any], axis: str) -> list[str] | None:
    """Surfaces in order along a PC: from ``pb_map.<axis>_order`` (a list of names, one per surface or per
    trial)."""
    order = pb_map.get(f"{axis}_order")
    if isinstance(order, list) and order and all(isinstance(s, str) for s in order):
        return _unique(order)
    return None


def paper_claims(metrics: Mapping[str, Any]) -> list[Claim]:
    """The paper's claims with this run's figures; the rules are in the module docstring."""
    claims: list[Claim] = []
    pb_map = metrics.get("pb_map", {})
    nn, sil = pb_map.get("nn_same_surface"), pb_map.get("silhouette")
    if isinstance(nn, (int, float)) and isinstance(sil, (int, float)):
        claims.append(Claim(
            "PB map", "the PBs of the two σ settings of one material lie close together",
            f"nearest trained PB of the same surface: {nn:.0%}; silhouette by surface: {sil:.2f}",
            bool(nn >= NN_SAME_SURFACE_MIN and sil >= SILHOUETTE_MIN),
            f"nn_same_surface ≥ {NN_SAME_SURFACE_MIN} and silhouette ≥ {SILHOUETTE_MIN}",
            "pb_map_sigma_pairs"))
    order = _surface_order(pb_map, "pc1")
    rule = "along PC1, the high-friction surfaces (Foam, Plastic) lie together at one end"
    if order is not None:
        high = [s for s in order if s in HIGH_FRICTION]
        low = [s for s in order if s in LOW_FRICTION]
        if high and low:
            ranks = sorted(order.index(s) for s in high)
            first, last = list(range(len(high))), list(range(len(order) - len(high), len(order)))
            at_end = ranks in (first, last)
            claims.append(Claim("PB map", "PC1 follows friction: Cardboard, Desk, Paper together; Plastic, "
                                "Foam apart", "PC1 order: " + " < ".join(order), bool(at_end), rule,
                                "pb_map_pc1_friction"))
        else:
            claims.append(Claim("PB map", "PC1 follows friction", "PC1 order: " + " < ".join(order), None,
                                rule + " (needs a high- and a low-friction surface in training)",
                                "pb_map_pc1_friction"))
    rho = pb_map.get("pc2_softness_spearman")
    if isinstance(rho, (int, float)):
        order2 = _surface_order(pb_map, "pc2")
        enough = order2 is None or len(order2) >= MIN_SURFACES_FOR_RANKS
        claims.append(Claim(
            "PB map", "PC2 follows softness",
            f"Spearman(PC2, softness) = {rho:.2f}" + (f"; PC2 order: {' < '.join(order2)}" if order2 else ""),
            bool(math.isfinite(rho) and abs(rho) >= SOFTNESS_SPEARMAN_MIN) if enough else None,
            f"|Spearman(PC2, softness)| ≥ {SOFTNESS_SPEARMAN_MIN} (needs ≥ {MIN_SURFACES_FOR_RANKS} "
            "trained surfaces)", "pb_map_pc2_softness"))
    recognition = metrics.get("recognition", {})
    checked = [s for s in PAPER_RECOGNISED if isinstance(recognition.get(s), Mapping)]
    if checked:
        parts = [f"{s}: {_fmt(recognition[s].get('correct_fraction'), 2)} "
                 f"(nearest {recognition[s].get('nearest')})" for s in checked]
        holds = all(isinstance(recognition[s].get("correct_fraction"), (int, float))
                    and recognition[s]["correct_fraction"] > CORRECT_FRACTION_MIN for s in checked)
        claims.append(Claim("Recognition", "the online PB from random motion on Desk, Foam and Cardboard "
                            "moves towards their trained PBs", "; ".join(parts), holds,
                            f"correct_fraction > {CORRECT_FRACTION_MIN} (most runs) on each",
                            "recognition_trained"))
    thin = recognition.get("thin_cardboard")
    if isinstance(thin, Mapping):
        trained = metrics.get("config", {}).get("collect", {}).get("surfaces", [])
        nearest = thin.get("nearest")
        claims.append(Claim("Recognition", "the unseen Thin Cardboard settles near Cardboard",
                            f"nearest trained surface: {nearest}",
                            (nearest == "cardboard") if "cardboard" in trained else None,
                            "nearest == cardboard (needs Cardboard in training)",
                            "recognition_thin_cardboard"))
    control = metrics.get("control", {})
    for task_key in sorted(k for k in control if k.startswith("task")):
        runs = control[task_key]
        if not all(isinstance(runs.get(c), Mapping) for c in ("basic", "correct", "wrong")):
            continue
        means = {c: runs[c].get("mean") for c in _ordered(runs, tuple(CONTROLLER_LABELS))
                 if isinstance(runs[c], Mapping)}
        measured = ", ".join(f"{CONTROLLER_LABELS.get(c, c)} {_fmt(m, 4)} ± {_fmt(runs[c].get('std'), 2)}"
                             for c, m in means.items())
        best = means["correct"]
        holds = all(best < (1.0 - CLEAR_MARGIN) * means[other] for other in ("basic", "wrong"))
        claims.append(Claim("Control", f"{task_key}: Correct has the smallest E_ave", measured, bool(holds),
                            f"E_ave(Correct) below E_ave(Basic) and E_ave(Wrong) by more than "
                            f"{CLEAR_MARGIN:.0%}", f"control_{task_key}"))
    adaptive = [(k, control[k]) for k in sorted(control) if k.startswith("task")
                and all(isinstance(control[k].get(c), Mapping) for c in ("basic", "correct", "adaptive"))]
    if adaptive:
        ratios = {k: runs["adaptive"]["mean"] / runs["correct"]["mean"] for k, runs in adaptive
                  if runs["correct"]["mean"]}
        below_basic = all(runs["adaptive"]["mean"] < (1.0 - CLEAR_MARGIN) * runs["basic"]["mean"]
                          for _, runs in adaptive)
        estimator = _adaptive_estimator(metrics)
        claims.append(Claim(
            "Beyond the paper", "Adaptive (PB estimated during control from 0"
            + (f", the {estimator} estimator" if estimator else "") + ") comes close to Correct",
            "E_ave(Adaptive) / E_ave(Correct): " + ", ".join(f"{k} {r:.2f}" for k, r in ratios.items()),
            bool(below_basic and all(r <= 1.0 + ADAPTIVE_MARGIN for r in ratios.values())),
            f"E_ave(Adaptive) ≤ (1 + {ADAPTIVE_MARGIN:.0%}) E_ave(Correct) and below Basic by more than "
            f"{CLEAR_MARGIN:.0%}, for each task", "adaptive"))
    return claims


def _adaptive_estimator(metrics: Mapping[str, Any]) -> str | None:
    """The online PB estimator Adaptive ran with (the control stage's settings), if recorded."""
    settings = metrics.get("control", {}).get("settings")
    estimator = settings.get("estimator") if isinstance(settings, Mapping) else None
    return str(estimator) if estimator else None


def _cpus_available() -> int:
    """CPU cores this process may run on (``taskset`` and container limits included)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def machine_facts() -> dict[str, str | None]:
    """What the run's figures depend on beyond the code and the seeds: the CPU (its name, with its family
    and model on x86 Linux, since a virtual machine may name only the vendor), the vector instructions
    torch picked its kernels for (``AVX2``, ``AVX512``, ...: their round-off differs, and over hundreds of
    training epochs so do the models), and the numerical libraries' versions. Two runs of the same code
    agree to the last digit only where these agree."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    import torch

    cpu = platform.processor() or platform.machine()
    try:
        fields: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():  # the first processor's entry
            key, colon, value = line.partition(":")
            if colon and key.strip() in ("model name", "cpu family", "model"):
                fields.setdefault(key.strip(), value.strip())
        if fields.get("model name"):
            cpu = fields["model name"] + (f" (family {fields['cpu family']}, model {fields['model']})"
                                          if {"cpu family", "model"} <= set(fields) else "")
    except OSError:  # not Linux
        pass

    def installed(package: str) -> str | None:
        try:
            return version(package)
        except PackageNotFoundError:
            return None

    return {"cpu": cpu, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "python": platform.python_version(), "torch": torch.__version__,
            "numpy": installed("numpy"), "mujoco": installed("mujoco")}


def machines_differ(first: Mapping[str, Any], second: Mapping[str, Any]) -> str | None:
    """A line saying how two runs' machines differ (their CPU or its kernels, or a library's version),
    or None where they match or a run does not record its machine."""
    a, b = (m.get("resources", {}).get("machine") for m in (first, second))
    if not isinstance(a, Mapping) or not isinstance(b, Mapping):
        return None
    changed = [f"{key} {a.get(key)} against {b.get(key)}" for key in sorted(set(a) | set(b))
               if a.get(key) != b.get(key)]
    return ("the two runs ran on different machines (" + "; ".join(changed) + "): their round-off "
            "differs, so their figures may too") if changed else None


def figure_sections(results: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """One replica's figures, in metrics.json's sections, from its stage results (``evaluate``,
    ``recognition``, ``control``, ``pb_value``)."""
    evaluation = results.get("evaluate", {})
    recognition: dict[str, Any] = {}
    for surface, entry in results.get("recognition", {}).items():
        entry = dict(entry) if isinstance(entry, Mapping) else entry
        expected = EXPECTED_NEAREST.get(surface)
        counts = entry.get("nearest_counts") if isinstance(entry, Mapping) else None
        if expected and entry.get("correct_fraction") is None and isinstance(counts, Mapping) and counts:
            entry["correct_fraction"] = counts.get(expected, 0) / sum(counts.values())
            entry["correct_means"] = f"the online PB ends nearest {expected}"
        recognition[surface] = entry
    sections = {
        "pb_map": dict(evaluation.get("pb_map", {})),
        "prediction": dict(evaluation.get("prediction", {})),
        "prediction_units": str(evaluation.get("units", "")),
        "prediction_seeds": dict(evaluation.get("prediction_seeds", {})),
        "summary_change_r2": dict(evaluation.get("summary_change_r2", {})),
        "recognition": recognition,
        "control": dict(results.get("control", {})),
    }
    pb_value = results.get("pb_value")
    if isinstance(pb_value, Mapping):
        sections["pb_value"] = {k: v for k, v in pb_value.items() if k in ("cold_start", "unseen", "reason")}
    comparison = results.get("comparison")
    if isinstance(comparison, Mapping):
        sections["estimator_comparison"] = dict(comparison)
    curved = results.get("curved")
    if isinstance(curved, Mapping):
        sections["curved"] = {k: v for k, v in curved.items()
                              if k in ("reason", "seed", "shapes", "reference")}
    return _nan_to_null(sections)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def combine_replicas(values: Sequence[Any]) -> Any:
    """The figures over replicas, leaf by leaf: the mean of numbers (nulls left out), the most common of
    names and flags (ties: the earliest replica), the first replica's lists. One replica: as it is."""
    present = [v for v in values if v is not None]
    if not present:
        return None
    if len(values) == 1 or all(v == present[0] for v in present):
        return copy.deepcopy(present[0])  # a copy: the replicas' own figures stay as they are
    if all(_is_number(v) for v in present):
        return float(sum(present) / len(present))
    if all(isinstance(v, Mapping) for v in present):
        keys = _unique([k for v in present for k in v])
        return {k: combine_replicas([v.get(k) for v in present]) for k in keys}
    if all(isinstance(v, (str, bool)) for v in present):
        return max(present, key=lambda v: (sum(1 for w in present if w == v), -present.index(v)))
    return copy.deepcopy(present[0])


# the per-run figures of a controller's runs pooled over replicas: (per-seed key, mean, std, per replica)
_POOLED_RUN_FIGURES = (("per_seed", "mean", "std", "per_replica_mean"),
                       ("loss_per_seed", "loss_mean", "loss_std", "loss_per_replica_mean"))


def pooled_control(controls: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """E_ave over replicas x seeds per task and controller: ``mean``, ``std`` (ddof 0) and ``per_seed`` of
    all runs, ``per_replica_mean``; L_ave (``loss_*``) the same way; each run's median-frame E and mean
    input (``median_per_seed``, ``input_per_seed``) concatenated; the other keys as
    :func:`combine_replicas`."""
    combined = combine_replicas(list(controls)) or {}
    if len(controls) <= 1:
        return dict(combined)
    for task in [k for k in combined if k.startswith("task")]:
        for controller in list(combined[task]):
            runs = [c.get(task, {}).get(controller) for c in controls]
            if not all(isinstance(r, Mapping) for r in runs):
                continue
            entry = dict(combined[task][controller])
            for per_seed, mean_key, std_key, per_replica in _POOLED_RUN_FIGURES:
                if not all(isinstance(r.get(per_seed), list) for r in runs):
                    continue
                values = [float(v) for r in runs for v in r[per_seed] if _is_number(v)]
                if values:
                    mean = sum(values) / len(values)
                    std = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
                    entry.update({mean_key: mean, std_key: std, per_seed: values,
                                  per_replica: [r.get(mean_key) for r in runs]})
            for per_run in ("median_per_seed", "input_per_seed"):  # per-run figures, concatenated
                if all(isinstance(r.get(per_run), list) for r in runs):
                    entry[per_run] = [copy.deepcopy(v) for r in runs for v in r[per_run]]
            combined[task][controller] = entry
    return combined


def _as_replicas(results: Any) -> list[dict[str, Any]]:
    """Replica summaries (:func:`ttnpb.experiments.reproduce.run_replica`); a mapping of stage results is
    one replica."""
    if isinstance(results, Mapping):
        return [{"replica": 0, "folder": ".", "seeds": {}, "results": results}]
    return [dict(r) for r in results]


def _summed_counts(counts: Sequence[Any]) -> dict[str, int]:
    """Counts per name summed over replicas (a name a replica did not count counts 0 there)."""
    total: dict[str, int] = {}
    for entry in counts:
        for name, count in (entry or {}).items():
            total[name] = total.get(name, 0) + int(count)
    return total


def _pool_counts(combined: dict[str, Any], sections: Sequence[Mapping[str, Any]]) -> None:
    """Counts over replicas are pooled, not averaged: the seeds where TTNPB beat the no-PB network (out of
    every replica's training seeds) and the runs ending nearest each surface (out of every replica's
    runs), so a count stays a count of runs."""
    over_seeds = [s.get("prediction_seeds") for s in sections]
    pooled = combined.get("prediction_seeds")
    if isinstance(pooled, dict) and all(isinstance(o, Mapping) for o in over_seeds):
        if "ttnpb_wins" in pooled:
            pooled["ttnpb_wins"] = _summed_counts([o.get("ttnpb_wins") for o in over_seeds])
        if "seeds" in pooled:
            pooled["seeds"] = [seed for o in over_seeds for seed in o.get("seeds", [])]
    for surface, entry in (combined.get("recognition") or {}).items():
        replica_entries = [s.get("recognition", {}).get(surface) for s in sections]
        if isinstance(entry, dict) and entry.get("nearest_counts") is not None:
            entry["nearest_counts"] = _summed_counts(
                [e.get("nearest_counts") if isinstance(e, Mapping) else None for e in replica_entries])


def build_metrics(config: Mapping[str, Any], results: Any,
                  timing_s: Mapping[str, float], peak_rss_mb: float, stages: Sequence[str],
                  extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """metrics.json's content: ``results`` is the list of replica summaries (or one replica's mapping of
    stage results). Each replica's figures and claims go to ``per_replica``; the top-level sections hold
    the figures over replicas (:func:`combine_replicas`; control pooled over replicas x seeds) and
    ``claims`` the verdicts over replicas (:mod:`ttnpb.experiments.verdicts`)."""
    from ttnpb.experiments.verdicts import SPREAD_RULE, judge_over_replicas

    replicas = _as_replicas(results)
    sections = [figure_sections(r["results"]) for r in replicas]
    per_replica_claims = [paper_claims({**section, "config": dict(config)}) for section in sections]
    combined = {key: combine_replicas([section.get(key) for section in sections]) for key in sections[0]}
    combined["control"] = pooled_control([section["control"] for section in sections])
    _pool_counts(combined, sections)
    comparisons = [section.get("estimator_comparison") for section in sections]
    if comparisons and all(isinstance(c, Mapping) and "reason" not in c for c in comparisons):
        from ttnpb.experiments.recognition import pool_comparisons

        combined["estimator_comparison"] = pool_comparisons(comparisons)
    if any("curved" in section for section in sections):
        from ttnpb.experiments.curved import pool_curved

        combined["curved"] = pool_curved([section.get("curved") for section in sections])
    judged = judge_over_replicas(per_replica_claims, [section["control"] for section in sections],
                                 CLEAR_MARGIN, ADAPTIVE_MARGIN)
    metrics: dict[str, Any] = {
        "schema_version": METRICS_SCHEMA_VERSION,
        "replicas": len(replicas),
        "stages": list(stages),
        **combined,
        "timing": {**{f"{name}_s": float(seconds) for name, seconds in timing_s.items()},
                   "total_s": float(sum(timing_s.values()))},
        "resources": {"peak_rss_mb": float(peak_rss_mb), "cpus_available": _cpus_available(),
                      "machine": machine_facts()},
        "config": dict(config),
        "spread_rule": SPREAD_RULE,
        "per_replica": [{"replica": int(r["replica"]), "folder": str(r.get("folder", "")),
                         "seeds": dict(r.get("seeds", {})), **section,
                         "claims": [c.as_dict() for c in claims]}
                        for r, section, claims in zip(replicas, sections, per_replica_claims, strict=True)],
    }
    if extra:
        metrics.update(extra)
    metrics = _nan_to_null(metrics)
    metrics["claims"] = _nan_to_null([c.as_dict() for c in judged])
    return metrics


def _nan_to_null(value: Any) -> Any:
    """NaN and ±inf become null, so metrics.json is strict JSON (a required figure that was NaN then
    fails the schema check by name)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _nan_to_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_null(v) for v in value]
    return value


# --------------------------------------------------------------------------------------------------
# Figures drawn from the results
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Figure:
    """One figure of the report: a PNG under the run folder, or the reason it is absent."""

    key: str
    title: str
    caption: str
    path: Path | None = None  # absolute path of the PNG
    absent: str | None = None  # why there is no figure (shown in its place)


# --------------------------------------------------------------------------------------------------
# report.md and report.html
# --------------------------------------------------------------------------------------------------


def _holds_text(holds: bool | None) -> str:
    return {True: "holds", False: "does not hold", None: "not checked"}[holds]


def _pb_value_tables(metrics: Mapping[str, Any]) -> list[tuple[str, list[str], list[list[str]]]]:
    """The cold-start and unseen-surface tables (mean over replicas, each replica in brackets)."""
    tables = []
    per_replica = [r.get("pb_value") for r in metrics.get("per_replica", [])]
    cold = [p.get("cold_start") for p in per_replica if isinstance(p, Mapping)]
    cold = [c for c in cold if isinstance(c, Mapping)]
    if cold:
        warmups = cold[0]["warmups"]
        rows = []
        for surface in cold[0]["surfaces"]:
            for name, label in (("ttnpb", "TTNPB, its trained PB"), ("no_pb", "no PB")):
                cells = []
                for i in range(len(warmups)):
                    values = [c["surfaces"][surface][name][i] for c in cold if surface in c["surfaces"]]
                    cells.append(_fmt(combine_replicas(values), 3)
                                 + (f" [{', '.join(_fmt(v, 3) for v in values)}]" if len(values) > 1 else ""))
                rows.append([surface, label, *cells])
        tables.append((f"Cold start: {cold[0]['horizon']}-step error on held-out starts against the steps of "
                       "history before them (mean over replicas [each replica])",
                       ["surface", "predictor", *(f"W = {w}" for w in warmups)], rows))
    unseen = [p.get("unseen") for p in per_replica if isinstance(p, Mapping)]
    unseen = [u for u in unseen if isinstance(u, Mapping)]
    if unseen:
        from ttnpb.experiments.pb_value import UNSEEN_LABELS, UNSEEN_PREDICTORS

        rows = []
        for surface in unseen[0]["surfaces"]:
            entries = [u["surfaces"][surface] for u in unseen if surface in u["surfaces"]]
            cells = []
            for name in UNSEEN_PREDICTORS:
                values = [e[name] for e in entries]
                cells.append(_fmt(combine_replicas(values), 3)
                             + (f" [{', '.join(_fmt(v, 3) for v in values)}]" if len(values) > 1 else ""))
            rows.append([surface, *cells, ", ".join(str(e["nearest"]) for e in entries)])
        tables.append((f"A surface never trained on: {unseen[0]['horizon']}-step error on the last "
                       f"{1 - unseen[0]['fit_fraction']:.0%} of its trial (the first part fits the PB "
                       "online)",
                       ["surface", *(UNSEEN_LABELS[n] for n in UNSEEN_PREDICTORS), "nearest trained surface"],
                       rows))
    return tables


Table = tuple[str, list[str], list[list[str]]]  # (title, header, rows)


def _measured_cause(key: str, metrics: Mapping[str, Any]) -> str:
    """What was measured about a failing claim: the finding of docs/findings.md (:data:`MEASURED_CAUSES`;
    Adaptive's was measured with the paper's update, so it is shown only where Adaptive ran that
    estimator), and for a controller claim what this run's own runs say on the task's measured loss
    (:func:`_task_loss_diagnosis`)."""
    known = "" if key == "adaptive" and _adaptive_estimator(metrics) not in (None, "paper") else \
        MEASURED_CAUSES.get(key, "")
    return "; ".join(part for part in (known, _task_loss_diagnosis(key, metrics)) if part)


def _task_loss_diagnosis(key: str, metrics: Mapping[str, Any]) -> str:
    """For each comparison of a controller claim that is not beyond its spread on E_ave, the same paired
    comparison on L_ave (the task's loss on the measured forces, what the planner minimises) and the
    controllers' mean f_ref_z per replica: whether the planner failed at its own loss, or met it while
    the paper's E went the other way (task 2: E2 divides the spread by mean |F_y|, the loss does not)."""
    from ttnpb.experiments.verdicts import E_MEDIAN, L_AVE, comparisons_for

    claim = next((c for c in metrics.get("claims", []) if c.get("key") == key), None)
    failing = {c.get("label") for c in (claim or {}).get("comparisons", [])
               if c.get("beyond_spread") is not True}
    replicas = metrics.get("per_replica") or [{"control": metrics.get("control", {})}]
    controls = [r.get("control", {}) for r in replicas]
    on_loss = comparisons_for(key, controls, CLEAR_MARGIN, ADAPTIVE_MARGIN, figure=L_AVE) or ()
    on_median = {c.label: c for c in comparisons_for(key, controls, CLEAR_MARGIN, ADAPTIVE_MARGIN,
                                                     figure=E_MEDIAN) or ()}
    parts, named = [], []
    for comparison in on_loss:
        if comparison.label not in failing or comparison.interval is None:
            continue
        low, high = comparison.interval
        verdict = ("the claim's way, beyond the spread" if low > 0 else
                   "the other way, beyond the spread" if high < 0 else "within the spread")
        median = on_median.get(comparison.label)
        median_text = (f"; on each run's median frame of E, {sum(d > 0 for d in median.differences)} of "
                       f"{len(median.differences)} pairs go the claim's way" if median else "")
        parts.append(f"{comparison.label}: mean {comparison.mean:.4g}, "
                     f"CI [{low:.4g}, {high:.4g}] ({verdict}){median_text}")
        task = comparison.label.split(":")[0]
        named += [(task, c) for c in _controllers_named(comparison.label) if (task, c) not in named]
    if not parts:
        return ""
    forces = "; ".join(f"{task} {CONTROLLER_LABELS.get(c, c)} {_f_ref_per_replica(controls, task, c)}"
                       for task, c in named)
    return ("on the task's loss measured on the forces (L_ave, what the planner minimises): "
            f"{'; '.join(parts)}; mean f_ref_z per replica: {forces}")


def _controllers_named(label: str) -> list[str]:
    """The controllers a comparison's label names, e.g. "task2: 0.99 Basic - Correct" -> basic, correct."""
    return [c for c, name in CONTROLLER_LABELS.items() if name in label.split(":", 1)[-1]]


def _mean_f_ref(input_per_seed: Sequence[Sequence[float]] | None) -> str:
    """The mean applied f_ref_z over runs, from each run's mean u (n/a where not recorded)."""
    if not input_per_seed:
        return "n/a"
    return _fmt(sum(u[2] for u in input_per_seed) / len(input_per_seed), 3)


def _f_ref_per_replica(controls: Sequence[Mapping[str, Any]], task: str, controller: str) -> str:
    """The mean f_ref_z of a controller's runs in each replica, "a / b / c"."""
    return " / ".join(_mean_f_ref(control.get(task, {}).get(controller, {}).get("input_per_seed"))
                      for control in controls)


def _task_loss_tables(control: Mapping[str, Mapping[str, Any]], controllers: Sequence[str]) -> list[Table]:
    """L_ave (the task's loss on the measured forces) and the mean applied f_ref_z per task and controller,
    pooled over replicas x seeds with each replica's mean; empty for a run that did not record them."""
    rows = []
    for task, runs in control.items():
        cells = []
        for c in controllers:
            run = runs.get(c)
            if run is None or run.loss_mean is None:
                cells.append("")
                continue
            per_replica = (" (" + " / ".join(_fmt(v, 3) for v in run.loss_per_replica_mean) + ")"
                           if run.loss_per_replica_mean and len(run.loss_per_replica_mean) > 1 else "")
            f_ref = f"; f_ref_z {_mean_f_ref(run.input_per_seed)}" if run.input_per_seed else ""
            cells.append(f"{_fmt(run.loss_mean)} ± {_fmt(run.loss_std, 2)}{per_replica}{f_ref}")
        if any(cells):
            rows.append([task, *cells])
    if not rows:
        return []
    return [("The task's loss on the measured forces (L_ave, what the planner minimises; mean ± std over "
             "replicas x seeds, each replica's mean in brackets; the mean applied f_ref_z after the "
             "warm-up). E_ave above is the paper's evaluation, which for task 2 is not the loss: E2 "
             "divides the shear spread by mean |F_y|, the loss does not",
             ["task", *(CONTROLLER_LABELS.get(c, c) for c in controllers)], rows)]


def _switch_cells(switch: Mapping[str, Any] | None) -> list[str]:
    """Per seed, median, within 10 steps of one estimator's change of surface."""
    if not isinstance(switch, Mapping):
        return ["n/a", "n/a", "n/a"]
    per_seed = ", ".join("never" if s is None else str(s) for s in switch.get("per_seed", []))
    median = "never" if switch.get("median") is None else _fmt(switch["median"], 3)
    return [per_seed, median, f"{switch.get('within_10', 0)} of {switch.get('seeds', 0)}"]


def _false_alarm_cell(row: Mapping[str, Any]) -> str:
    alarms = row.get("false_alarms")
    if not isinstance(alarms, Mapping):
        return "no detector"
    return f"{row.get('false_alarms_total')} in all; " + ", ".join(
        f"{surface} {sum(counts)} in {len(counts)} runs" for surface, counts in alarms.items())


def _comparison_tables(metrics: Mapping[str, Any]) -> list[Table]:
    """The estimators side by side: pooled over replicas, and each replica's figures."""
    pooled = metrics.get("estimator_comparison")
    if not isinstance(pooled, Mapping):
        return []
    settings = pooled.get("settings", {}) if isinstance(pooled.get("settings"), Mapping) else {}
    estimators = _ordered([e for e in pooled if e != "settings" and isinstance(pooled[e], Mapping)],
                          ("paper", "encoder", "hybrid"))
    if not estimators:
        return []
    change = settings.get("change") or ["?", "?"]
    at = settings.get("change_at", "?")
    replicas = metrics.get("replicas", 1)
    adaptive = _adaptive_estimator(metrics)
    header = ["estimator", f"{change[0]} → {change[1]} at step {at}: steps to switch per seed", "median",
              "within 10 steps", f"false alarms after step {settings.get('approach_steps', 20)} on a "
              f"constant surface ({settings.get('constant_steps', '?')}-step runs on a trained surface, "
              f"{settings.get('unseen_steps', settings.get('constant_steps', '?'))} on an unseen one)",
              "final distance to the trained PB (nearest own)", "unseen surfaces: final nearest (runs), "
              "distance to it, wander"]
    rows = []
    for estimator in estimators:
        row = pooled[estimator]
        final = ", ".join(f"{s} {_fmt(v.get('distance'), 3)} ({_fmt(v.get('nearest_own'), 2)})"
                          for s, v in row.get("final_distance", {}).items())
        unseen = "; ".join(
            f"{s}: {', '.join(f'{k} {n}' for k, n in v.get('nearest_counts', {}).items())}, "
            f"{_fmt(v.get('distance_to_nearest'), 3)}, {_fmt(v.get('wander'), 3)}"
            for s, v in row.get("unseen", {}).items())
        label = estimator + (" (Adaptive's)" if estimator == adaptive else "")
        rows.append([label, *_switch_cells(row.get("switch")), _false_alarm_cell(row), final, unseen])
    tables: list[Table] = [(
        f"Recognising a change of surface: the online PB estimators over {replicas} "
        f"replica{'s' if replicas != 1 else ''} (every replica's runs pooled; paper: the paper's update from "
        "p = 0, encoder: the encoder's PB of the newest steps with the change detector, hybrid: the encoder "
        f"refined by the paper's update; Adaptive in the control table runs {adaptive or 'paper'})",
        header, rows)]
    per_replica = [(r.get("replica"), r.get("estimator_comparison")) for r in metrics.get("per_replica", [])]
    per_replica = [(i, c) for i, c in per_replica if isinstance(c, Mapping)]
    if len(per_replica) > 1:
        rows = []
        for replica, comparison in per_replica:
            seeds = comparison.get("settings", {}).get("first_seed")
            for estimator in (e for e in estimators if isinstance(comparison.get(e), Mapping)):
                row = comparison[estimator]
                distances = [v.get("distance") for v in row.get("final_distance", {}).values()]
                distances = [d for d in distances if _is_number(d)]
                rows.append([str(replica), "" if seeds is None else str(seeds), estimator,
                             *_switch_cells(row.get("switch")),
                             "no detector" if row.get("false_alarms_total") is None
                             else str(row["false_alarms_total"]),
                             _fmt(sum(distances) / len(distances), 3) if distances else "n/a"])
        tables.append(("Recognising a change of surface: each replica (its own seeds)",
                       ["replica", "first seed", "estimator", "steps to switch per seed", "median",
                        "within 10 steps", "false alarms", "mean final distance to the trained PB"], rows))
    return tables


def _range_cell(entry: Any, digits: int = 3) -> str:
    """A figure over replicas: ``min–max`` (one value where they agree or there is one replica)."""
    if not isinstance(entry, Mapping) or entry.get("min") is None:
        return "n/a"
    low, high = _fmt(entry["min"], digits), _fmt(entry["max"], digits)
    return low if low == high else f"{low}–{high}"


def _curved_tables(metrics: Mapping[str, Any]) -> list[Table]:
    """The curved-surface section: the aims judged, the fit and the wiping over replicas (ranges), and
    each replica's figures; one line saying why where there are none."""
    from ttnpb.experiments.curved import RUN_KEYS, RUN_LABELS

    pooled = metrics.get("curved")
    if not isinstance(pooled, Mapping):
        return []
    if pooled.get("reason"):
        return [("Curved surfaces", ["section"], [[f"Absent: {pooled['reason']}"]])]
    replicas, seeds = pooled.get("replicas", 1), ", ".join(str(s) for s in pooled.get("seeds", []))
    plural = "s" if replicas != 1 else ""
    scope = f"over {replicas} replica{plural}, seed{plural} {seeds}"
    tables: list[Table] = [(
        f"Curved surfaces: the aims ({scope})",
        ["aim", "rule", "holds in", "over replicas", "each replica", "verdict"],
        [[a["aim"], a["rule"], f"{a['holds_in']} of {len(a['per_replica'])}", a["measured"],
          "; ".join(f"replica {v['replica']} ({_holds_text(v['holds'])}): {v['measured']}"
                    for v in a["per_replica"]), _holds_text(a["holds"])] for a in pooled.get("aims", [])])]
    shapes = pooled.get("shapes", {})
    tables.append((f"Curved surfaces: the depth-camera fit on the wiping path (min–max {scope})",
                   ["shape", "height error max [mm]", "height error rms [mm]", "normal error max [deg]",
                    "normal error rms [deg]"],
                   [[name, *(_range_cell(entry["fit"].get(m)) for m in
                             ("height_max_mm", "height_rms_mm", "normal_max_deg", "normal_rms_deg"))]
                    for name, entry in shapes.items()]))
    header = ["sheet", "path", "input", "contact share", "safety stops", "F^ave_z std after contact",
              "max taxel Fz", "E_ave (task 1)"]

    def row(sheet: str, path: str, controller: str, run: Mapping[str, Any]) -> list[str]:
        return [sheet, path, controller, _range_cell(run.get("contact_share")),
                f"{run.get('stopped', 0)} of {run.get('runs', 0)}", _range_cell(run.get("fz_std")),
                _range_cell(run.get("max_taxel_fz")), _range_cell(run.get("e_ave"), 4)
                if isinstance(run.get("e_ave"), Mapping) else ""]

    rows = []
    reference = pooled.get("reference")
    surface = metrics.get("config", {}).get("curved", {}).get("surface", "")
    if isinstance(reference, Mapping):
        rows.append(row(f"flat {surface}".strip(), "flat", "MPC", reference))
    for name, entry in shapes.items():
        for key in (k for k in RUN_KEYS if k in entry["runs"]):
            controller, path = RUN_LABELS[key]
            rows.append(row(name, path, controller, entry["runs"][key]))
    tables.append(("Curved surfaces: wiping along the fitted surface and along the flat plane (min–max "
                   f"{scope})",
                   header, rows))
    rows = []
    for replica in metrics.get("per_replica", []):
        section = replica.get("curved")
        if not isinstance(section, Mapping) or not isinstance(section.get("shapes"), Mapping):
            continue
        reference = section.get("reference")
        runs = [("flat", "flat", "MPC", reference)] if isinstance(reference, Mapping) else []
        runs += [(name, *RUN_LABELS[key][::-1], entry["runs"][key])
                 for name, entry in section["shapes"].items() for key in RUN_KEYS if key in entry["runs"]]
        for name, path, controller, run in runs:
            fit = section["shapes"].get(name, {}).get("fit", {})
            rows.append([str(replica.get("replica")), str(section.get("seed")), name,
                         _fmt(fit.get("height_max_mm"), 3) if fit else "", _fmt(fit.get("normal_max_deg"), 3)
                         if fit else "", path, controller, _fmt(run.get("contact_share"), 3),
                         str(run.get("stopped") or "-"), _fmt(run.get("fz_std"), 3),
                         _fmt(run.get("max_taxel_fz"), 3),
                         _fmt(run.get("e_ave"), 4) if "e_ave" in run else ""])
    if rows:
        tables.append(("Curved surfaces: each replica (its seed)",
                       ["replica", "seed", "sheet", "fit height max [mm]", "fit normal max [deg]", "path",
                        "input", "contact share", "safety stop", "F^ave_z std", "max taxel Fz", "E_ave"],
                       rows))
    return tables


def _as_typed(metrics: Metrics | Mapping[str, Any]) -> Metrics:
    return metrics if isinstance(metrics, Metrics) else validate_metrics(metrics)


def _tables(typed: Metrics) -> list[Table]:
    """(title, header, rows) of every table in the report."""
    metrics = typed.as_json()  # the sections not read through the models below
    tables: list[Table] = []
    replicas = typed.replicas

    def each_replica(claim: ClaimOverReplicas) -> str:
        return "; ".join(f"replica {v.replica} ({_holds_text(v.holds)}): {v.measured}"
                         for v in claim.per_replica)

    tables.append((f"The paper's claims over {replicas} replica{'s' if replicas != 1 else ''} "
                   "(rule over replicas: see below the summary)",
                   ["topic", "paper", "holds in", "over replicas", "each replica", "verdict", "rule",
                    "measured cause where it fails"],
                   [[c.topic, c.paper, f"{c.holds_in} of {replicas}", c.measured, each_replica(c),
                     _holds_text(c.holds), c.rule,
                     _measured_cause(c.key, metrics) if c.holds is False else ""] for c in typed.claims]))
    if typed.per_replica:
        tables.append(("Replicas: the seeds each one used (replica 0: the preset's own)",
                       ["replica", "folder", "collection seed", "training seeds", "recognition seeds",
                        "control seeds"],
                       [[str(r.replica), r.folder, str(r.seeds.collect),
                         *(", ".join(map(str, seeds)) for seeds in
                           (r.seeds.train, r.seeds.recognition, r.seeds.control))]
                        for r in typed.per_replica]))
    tables += _pb_value_tables(metrics)
    config = metrics.get("config", {})
    prediction = metrics.get("prediction", {})
    if prediction:
        columns = _ordered(_unique([k for v in prediction.values() if isinstance(v, Mapping) for k in v]),
                           PREDICTION_COLUMNS)
        units = metrics.get("prediction_units", "")
        surfaces = _ordered(prediction, config.get("collect", {}).get("surfaces", ()))
        tables.append((f"Prediction error on held-out steps ({units or 'smaller is better'}); TTNPB "
                       "against the same network without PB and against persistence (F_{t+k} = F_t)",
                       ["surface", *columns],
                       [[s, *(_fmt(prediction[s].get(c)) for c in columns)] for s in surfaces
                        if isinstance(prediction[s], Mapping)]))
    over_seeds = metrics.get("prediction_seeds")
    if isinstance(over_seeds, Mapping) and over_seeds.get("mean"):
        seeds = over_seeds.get("seeds", [])
        mean, std, wins = over_seeds["mean"], over_seeds.get("std", {}), over_seeds.get("ttnpb_wins", {})
        horizon = f"{over_seeds.get('horizon', 4)}step"
        columns = [f"{p}_{horizon}" for p in ("ttnpb", "no_pb", "persistence")]

        def cell(surface: str, column: str) -> str:
            return f"{_fmt(mean[surface].get(column), 3)} ± {_fmt(std.get(surface, {}).get(column), 2)}"

        tables.append((f"Prediction error over training seeds {', '.join(map(str, seeds))} ({horizon}, "
                       "mean ± std over each replica's seeds, averaged over replicas; each seed trains both "
                       "networks)",
                       ["surface", *columns, "seeds where TTNPB beat no-PB"],
                       [[s, *(cell(s, c) for c in columns), f"{wins.get(s)} of {len(seeds)}"]
                        for s in _ordered(mean, config.get("collect", {}).get("surfaces", ()))]))
    r2 = metrics.get("summary_change_r2")
    if isinstance(r2, Mapping) and r2.get("ttnpb"):
        names = SUMMARY_NAMES
        nets = [n for n in ("ttnpb", "no_pb") if isinstance(r2.get(n), Mapping)]
        tables.append(("How well the model predicts the one-step change of what u moves (R² on held-out "
                       "steps: 1 perfect, 0 no better than the mean change)",
                       ["surface", *(f"{n} {name}" for n in nets for name in names)],
                       [[s, *(_fmt(r2[n].get(s, {}).get(name), 2) for n in nets for name in names)]
                        for s in _ordered(r2["ttnpb"], config.get("collect", {}).get("surfaces", ()))]))
    recognised = typed.recognition.surfaces()
    rows = []
    for s in _ordered(recognised, typed.config.recognition.surfaces):
        v = recognised[s]
        if "nearest" in v.model_fields_set:
            shares = ", ".join(f"{k} {n}" for k, n in (v.nearest_counts or {}).items())
            means = str(v.correct_means) if "correct_means" in v.model_fields_set else "its own PB"
            rows.append([s, _fmt(v.correct_fraction, 2), means, str(v.nearest), shares])
    if rows:
        tables.append(("Online recognition: where the online PB ends after random motion",
                       ["surface", "correct fraction", "counted as correct", "most often nearest",
                        "final nearest surface (runs)"], rows))
    change = metrics.get("recognition", {}).get("surface_change")
    if isinstance(change, Mapping) and change:
        keys = _ordered(change, ("from", "to", "change_at", "steps_to_switch", "switched_fraction"))
        tables.append(("Change of surface during a run (steps until the online PB is nearest the new "
                       "surface for good)", keys, [[_fmt(change[k]) for k in keys]]))
    tables += _comparison_tables(metrics)
    control = typed.control.tasks()
    if control:
        controllers = _ordered(_unique([c for runs in control.values() for c in runs]),
                               typed.config.control.controllers)
        estimator = _adaptive_estimator(metrics)
        tables.append(("E_ave per task and controller (mean ± std over seeds; smaller is better"
                       + (f"; Adaptive: the {estimator} estimator" if estimator else "") + ")",
                       ["task", *(CONTROLLER_LABELS.get(c, c) for c in controllers)],
                       [[t, *(f"{_fmt(runs[c].mean)} ± {_fmt(runs[c].std, 2)}" if c in runs else ""
                              for c in controllers)] for t, runs in control.items()]))
        tables += _task_loss_tables(control, controllers)
    tables += _curved_tables(metrics)
    seconds = {**typed.timing.stages(), "total_s": typed.timing.total_s}  # stages in the order they ran
    cpu = typed.timing.per_replica_cpu_s or {}

    def replica_stage(replica: str, stage: str, wall: float) -> str:
        used = cpu.get(replica, {}).get(stage)
        return f"{wall:.1f} s" + (f" (CPU {used:.1f} s)" if used is not None else "")

    tables.append(("Time and memory (wall time; a replica's stage also waits in the shared pool's queue, "
                   "its CPU time does not)", ["figure", "value"],
                   [[k, f"{v:.1f} s"] for k, v in seconds.items()]
                   + [[f"replica {r} {k}", replica_stage(r, k, v)]
                      for r, stages in (typed.timing.per_replica_s or {}).items() for k, v in stages.items()]
                   + [[k, f"{v:.0f} MiB" if k.endswith("_mb") else str(v)]
                      for k, v in metrics["resources"].items() if _is_number(v)]
                   + [[f"machine: {k}", str(v)]
                      for k, v in (metrics["resources"].get("machine") or {}).items()]))
    tables += _cpu_share_table(cpu)
    return tables


def _cpu_share_table(cpu: Mapping[str, Mapping[str, float]]) -> list[Table]:
    """Where the work went: each stage's CPU time summed over the replicas, and its share of the total."""
    by_stage: dict[str, float] = {}
    for stages in cpu.values():
        for stage, used in stages.items():
            by_stage[stage] = by_stage.get(stage, 0.0) + float(used)
    total = sum(by_stage.values())
    if total <= 0:
        return []
    rows = [[stage, f"{used:.0f} s", f"{100 * used / total:.0f}%"] for stage, used in by_stage.items()]
    return [(f"CPU time per stage, summed over the {len(cpu)} replica(s): where the work goes",
             ["stage", "CPU time", "share"], [*rows, ["all", f"{total:.0f} s", "100%"]])]


def write_markdown(path: Path, metrics: Metrics | Mapping[str, Any], figures: Sequence[Figure],
                   title: str) -> Path:
    """report.md with figures linked relative to it (the PNGs lie beside it)."""
    typed = _as_typed(metrics)
    lines = [f"# {title}", "", *_markdown_tables(typed), "## Figures", ""]
    for figure in figures:
        lines += [f"### {figure.title}", ""]
        if figure.path is not None:
            relative = os.path.relpath(figure.path, path.parent)
            lines += [f"![{figure.title}]({relative})", "", figure.caption, ""]
        else:
            lines += [f"*Absent: {figure.absent}*", ""]
    lines += ["## Config", "", "```json", _config_json(typed), "```", ""]
    path.write_text("\n".join(lines))
    return path


def _markdown_tables(typed: Metrics) -> list[str]:
    """The summary line, the rule over replicas and every table, as Markdown lines."""
    lines = [_summary_line(typed), ""]
    if typed.spread_rule:
        lines += [f"**Rule over replicas.** {typed.spread_rule}", ""]
    for table_title, header, rows in _tables(typed):
        lines += [f"## {table_title}", "", "| " + " | ".join(header) + " |",
                  "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
        lines.append("")
    return lines


def write_results_doc(metrics_path: str | Path, out: str | Path, command: str = "make demo") -> Path:
    """A figures-free Markdown page of a run's results (docs/results.md): the summary, the rule over
    replicas and every table of the report, generated from the run's metrics.json alone."""
    metrics_path, out = Path(metrics_path), Path(out)
    typed = read_metrics(metrics_path)
    lines = ["# Results", "",
             f"Generated from the `metrics.json` of `{command}` by "
             f"`python -m ttnpb.experiments.report {metrics_path} --out {out}`; the figures are in that "
             "run's `report.html`. The claims table gives each replica's figures; the other tables give "
             "the mean over the replicas.", "", *_markdown_tables(typed)]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines))
    return out


def _config_json(typed: Metrics) -> str:
    return json.dumps(typed.config.model_dump(mode="json", by_alias=True, exclude_unset=True), indent=2)


def _summary_line(typed: Metrics) -> str:
    claims = typed.claims
    held = sum(1 for c in claims if c.holds is True)
    failed = sum(1 for c in claims if c.holds is False)
    preset = typed.config.preset or "?"
    unchecked = len(claims) - held - failed
    extra = typed.model_extra or {}
    version = extra.get("ttnpb_version")
    made = f" (ttnpb {version}, {extra.get('created', '')})" if version else ""
    replicas = typed.replicas
    scope = (f"over {replicas} independent replicas" if replicas > 1 else
             "in one replica (K = 1: the verdicts show no spread over replicas; run --replicas 3 for that)")
    return (f"Preset **{preset}**{made}: {held} of {len(claims)} claims hold {scope}, {failed} do not"
            + (f", {unchecked} could not be checked" if unchecked else "")
            + f"; the stages took {typed.timing.total_s:.0f} s in all.")


_VERDICT_CLASSES = {"holds": "holds", "does not hold": "fails"}  # table cells coloured in report.html


def write_html(path: Path, metrics: Metrics | Mapping[str, Any], figures: Sequence[Figure],
               title: str) -> Path:
    """report.html from the ``templates/report.html.j2`` template (autoescaped): one file, figures
    embedded as base64 PNG data URIs, no scripts or external links."""
    import jinja2

    typed = _as_typed(metrics)
    environment = jinja2.Environment(loader=jinja2.PackageLoader("ttnpb.experiments", "templates"),
                                     autoescape=True, undefined=jinja2.StrictUndefined,
                                     trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    embedded = [{"key": f.key, "title": f.title, "caption": f.caption, "absent": f.absent or "",
                 "png_base64": base64.b64encode(f.path.read_bytes()).decode("ascii") if f.path else None}
                for f in figures]
    tables = [{"title": t, "header": header,
               "rows": [[(cell, _VERDICT_CLASSES.get(cell)) for cell in row] for row in rows]}
              for t, header, rows in _tables(typed)]
    path.write_text(environment.get_template("report.html.j2").render(
        title=title, summary=_summary_line(typed).replace("**", ""), spread_rule=typed.spread_rule,
        tables=tables, figures=embedded, config_json=_config_json(typed)))
    return path


def write_report(out_dir: str | Path, metrics: Mapping[str, Any], figures: Sequence[Figure],
                 title: str = "TTNPB wiping: reproduction of the paper in simulation") -> dict[str, Path]:
    """Validate ``metrics`` and write metrics.json, report.md and report.html into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    typed = validate_metrics(metrics)
    for figure in figures:
        if figure.path is not None and not figure.path.is_file():
            raise ReportError(f"figure {figure.key!r}: {figure.path} does not exist")
    schema_path = _write_json(out_dir / METRICS_SCHEMA_FILE, metrics_schema())
    metrics_path = _write_json(out_dir / "metrics.json", typed.as_json())
    return {"metrics": metrics_path, "schema": schema_path,
            "markdown": write_markdown(out_dir / "report.md", typed, figures, title),
            "html": write_html(out_dir / "report.html", typed, figures, title)}


METRICS_SCHEMA_FILE = "metrics.schema.json"  # the JSON schema of metrics.json, written beside it


def _write_json(path: Path, content: Any) -> Path:
    """Write ``content`` as strict JSON (no NaN), replacing ``path`` in one step."""
    return atomic_write_text(path, json.dumps(content, indent=2, sort_keys=False, allow_nan=False) + "\n")


# --------------------------------------------------------------------------------------------------
# The report's figures, gathered from the stages' folders
# --------------------------------------------------------------------------------------------------

FIGURES_DIR = "figures"


def _copied(run_dir: Path, source: Path, name: str) -> Path | None:
    if not source.is_file():
        return None
    target = run_dir / FIGURES_DIR / name
    shutil.copyfile(source, target)
    return target


def _side_by_side(run_dir: Path, sources: Sequence[Path], relative: str, name: str) -> Path | None:
    """The figure ``relative`` of every replica folder in ``sources``, one panel per replica in a row
    (each replica has its own PB space, so their maps can be shown side by side but not overlaid); one
    replica's figure is copied as it is. None when no replica drew it."""
    found = [(r, source / relative) for r, source in enumerate(sources) if (source / relative).is_file()]
    if not found:
        return None
    if len(sources) == 1:
        return _copied(run_dir, found[0][1], name)
    from ttnpb.plotting import pyplot

    plt = pyplot()
    images = [(r, plt.imread(path)) for r, path in found]
    height = max(image.shape[0] for _, image in images)  # [px]
    width = sum(image.shape[1] for _, image in images)
    dpi = 100
    figure, axes = plt.subplots(1, len(images), figsize=(width / dpi / 1.6, height / dpi / 1.6 + 0.6),
                                dpi=dpi, squeeze=False,
                                gridspec_kw={"width_ratios": [image.shape[1] for _, image in images]})
    for axis, (replica, image) in zip(axes[0], images, strict=True):
        axis.imshow(image)
        axis.set_axis_off()
        axis.set_title(f"replica {replica}", fontsize=10)
    figure.tight_layout(pad=0.5)
    target = run_dir / FIGURES_DIR / name
    figure.savefig(target)
    plt.close(figure)
    return target


def _found(key: str, title: str, caption: str, path: Path | None, why_absent: str) -> Figure:
    return Figure(key, title, caption, path) if path is not None else Figure(key, title, caption,
                                                                            absent=why_absent)


def collect_figures(run_dir: str | Path, replicas: Any,
                    render: Mapping[str, Any] | None = None) -> list[Figure]:
    """The report's figures in order, as PNGs under ``run_dir/figures``: drawn here over every replica (the
    replicas' figures beside their mean, where the PB matters), or copied from the first replica's
    folders; a figure a stage did not make is listed with the reason. ``replicas``: the replica summaries
    (or one replica's mapping of stage results, with its stage folders in ``run_dir``)."""
    run_dir = Path(run_dir)
    replicas = _as_replicas(replicas)
    source = run_dir / str(replicas[0].get("folder", "."))
    results = replicas[0]["results"]
    figures_dir = run_dir / FIGURES_DIR
    if figures_dir.exists():
        shutil.rmtree(figures_dir)
    figures_dir.mkdir(parents=True)
    every = "one panel per replica" if len(replicas) > 1 else "this run"
    folders = [run_dir / str(r.get("folder", ".")) for r in replicas]
    sections = [figure_sections(r["results"]) for r in replicas]
    figures = [_found("replicas", "Every replica beside the mean",
                      "E_ave of each controller per task and the 4-step prediction error of TTNPB and the "
                      "no-PB network per surface: each replica's value (points; E_ave: its mean over seeds) "
                      "and the mean over replicas (bar).",
                      plot_replicas(sections, figures_dir / "replicas.png"),
                      "no replica has control or prediction figures")]
    figures += [
        _found("pb_map", "PB map", f"The trained PB of every trial in the plane of its two principal "
               f"components, coloured by surface and marked by σ setting (the paper's PB map; {every}).",
               _side_by_side(run_dir, folders, "evaluate/pb_map.png", "pb_map.png"),
               "the evaluate stage drew no pb_map.png"),
        _found("pb_trajectories", "PB trajectories of online recognition",
               "The PB estimated online from random motion on each surface, over the trained PB map "
               f"({every}).",
               _side_by_side(run_dir, folders, "recognition/pb_trajectories.png", "pb_trajectories.png"),
               "the recognition stage drew no pb_trajectories.png"),
        _found("surface_change", "Change of surface during a run",
               f"The online PB when the surface changes in the middle of a run ({every}).",
               _side_by_side(run_dir, folders, "recognition/surface_change.png", "surface_change.png"),
               "the recognition stage ran no change of surface"),
    ]
    figures.append(_found("estimator_comparison", "Recognising a change of surface: the estimators",
                          "Distance of the online PB to the new surface's trained PB over the change of "
                          "surface, one panel per estimator (paper, encoder, hybrid), one line per seed, "
                          f"with its steps to switch ({every}).",
                          _side_by_side(run_dir, folders, "comparison/comparison.png",
                                        "estimator_comparison.png"),
                          "the comparison stage did not run (comparison.enabled: false)"))
    figures.append(_found("e_ave", "E_ave per task and controller",
                          "Mean of E over the run after the approach (bars) and its spread over seeds "
                          f"(± std); smaller is better ({every}).",
                          _side_by_side(run_dir, folders, "control/e_ave.png", "e_ave.png"),
                          "the control stage drew no e_ave.png"))
    figures += control_figures(run_dir, results, source)
    figures += pb_value_figures(run_dir, sections)
    figures += curved_figures(run_dir, folders, results)
    picture = render.get("picture") if isinstance(render, Mapping) else None
    if render is None:  # one run's results: the render stage's result is among them
        render = results.get("render", {})
        picture = render.get("picture") if isinstance(render, Mapping) else None
    figures.append(_found("arm", "The arm wiping (simulation)",
                          "The simulated myCobot 280 wiping Foam with the Basic input, MuJoCo offscreen.",
                          _copied(run_dir, run_dir / picture, "arm_wiping.png") if picture else None,
                          str(render.get("reason") if isinstance(render, Mapping) else "") or "not rendered"))
    return figures


def curved_figures(run_dir: Path, folders: Sequence[Path], results: Mapping[str, Any]) -> list[Figure]:
    """The curved-surface section's figures: the depth scan of each shape preset (the first replica's)
    and F^ave_z along the fitted surface and the flat plane (one panel per replica)."""
    curved = results.get("curved")
    why = (str(curved.get("reason")) if isinstance(curved, Mapping) and curved.get("reason")
           else "the curved stage did not run")
    surface = curved.get("settings", {}).get("surface", "") if isinstance(curved, Mapping) else ""
    every = "one panel per replica" if len(folders) > 1 else "this run"
    return [
        _found("curved_shapes", "Curved surfaces: the shape presets under the depth camera",
               f"The simulated depth camera's image of each shape preset ({surface}, the first replica's "
               "noise): depth [mm] along the optical axis, looking down from 450 mm, image right = base +y.",
               _copied(run_dir, folders[0] / "curved/shapes.png", "curved_shapes.png"), why),
        _found("curved_wiping", "Curved surfaces: the wiping",
               "F^ave_z over each run on each wiped shape: the Basic input and the MPC (task 1), along the "
               "fitted surface (solid) and along the flat plane (dashed), with the flat sheet's MPC run "
               f"({every}).",
               _side_by_side(run_dir, list(folders), "curved/wiping.png", "curved_wiping.png"), why),
    ]


def pb_value_figures(run_dir: Path, sections: Sequence[Mapping[str, Any]]) -> list[Figure]:
    """Cold start and the unseen surface, every replica drawn (:mod:`ttnpb.experiments.pb_value`)."""
    from ttnpb.experiments.pb_value import plot_cold_start, plot_unseen

    values = [s.get("pb_value") for s in sections]
    values = [v for v in values if isinstance(v, Mapping)]
    cold = [v["cold_start"] for v in values if isinstance(v.get("cold_start"), Mapping)]
    unseen = [v["unseen"] for v in values if isinstance(v.get("unseen"), Mapping)]
    why = next((str(v.get("reason")) for v in values if v.get("reason")),
               "the pb_value stage did not run")
    return [
        _found("cold_start", "Where the PB matters: cold start",
               "The 4-step prediction error on held-out starts against the steps of history the LSTM is "
               "warmed up with (from a zero state), per trained surface: TTNPB with the surface's trained PB "
               "against the no-PB network. Thin lines: each replica; thick: their mean.",
               plot_cold_start(cold, run_dir / FIGURES_DIR / "cold_start.png") if cold else None, why),
        _found("unseen_surface", "Where the PB matters: a surface never trained on",
               "The 4-step prediction error on the second half of a trial on a surface outside the training "
               "set: TTNPB with the PB fitted online on the first half, with p = 0, with the trained PB of "
               "the nearest surface, and persistence. Bars: mean over replicas; points: each replica.",
               plot_unseen(unseen, run_dir / FIGURES_DIR / "unseen_surface.png") if unseen else None, why),
    ]


def plot_replicas(sections: Sequence[Mapping[str, Any]], path: Path) -> Path | None:
    """Each replica's E_ave per task and controller and 4-step errors per surface, as points beside the
    mean over replicas (bars)."""
    from ttnpb.plotting import pyplot, save_figure

    controls = [s.get("control", {}) for s in sections]
    tasks = sorted(k for k in controls[0] if k.startswith("task")) if controls else []
    predictions = [s.get("prediction", {}) for s in sections]
    surfaces = list(predictions[0]) if predictions else []
    panels = len(tasks) + (1 if surfaces else 0)
    if panels == 0:
        return None
    plt = pyplot()
    import numpy as np

    fig, axes = plt.subplots(1, panels, figsize=(3.0 * panels, 2.8), squeeze=False)
    offsets = np.linspace(-0.15, 0.15, len(sections)) if len(sections) > 1 else np.zeros(1)

    def draw(ax: Any, labels: list[str], per_replica: list[list[float | None]], ylabel: str) -> None:
        x = np.arange(len(labels))
        values = np.array([[np.nan if v is None else v for v in row] for row in per_replica], dtype=float)
        ax.bar(x, np.nanmean(values, axis=0), 0.6, color="#c9d8ea", label="mean over replicas")
        for r, row in enumerate(values):
            ax.plot(x + offsets[r], row, "o", markersize=4, label=f"replica {r}")
        ax.set_xticks(x, labels, fontsize=7, rotation=30)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)

    for ax, task in zip(axes[0], tasks, strict=False):
        controllers = [c for c in CONTROLLER_LABELS if c in controls[0][task]]
        draw(ax, [CONTROLLER_LABELS[c] for c in controllers],
             [[control.get(task, {}).get(c, {}).get("mean") for c in controllers] for control in controls],
             "E_ave")
        ax.set_title(task, fontsize=9)
    if surfaces:
        ax = axes[0][-1]
        labels = [f"{s}\n{net}" for s in surfaces for net in ("TTNPB", "no PB")]
        draw(ax, labels, [[p.get(s, {}).get(key) for s in surfaces for key in ("ttnpb_4step", "no_pb_4step")]
                          for p in predictions], "4-step RMSE [sensor unit]")
        ax.set_title("prediction", fontsize=9)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def _task_keys(results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    control = results.get("control", {})
    return [k for k in control if k.startswith("task")] if isinstance(control, Mapping) else []


def control_figures(run_dir: Path, results: Mapping[str, Mapping[str, Any]],
                    source: Path | None = None) -> list[Figure]:
    """The control input over time per task and the taxel heat maps of a Basic and a Correct run (the
    first seed of the replica whose stage folders are under ``source``, default ``run_dir``)."""
    source = source or run_dir
    figures = []
    for task in _task_keys(results):
        figures.append(_found(f"{task}_input", f"{task}: the most important input over time",
                              "f_ref_z for task 1, τ_ref_roll for tasks 2 and 3 (the first seed of each "
                              "controller), as the paper plots them.",
                              _copied(run_dir, source / f"control/{task}_input.png", f"{task}_input.png"),
                              f"the control stage drew no {task}_input.png"))
    runs = source / "control" / "runs"
    settings = results.get("control", {}).get("settings", {})
    seed = int(settings.get("first_seed", 0)) if isinstance(settings, Mapping) else 0
    pairs = [(t, runs / f"{t}_basic_seed{seed}.npz", runs / f"{t}_correct_seed{seed}.npz")
             for t in _task_keys(results)]
    pairs = [p for p in pairs if p[1].is_file() and p[2].is_file()]
    heat = plot_taxel_heatmaps(pairs, run_dir / FIGURES_DIR / "taxel_heatmaps.png") if pairs else None
    figures.append(_found("taxel_heatmaps", "Taxel forces: Basic and Correct",
                          "Mean force per taxel after the approach, on the 4 x 6 pad (line 0 is the left "
                          "line, column 0 the front), of the first seed of Basic and of Correct: F_z for "
                          "tasks 1 and 3, F_y for task 2. One colour scale per task.",
                          heat, "the control stage kept no Basic and Correct run logs"))
    return figures


def plot_taxel_heatmaps(pairs: Sequence[tuple[str, Path, Path]], path: Path) -> Path:
    """One row per task: the mean taxel force of a Basic and of a Correct run as 4 x 6 heat maps.

    ``pairs``: (task key, Basic run .npz, Correct run .npz), logs written by
    :meth:`ttnpb.experiments.control.ControlRun.save` (``forces`` (T, 24, 3), ``attrs`` JSON).
    """
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    import numpy as np

    from ttnpb.sensor.layout import as_grid

    fig, axes = plt.subplots(len(pairs), 2, figsize=(7.2, 2.5 * len(pairs)), squeeze=False,
                             constrained_layout=True)
    for row, (task, *logs) in enumerate(pairs):
        axis = 1 if task == "task2" else 2  # F_y for the shear task, F_z otherwise
        grids, titles = [], []
        for log in logs:
            with np.load(log) as data:
                attrs = json.loads(str(data["attrs"]))
                forces = np.asarray(data["forces"])  # (T, 24, 3)
            warmup = int(attrs.get("warmup", 0))
            warmup = warmup if len(forces) > warmup else 0
            grids.append(as_grid(forces[warmup:, :, axis].mean(axis=0)))  # (4, 6)
            label = CONTROLLER_LABELS.get(attrs.get("controller"), attrs.get("controller"))
            titles.append(f"{task} {label}: mean F{'xyz'[axis]} "
                          f"(E_ave {attrs.get('e_ave', float('nan')):.3g})")
        limit = max(float(np.abs(g).max()) for g in grids) or 1.0
        low = -limit if axis == 1 else min(0.0, min(float(g.min()) for g in grids))
        for col, (grid, title) in enumerate(zip(grids, titles, strict=True)):
            ax = axes[row][col]
            image = ax.imshow(grid, cmap="coolwarm" if axis == 1 else "viridis", vmin=low, vmax=limit)
            ax.set_title(title, fontsize=8)
            ax.set_xticks(range(grid.shape[1]))
            ax.set_yticks(range(grid.shape[0]))
            ax.set_xlabel("column (0 = front)", fontsize=7)
            ax.set_ylabel("line (0 = left)", fontsize=7)
            ax.tick_params(labelsize=7)
        fig.colorbar(image, ax=list(axes[row]), shrink=0.85, label="sensor unit")
    return save_figure(fig, path, dpi=110)


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="Write a run's results as a Markdown page "
                                     "(docs/results.md), or with --same-as, say whether two runs gave the "
                                     "same figures")
    parser.add_argument("metrics", type=Path, help="the run's metrics.json")
    output = parser.add_mutually_exclusive_group(required=True)
    output.add_argument("--out", type=Path, help="the Markdown file to write")
    output.add_argument("--same-as", type=Path, metavar="OTHER", help="another run's metrics.json: list "
                        f"where the two differ, {', '.join(RUN_FACTS)} aside; exit 1 if anywhere")
    parser.add_argument("--command", default="make demo", help="the command that made the run")
    arguments = parser.parse_args()
    try:
        if arguments.same_as is not None:
            first, second = load_metrics(arguments.metrics), load_metrics(arguments.same_as)
            differences = metrics_differences(first, second)
            for line in differences[:50]:
                print(line)
            note = machines_differ(first, second)
            if note:
                print(f"note: {note}")
            print(f"{arguments.metrics} and {arguments.same_as}: "
                  + (f"{len(differences)} difference(s)" if differences else "the same to the last digit")
                  + f" ({', '.join(RUN_FACTS)} aside)")
            raise SystemExit(1 if differences else 0)
        print(write_results_doc(arguments.metrics, arguments.out, arguments.command))
    except ReportError as err:
        raise SystemExit(f"error: {err}") from None

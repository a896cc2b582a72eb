"""The paper's claims judged over independent replicas, with their spread.

Each replica's figures are judged by the claim's own rule (:func:`ttnpb.experiments.report.paper_claims`,
unchanged). Over the K replicas:

- a claim *holds in k of K* when its rule holds in k replicas; it holds over the replicas only when
  k is a majority (k > K / 2);
- a claim that compares controllers (Correct against Basic and Wrong; Adaptive against Correct and
  Basic) must also show its difference beyond the spread: for each comparison of the rule, the
  differences of the paired runs (same replica, same seed: the same start, the same random stream) are
  pooled over replicas x seeds, and the 95% paired bootstrap confidence interval of their mean
  (percentile method, :func:`scipy.stats.bootstrap`, a fixed random stream so a run repeats) must lie
  above 0. The differences carry the claim's own margin: "Correct below Basic by more than 1%" becomes
  d = 0.99 E_ave(Basic) - E_ave(Correct) > 0. With fewer than 2 pairs the spread cannot be measured
  and such a claim is "not checked".
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

CONFIDENCE = 0.95  # of the paired bootstrap interval
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 0  # the bootstrap's own random stream: the same figures give the same interval
MIN_PAIRS = 2  # fewer paired runs cannot show a spread

SPREAD_RULE = (
    "Each claim is judged in each replica by its own rule; it holds when it holds in a majority of the "
    "replicas (k > K/2). A comparison of controllers also needs its difference beyond the spread: the "
    "paired differences (same replica and seed; the claim's margin included, e.g. 0.99 E_ave(Basic) - "
    f"E_ave(Correct)) over replicas x seeds must have a {CONFIDENCE:.0%} paired bootstrap confidence "
    "interval of their mean above 0 (percentile method); with fewer than "
    f"{MIN_PAIRS} pairs such a claim is not checked.")


def paired_interval(differences: Sequence[float], confidence: float = CONFIDENCE,
                    resamples: int = BOOTSTRAP_RESAMPLES,
                    seed: int = BOOTSTRAP_SEED) -> tuple[float, float] | None:
    """The bootstrap confidence interval (percentile) of the mean of paired differences; None with fewer
    than :data:`MIN_PAIRS` of them."""
    from scipy.stats import bootstrap

    values = np.asarray([float(d) for d in differences], dtype=np.float64)
    if values.size < MIN_PAIRS or not np.isfinite(values).all():
        return None
    if np.all(values == values[0]):  # no spread at all: the interval is the value itself
        return float(values[0]), float(values[0])
    with warnings.catch_warnings():  # a few pairs make a coarse resampling distribution; that is the point
        warnings.simplefilter("ignore")
        result = bootstrap((values,), np.mean, confidence_level=confidence, n_resamples=resamples,
                           method="percentile", random_state=np.random.default_rng(seed))
    interval = result.confidence_interval
    return float(interval.low), float(interval.high)


@dataclass(frozen=True)
class PairedComparison:
    """One comparison of a claim's rule over replicas x seeds: ``differences`` > 0 means it goes the
    claim's way."""

    label: str  # e.g. "task1: 0.99 Basic - Correct"
    differences: tuple[float, ...]  # one per (replica, seed) pair [E_ave]
    interval: tuple[float, float] | None  # CONFIDENCE bootstrap interval of the mean difference

    @property
    def mean(self) -> float:
        return float(np.mean(self.differences)) if self.differences else math.nan

    @property
    def beyond_spread(self) -> bool | None:
        return None if self.interval is None else bool(self.interval[0] > 0.0)

    def as_dict(self) -> dict[str, Any]:
        return {"label": self.label, "mean_difference": self.mean, "pairs": len(self.differences),
                "interval": list(self.interval) if self.interval else None,
                "confidence": CONFIDENCE, "beyond_spread": self.beyond_spread,
                "differences": list(self.differences)}


@dataclass(frozen=True)
class ReplicaVerdict:
    replica: int
    measured: str
    holds: bool | None

    def as_dict(self) -> dict[str, Any]:
        return {"replica": self.replica, "measured": self.measured, "holds": self.holds}


@dataclass(frozen=True)
class ReplicatedClaim:
    """A claim over K replicas: each replica's verdict, and the verdict over them."""

    key: str
    topic: str
    paper: str
    rule: str  # the claim's own rule (per replica)
    per_replica: tuple[ReplicaVerdict, ...]
    comparisons: tuple[PairedComparison, ...] = field(default=())
    is_comparison: bool = False

    @property
    def replicas(self) -> int:
        return len(self.per_replica)

    @property
    def holds_in(self) -> int:
        return sum(1 for v in self.per_replica if v.holds is True)

    @property
    def majority(self) -> bool:
        return self.holds_in > self.replicas / 2

    @property
    def holds(self) -> bool | None:
        if all(v.holds is None for v in self.per_replica):
            return None
        if not self.majority:
            return False
        if not self.is_comparison:
            return True
        beyond = [c.beyond_spread for c in self.comparisons]
        if not beyond or any(b is None for b in beyond):
            return None  # the spread cannot be measured
        return all(beyond)

    @property
    def measured(self) -> str:
        unchecked = sum(1 for v in self.per_replica if v.holds is None)
        text = f"holds in {self.holds_in} of {self.replicas} replicas" + (
            f" ({unchecked} could not check it)" if unchecked else "")
        if self.is_comparison:
            parts = []
            for c in self.comparisons:
                spread = (f"{CONFIDENCE:.0%} CI [{c.interval[0]:.4g}, {c.interval[1]:.4g}]" if c.interval
                          else f"spread not measurable ({len(c.differences)} pair)")
                parts.append(f"{c.label}: mean {c.mean:.4g}, {spread}")
            text += "; " + "; ".join(parts) if parts else "; no paired runs"
        if self.replicas == 1:
            text += f" (one replica: {self.per_replica[0].measured})"
        return text

    @property
    def full_rule(self) -> str:
        over = ("holds in a majority of replicas and every paired difference's "
                f"{CONFIDENCE:.0%} bootstrap interval lies above 0") if self.is_comparison else \
            "holds in a majority of replicas"
        return f"per replica: {self.rule}; over replicas: {over}"

    def as_dict(self) -> dict[str, Any]:
        return {"key": self.key, "topic": self.topic, "paper": self.paper, "measured": self.measured,
                "holds": self.holds, "holds_in": self.holds_in, "replicas": self.replicas,
                "rule": self.full_rule, "per_replica": [v.as_dict() for v in self.per_replica],
                "comparisons": [c.as_dict() for c in self.comparisons]}


E_AVE = "per_seed"  # the control table's per-run E_ave, what the claims judge
L_AVE = "loss_per_seed"  # the per-run mean of the task's loss on the measured forces (a diagnosis)
E_MEDIAN = "median_per_seed"  # the per-run E of the median frame (a diagnosis)


def _per_seed(control: Mapping[str, Any], task: str, controller: str, figure: str = E_AVE
              ) -> list[float] | None:
    entry = control.get(task, {}).get(controller) if isinstance(control.get(task), Mapping) else None
    values = entry.get(figure) if isinstance(entry, Mapping) else None
    return [float(v) for v in values] if isinstance(values, list) else None


def _pooled(controls: Sequence[Mapping[str, Any]], task: str, better: str, worse: str,
            worse_scale: float, figure: str = E_AVE) -> list[float] | None:
    """worse_scale * E(worse) - E(better) over replicas x seeds (paired by replica and seed); ``figure``
    the per-run figure compared (:data:`E_AVE` or :data:`L_AVE`)."""
    out: list[float] = []
    for control in controls:
        a, b = _per_seed(control, task, better, figure), _per_seed(control, task, worse, figure)
        if a is None or b is None or len(a) != len(b):
            return None
        out.extend(worse_scale * y - x for x, y in zip(a, b, strict=True))
    return out


def comparisons_for(key: str, controls: Sequence[Mapping[str, Any]], clear_margin: float,
                    adaptive_margin: float, figure: str = E_AVE) -> tuple[PairedComparison, ...] | None:
    """The paired comparisons of a controller claim (None: ``key`` is not one), with the claim's margins:
    ``clear_margin`` (relative difference below which two controllers count as equal) and
    ``adaptive_margin`` (how far above Correct's E_ave Adaptive's may lie). ``figure``: what is compared,
    E_ave (the claim) or L_ave (:data:`L_AVE`, the same comparison on the task's measured loss)."""
    specs: list[tuple[str, str, str, str, float]] = []  # (label, task, better, worse, scale)
    if key.startswith("control_task"):
        task = key.removeprefix("control_")
        for other in ("basic", "wrong"):
            specs.append((f"{task}: {1 - clear_margin:g} {other.capitalize()} - Correct", task,
                          "correct", other, 1.0 - clear_margin))
    elif key == "adaptive":
        tasks = sorted({t for c in controls for t in c if t.startswith("task")})
        for task in tasks:
            specs.append((f"{task}: {1 + adaptive_margin:g} Correct - Adaptive", task, "adaptive", "correct",
                          1.0 + adaptive_margin))
            specs.append((f"{task}: {1 - clear_margin:g} Basic - Adaptive", task, "adaptive", "basic",
                          1.0 - clear_margin))
    else:
        return None
    out = []
    for label, task, better, worse, scale in specs:
        differences = _pooled(controls, task, better, worse, scale, figure)
        if differences is None:
            continue
        out.append(PairedComparison(label, tuple(differences), paired_interval(differences)))
    return tuple(out)


def judge_over_replicas(per_replica_claims: Sequence[Sequence[Any]], controls: Sequence[Mapping[str, Any]],
                        clear_margin: float, adaptive_margin: float) -> list[ReplicatedClaim]:
    """Every claim that some replica judged, in the first replica's order, over all replicas.

    ``per_replica_claims``: each replica's :class:`ttnpb.experiments.report.Claim` list;
    ``controls``: each replica's control results (``task<k>.<controller>.per_seed``); the margins are the
    claims' own (:func:`comparisons_for`).
    A replica that could not judge a claim counts as "not checked" for it."""
    order: list[str] = []
    by_key: list[dict[str, Any]] = []
    for claims in per_replica_claims:
        by_key.append({c.key: c for c in claims})
        order.extend(c.key for c in claims if c.key not in order)
    judged = []
    for key in order:
        first = next(claims[key] for claims in by_key if key in claims)
        verdicts = tuple(ReplicaVerdict(r, claims[key].measured, claims[key].holds) if key in claims
                         else ReplicaVerdict(r, "not judged in this replica", None)
                         for r, claims in enumerate(by_key))
        comparisons = comparisons_for(key, controls, clear_margin, adaptive_margin)
        judged.append(ReplicatedClaim(key, first.topic, first.paper, first.rule, verdicts,
                                      comparisons or (), is_comparison=comparisons is not None))
    return judged

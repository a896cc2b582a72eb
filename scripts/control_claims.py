"""Judge the control claims of several control studies, one study per trained model, as the report judges
its replicas.

    python scripts/control_claims.py STUDY [STUDY ...]

Each STUDY is the ``control.json`` of a control study (or the folder holding it): ``ttnpb control --study``,
or a reproduction's ``replica<r>/control``. A reproduction judges each claim on each replica's first
trained TTNPB only; running the same study with the models of the ``seeds`` stage (the same data, other
training seeds) and judging them here says whether a verdict is a draw of that one training seed:

    ttnpb control --study --model runs/demo/replica0/seeds/ttnpb_seed1.pt --surface foam \\
        --wrong-surface desk --tasks 1,2,3 --controllers basic,correct,wrong --seeds 3 --seed 0 \\
        --steps 150 --warmup 20 --workers 2 --out runs/control_seed1

(``--seed 3r`` for replica r: the experiments' seeds of that replica). For every controller claim that the
studies can judge (tasks 1–3: Correct has the smallest E_ave; Adaptive close to Correct, where the studies
ran Adaptive) it prints each study's verdict under the report's per-replica rule
(:func:`ttnpb.experiments.report.paper_claims`), then the verdict over the studies under the report's rule
over replicas (:func:`ttnpb.experiments.verdicts.judge_over_replicas`: a majority, and every paired
difference's bootstrap interval over studies x seeds above 0). Studies of the same replica's data share
their experiments' seeds, so their pairs are not independent draws of the sensor noise; the interval is
indicative.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ttnpb.experiments.report import ADAPTIVE_MARGIN, CLEAR_MARGIN, paper_claims
from ttnpb.experiments.verdicts import judge_over_replicas


def read_study(path: Path) -> dict[str, Any]:
    """The control results of a study: ``path`` is its control.json or the folder holding it."""
    file = path / "control.json" if path.is_dir() else path
    try:
        control = json.loads(file.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{file}: cannot read a control study ({error})") from None
    if not isinstance(control, dict) or not any(k.startswith("task") for k in control):
        raise ValueError(f"{file}: not a control study's results (no task<k> entry)")
    for task, runs in control.items():
        if not task.startswith("task"):
            continue
        if not isinstance(runs, dict):
            raise ValueError(f"{file}: {task}: expected each controller's results")
        for controller, entry in runs.items():
            per_seed = entry.get("per_seed") if isinstance(entry, dict) else None
            if not (isinstance(per_seed, list) and per_seed and isinstance(entry.get("mean"), (int, float))
                    and all(isinstance(v, (int, float)) for v in per_seed)):
                raise ValueError(f"{file}: {task}.{controller}: expected a mean and a per_seed list of E_ave")
    return control


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("studies", nargs="+", type=Path, help="control.json files or their folders")
    args = parser.parse_args(argv)
    try:
        controls = [read_study(path) for path in args.studies]
    except ValueError as error:
        parser.error(str(error))
    per_study = [[c for c in paper_claims({"control": control}) if c.key.startswith(("control_", "adaptive"))]
                 for control in controls]
    judged = judge_over_replicas(per_study, controls, CLEAR_MARGIN, ADAPTIVE_MARGIN)
    if not judged:
        parser.error("the studies hold no controller claim to judge (tasks 1-3 need Basic, Correct and "
                     "Wrong; Adaptive's claim needs Adaptive too)")
    for claim in judged:
        verdict = {True: "holds", False: "does not hold", None: "cannot say"}[claim.holds]
        print(f"{claim.paper}: {verdict} (holds in {claim.holds_in} of {claim.replicas} studies)")
        for path, study in zip(args.studies, claim.per_replica, strict=True):
            mark = {True: "holds", False: "does not hold", None: "not judged"}[study.holds]
            print(f"  {path}: {mark}: {study.measured}")
        for comparison in claim.comparisons:
            low, high = comparison.interval if comparison.interval else (float("nan"), float("nan"))
            print(f"  {comparison.label}: mean {comparison.mean:.4g}, 95% CI [{low:.4g}, {high:.4g}] over "
                  f"{len(comparison.differences)} pairs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

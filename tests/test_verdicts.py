"""Claims over replicas: "holds in k of K", the majority, and the paired bootstrap interval that a
comparison of controllers must clear; metrics.json's per-replica figures and verdicts."""

from __future__ import annotations

import pytest

from ttnpb.experiments.report import build_metrics, validate_metrics
from ttnpb.experiments.verdicts import MIN_PAIRS, SPREAD_RULE, paired_interval

SURFACES = ["desk", "foam", "plastic", "paper", "cardboard"]
CONTROLLERS = ["basic", "correct", "wrong", "adaptive"]
STAGES = ["replicas", "render", "report"]


def _config():
    return {"preset": "test", "collect": {"surfaces": SURFACES},
            "recognition": {"surfaces": ["desk", "foam", "thin_cardboard"]},
            "control": {"tasks": [1, 2, 3], "controllers": CONTROLLERS}}


def _runs(values):
    return {"mean": sum(values) / len(values), "std": 0.0, "per_seed": list(values)}


def _replica(index, correct, basic=(3.0, 3.1, 2.9), wrong=(2.0, 2.1, 1.9), nn=1.0):
    """One replica's stage results; ``correct`` are Correct's E_ave per seed on every task."""
    control = {f"task{k}": {"basic": _runs(basic), "correct": _runs(correct), "wrong": _runs(wrong),
                            "adaptive": _runs([1.02 * v for v in correct])} for k in (1, 2, 3)}
    results = {
        "evaluate": {
            "prediction": {s: {"ttnpb_4step": 2.0, "no_pb_4step": 3.0, "persistence_4step": 4.0}
                           for s in SURFACES},
            "pb_map": {"nn_same_surface": nn, "silhouette": 0.7,
                       "pc1_order": ["desk", "paper", "cardboard", "plastic", "foam"],
                       "pc2_order": ["desk", "plastic", "paper", "foam", "cardboard"],
                       "pc2_softness_spearman": -0.9},
        },
        "recognition": {"desk": {"correct_fraction": 1.0, "nearest": "desk"},
                        "foam": {"correct_fraction": 0.8, "nearest": "foam"},
                        "thin_cardboard": {"correct_fraction": None, "trained": False,
                                           "nearest": "cardboard"}},
        "control": control,
    }
    return {"replica": index, "folder": f"replica{index}", "seeds": {"collect": index}, "results": results}


def _metrics(replicas):
    return build_metrics(_config(), replicas, {s: 1.0 for s in STAGES}, 100.0, STAGES)


def _claim(metrics, key):
    return next(c for c in metrics["claims"] if c["key"] == key)


def test_paired_interval_needs_pairs_and_follows_the_differences():
    assert paired_interval([1.0] * (MIN_PAIRS - 1)) is None
    assert paired_interval([0.5, 0.5, 0.5]) == (0.5, 0.5)
    low, high = paired_interval([1.0, 1.2, 0.9, 1.1, 1.05])
    assert 0.9 <= low < high <= 1.2
    low, _ = paired_interval([1.0, -1.1, 0.9, -1.0, 1.2])
    assert low < 0
    assert paired_interval([1.0, 1.2, 0.9]) == paired_interval([1.0, 1.2, 0.9])  # a fixed random stream


def test_a_claim_holding_in_every_replica_beyond_the_spread_holds():
    metrics = _metrics([_replica(r, correct=(1.0, 1.1, 0.9)) for r in range(3)])
    validate_metrics(metrics)
    task1 = _claim(metrics, "control_task1")
    assert task1["holds"] is True and task1["holds_in"] == 3 and task1["replicas"] == 3
    assert [v["holds"] for v in task1["per_replica"]] == [True, True, True]
    assert all(c["beyond_spread"] and c["pairs"] == 9 for c in task1["comparisons"])
    assert "holds in 3 of 3 replicas" in task1["measured"] and "bootstrap" in task1["rule"]
    assert metrics["replicas"] == 3 and len(metrics["per_replica"]) == 3
    assert metrics["spread_rule"] == SPREAD_RULE


def test_a_large_mean_difference_with_opposite_signs_across_replicas_does_not_hold():
    # replica 0: Correct far better than Basic and Wrong; replicas 1 and 2: Correct a little worse.
    # The mean over replicas favours Correct by a wide margin, but the claim holds in 1 of 3.
    replicas = [_replica(0, correct=(0.01, 0.01, 0.01), basic=(30.0, 30.0, 30.0), wrong=(30.0, 30.0, 30.0)),
                _replica(1, correct=(2.2, 2.2, 2.2)), _replica(2, correct=(2.2, 2.2, 2.2))]
    metrics = _metrics(replicas)
    task1 = _claim(metrics, "control_task1")
    pooled = metrics["control"]["task1"]
    assert pooled["correct"]["mean"] < 0.2 * pooled["basic"]["mean"]  # the mean alone says "holds"
    assert task1["holds_in"] == 1 and task1["holds"] is False
    assert [v["holds"] for v in task1["per_replica"]] == [True, False, False]


def test_a_majority_within_the_spread_does_not_hold():
    # Correct wins on the mean in 2 of 3 replicas, but its seeds scatter across Wrong's: the paired
    # differences' interval includes 0
    replicas = [_replica(r, correct=(0.5, 3.4, 1.4), wrong=(2.0, 2.0, 2.0)) for r in range(2)]
    replicas.append(_replica(2, correct=(2.5, 2.6, 2.4)))
    task1 = _claim(_metrics(replicas), "control_task1")
    assert task1["holds_in"] == 2 and task1["holds"] is False
    vs_wrong = next(c for c in task1["comparisons"] if "Wrong" in c["label"])
    assert vs_wrong["beyond_spread"] is False and vs_wrong["interval"][0] < 0 < vs_wrong["interval"][1]


def test_claims_without_a_comparison_need_a_majority_of_replicas():
    replicas = [_replica(0, correct=(1.0, 1.0, 1.0)), _replica(1, correct=(1.0, 1.0, 1.0), nn=0.2),
                _replica(2, correct=(1.0, 1.0, 1.0), nn=0.2)]
    sigma = _claim(_metrics(replicas), "pb_map_sigma_pairs")
    assert sigma["holds_in"] == 1 and sigma["holds"] is False
    two_of_three = [replicas[0], replicas[0], replicas[1]]
    assert _claim(_metrics(two_of_three), "pb_map_sigma_pairs")["holds"] is True


def test_one_seed_in_one_replica_cannot_show_a_spread():
    metrics = _metrics([_replica(0, correct=(1.0,), basic=(3.0,), wrong=(2.0,))])
    task1 = _claim(metrics, "control_task1")
    assert task1["holds_in"] == 1 and task1["holds"] is None and "spread not measurable" in task1["measured"]


def test_figures_over_replicas_are_means_and_each_replica_keeps_its_own():
    replicas = [_replica(r, correct=(1.0, 1.0, 1.0), nn=v) for r, v in enumerate((1.0, 0.8, 0.9))]
    metrics = _metrics(replicas)
    assert metrics["pb_map"]["nn_same_surface"] == pytest.approx(0.9)
    assert [r["pb_map"]["nn_same_surface"] for r in metrics["per_replica"]] == [1.0, 0.8, 0.9]
    assert metrics["control"]["task2"]["basic"]["per_seed"] == [3.0, 3.1, 2.9] * 3
    assert metrics["recognition"]["thin_cardboard"]["nearest"] == "cardboard"
    del metrics["per_replica"][2]
    with pytest.raises(Exception, match="per_replica"):
        validate_metrics(metrics)


def _with_losses(replica, correct_loss, basic_loss=(0.70, 0.72, 0.71), f_ref_correct=130.0):
    """``replica`` with L_ave per seed (the task's loss on the measured forces) and mean inputs on task 2."""
    task2 = replica["results"]["control"]["task2"]
    for controller, losses, f_ref in (("correct", correct_loss, f_ref_correct),
                                      ("basic", basic_loss, 200.0), ("wrong", basic_loss, 260.0),
                                      ("adaptive", correct_loss, f_ref_correct)):
        task2[controller] = {**task2[controller], "loss_per_seed": list(losses),
                             "median_per_seed": [10 * v for v in losses],
                             "loss_mean": sum(losses) / len(losses), "loss_std": 0.0,
                             "input_per_seed": [[0.0, 0.0, f_ref]] * len(losses)}
    return replica


def test_the_measured_loss_is_pooled_over_replicas_like_e_ave():
    replicas = [_with_losses(_replica(r, correct=(1.0, 1.1, 0.9)), correct_loss=(0.2 + r, 0.3, 0.25))
                for r in range(2)]
    runs = _metrics(replicas)["control"]["task2"]["correct"]
    assert runs["loss_per_seed"] == [0.2, 0.3, 0.25, 1.2, 0.3, 0.25]
    assert runs["loss_per_replica_mean"] == pytest.approx([0.25, 0.5833333])
    assert runs["loss_mean"] == pytest.approx(sum(runs["loss_per_seed"]) / 6)
    assert len(runs["input_per_seed"]) == 6 and len(runs["median_per_seed"]) == 6
    validate_metrics(_metrics(replicas))


def test_a_failing_claim_reports_what_its_measured_loss_says():
    from ttnpb.experiments.report import _task_loss_diagnosis

    # task 2: E_ave of Correct above Basic with opposite signs over replicas (fails), while on the loss
    # it minimises Correct is far below Basic in every pair
    e_ave = [(2.0, 2.1, 1.9), (3.5, 3.6, 3.4), (3.4, 3.5, 3.6)]  # Correct's E_ave per replica and seed
    loss = [(0.26, 0.28, 0.27), (0.27, 0.29, 0.26), (0.25, 0.27, 0.28)]  # Correct's L_ave
    replicas = [_with_losses(_replica(r, correct=e_ave[r], wrong=(5.0, 5.1, 4.9)), correct_loss=loss[r])
                for r in range(3)]
    metrics = _metrics(replicas)
    assert _claim(metrics, "control_task2")["holds"] is False
    text = _task_loss_diagnosis("control_task2", metrics)
    assert "task2: 0.99 Basic - Correct" in text and "the claim's way, beyond the spread" in text
    assert "Correct 130 / 130 / 130" in text and "Basic 200 / 200 / 200" in text
    assert "on each run's median frame of E, 9 of 9 pairs go the claim's way" in text
    assert "Wrong - Correct" not in text  # Correct beats Wrong on E_ave beyond the spread: not a failure
    # a claim that holds needs no diagnosis, and a run without the loss figures gives none
    assert _task_loss_diagnosis("control_task1", metrics) == ""
    plain = _metrics([_replica(r, correct=(3.5, 3.6, 3.4)) for r in range(3)])
    assert _task_loss_diagnosis("control_task2", plain) == ""

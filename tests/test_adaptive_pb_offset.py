"""scripts/adaptive_pb_offset.py: Adaptive's gap to Correct, split into where its PB sits and how it moves,
by control runs with the PB held fixed; on a small model and short runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from repo_scripts import load_script
from ttnpb.experiments.control import run_control
from ttnpb.model.checkpoint import TrainedModel, TrialInfo, load_model, save_model
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.training import TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))
STEPS = 23  # the 20-step warm-up, then 3 steps that E_ave reads


def _replica(root, seeds=(0,)):
    """A replica folder: a small model and its control stage's task-2 logs (Adaptive, Correct) on Foam."""
    torch.manual_seed(0)
    trials = [TrialInfo("trial_000", "desk", (10.0, 30.0)), TrialInfo("trial_001", "foam", (3.0, 10.0))]
    model = TrainedModel(network=TTNPB(SMALL).eval(), pbs=torch.tensor([[0.1, 0.2], [-0.3, 0.4]]),
                         trials=trials, config=TrainConfig(network=SMALL))
    path = save_model(model, root / "model" / "ttnpb.pt")
    model = load_model(path)
    for seed in seeds:
        for controller, spec in (("adaptive", "online"), ("correct", "correct")):
            run = run_control(model, "foam", 2, spec, steps=STEPS, seed=seed)
            run.save(root / "control" / "runs" / f"task2_{controller}_seed{seed}.npz")
    return model


def test_fixed_pb_runs_reproduce_correct_and_place_adaptives_pb(tmp_path, capsys):
    model = _replica(tmp_path / "run" / "replica0")
    out, figure = tmp_path / "offset.json", tmp_path / "offset.png"
    script = load_script("scripts/adaptive_pb_offset.py")
    assert script.main([str(tmp_path / "run"), "--jitter", "0.05", "--directions", "3", "--json", str(out),
                        "--figure", str(figure)]) == 0
    (row,) = json.loads(out.read_text())["replica0"]
    with np.load(tmp_path / "run" / "replica0" / "control" / "runs" / "task2_adaptive_seed0.npz") as log:
        adaptive_pbs = log["pbs"]
    foam = model.pb_for_surface("foam")
    # the rerun with the trained PB is Correct's logged run, to round-off
    assert row["correct_rerun"] == pytest.approx(row["correct"], rel=1e-9)
    mean = adaptive_pbs[20:].mean(axis=0)
    np.testing.assert_allclose(row["adaptive_mean_pb"], mean, rtol=1e-12)
    assert row["adaptive_mean_pb_distance"] == pytest.approx(float(np.linalg.norm(mean - foam)))
    # the fixed-PB run at Adaptive's mean is a run with that PB: the same as one made here
    held = run_control(model, "foam", 2, f"{float(mean[0])!r},{float(mean[1])!r}", steps=STEPS, seed=0)
    assert row["fixed_at_adaptive_mean"] == pytest.approx(held.e_ave, rel=1e-12)
    assert len(row["jittered"]) == 3 and all(np.isfinite(row["jittered"]))
    # each moved run's E_ave, median frame and L_ave are those of a run with that PB made here
    moved = foam + 0.05 * np.array([np.cos(2 * np.pi / 3), np.sin(2 * np.pi / 3)])
    again = run_control(model, "foam", 2, f"{float(moved[0])!r},{float(moved[1])!r}", steps=STEPS, seed=0)
    assert [row["jittered"][1], row["jittered_median"][1], row["jittered_loss"][1]] == pytest.approx(
        [again.e_ave, again.e_median, again.loss_ave], rel=1e-12)
    assert row["jittered_input"][1] == pytest.approx(again.input_ave, rel=1e-12)
    correct = run_control(model, "foam", 2, "correct", steps=STEPS, seed=0)
    assert [row["correct_median"], row["correct_loss"], *row["correct_input"]] == pytest.approx(
        [correct.e_median, correct.loss_ave, *correct.input_ave], rel=1e-9)
    assert np.isfinite(row["fit_to_correct_log_distance"]) and figure.stat().st_size > 0
    assert "RERUN DIFFERS" not in capsys.readouterr().out
    # each finished unit was logged: a rerun (an interrupted one, or this) runs none of them again
    assert len((tmp_path / "offset.units.jsonl").read_text().splitlines()) == 1

    def not_again(*args, **kwargs):
        raise AssertionError("a logged unit ran again")

    script.seed_figures = not_again
    arguments = [str(tmp_path / "run"), "--jitter", "0.05", "--directions", "3", "--json", str(out)]
    assert script.main(arguments) == 0
    assert json.loads(out.read_text())["replica0"] == [row]


def test_a_folder_without_control_logs_fails_with_one_line(tmp_path, capsys):
    script = load_script("scripts/adaptive_pb_offset.py")
    (tmp_path / "replica0").mkdir()
    assert script.main([str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("adaptive_pb_offset:") and "expected model/ttnpb.pt and control/runs" in err
    assert "\n" not in err
    assert script.main([str(tmp_path), "--jitter", "-1"]) == 2
    assert "--jitter -1.0" in capsys.readouterr().err


def test_the_press_force_summary_measures_how_much_of_e_ave_the_settled_force_explains():
    script = load_script("scripts/adaptive_pb_offset.py")
    force = np.array([100.0, 150.0, 200.0, 250.0])

    def row(e_ave):
        return {"correct": 0.04, "correct_median": 0.02, "correct_loss": 0.5, "correct_input": [0, 0, 160.0],
                "jittered": list(e_ave), "jittered_median": [0.02] * 4, "jittered_loss": [0.5, 1.0, 0.5, 0.5],
                "jittered_input": [[0.0, 0.0, f] for f in force]}

    exact = row(0.04 + 1e-6 * (force - 160.0) ** 2)  # E_ave a quadratic in the force: all of it explained
    lines = script.press_force_summary({"replica0": [exact]})
    assert lines[0].startswith("replica0: moved runs' mean f_ref_z 100–250 (Correct 160); over Correct's:")
    assert lines[0].endswith("median frame 1.00–1.00, L_ave 1.00–2.00")
    assert lines[-1].startswith("a quadratic in the mean f_ref_z accounts for 1.00 of")
    alternating = row([0.04, 0.05, 0.04, 0.05])  # no quadratic follows a zigzag: part of it unexplained
    share = float(script.press_force_summary({"replica0": [alternating]})[-1].split()[8])
    assert 0.0 < share < 1.0

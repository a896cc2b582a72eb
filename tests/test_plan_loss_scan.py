"""scripts/plan_loss_scan.py: the planner's loss along one input during its own fixed-PB runs; on a small
model and short runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from repo_scripts import load_script
from ttnpb.config import InputRange
from ttnpb.experiments.control import run_control
from ttnpb.model.checkpoint import TrainedModel, TrialInfo, load_model, save_model
from ttnpb.model.network import TTNPB, NetworkConfig
from ttnpb.model.training import TrainConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = NetworkConfig(encoder_units=(48, 32, 24), lstm_units=24, decoder_units=(24, 32, 48))


@pytest.fixture
def model_file(tmp_path):
    torch.manual_seed(0)
    trials = [TrialInfo("trial_000", "desk", (10.0, 30.0)), TrialInfo("trial_001", "foam", (3.0, 10.0))]
    model = TrainedModel(network=TTNPB(SMALL).eval(), pbs=torch.tensor([[0.1, 0.2], [-0.3, 0.4]]),
                         trials=trials, config=TrainConfig(network=SMALL))
    return save_model(model, tmp_path / "ttnpb.pt")


def test_local_minima_are_interior_points_below_both_neighbours():
    script = load_script("scripts/plan_loss_scan.py")
    grid = np.arange(7.0)
    assert script.local_minima(np.array([3.0, 1.0, 2.0, 0.5, 0.7, 0.6, 0.1]), grid) == [1.0, 3.0]
    assert script.local_minima(np.array([3.0, 2.0, 1.0, 0.0, -1.0, -2.0, -3.0]), grid) == []  # at an end


def test_the_scanned_runs_are_the_control_stages_runs_and_record_each_scan(model_file, tmp_path, capsys):
    script = load_script("scripts/plan_loss_scan.py")
    out = tmp_path / "scan.json"
    assert script.main([str(model_file), "--task", "2", "--seed", "0", "--steps", "23", "--at", "20,22",
                        "--points", "5", "--input", "f_ref_z", "--jitter", "0.05", "--directions", "2",
                        "--json", str(out)]) == 0
    runs = json.loads(out.read_text())
    assert list(runs) == ["trained", "moved 0.00 rad", "moved 3.14 rad"]
    model = load_model(model_file)
    for run in runs.values():
        # scanning does not change the run: its E_ave and mean f_ref_z are those of run_control's run
        pb = np.array(run["pb"])
        control = run_control(model, "foam", 2, f"{float(pb[0])!r},{float(pb[1])!r}", steps=23, seed=0)
        assert run["e_ave"] == pytest.approx(control.e_ave, rel=1e-12)
        assert run["mean_applied"] == pytest.approx(control.input_ave[2], rel=1e-12)
        assert [scan["step"] for scan in run["scans"]] == [20, 22]
        for scan in run["scans"]:
            f_range = InputRange()
            assert scan["lowest"] in np.linspace(f_range.low[2], f_range.high[2], 5)  # a grid point
            assert scan["lowest_at"] in ("low end", "high end", "inside")
    np.testing.assert_allclose(runs["trained"]["pb"], model.pb_for_surface("foam"))
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 3 and printed[0].startswith("trained: E_ave ")
    assert "of 2 scanned steps; step 20: applied " in printed[0]
    # each finished run was logged at once: a rerun (an interrupted one, or this) makes none of them again
    assert len((tmp_path / "scan.units.jsonl").read_text().splitlines()) == 3

    def not_again(*args, **kwargs):
        raise AssertionError("a logged run was made again")

    script.scan_run = not_again
    assert script.main([str(model_file), "--task", "2", "--seed", "0", "--steps", "23", "--at", "20,22",
                        "--points", "5", "--input", "f_ref_z", "--jitter", "0.05", "--directions", "2",
                        "--json", str(out)]) == 0
    assert json.loads(out.read_text()) == runs


def test_bad_arguments_are_one_line(model_file, capsys):
    script = load_script("scripts/plan_loss_scan.py")
    assert script.main([str(model_file), "--at", "3,x"]) == 2
    assert capsys.readouterr().err.strip() == "plan_loss_scan: --at '3,x': expected steps separated by commas"
    assert script.main([str(model_file), "--steps", "10", "--at", "10"]) == 2
    assert "steps from 0 to --steps - 1" in capsys.readouterr().err
    assert script.main([str(model_file), "--steps", "3", "--at", "1", "--json",
                        str(model_file.parent / "missing" / "scan.json")]) == 1  # a folder that is not there
    err = capsys.readouterr().err.strip()
    assert err.startswith("plan_loss_scan: ") and "No such file or directory" in err and "\n" not in err
    assert script.main([str(model_file), "--surface", "granite"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("plan_loss_scan: surface 'granite' is not in this model") and "\n" not in err


def test_the_simulated_branch_replays_the_run_up_to_its_step_then_holds_the_plan(model_file):
    """A branch with the key input held at the value the run applied at the step is the run itself up
    to the first measured frame of the horizon; the simulated figures sit beside the model's own."""
    from ttnpb.planning.tasks import load_task

    script = load_script("scripts/plan_loss_scan.py")
    model, task = load_model(model_file), load_task(2)
    pb = model.pb_for_surface("foam")
    run = script.scan_run(model, "foam", 2, pb, 26, 0, {21}, 5, key=2, simulate=3)
    (scan,) = run["scans"]
    grid = np.linspace(InputRange().low[2], InputRange().high[2], 5)
    assert scan["simulated"]["values"] == list(grid[[0, 2, 4]])
    assert scan["simulated"]["model"] == [scan["losses"][i] for i in (0, 2, 4)]
    assert len(scan["simulated"]["simulator"]) == 3 and all(np.isfinite(scan["simulated"]["simulator"]))
    _, original = script._fixed_pb_run(model, "foam", task, pb, 23, 0, lambda mpc: mpc)
    branch, replayed = script._fixed_pb_run(model, "foam", task, pb, 23, 0,
                                            lambda mpc: script.BranchPolicy(mpc, 2, 21, scan["applied"]))
    np.testing.assert_allclose(replayed[21].forces, original[21].forces, rtol=0, atol=0)  # before: replay
    np.testing.assert_allclose(replayed[22].forces, original[22].forces, atol=1e-3)  # u_21 the same
    assert branch.held.shape == (4, 3)

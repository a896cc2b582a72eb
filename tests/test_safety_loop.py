"""Each safety limit, reached in a real simulated wipe, stops the loop, names the limit and lifts the pad
off along its normal."""

import dataclasses

import numpy as np
import pytest

from ttnpb.config import SafetyConfig, WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.sim import SimRobot


@pytest.fixture(scope="module")
def robot():
    with SimRobot("desk") as robot:
        yield robot


START_Z = WipeConfig().path.start_z  # [mm]


@pytest.mark.parametrize(
    ("limits", "limit"),
    [
        ({"max_taxel_force": 120.0}, "max_taxel_force"),
        ({"max_total_force": 2000.0}, "max_total_force"),
        ({"max_depth_below_contact": 0.5}, "max_depth_below_contact"),
        ({"workspace_min": (60.0, -200.0, START_Z - 12.0)}, "workspace"),
    ],
)
def test_limit_stops_the_wipe_and_lifts_off(robot, limits, limit):
    config = WipeConfig(safety=dataclasses.replace(SafetyConfig(), **limits))
    result = run_wipe(robot, ConstantInput((0.0, 0.0, 300.0)), 60, config, seed=0)
    assert result.violation is not None and result.violation.limit == limit
    assert result.steps < 60
    assert limit in str(result.violation)
    last_target_z = result.records[-1].pose_target[2] if result.records else START_Z
    lifted_z = robot.get_observation().pose_target.z
    assert lifted_z == pytest.approx(last_target_z + config.safety.lift_off_distance, abs=1.0)
    assert robot.true_pad_pose()[2] > result.records[-1].true_pad_pose[2] + 5.0  # the pad really rose


def test_no_limit_reached_runs_every_step(robot):
    result = run_wipe(robot, ConstantInput(), 15, WipeConfig(), seed=0)
    assert result.violation is None and result.steps == 15


class NaNAfter:
    """Basic's u, then from step ``at`` on a NaN τ_ref_roll (as a diverged model would plan)."""

    def __init__(self, at: int) -> None:
        self.at = at

    def reset(self, obs) -> None:
        pass

    def __call__(self, step, obs):
        return np.array([np.nan if step >= self.at else 0.0, 0.0, 200.0])


def test_a_nan_input_stops_the_wipe_before_anything_is_sent(robot, monkeypatch):
    sent = []
    send = robot.send_action
    monkeypatch.setattr(robot, "send_action", lambda target: sent.append(target.as_array()) or send(target))
    result = run_wipe(robot, NaNAfter(5), 20, WipeConfig(), seed=0)
    assert result.steps == 5 and result.violation.limit == "input_not_finite"
    assert "u[0] of the policy's u" in str(result.violation)
    assert all(np.isfinite(target).all() for target in sent)  # the lift-off included
    assert robot.true_pad_pose()[2] > result.records[-1].true_pad_pose[2] + 5.0  # and it lifted off

"""Before a run, the MPC and the online PB estimators load what their first steps would otherwise load
while the arm moves (the compiled kernels: about a second, which a hardware watchdog reports as a missed
control step); run_wipe calls it before the trial starts, and it leaves the policy as it was."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from test_change import _encoder
from test_change import _network as _small_network
from ttnpb.control.loop import prepare_policy, run_wipe
from ttnpb.model import kernels
from ttnpb.model.recognition import PBEstimator, SwitchingEstimator
from ttnpb.planning.mpc import MPCPolicy
from ttnpb.planning.tasks import TASK1

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_prepare_once_runs_each_user_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernels, "_PREPARED", set())
    calls: list[str] = []
    assert kernels.prepare_once("a", lambda: calls.append("a"))
    assert not kernels.prepare_once("a", lambda: calls.append("a again"))
    assert kernels.prepare_once("b", lambda: calls.append("b"))
    assert calls == ["a", "b"]


def test_a_failed_preparation_is_tried_again(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(kernels, "_PREPARED", set())

    def fail() -> None:
        raise RuntimeError("no kernels")

    with pytest.raises(RuntimeError):
        kernels.prepare_once("a", fail)
    assert kernels.prepare_once("a", lambda: None)


@pytest.mark.parametrize("kind", ["paper", "hybrid"])
def test_prepare_leaves_the_policy_and_its_estimator_as_they_were(monkeypatch: pytest.MonkeyPatch,
                                                                 kind: str) -> None:
    monkeypatch.setattr(kernels, "_PREPARED", set())  # so that the copies are really fed here
    network = _small_network()
    estimator = (PBEstimator(network) if kind == "paper"
                 else SwitchingEstimator(network, _encoder(network)))
    policy = MPCPolicy(network, TASK1, estimator=estimator)
    plan, state = policy.plan.clone(), tuple(t.clone() for t in policy.state)
    policy.prepare()
    assert {"planner", f"estimator {kind}"} <= kernels._PREPARED
    assert torch.equal(policy.plan, plan)
    assert all(torch.equal(a, b) for a, b in zip(policy.state, state, strict=True))
    assert policy.plan_losses == [] and policy._previous is None
    assert estimator.n_transitions == 0 and len(estimator.history) == 1
    np.testing.assert_array_equal(estimator.pb, [0.0, 0.0])
    assert estimator.network is network and policy.network is network


def test_run_wipe_prepares_the_policy_before_the_trial_starts() -> None:
    events: list[str] = []

    class Robot:  # the part of the Robot interface run_wipe reaches before the first step
        control_period = 0.2

        def check_path(self, path) -> None:
            events.append("check_path")

        def configure_safety(self, safety) -> None:
            events.append("configure_safety")

        def start_trial(self, start, seed=None):
            events.append("start_trial")
            raise KeyboardInterrupt  # ends the run here: only the order is under test

    class Policy:
        def prepare(self) -> None:
            events.append("prepare")

        def reset(self, obs) -> None:
            events.append("reset")

        def __call__(self, step, obs) -> np.ndarray:
            return np.zeros(3)

    with pytest.raises(KeyboardInterrupt):
        run_wipe(Robot(), Policy(), steps=3)
    assert events.index("prepare") < events.index("start_trial")
    prepare_policy(object())  # a policy without prepare() is left alone


def test_a_fresh_process_has_every_kernel_of_an_adaptive_step_loaded_after_prepare() -> None:
    """In a process of its own (no other test has called a kernel there): before prepare() no kernel is
    loaded; after it, the planner's rollout and backward and the PB update's kernel are, so the run's
    first steps load nothing."""
    script = textwrap.dedent("""
        import json
        import sys
        sys.path[:0] = sys.argv[1:]
        from test_mpc import _network
        from ttnpb.model import kernels
        from ttnpb.model.recognition import PBEstimator
        from ttnpb.planning.mpc import MPCPolicy
        from ttnpb.planning.tasks import TASK1
        used = (kernels.rollout_forward, kernels.rollout_backward, kernels.buffer_loss_and_grad)
        network = _network()
        policy = MPCPolicy(network, TASK1, estimator=PBEstimator(network))
        before = [len(k.signatures) for k in used]
        policy.prepare()
        print(json.dumps({"before": before, "after": [len(k.signatures) for k in used]}))
    """)
    result = subprocess.run([sys.executable, "-c", script, str(Path(__file__).parent)], capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    loaded = json.loads(result.stdout.strip().splitlines()[-1])
    assert loaded["before"] == [0, 0, 0] and all(n >= 1 for n in loaded["after"])

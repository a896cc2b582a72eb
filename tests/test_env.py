"""Conformance of ``ttnpb/Wipe-v0`` (dm_control's suite test and Gymnasium's checker): spaces, check_env,
same seed gives the same run, no NaN, observations not aliased; the action scaling, the reward, surface
and seed options, the safety termination, and the MPC and Basic input as agents."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from ttnpb.config import BASIC_INPUT, InputRange, SafetyConfig, WipeConfig
from ttnpb.control.loop import ConstantInput
from ttnpb.envs import WIPE_ENV_ID, register_envs
from ttnpb.envs.wipe import EnvError, PolicyAgent, WipeEnv, basic_agent, mpc_agent, run_episode
from ttnpb.model.checkpoint import TrainedModel, TrialInfo
from ttnpb.model.config import TrainConfig
from ttnpb.model.network import TTNPB
from ttnpb.model.recognition import RecognitionConfig
from ttnpb.planning.tasks import TASK1, Task

STEPS = 12


@pytest.fixture
def env():
    environment = WipeEnv(surface="foam", task=1, max_steps=STEPS)
    yield environment
    environment.close()


def _random_actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def _rollout(env: gym.Env, seed: int, actions: np.ndarray, options=None):
    observation, _ = env.reset(seed=seed, options=options)
    observations, rewards = [observation], []
    for action in actions:
        observation, reward, terminated, truncated, _ = env.step(action)
        observations.append(observation)
        rewards.append(reward)
        if terminated or truncated:
            break
    return observations, rewards


@pytest.mark.parametrize("flat", [False, True])
def test_passes_gymnasiums_checker_without_warnings(flat):
    environment = WipeEnv(surface="foam", max_steps=STEPS, flat_observation=flat)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(environment, skip_render_check=True)
    environment.close()


def test_spaces_are_float32_and_hold_every_observation(env):
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (3,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    assert {k: s.shape for k, s in env.observation_space.spaces.items()} == {
        "forces": (72,), "position": (3,), "previous_action": (3,)}
    observations, rewards = _rollout(env, 0, _random_actions(STEPS))
    for observation in observations:
        assert env.observation_space.contains(observation)
        assert all(np.isfinite(v).all() for v in observation.values())
    assert np.isfinite(rewards).all()


def test_flat_observation_is_the_dict_in_key_order():
    dict_env = WipeEnv(surface="foam", max_steps=STEPS)
    flat_env = WipeEnv(surface="foam", max_steps=STEPS, flat_observation=True)
    (d,), (f,) = _rollout(dict_env, 4, [])[0], _rollout(flat_env, 4, [])[0]
    assert f.shape == (78,) and f.dtype == np.float32
    np.testing.assert_array_equal(f, np.concatenate([d["forces"], d["position"], d["previous_action"]]))
    dict_env.close()
    flat_env.close()


def test_same_seed_gives_the_same_run_and_another_seed_does_not(env):
    actions = _random_actions(STEPS, seed=1)
    first, rewards_1 = _rollout(env, 7, actions)
    second, rewards_2 = _rollout(env, 7, actions)
    other, _ = _rollout(env, 8, actions)
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    assert rewards_1 == rewards_2
    assert not np.array_equal(first[-1]["forces"], other[-1]["forces"])  # the sensor noise differs


def test_observations_are_not_aliased(env):
    observation, _ = env.reset(seed=0)
    kept = {k: v.copy() for k, v in observation.items()}
    nxt, *_ = env.step(np.array([0.0, 0.0, 0.5], dtype=np.float32))
    for key in observation:
        np.testing.assert_array_equal(observation[key], kept[key])  # stepping did not change it
        assert not np.shares_memory(observation[key], nxt[key])


def test_actions_map_onto_the_collection_range(env):
    u_range = InputRange()
    np.testing.assert_allclose(env.input_from_action(-np.ones(3)), u_range.low, atol=1e-4)
    np.testing.assert_allclose(env.input_from_action(np.ones(3)), u_range.high, atol=1e-4)
    np.testing.assert_allclose(env.input_from_action(env.action_from_input(np.array(BASIC_INPUT))),
                               BASIC_INPUT, atol=1e-4)
    np.testing.assert_allclose(env.input_from_action(np.array([5.0, -5.0, 0.0])),  # out of range: clipped
                               [u_range.tau_max, -u_range.tau_max, (u_range.f_min + u_range.f_max) / 2],
                               atol=1e-4)
    observation, _ = env.reset(seed=0)
    np.testing.assert_allclose(observation["previous_action"], env.action_from_input(np.array(BASIC_INPUT)))
    action = np.array([0.2, -0.4, 0.6], dtype=np.float32)
    observation, _, _, _, info = env.step(action)
    np.testing.assert_array_equal(observation["previous_action"], action)
    np.testing.assert_allclose(info["u"], env.input_from_action(action))


def test_reward_is_minus_the_task_loss_on_the_new_forces_plus_smoothing():
    def mean_normal_force(forces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return forces[..., 2].mean(dim=(1, 2)) / 100.0  # (B,)

    task = Task("mean_fz", mean_normal_force, smoothing_weight=0.5)
    environment = WipeEnv(surface="foam", task=task, max_steps=STEPS)
    observation, _ = environment.reset(seed=2)
    previous = observation["previous_action"]
    action = np.array([0.1, 0.0, 0.4], dtype=np.float32)
    observation, reward, *_ = environment.step(action)
    expected = -(observation["forces"].reshape(24, 3)[:, 2].mean() / 100.0
                 + 0.5 * np.sum((action - previous) ** 2))
    assert reward == pytest.approx(expected, rel=1e-5)
    environment.close()


def test_paper_task_reports_its_evaluation_value(env):
    env.reset(seed=0)
    observation, _, _, _, info = env.step(env.action_from_input(np.array(BASIC_INPUT)))
    assert info["E"] == pytest.approx(TASK1.evaluate(observation["forces"].reshape(24, 3)), rel=1e-5)


def test_episode_truncates_after_max_steps(env):
    observation, _ = env.reset(seed=0)
    agent = basic_agent(env)
    for step in range(1, STEPS + 1):
        observation, _, terminated, truncated, info = env.step(agent(observation))
        assert not terminated, info["violation"]
        assert truncated == (step == STEPS)
    with pytest.raises(EnvError, match="call reset"):
        env.step(agent(observation))


def test_surface_comes_from_reset_options(env):
    _, info = env.reset(seed=0)
    assert info["surface"] == "foam"
    _, info = env.reset(seed=0, options={"surface": "desk"})
    assert info["surface"] == "desk" and env.surface == "desk"
    _, info = env.reset(seed=0)  # the last surface stays
    assert info["surface"] == "desk"
    with pytest.raises(EnvError, match="unknown key"):
        env.reset(options={"surfce": "desk"})


def test_a_yaml_surface_is_reported_by_the_name_it_declares(tmp_path):
    path = tmp_path / "sheet_v3.yaml"
    path.write_text("name: felt\nfriction: 0.6\ntimeconst: 0.05\ncompliant_depth: 2\n")
    env = WipeEnv(surface=str(path), max_steps=2)
    try:
        _, info = env.reset(seed=0)
        assert info["surface"] == "felt" and env.surface_name == "felt" and env.surface == str(path)
        assert env.robot.surface.friction == 0.6
        _, _, _, _, info = env.step(np.zeros(3, dtype=np.float32))
        assert info["surface"] == "felt"
    finally:
        env.close()
    with pytest.raises(Exception, match="valid"):
        env.reset(options={"surface": "marble"})


def test_a_safety_limit_terminates_lifts_off_and_says_why():
    config = WipeConfig(safety=SafetyConfig(max_taxel_force=40.0))
    environment = WipeEnv(surface="foam", max_steps=60, wipe_config=config, violation_penalty=100.0)
    observation, _ = environment.reset(seed=0)
    press = environment.action_from_input(np.array([0.0, 0.0, 300.0]))
    for _ in range(60):
        observation, reward, terminated, truncated, info = environment.step(press)
        if terminated:
            break
    assert terminated and not truncated
    assert "max_taxel_force" in info["violation"]
    assert reward < -100.0  # the penalty: ending early never pays
    assert observation["forces"].reshape(24, 3)[:, 2].max() < 40.0  # lifted off
    environment.close()


def test_a_stop_by_the_backend_itself_terminates_the_episode_and_lifts_off():
    """A backend that stops the arm on its own (a hardware watchdog, the simulator's pad off its patch)
    raises SafetyStop from a step; the episode ends as for a limit the loop found, not with the error."""
    from ttnpb.robot.safety import SafetyStop, SafetyViolation
    from ttnpb.robot.sim import SimRobot

    class StopsAtTheThirdStep(SimRobot):
        steps = 0

        def wait_next_step(self) -> float:
            lateness = super().wait_next_step()
            self.steps += 1
            if self.steps == 3:
                raise SafetyStop(SafetyViolation("missed_control_step", 0.5, 0.1, 0.6, "a watchdog"))
            return lateness

    robot = StopsAtTheThirdStep(surface="foam")
    environment = WipeEnv(robot=robot, max_steps=10)
    environment.reset(seed=0)
    press = environment.action_from_input(np.array([0.0, 0.0, 200.0]))
    outcomes = [environment.step(press) for _ in range(3)]
    assert [terminated for _, _, terminated, _, _ in outcomes] == [False, False, True]
    _, reward, _, truncated, info = outcomes[-1]
    assert not truncated and info["violation"].startswith("safety limit missed_control_step: value 0.5")
    assert reward < -environment.violation_penalty
    with pytest.raises(EnvError, match="the episode has ended"):
        environment.step(press)
    environment.close()
    robot.disconnect()


def test_a_given_robot_is_used_on_its_own_surface():
    from ttnpb.robot.sim import SimRobot

    robot = SimRobot(surface="desk")
    environment = WipeEnv(robot=robot, max_steps=2)
    _, info = environment.reset(seed=0)
    assert info["surface"] == "desk" and environment.robot is robot
    _, info = environment.reset(seed=0, options={"surface": "foam"})
    assert info["surface"] == "foam" and robot.surface.name == "foam"  # changed in place
    environment.close()
    assert robot.is_connected  # not ours to disconnect
    robot.disconnect()


def test_registered_id_makes_the_environment():
    assert register_envs() == [WIPE_ENV_ID]
    assert register_envs() == [WIPE_ENV_ID]  # twice is harmless
    environment = gym.make(WIPE_ENV_ID, surface="desk", task=2, max_steps=3)
    assert isinstance(environment.unwrapped, WipeEnv)
    observation, _ = environment.reset(seed=0)
    _, _, _, truncated, _ = environment.step(environment.action_space.sample())
    assert environment.observation_space.contains(observation)
    environment.close()


def test_bad_arguments_are_named():
    with pytest.raises(EnvError, match="max_steps"):
        WipeEnv(max_steps=0)
    # a fraction or a string is refused, not truncated or left to fail at the first comparison
    for bad in (2.5, "5", True):
        with pytest.raises(EnvError, match=r"WipeEnv max_steps = .*: expected a positive integer"):
            WipeEnv(max_steps=bad)
    for bad in (-1.0, float("nan"), float("inf"), "100"):
        with pytest.raises(EnvError, match=r"WipeEnv violation_penalty = .*: expected a finite number >= 0"):
            WipeEnv(violation_penalty=bad)
    for bad in ((96,), (96, 0), (96.5, 64), "96x64"):
        with pytest.raises(EnvError, match=r"WipeEnv render_size = .*: expected \(width, height\)"):
            WipeEnv(render_size=bad)
    with pytest.raises(EnvError, match="render_mode"):
        WipeEnv(render_mode="human")
    with pytest.raises(Exception, match="task"):
        WipeEnv(task=7)
    with pytest.raises(EnvError, match="before reset"):
        WipeEnv().step(np.zeros(3, dtype=np.float32))


@pytest.fixture
def one_torch_thread():
    """The planner runs batches of 5 short rollouts: one thread is fastest (and does not spin against the
    other processes of a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _untrained_model() -> TrainedModel:
    torch.manual_seed(0)
    trials = [TrialInfo(f"trial_{i}", surface, (10.0, 30.0)) for i, surface in enumerate(("desk", "foam"))]
    return TrainedModel(network=TTNPB(), pbs=torch.tensor([[0.5, -0.5], [-0.5, 0.5]]), trials=trials,
                        config=TrainConfig())


def test_the_basic_input_as_an_agent_applies_the_basic_u(env):
    for agent in (PolicyAgent(env, ConstantInput()), mpc_agent(env, _untrained_model(), pb="basic")):
        observation, _ = env.reset(seed=0)
        _, _, _, _, info = env.step(agent(observation))
        np.testing.assert_allclose(info["u"], BASIC_INPUT, atol=1e-3)


@pytest.mark.parametrize("pb", ["correct", "online"])
def test_the_mpc_planner_runs_as_an_agent(pb, one_torch_thread):
    model = _untrained_model()
    environment = WipeEnv(surface="foam", task=1, max_steps=5)
    # a small estimator buffer, so that the online PB is updated within the short episode
    agent = mpc_agent(environment, model, pb=pb, recognition=RecognitionConfig(buffer_size=4, threshold=1))
    result = run_episode(environment, agent, seed=0)
    environment.close()
    assert result["steps"] == 5 and np.isfinite(result["return"]) and np.isfinite(result["E_ave"])
    policy = agent.policy
    assert len(policy.plan_losses) == result["steps"]  # the planner ran once per step
    if pb == "correct":  # the PB learned for the environment's surface
        np.testing.assert_allclose(policy.pb, model.pb_for_surface("foam"))
    else:
        assert policy.estimator.updates > 0 and np.linalg.norm(policy.pb) > 0  # estimated from 0 online


_RENDER = """
import numpy as np
from ttnpb.envs.wipe import WipeEnv
env = WipeEnv(surface="foam", max_steps=3, render_mode="rgb_array", render_size=(96, 64))
env.reset(seed=0)
frame = env.render()
env.step(np.zeros(3, dtype=np.float32))
again = env.render()
assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8 and frame.std() > 1, frame.std()
assert not np.shares_memory(frame, again)
env.close()
print("rendered")
"""


def test_renders_rgb_frames_where_offscreen_opengl_exists():
    done = subprocess.run([sys.executable, "-c", _RENDER], env={**os.environ, "MUJOCO_GL": "egl"},
                          capture_output=True, text=True, timeout=120)
    if done.returncode != 0 and ("EGL" in done.stderr or "OpenGL" in done.stderr or "gl" in done.stderr):
        pytest.skip(f"no offscreen OpenGL here: {done.stderr.strip().splitlines()[-1]}")
    assert done.returncode == 0, done.stderr
    assert "rendered" in done.stdout


@pytest.mark.parametrize(("action", "message"), [(np.zeros(2), r"action of shape \(2,\); expected \(3,\)"),
                                                 ("abc", "is not an array of 3 numbers"),
                                                 (np.array([0.0, np.nan, 0.0]), "is not finite")])
def test_a_bad_action_is_refused_with_one_line_and_the_episode_goes_on(env, action, message):
    observation, _ = env.reset(seed=0)
    with pytest.raises(EnvError, match=message):
        env.step(action)
    _, reward, terminated, _, info = env.step(basic_agent(env)(observation))  # nothing was sent
    assert np.isfinite(reward) and not terminated and info["step"] == 1


def test_bad_settings_and_tasks_are_refused_at_construction():
    from ttnpb.planning.tasks import TaskError
    from ttnpb.sim.materials import UnknownSurfaceError

    for kwargs, message in [({"wipe_config": {"gains": 1}}, "WipeEnv wipe_config: expected a WipeConfig"),
                            ({"wipe_config": {}}, "got dict"),  # not taken for the defaults
                            ({"sim_config": 5}, "WipeEnv sim_config: expected a SimConfig"),
                            ({"robot": 5}, "WipeEnv robot: expected a ttnpb Robot"),
                            ({"flat_observation": "no"}, "flat_observation = 'no': expected True or False")]:
        with pytest.raises(EnvError, match=message):
            WipeEnv(**kwargs)
    with pytest.raises(UnknownSurfaceError, match="unknown surface 'lava'"):  # not at the first reset()
        WipeEnv(surface="lava")
    # a loss of the wrong shape or one that is NaN fails its trial call, not at the first step
    with pytest.raises(TaskError, match=r"loss returned shape \(\), expected \(2,\)"):
        WipeEnv(task=lambda forces, u: forces.sum())
    with pytest.raises(TaskError, match="expected finite values"):
        WipeEnv(task=lambda forces, u: forces.sum(dim=(1, 2, 3)) * float("nan"))


def test_bad_reset_options_leave_the_environment_as_it_was(env):
    from ttnpb.robot.surface import SurfaceRefError
    from ttnpb.sim.materials import UnknownSurfaceError

    env.reset(seed=0)
    for options, error, message in [([("surface", "desk")], EnvError, "expected a dict"),
                                    ("surface", EnvError, "expected a dict"),
                                    ({"surface": "lava"}, UnknownSurfaceError, "unknown surface 'lava'"),
                                    ({"surface": None}, SurfaceRefError, "surface None")]:
        with pytest.raises(error, match=message):
            env.reset(seed=0, options=options)
        assert env.surface == "foam" and env.surface_name == "foam"
    _, info = env.reset(seed=0)  # before: every later reset failed on the refused surface
    assert info["surface"] == "foam"


def test_a_complex_action_is_refused_not_cast_to_its_real_part(env):
    env.reset(seed=0)
    with pytest.raises(EnvError, match="is complex; expected 3 real numbers"):
        env.step(np.array([0.5j, 0.0, 0.0]))

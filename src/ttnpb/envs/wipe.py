"""``ttnpb/Wipe-v0``: the wiping task as a Gymnasium environment, on the same loop as every command.

One environment step is one 0.2 s control step of :class:`ttnpb.control.loop.WipeSession` (the pieces
:func:`~ttnpb.control.loop.run_wipe` runs): the action becomes u_t, the clipped P-controller turns it into
a pose target along the back-and-forth path, the safety layer checks it, the robot follows it for one
period, and the next observation is read.

- **Action** (3,) float32 in [-1, 1]: u = (τ_ref_roll, τ_ref_pitch, f_ref_z) scaled by its
  data-collection range (:class:`~ttnpb.config.InputRange`, the same map the MPC plans in:
  :class:`~ttnpb.planning.mpc.InputScaler`).
- **Observation** (float32): a Dict ``{"forces": (72,) F_t [sensor unit] taxel-major, "position": (3,)
  x_t [mm] (FK of the measured angles), "previous_action": (3,) u_{t-1} scaled as the action}``, or, with
  ``flat_observation=True``, those 78 values concatenated in that order. ``previous_action`` starts at the
  Basic input (τ_ref = 0, f_ref_z = 200). Forces are clipped to ±:data:`FORCE_BOUND` and positions to
  ±:data:`POSITION_BOUND` so that the Box bounds are finite (far beyond the safety limits).
- **Reward**: minus the task's loss (:mod:`ttnpb.planning.tasks`, a paper task 1–3, a dotted path, a
  :class:`~ttnpb.planning.tasks.Task` or a bare loss ``(F (B, H, 24, 3), u (B, H, 3)) -> (B,)``) on the
  forces F_{t+1} the action led to, plus the task's smoothing term on (u_{t-1}, u_t), as the planner sees
  it: ``r_t = −(loss(F_{t+1}, u_t) + w · ||u_t − u_{t−1}||²)`` on scaled u. ``info["E"]`` is the task's
  evaluation value (E1–E3 for the paper's tasks) of F_{t+1}.
- **Termination**: a safety limit (the pad lifts off; ``info["violation"]`` says which limit and the
  value; ``violation_penalty`` is subtracted once, so ending an episode early never pays).
  **Truncation**: after ``max_steps`` steps.
- **Surface and seed**: ``reset(seed=..., options={"surface": "foam"})`` (a preset name or a
  :class:`ttnpb.sim.materials.SurfaceSpec`; the simulator changes it in place) or the constructor's
  ``surface``. The seed of each trial (the simulator's sensor noise) is drawn from ``self.np_random``, so
  the same ``reset(seed=...)`` gives the same run.

:class:`PolicyAgent` runs any :class:`~ttnpb.control.loop.InputPolicy` (the gradient MPC, the Basic
constant input) as an agent of this environment, so RL baselines can be compared with the planner on the
same task and loop; :func:`mpc_agent` builds the paper's MPC for a trained model.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ttnpb.config import BASIC_INPUT, WipeConfig, check_count, config_or_default, is_integer
from ttnpb.control.loop import ConstantInput, InputPolicy, WipeSession, prepare_policy
from ttnpb.errors import TTNPBError
from ttnpb.planning.mpc import InputScaler
from ttnpb.planning.tasks import LossFn, Task, load_task
from ttnpb.robot.base import Observation, Robot
from ttnpb.robot.safety import SafetyStop
from ttnpb.robot.surface import SurfaceLike, surface_ref
from ttnpb.sensor.layout import N_AXES, N_FORCE, N_TAXELS
from ttnpb.sim.config import SimConfig

OBSERVATION_KEYS = ("forces", "position", "previous_action")
FORCE_BOUND = 1.0e4  # [sensor unit] observation bound on each force component (the safety limit is 600)
POSITION_BOUND = 1.0e3  # [mm] observation bound on x (the arm reaches about 300 mm)


class EnvError(TTNPBError, ValueError):
    """The environment was given a bad argument or used out of order."""


def _surface_name(surface: SurfaceLike) -> str:
    """The name of a surface (a YAML file's declared name, a real surface's label)."""
    return surface_ref(surface, simulated=False).name


class WipeEnv(gym.Env[Any, np.ndarray]):
    """The wiping task (see the module docstring).

    Args:
        surface: the simulator's surface at the first reset (a preset name, a surface YAML path, a
            ``SurfaceSpec`` or a :class:`~ttnpb.robot.surface.SurfaceRef`).
        task: 1, 2, 3, a dotted path ``package.module:name``, a ``Task`` or a bare loss callable.
        max_steps: control steps per episode (0.2 s each).
        flat_observation: a flat (78,) Box instead of the Dict.
        wipe_config: gains, input range, path, safety limits (default: the paper's).
        sim_config: the simulator's parameters (``ttnpb.sim.config.SimConfig``), default if None.
        robot: run on this robot instead of a simulator made here (e.g. hardware); it is taken to be on
            ``surface`` (a simulator reports its own), the environment does not disconnect it on
            ``close()``, and ``options={"surface": ...}`` needs its ``set_surface``.
        violation_penalty: subtracted from the reward of the step a safety limit ends.
        render_mode: ``"rgb_array"`` (simulator only; MuJoCo offscreen, software OpenGL).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, surface: SurfaceLike = "foam", task: int | str | Task | LossFn = 1,
                 max_steps: int = 150, flat_observation: bool = False, wipe_config: WipeConfig | None = None,
                 sim_config: Any = None, robot: Robot | None = None, violation_penalty: float = 100.0,
                 render_mode: str | None = None, render_size: tuple[int, int] = (480, 360)) -> None:
        max_steps = check_count("WipeEnv max_steps", max_steps, EnvError)
        if isinstance(violation_penalty, bool) or not isinstance(violation_penalty, numbers.Real) \
                or not 0.0 <= violation_penalty < math.inf:
            raise EnvError(f"WipeEnv violation_penalty = {violation_penalty!r}: expected a finite number "
                           ">= 0")
        if not (isinstance(render_size, tuple | list) and len(render_size) == 2
                and all(is_integer(n) and n > 0 for n in render_size)):
            raise EnvError(f"WipeEnv render_size = {render_size!r}: expected (width, height) in pixels, "
                           "two positive integers")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvError(f"WipeEnv render_mode = {render_mode!r}: expected one of "
                           f"{self.metadata['render_modes']} or None")
        if not isinstance(flat_observation, bool | np.bool_):
            raise EnvError(f"WipeEnv flat_observation = {flat_observation!r}: expected True or False")
        if robot is not None and not isinstance(robot, Robot):
            raise EnvError(f"WipeEnv robot: expected a ttnpb Robot (or None for a simulator made here), got "
                           f"{type(robot).__name__}")
        self.task = self._resolve_task(task)
        self.max_steps = max_steps
        self.flat_observation = bool(flat_observation)
        self.config = config_or_default("WipeEnv wipe_config", wipe_config, WipeConfig, EnvError)
        self.sim_config = None if sim_config is None else config_or_default("WipeEnv sim_config", sim_config,
                                                                            SimConfig, EnvError)
        self._robot = robot
        self._owns_robot = robot is None
        self.surface = surface  # checked here: an unknown name fails now, not at the first reset()
        self.violation_penalty = float(violation_penalty)
        self.render_mode = render_mode
        self.render_size = (int(render_size[0]), int(render_size[1]))
        # the surface the robot is on now: a given robot is taken to be on ``surface`` (a simulator says)
        self._robot_surface: Any = getattr(robot, "surface", surface) if robot is not None else None
        if robot is not None:
            self.surface = self._robot_surface
        self._session: WipeSession | None = None
        self._camera: SimCamera | None = None
        self.scaler = InputScaler(self.config.input_range)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        boxes = {
            "forces": spaces.Box(-FORCE_BOUND, FORCE_BOUND, shape=(N_FORCE,), dtype=np.float32),
            "position": spaces.Box(-POSITION_BOUND, POSITION_BOUND, shape=(3,), dtype=np.float32),
            "previous_action": spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32),
        }
        if self.flat_observation:
            low = np.concatenate([boxes[k].low for k in OBSERVATION_KEYS])
            high = np.concatenate([boxes[k].high for k in OBSERVATION_KEYS])
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            self.observation_space = spaces.Dict(boxes)
        self._basic_action = self.action_from_input(np.asarray(BASIC_INPUT))
        self._previous_action = self._basic_action.copy()
        self.elapsed_steps = 0
        self._episode_over = False
        self.robot_observation: Observation | None = None  # the latest reading (for InputPolicy agents)

    # -- conversions ------------------------------------------------------------------------------
    @staticmethod
    def _resolve_task(task: Any) -> Task:
        if (isinstance(task, numbers.Integral | str | Task) and not isinstance(task, bool)) or callable(task):
            return load_task(task)  # a Task or a loss passes its trial call here, before any step
        raise EnvError(f"WipeEnv task = {task!r}: expected 1, 2, 3, a dotted path, a Task or a loss callable")

    def input_from_action(self, action: np.ndarray) -> np.ndarray:
        """(3,) action in [-1, 1] -> u in its collection range (float64)."""
        scaled = torch.as_tensor(np.clip(np.asarray(action, dtype=np.float32).reshape(3), -1.0, 1.0))
        return self.scaler.clip(self.scaler.unscale(scaled).numpy().astype(np.float64))

    def action_from_input(self, u: np.ndarray) -> np.ndarray:
        """(3,) u -> action in [-1, 1] (float32)."""
        scaled = self.scaler.scale(torch.as_tensor(np.asarray(u, dtype=np.float32).reshape(3)))
        return np.clip(scaled.numpy(), -1.0, 1.0).astype(np.float32)

    def _observation(self, obs: Observation) -> Any:
        parts = {
            "forces": np.clip(np.asarray(obs.forces, dtype=np.float32).reshape(N_FORCE),
                              -FORCE_BOUND, FORCE_BOUND),  # (72,) [sensor unit]
            "position": np.clip(np.asarray(obs.hand_position, dtype=np.float32),
                                -POSITION_BOUND, POSITION_BOUND),  # (3,) [mm]
            "previous_action": self._previous_action.copy(),  # (3,) scaled u_{t-1}
        }
        if self.flat_observation:
            return np.concatenate([parts[k] for k in OBSERVATION_KEYS])  # (78,)
        return parts

    # -- the surface and the robot ------------------------------------------------------------------
    @property
    def surface(self) -> SurfaceLike:
        """The surface as it was given (a name, a YAML path, a spec or a reference)."""
        return self._surface

    @surface.setter
    def surface(self, value: SurfaceLike) -> None:
        label = self._surface_label_of(value)  # a bad surface is refused before anything changes
        self._surface = value
        self._surface_label = label  # once: a YAML path is read here, not every step

    def _surface_label_of(self, surface: SurfaceLike) -> str:
        """The name of ``surface``, checked as the robot will take it: on a simulator (made here or given)
        a name must be a preset (or UnknownSurfaceError lists them); a real arm's surface may be a label."""
        robot = getattr(self, "_robot", None)
        on_simulator = robot is None or getattr(robot, "backend", None) == "sim"
        return surface_ref(surface, simulated=on_simulator).name

    @property
    def surface_name(self) -> str:
        """The surface's name (a YAML surface's declared name), as ``info["surface"]`` reports it."""
        return self._surface_label

    @property
    def robot(self) -> Robot | None:
        """The robot the environment runs on (made at the first ``reset()`` unless one was given)."""
        return self._robot

    def _ensure_robot(self, surface: SurfaceLike) -> Robot:
        if self._robot is None:
            from ttnpb.robot.factory import create_robot

            self._robot = create_robot("sim", surface=surface, sim_config=self.sim_config)
            self._robot_surface = surface
        robot = self._robot
        if not robot.is_connected:
            robot.connect()
        if _surface_name(surface) != _surface_name(self._robot_surface):
            set_surface = getattr(robot, "set_surface", None)
            if set_surface is None:
                raise EnvError(f"the {robot.backend} robot cannot change its surface; remove "
                               "options['surface'] or give a simulator")
            set_surface(surface)
            self._robot_surface = surface
        return robot

    # -- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        if options is not None and not isinstance(options, Mapping):
            raise EnvError(f"WipeEnv.reset options = {options!r}: expected a dict such as "
                           "{'surface': 'foam'}, or None")
        options = dict(options or {})
        unknown = sorted(set(options) - {"surface"})
        if unknown:
            raise EnvError(f"WipeEnv.reset options: unknown key(s) {unknown}; valid keys are ['surface']")
        if "surface" in options:
            self.surface = options["surface"]  # a bad surface is refused and leaves the environment as it was
        super().reset(seed=seed)
        robot = self._ensure_robot(self.surface)
        self._session = WipeSession(robot, self.config)
        trial_seed = int(self.np_random.integers(0, 2**31 - 1))
        obs = self._session.start(seed=trial_seed)
        self.robot_observation = obs
        self.elapsed_steps = 0
        self._episode_over = False
        self._previous_action = self._basic_action.copy()
        return self._observation(obs), {"surface": self._surface_label, "trial_seed": trial_seed,
                                        "task": self.task.name}

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._session is None:
            raise EnvError("WipeEnv.step() called before reset()")
        if self._episode_over:
            raise EnvError("WipeEnv.step(): the episode has ended (terminated or truncated); call reset()")
        session = self._session
        if np.iscomplexobj(action):  # numpy would drop the imaginary part with a warning
            raise EnvError(f"WipeEnv.step(): action {action!r} is complex; expected 3 real numbers")
        try:
            action = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise EnvError(f"WipeEnv.step(): action {action!r} is not an array of 3 numbers") from None
        if action.size != 3:
            raise EnvError(f"WipeEnv.step(): action of shape {action.shape}; expected (3,) (the scaled "
                           "τ_ref_roll, τ_ref_pitch, f_ref_z in [-1, 1])")
        if not np.all(np.isfinite(action)):  # a diverged policy: refused before anything is sent, so that
            # no NaN reaches the arm or the reward (the episode goes on after a valid action)
            raise EnvError(f"WipeEnv.step(): action {np.array2string(action.reshape(-1))} is not finite")
        action = np.clip(action.reshape(3), -1.0, 1.0)  # (3,)
        u = self.input_from_action(action)  # (3,) raw
        try:
            record = session.apply(u)
            if record is not None:
                session.wait()
                obs = session.observe()
                session.check()
            else:
                obs = session.observation
        except SafetyStop as stop:  # the backend stopped the arm itself (a watchdog; the pad off the patch)
            session.violation = stop.violation
            obs = session.observation
        terminated = session.violation is not None
        if terminated:
            session.lift_off()
            obs = session.observe()
        assert obs is not None
        self.elapsed_steps += 1
        forces = torch.as_tensor(np.asarray(obs.forces, dtype=np.float32))[None, None]  # (1, 1, 24, 3)
        with torch.no_grad():
            loss = float(self.task.loss(forces, torch.as_tensor(action)[None, None])[0])
        smooth = float(np.sum((action - self._previous_action) ** 2))
        reward = -(loss + self.task.smoothing_weight * smooth)
        if terminated:
            reward -= self.violation_penalty
        self._previous_action = action.copy()
        self.robot_observation = obs
        truncated = not terminated and self.elapsed_steps >= self.max_steps
        self._episode_over = terminated or truncated
        info = {
            "u": u,  # (3,) the input applied (τ_ref_roll, τ_ref_pitch, f_ref_z)
            "E": self.task.evaluate(np.asarray(obs.forces).reshape(N_TAXELS, N_AXES)),
            "loss": loss,
            "step": self.elapsed_steps,
            "surface": self._surface_label,
            "violation": None if session.violation is None else str(session.violation),
        }
        return self._observation(obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """An (H, W, 3) uint8 picture of the arm (``render_mode="rgb_array"``, simulator only)."""
        if self.render_mode is None:
            return None
        if self._robot is None or not self._robot.is_connected:
            raise EnvError("WipeEnv.render(): call reset() first")
        if self._camera is None:
            width, height = self.render_size
            self._camera = SimCamera(self._robot, width=width, height=height)
        return self._camera.render()

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        if self._robot is not None and self._owns_robot:
            self._robot.disconnect()
            self._robot = None
            self._robot_surface = None
        self._session = None


class SimCamera:
    """Offscreen pictures of the simulated arm (MuJoCo ``Renderer``; needs OpenGL, e.g. ``MUJOCO_GL=egl``
    or ``osmesa`` for software rendering). A free camera looks at the pad from the front left; with
    ``follow=False`` it keeps the point it looked at in the first picture (a steady view for a strip)."""

    def __init__(self, robot: Robot, width: int = 480, height: int = 360, distance: float = 0.55,
                 azimuth: float = 150.0, elevation: float = -22.0, follow: bool = True) -> None:
        if getattr(robot, "backend", None) != "sim" or not hasattr(robot, "model"):
            raise EnvError(f"only the simulator can be drawn, not the {getattr(robot, 'backend', '?')} robot")
        self.robot = robot
        self.width, self.height = int(width), int(height)
        self.distance, self.azimuth, self.elevation = distance, azimuth, elevation
        self.follow = follow
        self._lookat: np.ndarray | None = None  # (3,) [m] where the camera looks
        self._renderer: Any = None
        self._model: Any = None

    def render(self) -> np.ndarray:
        """(height, width, 3) uint8."""
        import mujoco

        robot: Any = self.robot
        if robot.model is not self._model:  # the simulator rebuilds its model when the surface changes
            self.close()
            self._renderer = mujoco.Renderer(robot.model, self.height, self.width)
            self._model = robot.model
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        if self.follow or self._lookat is None:
            pad = np.asarray(robot.true_pad_pose()[:3]) / 1000.0  # [m]
            self._lookat = np.array([pad[0] * 0.6, pad[1], pad[2] + 0.02])
        camera.lookat[:] = self._lookat
        camera.distance, camera.azimuth, camera.elevation = self.distance, self.azimuth, self.elevation
        self._renderer.update_scene(robot.data, camera)
        return np.array(self._renderer.render(), dtype=np.uint8)  # a copy, not the renderer's buffer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
        self._renderer = None
        self._model = None


# --------------------------------------------------------------------------------------------------
# Input policies (the MPC, the Basic input) as agents of the environment
# --------------------------------------------------------------------------------------------------


class PolicyAgent:
    """Runs an :class:`~ttnpb.control.loop.InputPolicy` as an agent: ``action = agent(observation)``.

    The policy sees the robot's full :class:`~ttnpb.robot.base.Observation` (what it sees in
    :func:`~ttnpb.control.loop.run_wipe`) and is reset at the first step of each episode; its u is
    returned scaled to [-1, 1] as the environment's action. The policy's ``prepare()`` runs here
    (:func:`~ttnpb.control.loop.prepare_policy`: the MPC loads its compiled kernels), so on a robot with a
    watchdog make the agent before ``env.reset``, which starts the trial.
    """

    def __init__(self, env: gym.Env, policy: InputPolicy) -> None:
        base = env.unwrapped
        if not isinstance(base, WipeEnv):
            raise EnvError(f"PolicyAgent needs a ttnpb WipeEnv, got {type(base).__name__}")
        self.env = base
        self.policy = policy
        prepare_policy(policy)

    def __call__(self, observation: Any = None) -> np.ndarray:
        obs = self.env.robot_observation
        if obs is None:
            raise EnvError("PolicyAgent: reset the environment before asking for an action")
        step = self.env.elapsed_steps
        if step == 0:
            self.policy.reset(obs)
        return self.env.action_from_input(self.policy(step, obs))


def basic_agent(env: gym.Env) -> PolicyAgent:
    """The paper's Basic controller (τ_ref = 0, f_ref_z = 200) as an agent."""
    return PolicyAgent(env, ConstantInput())


def mpc_agent(env: gym.Env, model: Any, pb: str | np.ndarray = "correct", *, pb_surface: str | None = None,
              wrong_surface: str | None = None, planner: Any = None, recognition: Any = None) -> PolicyAgent:
    """The paper's controllers on the environment's task as an agent, built as ``ttnpb control`` builds
    them (:func:`ttnpb.planning.policies.resolve_pb` and ``make_policy``): the gradient MPC
    (:class:`ttnpb.planning.mpc.MPCPolicy`) or, for ``"basic"``, the constant Basic input.

    ``model``: a :class:`~ttnpb.model.checkpoint.TrainedModel` or a model file path. ``pb``: ``"correct"``
    (the PB learned for ``pb_surface``; by default, for the environment's surface's name), ``"wrong"``
    (that of ``wrong_surface``),
    ``"adaptive"``/``"online"`` (estimated during the run from 0, with ``recognition`` settings), a trained
    surface's name, ``"x,y"``, a (2,) PB, or ``"basic"``.
    """
    from ttnpb.model.checkpoint import load_model
    from ttnpb.planning.policies import make_policy, resolve_pb

    base = env.unwrapped
    if not isinstance(base, WipeEnv):
        raise EnvError(f"mpc_agent needs a ttnpb WipeEnv, got {type(base).__name__}")
    trained = load_model(model) if isinstance(model, (str, Path)) else model
    if isinstance(pb, str):
        resolved = resolve_pb(trained, pb, pb_surface or base.surface_name, wrong_surface)
    else:
        resolved = np.asarray(pb, dtype=np.float64).reshape(2)
    policy = make_policy(trained, base.task, resolved, planner=planner, recognition=recognition,
                         wipe_config=base.config)
    return PolicyAgent(base, policy)


def run_episode(env: gym.Env, agent: Any, seed: int | None = None,
                options: dict[str, Any] | None = None) -> dict[str, Any]:
    """One episode with ``agent(observation) -> action``. Returns the return, E_ave (the mean of
    ``info["E"]`` over the steps), the steps and the violation, if any."""
    observation, _ = env.reset(seed=seed, options=options)
    total, values, steps, info = 0.0, [], 0, {}
    while True:
        observation, reward, terminated, truncated, info = env.step(agent(observation))
        total += reward
        values.append(info["E"])
        steps += 1
        if terminated or truncated:
            break
    return {"return": total, "E_ave": float(np.mean(values)), "steps": steps,
            "violation": info.get("violation")}

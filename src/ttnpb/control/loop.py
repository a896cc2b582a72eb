"""The closed wiping loop: observe -> u -> P-controller -> IK -> robot, one control step at a time.

Every command that moves the arm (sim, collect, recognize, control, the Gymnasium environment) runs this
loop, so the safety layer, the path and the controller are the same everywhere. At step t the loop reads
F_t and x_t, asks the input policy for u_t, turns u_t into the pose target for the next period, sends it
and waits one period; the record of step t is (F_t, x_t, u_t, the target sent, ...), so that
F_{t+1} = h(F_t, x_t, u_t) holds between consecutive records.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from ttnpb.arm.pose import start_pose
from ttnpb.config import BASIC_INPUT, WipeConfig, check_count, check_seed, config_or_default
from ttnpb.control.proportional import ProportionalController
from ttnpb.robot.base import Observation, Robot
from ttnpb.robot.safety import INPUT_NOT_FINITE, SafetyMonitor, SafetyStop, SafetyViolation, first_not_finite

if TYPE_CHECKING:
    from ttnpb.control.surface_path import SurfacePath

logger = logging.getLogger(__name__)


# whether Ctrl-C during run_wipe propagates (after the lift-off) instead of ending the trial with a partial
# result: set by interruption_ends_the_study() around the runs of a study
_INTERRUPTION_ENDS_THE_STUDY: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "interruption_ends_the_study", default=False)


@contextlib.contextmanager
def interruption_ends_the_study() -> Iterator[None]:
    """Within this block, Ctrl-C during :func:`run_wipe` lifts the pad off as always and then raises
    ``KeyboardInterrupt`` instead of returning the steps recorded so far.

    A single trial keeps its partial run (``result.interrupted``; the caller reports it). A study is many
    runs whose figures are compared: a run cut short must not be counted as one of them, and the runs
    after it should not start, so each study runs its units of work inside this block (in the process
    that runs them: the block is a context variable, per thread and per process)."""
    token = _INTERRUPTION_ENDS_THE_STUDY.set(True)
    try:
        yield
    finally:
        _INTERRUPTION_ENDS_THE_STUDY.reset(token)


@dataclass(frozen=True)
class StepRecord:
    """What one control step recorded. All arrays are owned copies."""

    step: int
    time: float  # [s]
    forces: np.ndarray  # (24, 3) F_t [sensor unit]
    hand_position: np.ndarray  # (3,) x_t [mm], FK of measured angles
    u: np.ndarray  # (3,) u_t = (τ_ref_roll, τ_ref_pitch, f_ref_z)
    joint_angles: np.ndarray  # (6,) measured [deg]
    joint_targets: np.ndarray  # (6,) sent at the previous step [deg]
    pose_target: np.ndarray  # (5,) x, y, z [mm], roll, pitch [deg] sent at this step
    true_pad_pose: np.ndarray  # (6,) [mm, deg]; NaN where the backend cannot know it (hardware)


class InputPolicy(Protocol):
    """Chooses u_t from the observation; the random walk, a constant u and the MPC all are one.

    A policy may also define ``prepare()``, which :func:`run_wipe` calls before the trial starts: the
    place to load what its first step would otherwise load while the arm moves (the MPC loads its
    compiled kernels there, about a second on the first trial of a process, which a hardware watchdog
    would report as a missed control step; :func:`prepare_policy`)."""

    def reset(self, obs: Observation) -> None: ...

    def __call__(self, step: int, obs: Observation) -> np.ndarray: ...  # (3,)


def prepare_policy(policy: InputPolicy) -> None:
    """Call the policy's ``prepare()``, where it has one (see :class:`InputPolicy`)."""
    prepare = getattr(policy, "prepare", None)
    if callable(prepare):
        prepare()


class ConstantInput:
    """The Basic controller's input: a fixed u (default τ_ref = 0, f_ref_z = 200)."""

    def __init__(self, u: tuple[float, float, float] = BASIC_INPUT) -> None:
        self.u = np.asarray(u, dtype=np.float64)

    def reset(self, obs: Observation) -> None:
        pass

    def __call__(self, step: int, obs: Observation) -> np.ndarray:
        return self.u.copy()


@dataclass
class WipeResult:
    steps: int  # steps recorded
    violation: SafetyViolation | None = None
    interrupted: bool = False  # stopped by Ctrl-C (the pad was lifted off)
    records: list[StepRecord] = field(default_factory=list)

    @property
    def stopped_early(self) -> bool:
        return self.violation is not None or self.interrupted


class WipeSession:
    """The closed loop one control step at a time: the form a Gymnasium environment needs.

    :func:`run_wipe` drives a session; an environment calls the same pieces in the same order, so the
    P-controller, the safety layer and the path are shared. A control step is::

        violation = session.check()        # safety on the current observation F_t, x_t
        record = session.apply(u)          # clip u_t, P-controller, safety on the target, send, record
        session.wait()                     # advance one control period
        obs = session.observe()            # F_{t+1}, x_{t+1}

    After a violation (``check`` returns it or ``apply`` returns ``None``; ``session.violation`` says
    which) the caller lifts off with :meth:`lift_off`.
    """

    def __init__(self, robot: Robot, config: WipeConfig | None = None,
                 surface_path: SurfacePath | None = None) -> None:
        self.robot = robot
        self.config = config_or_default("wipe config", config, WipeConfig)
        # None: the flat-plane path; otherwise the path, tilt and press direction follow a fitted surface
        self.surface_path = surface_path
        self.controller = self._new_controller()
        self.safety = self._new_safety()
        self.low = np.asarray(self.config.input_range.low, dtype=np.float64)  # (3,)
        self.high = np.asarray(self.config.input_range.high, dtype=np.float64)  # (3,)
        self.observation: Observation | None = None
        self.violation: SafetyViolation | None = None
        self.step_index = 0  # control steps applied since start()

    def start(self, seed: int | None = None) -> Observation:
        """Begin a trial: move to :func:`start_pose`, tare, reset controller and safety state."""
        self.controller = self._new_controller()
        self.safety = self._new_safety()
        self.violation = None
        self.step_index = 0
        self.robot.check_path(self.config.path)  # the simulator's patch must cover it
        self.robot.configure_safety(self.config.safety)  # a hardware watchdog needs the same limits
        start = (start_pose(self.config) if self.surface_path is None
                 else self.surface_path.start_pose(self.config))
        self.observation = self.robot.start_trial(start, seed=seed)
        self.controller.reset(self.observation.pose_target)
        return self.observation

    def _new_controller(self) -> ProportionalController:
        if self.surface_path is None:
            return ProportionalController(self.config.controller)
        return self.surface_path.controller(self.config.controller)

    def _new_safety(self) -> SafetyMonitor:
        if self.surface_path is None:
            return SafetyMonitor(self.config.safety)
        return self.surface_path.safety(self.config.safety)

    def _current(self) -> Observation:
        if self.observation is None:
            raise RuntimeError("WipeSession.start() must be called before stepping")
        return self.observation

    def check(self) -> SafetyViolation | None:
        """Safety check of the current observation; remembers and returns the violation, if any."""
        violation = self.safety.check(self._current())
        if violation is not None:
            self.violation = violation
        return violation

    def apply(self, u: np.ndarray) -> StepRecord | None:
        """Clip ``u`` (3,) to the input range, run the P-controller, check the target, send it and return
        the step's record; ``None`` if the target broke a safety limit (nothing is sent then)."""
        obs = self._current()
        u = np.asarray(u, dtype=np.float64).reshape(3)  # (3,)
        if (bad := first_not_finite(u)) is not None:  # e.g. a model that diverged: nothing is sent
            self.violation = SafetyViolation(INPUT_NOT_FINITE, bad[1], float("nan"), obs.time,
                                             f"u[{bad[0]}] of the policy's u = {np.array2string(u)}")
            return None
        u = np.clip(u, self.low, self.high)  # (3,)
        period = self.robot.control_period
        target = self.controller.step(obs.forces, u, self.config.path.xy((self.step_index + 1) * period))
        violation = self.safety.check(obs, target)
        if violation is not None:
            self.violation = violation
            return None
        sent = self.robot.send_action(target)
        record = StepRecord(
            step=self.step_index,
            time=obs.time,
            forces=obs.forces.copy(),
            hand_position=obs.hand_position.copy(),
            u=u,
            joint_angles=obs.joint_angles.copy(),
            joint_targets=obs.joint_targets.copy(),
            pose_target=sent.as_array(),
            true_pad_pose=(obs.true_pad_pose.copy() if obs.true_pad_pose is not None
                           else np.full(6, np.nan)),
        )
        self.step_index += 1
        return record

    def wait(self) -> float:
        """Advance one control period; returns the lateness [s] the robot reports. A step later than
        ``safety.max_step_overrun`` is a violation (``max_step_overrun``); the caller then lifts off."""
        lateness = self.robot.wait_next_step()
        overrun = self.config.safety.max_step_overrun  # [s]
        if lateness > overrun and self.violation is None:
            time_s = self._current().time + self.robot.control_period
            self.violation = SafetyViolation("max_step_overrun", lateness, overrun, time_s,
                                             "control step late [s]")
        return lateness

    def observe(self) -> Observation:
        """Read the newest observation and make it the current one."""
        self.observation = self.robot.get_observation()
        return self.observation

    def lift_off(self) -> None:
        """Move the pad away from the surface along its normal (after a violation or an interrupt)."""
        self.robot.lift_off(self.config.safety.lift_off_distance)


def run_wipe(
    robot: Robot,
    policy: InputPolicy,
    steps: int,
    config: WipeConfig | None = None,
    *,
    seed: int | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
    keep_records: bool = True,
    progress: Callable[[int], None] | None = None,
    surface_path: SurfacePath | None = None,
) -> WipeResult:
    """Run one trial of ``steps`` control steps on a connected robot.

    ``surface_path`` (None: the flat-plane path) makes the path, the tilt targets, the press direction
    and the depth limit follow a fitted surface (:mod:`ttnpb.control.surface_path`).
    ``on_step`` receives each record as soon as it exists (the dataset writer flushes from there).
    The pad is lifted off along its normal at the end of every trial. A safety violation ends the trial
    early with ``result.violation`` set; Ctrl-C lifts
    off, sets ``result.interrupted`` and returns (the caller decides how to report it), or inside
    :func:`interruption_ends_the_study` lifts off and raises ``KeyboardInterrupt``. A ``steps`` that is not
    a positive integer, or a ``seed`` that is not one, raises :class:`~ttnpb.config.ConfigError` before the
    robot moves.
    """
    check_count("steps", steps)
    if seed is not None:
        check_seed("seed", seed)
    session = WipeSession(robot, config, surface_path)
    prepare_policy(policy)  # before the start move: a hardware watchdog watches every step after it
    obs = session.start(seed=seed)
    policy.reset(obs)
    result = WipeResult(steps=0)
    try:
        for step in range(steps):
            if step > 0:
                obs = session.observe()
            if session.check() is not None:
                break
            record = session.apply(policy(step, obs))
            if record is None:
                break
            result.steps += 1
            if keep_records:
                result.records.append(record)
            if on_step is not None:
                on_step(record)
            if progress is not None:
                progress(1)
            session.wait()
            if session.violation is not None:
                break
    except SafetyStop as stop:  # the backend's own watchdog stopped the arm (hardware)
        session.violation = stop.violation
    except KeyboardInterrupt:
        result.interrupted = True
    result.violation = session.violation
    if result.stopped_early:
        when = session.observation.time if session.observation is not None else float("nan")
        logger.warning("wipe stopped after %d steps: %s", result.steps,
                       result.violation or f"interrupted (Ctrl-C) after t={when:.2f} s")
    # every trial ends with the pad off the surface: an arm left pressing with no loop running is unsafe
    # (and a hardware watchdog would otherwise report the end of the trial as a missed control step)
    session.lift_off()
    if result.interrupted and _INTERRUPTION_ENDS_THE_STUDY.get():
        raise KeyboardInterrupt
    return result

"""The closed wiping loop: observe -> u -> P-controller -> IK -> robot, one control step at a time.

Every command that moves the arm (sim, collect, recognize, control, the Gymnasium environment) runs this
loop, so the safety layer, the path and the controller are the same everywhere. At step t the loop reads
F_t and x_t, asks the input policy for u_t, turns u_t into the pose target for the next period, sends it
and waits one period; the record of step t is (F_t, x_t, u_t, the target sent, ...), so that
F_{t+1} = h(F_t, x_t, u_t) holds between consecutive records.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ttnpb.config import BASIC_INPUT, WipeConfig
from ttnpb.control.proportional import ProportionalController
from ttnpb.control.safety import SafetyMonitor, SafetyViolation
from ttnpb.robot.base import Observation, PoseTarget, Robot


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
    """Chooses u_t from the observation; the random walk, a constant u and the MPC all are one."""

    def reset(self, obs: Observation) -> None: ...

    def __call__(self, step: int, obs: Observation) -> np.ndarray: ...  # (3,)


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


def start_pose(config: WipeConfig) -> PoseTarget:
    """Where every trial starts: the path's first point, ``start_z`` high, pad level."""
    x, y = config.path.xy(0.0)
    return PoseTarget(x, y, config.path.start_z, 0.0, 0.0)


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
) -> WipeResult:
    """Run one trial of ``steps`` control steps on a connected robot.

    ``on_step`` receives each record as soon as it exists (the dataset writer flushes from there).
    A safety violation lifts the pad off and ends the trial with ``result.violation`` set; Ctrl-C lifts
    off, sets ``result.interrupted`` and returns (the caller decides how to report it).
    """
    config = config or WipeConfig()
    controller = ProportionalController(config.controller)
    safety = SafetyMonitor(config.safety)
    start = start_pose(config)
    obs = robot.start_trial(start, seed=seed)
    controller.reset(obs.pose_target)
    policy.reset(obs)
    result = WipeResult(steps=0)
    period = robot.control_period
    low = np.asarray(config.input_range.low)
    high = np.asarray(config.input_range.high)
    try:
        for step in range(steps):
            if step > 0:
                obs = robot.get_observation()
            violation = safety.check(obs)
            if violation is not None:
                result.violation = violation
                break
            u = np.clip(np.asarray(policy(step, obs), dtype=np.float64), low, high)  # (3,)
            target = controller.step(obs.forces, u, config.path.xy((step + 1) * period))
            violation = safety.check(obs, target)
            if violation is not None:
                result.violation = violation
                break
            sent = robot.send_action(target)
            record = StepRecord(
                step=step,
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
            result.steps += 1
            if keep_records:
                result.records.append(record)
            if on_step is not None:
                on_step(record)
            if progress is not None:
                progress(1)
            robot.wait_next_step()
    except KeyboardInterrupt:
        result.interrupted = True
    if result.stopped_early:
        robot.lift_off(config.safety.lift_off_distance)
    return result

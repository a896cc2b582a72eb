"""The one robot interface that the simulator and the hardware backends implement.

Modelled on lerobot's ``Robot``: features declared up front, ``connect``/``disconnect`` (also as a context
manager), ``get_observation()`` returning a plain record, ``send_action()`` returning what was really sent
after clipping. The wiping loop, data collection, recognition and control only ever call this interface,
so they never know which backend runs.

Time: a backend advances by one control period in :meth:`Robot.wait_next_step` (the simulator integrates
its physics for that long; hardware sleeps until the next tick and reports overruns).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from ttnpb.arm.pose import PoseTarget, pad_normal
from ttnpb.config import PathConfig, SafetyConfig
from ttnpb.errors import TTNPBError
from ttnpb.sensor.layout import N_AXES, N_TAXELS


class RobotError(TTNPBError, RuntimeError):
    """A backend failed: not connected, a failed read, a bad reply. The message says what and where."""


@dataclass(frozen=True)
class Observation:
    """One reading of the robot and the skin at one control step. Arrays are owned copies."""

    forces: np.ndarray  # (24, 3) taxel forces [sensor unit], offset removed, pad frame
    joint_angles: np.ndarray  # (6,) measured joint angles [deg]
    hand_position: np.ndarray  # (3,) pad centre from FK of the *measured* angles [mm] (x_t of the method)
    joint_targets: np.ndarray  # (6,) last joint targets sent [deg]
    pose_target: PoseTarget  # last pose target sent
    time: float  # [s] since connect (simulated time in the simulator)
    true_pad_pose: np.ndarray | None = None  # (6,) x, y, z [mm], roll, pitch, yaw [deg]; simulator only
    sensor_age: float = 0.0  # [s] age of the taxel frame when read

    def __post_init__(self) -> None:
        if self.forces.shape != (N_TAXELS, N_AXES):
            raise ValueError(f"Observation.forces has shape {self.forces.shape}, expected (24, 3)")
        if self.joint_angles.shape != (6,) or self.hand_position.shape != (3,):
            raise ValueError("Observation.joint_angles must be (6,) and hand_position (3,)")

    @property
    def mean_fz(self) -> float:
        """F^ave_z [sensor unit]."""
        return float(self.forces[:, 2].mean())


class Robot(abc.ABC):
    """An arm with the uSkin pad that follows pad pose targets at the control rate."""

    #: a short name stored with every recording ("sim", "mycobot")
    backend: str = "abstract"

    def __init__(self) -> None:
        self._connected = False

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._connected

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the backend (build the simulation, open the serial port and the sensor stream)."""

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Release the backend. Safe to call twice."""

    def __enter__(self) -> Robot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def _require_connected(self) -> None:
        if not self._connected:
            raise RobotError(f"{type(self).__name__} is not connected; call connect() first")

    # -- per trial ---------------------------------------------------------------------------------
    def configure_safety(self, config: SafetyConfig) -> None:
        """Receive the run's safety limits before a trial starts (the wiping loop calls this).

        A backend with its own watchdog (hardware: sensor age, failed reads, missed steps, force limits
        between steps) uses them; the default ignores them, as the loop's :class:`SafetyMonitor` checks
        every step anyway.
        """
        return None

    def check_path(self, path: PathConfig) -> None:
        """Refuse, before the arm moves, a wiping path this backend cannot wipe (the wiping loop calls
        this at the start of each trial). The simulator refuses a path its surface patch does not cover;
        the default accepts every path (a real desk reaches as far as the arm does).
        """
        return None

    @abc.abstractmethod
    def start_trial(self, start: PoseTarget, seed: int | None = None) -> Observation:
        """Move to ``start`` (above the surface, no contact), remove the sensor offset, and return the
        first observation. ``seed`` seeds the backend's randomness (sensor noise in the simulator)."""

    @property
    def sensor_offset(self) -> np.ndarray | None:
        """(24, 3) the no-contact reading [raw sensor unit] removed at the last :meth:`start_trial`, or
        None where the backend does not report it. Data collection stores it with every trial."""
        return None

    # -- per control step --------------------------------------------------------------------------
    @abc.abstractmethod
    def get_observation(self) -> Observation:
        """The newest reading. Never blocks longer than a fraction of a control period."""

    @abc.abstractmethod
    def send_action(self, target: PoseTarget) -> PoseTarget:
        """Solve IK for ``target`` and send the joint targets. Returns the pose target really used
        (after the backend's own clipping to joint and workspace limits)."""

    @abc.abstractmethod
    def wait_next_step(self) -> float:
        """Advance to the next control step. Returns the time [s] by which the step was late (0 if on
        time; always 0 in the simulator)."""

    @property
    @abc.abstractmethod
    def control_period(self) -> float:
        """[s] one control step (0.2 s at 5 Hz)."""

    def lift_off(self, distance: float, steps: int = 3) -> None:
        """Move the pad ``distance`` [mm] away from the surface along its normal and hold there.

        Used by the safety layer; backends may override with something faster, never slower.
        """
        obs = self.get_observation()
        target = obs.pose_target
        normal = pad_normal(target)  # (3,) unit vector out of the skin, world frame
        lifted = target.replace(
            x=target.x - distance * normal[0],
            y=target.y - distance * normal[1],
            z=target.z - distance * normal[2],
        )
        for _ in range(steps):
            self.send_action(lifted)
            self.wait_next_step()

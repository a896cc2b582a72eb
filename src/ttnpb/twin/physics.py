"""The simulated arm and skin stepped in real time: the twin's physics.

A background thread advances the MuJoCo model (:class:`ttnpb.robot.sim.SimRobot`, the same model as the
simulator backend) by one skin sample period at a time, paced by the wall clock, and publishes the
newest measured joint angles and raw skin reading. Joint targets arriving over the serial link move the
servo set points as the simulator backend does within a control step: a linear ramp from where the set
points are to the new targets over ``ramp_time`` (the control period), stretched where the move is
larger than the servos' speed allows (``servo_rate`` [deg/s] per pymycobot speed unit). So a step sent on
time behaves as in the simulator; one sent late, or read late, shows what the wire costs.

Skin frames are raw 16-bit counts: ``32768 + reading``, the reading being the simulated skin's output in
sensor units (offset, drift and noise included; gain 1 count per unit, as ``skin.gain = 1`` in hw.yaml).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from ttnpb.config import check_positive, check_value, convert_value
from ttnpb.robot.base import PoseTarget
from ttnpb.robot.mycobot.xela import RAW_ZERO
from ttnpb.robot.sim import SimRobot

logger = logging.getLogger(__name__)

#: [deg/s per pymycobot speed unit] the twin's servo speed limit (speed 50: 100 deg/s)
DEFAULT_SERVO_RATE = 2.0
#: the thread resynchronises with the wall clock when it falls this far behind [s]
MAX_LAG = 0.2


class ServoRamp:
    """Set points (6,) [deg] that move linearly from ``start`` to ``goal`` over ``duration`` [s]."""

    def __init__(self, angles: np.ndarray, now: float) -> None:
        self.start = np.asarray(angles, dtype=np.float64).copy()
        self.goal = self.start.copy()
        self.t0 = now
        self.duration = 0.0

    def at(self, now: float) -> np.ndarray:
        if self.duration <= 0:
            return self.goal.copy()
        share = min(1.0, max(0.0, (now - self.t0) / self.duration))
        return self.start + (self.goal - self.start) * share

    def retarget(self, goal: np.ndarray, now: float, duration: float) -> None:
        self.start = self.at(now)
        self.goal = np.asarray(goal, dtype=np.float64).copy()
        self.t0, self.duration = now, duration


class TwinPhysics:
    """The MuJoCo arm and skin in real time, driven through :meth:`command` (an ``ArmModel``). A bad
    ``ramp_time`` or ``servo_rate`` raises :class:`~ttnpb.config.ConfigError` naming it."""

    def __init__(self, robot: SimRobot, start: PoseTarget, *, seed: int = 0, ramp_time: float | None = None,
                 servo_rate: float = DEFAULT_SERVO_RATE) -> None:
        ramp_time = convert_value(float, robot.control_period if ramp_time is None else ramp_time,
                                  "TwinPhysics ramp_time")
        check_value(ramp_time >= 0, "TwinPhysics ramp_time", ramp_time, "seconds >= 0")
        servo_rate = convert_value(float, servo_rate, "TwinPhysics servo_rate")
        check_positive("TwinPhysics servo_rate", servo_rate)
        self.robot = robot
        self.start_pose = start
        self.seed = seed
        self.ramp_time = ramp_time  # [s]
        self.servo_rate = servo_rate  # [deg/s per speed unit]
        self.lag_events = 0  # times the thread fell more than MAX_LAG behind the wall clock
        self.samples = 0  # skin samples simulated
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._angles = np.zeros(6)  # (6,) [deg] newest measured
        self._raw = np.full((24, 3), float(RAW_ZERO))  # (24, 3) [raw count] newest skin frame, pad order
        self._ramp = ServoRamp(np.zeros(6), time.monotonic())

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> TwinPhysics:
        self.robot.connect()
        q = self.robot.rest_at(self.start_pose, self.seed)
        with self._lock:
            self._ramp = ServoRamp(q, time.monotonic())
            self._angles = self.robot.measured_joint_angles()
            self._raw = RAW_ZERO + self.robot.skin.reading
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="twin-physics", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.robot.disconnect()

    # -- ArmModel ----------------------------------------------------------------------------------
    def measured_angles(self) -> np.ndarray:
        with self._lock:
            return self._angles.copy()

    def command(self, angles: np.ndarray, speed: int) -> None:
        now = time.monotonic()
        with self._lock:
            distance = float(np.max(np.abs(np.asarray(angles) - self._ramp.at(now))))  # [deg]
            duration = max(self.ramp_time, distance / (self.servo_rate * max(int(speed), 1)))
            self._ramp.retarget(angles, now, duration)

    # -- the skin ----------------------------------------------------------------------------------
    def raw_counts(self, sensor_id: int = 1) -> np.ndarray:
        """(24, 3) [raw count] the newest skin frame in pad order (sensor 1 is the pad)."""
        with self._lock:
            return self._raw.copy()

    def true_pad_pose(self) -> np.ndarray:
        """(6,) the simulated pad's pose [mm, deg] (what FK of the encoders cannot see)."""
        with self._lock:
            return self.robot.true_pad_pose()

    # -- the thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        period = self.robot.sample_period  # [s]
        next_tick = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now < next_tick:
                time.sleep(next_tick - now)
            elif now - next_tick > MAX_LAG:  # the host could not keep up: skip ahead, do not race
                self.lag_events += 1
                next_tick = now
            with self._lock:
                reading = self.robot.step_servos(self._ramp.at(next_tick))  # (24, 3) [sensor unit]
                self._angles = self.robot.measured_joint_angles()
                self._raw = RAW_ZERO + reading
            self.samples += 1
            next_tick += period

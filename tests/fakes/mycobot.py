"""The package's myCobot serial port (:class:`ttnpb.twin.mycobot_serial.MyCobotSerial`) on a kinematic
arm whose joints move towards the last target at ``rate_per_speed * speed`` [deg/s]: pymycobot's own
code runs against it in the driver's unit tests. Switches: ``silent`` (no reply to angle reads) and
``reply_delay`` [s] (replies late), the twin's stalled-serial and latency faults."""

from __future__ import annotations

import threading
import time

import numpy as np

from ttnpb.twin.mycobot_serial import MyCobotSerial


class KinematicArm:
    """Joints (6,) [deg] that move towards their target at a speed-proportional rate, nothing else."""

    def __init__(self, start_angles: np.ndarray, rate_per_speed: float) -> None:
        self.angles = np.asarray(start_angles, dtype=np.float64).copy()  # (6,) [deg]
        self.target = self.angles.copy()  # (6,) [deg]
        self.speed = 1
        self.rate_per_speed = rate_per_speed  # [deg/s per pymycobot speed unit]
        self._lock = threading.Lock()
        self._last_update = time.monotonic()

    def measured_angles(self) -> np.ndarray:
        with self._lock:
            now = time.monotonic()
            step = self.rate_per_speed * self.speed * (now - self._last_update)
            self.angles += np.clip(self.target - self.angles, -step, step)
            self._last_update = now
            return self.angles.copy()

    def command(self, angles: np.ndarray, speed: int) -> None:
        self.measured_angles()  # settle the motion so far before the target changes
        with self._lock:
            self.target = np.asarray(angles, dtype=np.float64).copy()
            self.speed = speed


class FakeMyCobot(MyCobotSerial):
    """``with FakeMyCobot(start_angles) as arm: MyCobot280(arm.port, 115200)``."""

    def __init__(self, start_angles: np.ndarray | None = None, rate_per_speed: float = 10.0) -> None:
        super().__init__(KinematicArm(np.zeros(6) if start_angles is None else start_angles, rate_per_speed))

    def current_angles(self) -> np.ndarray:
        """(6,) [deg] where the joints are now (moving towards the target)."""
        return self.arm.measured_angles()

    @property
    def silent(self) -> bool:
        return self.faults.serial_stalled

    @silent.setter
    def silent(self, value: bool) -> None:
        self.faults.serial_stalled = value

    @property
    def reply_delay(self) -> float:
        return self.faults.latency

    @reply_delay.setter
    def reply_delay(self, value: float) -> None:
        self.faults.latency = value

"""The real myCobot 280 with the uSkin pad, behind the same :class:`~ttnpb.robot.base.Robot` interface as
the simulator.

- Arm: pymycobot's ``MyCobot280`` on the serial port of the configured variant (M5: USB serial at
  115200 baud; Pi: ``/dev/ttyAMA0`` at 1000000), in fresh mode (the newest command wins). One background
  thread owns the port: it writes the newest joint command as soon as there is one and otherwise reads
  the joint angles at ``read_rate``; a lift-off is written at once by the thread that orders it, even
  while a read waits for its reply. A read that returns −1, garbage or nothing (pymycobot retries and
  gives up after about 1.5 s) is a failed read; the control step never waits for one, it uses the newest
  good reading and the watchdog stops the arm when that is older than ``max_read_age``.
- Kinematics: IK on the host and FK of the measured angles with
  :class:`ttnpb.arm.kinematics.ArmKinematics`, the simulator's own model, with the pad's tool offset
  from the config and the vendor's joint limits; ``x_t`` is the pad centre from FK of the measured angles.
- Skin: :class:`ttnpb.robot.mycobot.xela.XelaClient`, tared at every :meth:`MyCobotRobot.start_trial`.
- Safety: :class:`ttnpb.robot.mycobot.watchdog.Watchdog` (sensor age, robot reads, missed steps, force
  limits between steps); any trip lifts the pad off along its normal and refuses further motion.

pymycobot (the ``hardware`` extra) is imported only when :meth:`MyCobotRobot.connect` runs.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.arm.kinematics import DEFAULT_TOOL_OFFSET_MM, ArmKinematics
from ttnpb.arm.pose import PoseTarget, pad_normal
from ttnpb.config import SafetyConfig
from ttnpb.robot.base import Observation, Robot, RobotError
from ttnpb.robot.mycobot.config import HardwareConfig, MyCobotConfig
from ttnpb.robot.mycobot.watchdog import Watchdog
from ttnpb.robot.mycobot.xela import XelaClient
from ttnpb.robot.safety import SafetyMonitor, SafetyViolation

logger = logging.getLogger(__name__)

N_JOINTS = 6
REACH_TOLERANCE = (0.5, 0.5)  # [mm], [deg]: an IK solution this close to its target reaches it
READ_LATENCY_WINDOW = 200  # readings kept for the latency statistics


# --------------------------------------------------------------------------------------------------
# The serial link: one thread owns the port
# --------------------------------------------------------------------------------------------------


@dataclass
class LinkStats:
    """Counters of the serial thread (for ``ttnpb hw check`` and the logs)."""

    reads: int = 0  # good joint readings
    failed_reads: int = 0  # −1, malformed or no reply
    commands: int = 0  # joint commands written
    failed_writes: int = 0  # joint commands the port refused (cable pulled, device gone)
    last_error: str = ""
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=READ_LATENCY_WINDOW))  # [s]
    first_read: float | None = None  # monotonic [s]
    last_read: float | None = None

    @property
    def read_rate(self) -> float:
        """[Hz] good readings per second since the first."""
        if self.first_read is None or self.last_read is None or self.reads < 2:
            return 0.0
        span = self.last_read - self.first_read
        return (self.reads - 1) / span if span > 0 else 0.0


@dataclass
class _Command:
    angles: list[float]  # (6,) [deg]
    speed: int
    written: threading.Event = field(default_factory=threading.Event)  # set once the write was tried
    error: str = ""  # why the port refused it ("" once it is on the wire)


class SerialWriteError(RuntimeError):
    """The serial port refused a write. Not a ``serial.SerialException``, so that pymycobot's write, which
    logs and drops those, lets it through to :class:`ArmLink`."""


def raise_write_errors(driver: Any) -> None:
    """Make the driver's writes raise :class:`SerialWriteError` when the port refuses them. pymycobot
    catches the ``SerialException`` of a vanished port (cable pulled) and returns as if the command had
    been sent; a lift-off that never reached the arm must not be reported as done."""
    import serial

    port = getattr(driver, "_serial_port", None)
    if port is None:  # another pymycobot layout: its writes stay as they are
        return
    write = port.write

    def checked_write(data: Any) -> Any:
        try:
            return write(data)
        except serial.SerialException as err:
            raise SerialWriteError(f"{port.port}: {err}") from None

    port.write = checked_write


def valid_angles(reply: Any) -> np.ndarray | None:
    """pymycobot's ``get_angles()`` reply as (6,) [deg], or None for −1, an empty or a malformed reply."""
    if not isinstance(reply, (list, tuple)) or len(reply) != N_JOINTS:
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in reply):
        return None
    angles = np.asarray(reply, dtype=np.float64)
    if np.any(np.abs(angles) > 200.0):  # beyond any joint's travel: a corrupted frame
        return None
    return angles


class ArmLink:
    """The myCobot's serial port behind a thread: non-blocking commands, newest joint reading with age."""

    def __init__(self, config: MyCobotConfig) -> None:
        self.config = config
        self.stats = LinkStats()
        self._driver: Any = None
        self._cond = threading.Condition()
        self._pending: _Command | None = None
        self._angles: np.ndarray | None = None  # (6,) newest good reading [deg]
        self._received: float | None = None  # its monotonic time [s]
        self._stop = False
        self._thread: threading.Thread | None = None
        # serialises writes of the serial thread and of an urgent command from another thread; pymycobot's
        # own lock is off, as it would hold an urgent lift-off behind a read waiting ~1.5 s for a reply
        self._write_lock = threading.Lock()

    def open(self) -> None:
        port, baud = self.config.serial_port, self.config.serial_baudrate
        try:
            from pymycobot import MyCobot280
        except ImportError as err:
            raise RobotError("the mycobot backend needs pymycobot: pip install 'ttnpb[hardware]' "
                             f"({err})") from None
        try:
            self._driver = MyCobot280(port, str(baud), timeout=self.config.serial_timeout, thread_lock=False)
        except Exception as err:  # pyserial raises SerialException (an OSError subclass) and ValueError
            raise RobotError(f"myCobot: cannot open serial port {port} at {baud} baud ({err})") from None
        raise_write_errors(self._driver)
        self._driver.set_fresh_mode(1)
        mode = self._driver.get_fresh_mode()
        angles = valid_angles(self._driver.get_angles())
        if angles is None:
            self._driver.close()
            raise RobotError(f"myCobot: no joint angles from {port} at {baud} baud; check the cable, the "
                             f"baud rate of the variant ({self.config.variant!r}) and that the M5 base "
                             "runs 'Transponder -> USB UART'")
        if mode != 1:
            self._driver.close()
            raise RobotError(f"myCobot on {port}: fresh mode not confirmed (get_fresh_mode() = {mode!r})")
        self._store(angles, 0.0)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="mycobot-serial", daemon=True)
        self._thread.start()
        logger.info("myCobot: %s at %d baud, fresh mode on, joints %s deg", port, baud, np.round(angles, 1))

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=3.0)
            self._thread = None
        if self._driver is not None:
            try:
                self._driver.close()
            except Exception:  # noqa: BLE001 - the port may already be gone (cable pulled)
                pass
            self._driver = None

    # -- used by the control thread (never blocks on the port) ---------------------------------------
    def command(self, angles: np.ndarray, speed: int, urgent: bool = False) -> _Command:
        """Queue joint targets (6,) [deg]; a newer command replaces one not yet written. Returns the
        command: its ``written`` event is set once the write was tried, ``error`` says why it failed.
        ``urgent`` (a lift-off) writes it from the calling thread at once, even while the serial thread
        waits for a reply (the link is full duplex)."""
        command = _Command([float(a) for a in angles], int(speed))
        with self._cond:
            if urgent:
                self._pending = None  # nothing older may follow it
            else:
                self._pending = command
                self._cond.notify_all()
        if urgent:
            self._write(command)
        return command

    def latest(self) -> tuple[np.ndarray | None, float]:
        """(newest good joint reading (6,) [deg] or None, its age [s] (inf if none))."""
        with self._cond:
            angles, received = self._angles, self._received
        if angles is None or received is None:
            return None, float("inf")
        return angles.copy(), time.monotonic() - received

    def read_age(self) -> float:
        return self.latest()[1]

    # -- the serial thread ---------------------------------------------------------------------------
    def _store(self, angles: np.ndarray, latency: float) -> None:
        now = time.monotonic()
        with self._cond:
            self._angles, self._received = angles, now
        self.stats.reads += 1
        self.stats.latencies.append(latency)
        if self.stats.first_read is None:
            self.stats.first_read = now
        self.stats.last_read = now

    def _run(self) -> None:
        read_interval = 1.0 / self.config.read_rate
        next_read = time.monotonic()
        while True:
            with self._cond:
                while not self._stop and self._pending is None and time.monotonic() < next_read:
                    self._cond.wait(max(0.0, next_read - time.monotonic()))
                if self._stop:
                    return
                command, self._pending = self._pending, None
            if command is not None:
                self._write(command)
                continue
            next_read = max(next_read + read_interval, time.monotonic())
            started = time.monotonic()
            try:
                reply = self._driver.get_angles()
            except Exception as err:  # noqa: BLE001 - e.g. the USB cable pulled: a failed read
                reply = f"{type(err).__name__}: {err}"
            angles = valid_angles(reply)
            if angles is None:
                self.stats.failed_reads += 1
                self._note(f"get_angles() failed (reply {reply!r} after {time.monotonic() - started:.2f} s)")
            else:
                self._store(angles, time.monotonic() - started)

    def _write(self, command: _Command) -> None:
        with self._write_lock:
            try:
                self._driver.send_angles(command.angles, command.speed, _async=True)
                self.stats.commands += 1
            except Exception as err:  # noqa: BLE001 - a failed write is reported, the watchdog acts
                command.error = f"{type(err).__name__}: {err}"
                self.stats.failed_writes += 1
                self._note(f"send_angles failed ({command.error})")
        command.written.set()

    def _note(self, problem: str) -> None:
        if problem != self.stats.last_error:
            logger.warning("myCobot: %s", problem)
        self.stats.last_error = problem


# --------------------------------------------------------------------------------------------------
# The robot
# --------------------------------------------------------------------------------------------------


def lifted_target(target: PoseTarget, distance: float) -> PoseTarget:
    """``target`` moved ``distance`` [mm] away from the surface along the pad normal (as Robot.lift_off)."""
    normal = pad_normal(target)  # (3,) out of the skin, towards the surface
    return target.replace(x=target.x - distance * normal[0], y=target.y - distance * normal[1],
                          z=target.z - distance * normal[2])


class MyCobotRobot(Robot):
    """myCobot 280 + uSkin. ``MyCobotRobot.from_config("hw.yaml")``; see docs/hardware.md."""

    backend = "mycobot"

    def __init__(self, config: HardwareConfig | None = None) -> None:
        super().__init__()
        self.config = config or HardwareConfig()
        tool_offset = self.config.robot.tool_offset
        self.kinematics = ArmKinematics(DEFAULT_TOOL_OFFSET_MM if tool_offset is None else tool_offset)
        self.skin = XelaClient(self.config.skin)
        self.link = ArmLink(self.config.robot)
        self.safety = SafetyConfig()
        self._force_monitor = self._make_force_monitor()
        # guards the kinematic model (one MjData, used by the control thread and the watchdog thread)
        # and the pair (last target, last joint targets), so that a lift-off is always the last command
        self._motion_lock = threading.RLock()
        self._t0 = time.monotonic()
        self._target = PoseTarget(0.0, 0.0, 0.0)  # last pose target sent
        self._joint_targets = np.zeros(N_JOINTS)  # (6,) last joint targets sent [deg]
        self._lifted = False
        self._next_tick = 0.0
        self.watchdog = Watchdog(self.config.control_period, self.safety.max_step_overrun, self._probe,
                                 self._on_trip, check_interval=self.config.watchdog.check_interval,
                                 time_origin=self._t0)

    @classmethod
    def from_config(cls, path_or_config: str | Path | HardwareConfig) -> MyCobotRobot:
        """From a ``hw.yaml`` path (see examples/hw.yaml) or a :class:`HardwareConfig`."""
        if isinstance(path_or_config, HardwareConfig):
            return cls(path_or_config)
        return cls(HardwareConfig.from_yaml(path_or_config))

    @property
    def control_period(self) -> float:
        return self.config.control_period

    def _time(self) -> float:
        return time.monotonic() - self._t0

    # -- lifecycle -----------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            return
        self.skin.connect()
        try:
            self.link.open()
        except BaseException:
            self.skin.close()
            raise
        angles, _ = self.link.latest()
        assert angles is not None
        self._joint_targets = angles.copy()
        with self._motion_lock:
            pose = self.kinematics.pad_pose(angles)  # (6,)
        self._target = PoseTarget(*(float(v) for v in pose[:5]))
        self._t0 = time.monotonic()
        self.watchdog.time_origin = self._t0
        self.watchdog.start()
        self._connected = True

    def disconnect(self) -> None:
        if not self._connected:
            return
        try:
            if self.watchdog.armed:
                logger.info("myCobot: disconnecting during a trial; lifting the pad off first")
                self.lift_off(self.safety.lift_off_distance)
        finally:
            self.watchdog.stop()
            self.link.close()
            self.skin.close()
            self._connected = False

    def configure_safety(self, config: SafetyConfig) -> None:
        self.safety = config
        self.watchdog.max_step_overrun = config.max_step_overrun
        self._force_monitor = self._make_force_monitor()

    def _make_force_monitor(self) -> SafetyMonitor:
        """The loop's force limits, tightened to the skin's own (vendor newtons x calibrated factor)."""
        skin_limit = self.config.skin.max_taxel_force  # [sensor unit]
        limits = dataclasses.replace(self.safety,
                                     max_taxel_force=min(self.safety.max_taxel_force, skin_limit))
        return SafetyMonitor(limits, self.kinematics.joint_limits_deg)

    # -- per trial -------------------------------------------------------------------------------------
    def start_trial(self, start: PoseTarget, seed: int | None = None) -> Observation:
        """Move slowly to ``start`` (above the surface), tare the skin there, arm the watchdog.
        ``seed`` is unused: the hardware has no randomness of its own."""
        self._require_connected()
        self.watchdog.disarm()
        angles, age = self.link.latest()
        if angles is None or age > self.config.robot.max_read_age:
            raise RobotError(f"myCobot: no recent joint reading ({age:.2f} s old"
                             f"{self._link_problem('; ')})")
        q = self._solve_start(start, angles)
        with self._motion_lock:
            self._lifted = False
            self.link.command(q, self.config.robot.move_speed)
            self._joint_targets, self._target = q, start
        self._wait_until_reached(q)
        time.sleep(self.config.robot.settle_time)
        self.skin.tare()
        self._force_monitor = self._make_force_monitor()
        self._next_tick = time.monotonic()
        self.watchdog.arm()
        return self.get_observation()

    def _solve_start(self, start: PoseTarget, angles: np.ndarray) -> np.ndarray:
        q = angles
        for _ in range(10):  # the start pose may be far from the current one: iterate the warm start
            with self._motion_lock:
                q = self.kinematics.ik(start, q)
                position_error, angle_error = self.kinematics.pose_error(start, q)
            if position_error <= REACH_TOLERANCE[0] and angle_error <= REACH_TOLERANCE[1]:
                return q
        raise RobotError(f"myCobot: start pose {start} is out of reach (IK error {position_error:.1f} mm, "
                         f"{angle_error:.1f} deg)")

    def _wait_until_reached(self, q: np.ndarray) -> None:
        c = self.config.robot
        deadline = time.monotonic() + c.start_timeout
        while True:
            angles, age = self.link.latest()
            if (angles is not None and age <= c.max_read_age
                    and np.max(np.abs(angles - q)) <= c.start_tolerance):
                return
            if time.monotonic() > deadline:
                error = "no reading" if angles is None else f"{np.max(np.abs(angles - q)):.1f} deg off"
                raise RobotError(f"myCobot: start pose not reached within {c.start_timeout:g} s ({error}; "
                                 f"robot.start_tolerance = {c.start_tolerance:g} deg)")
            time.sleep(0.02)

    # -- per control step ------------------------------------------------------------------------------
    def _observe(self) -> Observation:
        """The newest frame and joint reading, whatever their age."""
        frame = self.skin.read_latest(max_age=float("inf"))
        angles, _ = self.link.latest()
        assert angles is not None  # connect() stored one
        with self._motion_lock:
            position, _rotation = self.kinematics.fk(angles)
            joint_targets, target = self._joint_targets.copy(), self._target
        return Observation(forces=frame.forces, joint_angles=angles, hand_position=position,
                           joint_targets=joint_targets, pose_target=target, time=self._time(),
                           sensor_age=frame.age)

    def _probe(self) -> SafetyViolation | None:
        """The watchdog's health check: sensor age, robot read age, force and joint limits."""
        now = self._time()
        sensor_age = self.skin.age()
        if sensor_age > self.safety.max_sensor_age:
            detail = self.skin.stats.last_error or ("no frame yet" if sensor_age == float("inf") else "")
            return SafetyViolation("sensor_stale", sensor_age, self.safety.max_sensor_age, now, detail)
        read_age = self.link.read_age()
        if read_age > self.config.robot.max_read_age:
            return SafetyViolation("robot_read", read_age, self.config.robot.max_read_age, now,
                                   self.link.stats.last_error)
        return self._force_monitor.check(self._observe())

    def _link_problem(self, before: str, after: str = "") -> str:
        """The serial link's last problem between ``before`` and ``after``, or "" when it has none yet (a
        read still waiting for its reply)."""
        problem = self.link.stats.last_error
        return f"{before}{problem}{after}" if problem else ""

    def _on_trip(self, violation: SafetyViolation) -> None:
        self.lift_off(self.safety.lift_off_distance)

    def get_observation(self) -> Observation:
        self._require_connected()
        self.watchdog.raise_if_tripped()
        if self.watchdog.armed:
            self.watchdog.check()  # the same checks as the thread, now, so every step sees them
            self.watchdog.raise_if_tripped()
        else:
            sensor_age = self.skin.age()
            if sensor_age > self.safety.max_sensor_age:
                self.skin.read_latest(self.safety.max_sensor_age)  # raises StaleFrameError with the detail
            read_age = self.link.read_age()
            if read_age > self.config.robot.max_read_age:
                raise RobotError(f"myCobot: newest joint reading is {read_age:.2f} s old"
                                 f"{self._link_problem(' (', ')')}")
        return self._observe()

    def send_action(self, target: PoseTarget) -> PoseTarget:
        self._require_connected()
        with self._motion_lock:
            self.watchdog.raise_if_tripped()
            if self._lifted:
                raise RobotError("myCobot: the pad has been lifted off; start a new trial to move again")
            q = self.kinematics.ik(target, self._joint_targets)
            position_error, angle_error = self.kinematics.pose_error(target, q)
            sent = target
            if position_error > REACH_TOLERANCE[0] or angle_error > REACH_TOLERANCE[1]:
                reached = self.kinematics.pad_pose(q)  # (6,) the closest pose the joint limits allow
                sent = PoseTarget(*(float(v) for v in reached[:5]))
            self.link.command(q, self.config.robot.speed)
            self._joint_targets, self._target = q, sent
            self.watchdog.beat()
        return sent

    def wait_next_step(self) -> float:
        self._require_connected()
        self._next_tick += self.config.control_period
        now = time.monotonic()
        lateness = 0.0
        if now < self._next_tick:
            time.sleep(self._next_tick - now)
        else:
            lateness = now - self._next_tick
            self._next_tick = now
        self.watchdog.raise_if_tripped()
        return lateness

    def lift_off(self, distance: float, steps: int = 3) -> None:
        """Send the pad ``distance`` [mm] back along its normal from the last target, at ``lift_speed``,
        and accept no further motion until the next trial. Needs no sensor frame and no fresh joint
        reading; returns once the command is on the wire (fresh mode executes it at once)."""
        self.watchdog.disarm()
        with self._motion_lock:
            if self._lifted:
                return
            lifted = lifted_target(self._target, distance)
            q = self.kinematics.ik(lifted, self._joint_targets)
            command = self.link.command(q, self.config.robot.lift_speed, urgent=True)
            self._lifted = True
            self._joint_targets, self._target = q, lifted
        reason = self.watchdog.violation
        logger.warning("myCobot: lifting the pad %.0f mm off along its normal (to z = %.1f mm) at t=%.2f s%s",
                       distance, lifted.z, self._time(), f" after {reason}" if reason else "")
        if not command.written.wait(timeout=2.0):
            logger.error("myCobot: the lift-off command was not written within 2 s (%s)",
                         self.link.stats.last_error)
        elif command.error:
            logger.error("myCobot: the lift-off did not reach the arm (%s); it may still be pressing: "
                         "switch it off or lift the pad by hand", command.error)

    # -- introspection ---------------------------------------------------------------------------------
    @property
    def sensor_offset(self) -> np.ndarray | None:
        """(24, 3) [raw count] the no-contact baseline of the last taring (pad order), None before."""
        return self.skin.baseline if self.skin.is_tared else None

    @property
    def lifted(self) -> bool:
        """True after a lift-off, until the next trial starts."""
        return self._lifted

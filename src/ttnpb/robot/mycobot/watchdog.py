"""The safety watchdog of hardware runs: it stops the arm pressing when the control loop cannot.

The wiping loop's :class:`ttnpb.robot.safety.SafetyMonitor` checks each control step. On hardware a lot
can go wrong between two steps, or stop the steps altogether, so a backend runs a :class:`Watchdog`: a
background thread that, while a trial is armed, calls the backend's ``probe`` every ``check_interval``
(stale or missing sensor frames, a failed or slow robot read, force limits on the newest frame) and
checks the heartbeat the backend gives at every control step (a missed control step: no step for longer
than the control period plus ``SafetyConfig.max_step_overrun``). The first problem *trips* it: the
violation is logged with its time, ``on_trip`` lifts the pad off along its normal and the backend
refuses further motion (:meth:`Watchdog.raise_if_tripped` raises
:class:`ttnpb.robot.safety.SafetyStop`, which the loop turns into ``result.violation``) until the next
trial re-arms it. Ctrl-C reaches the loop as ``KeyboardInterrupt``; the loop lifts off the same way.

Violation names (``SafetyViolation.limit``): ``sensor_stale`` (value: frame age [s], inf if none has
arrived), ``robot_read`` (age of the newest good joint reading [s]), ``missed_control_step`` (the time
by which the step is overdue [s]), and the force limits of :class:`SafetyMonitor`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from ttnpb.robot.safety import SafetyStop, SafetyViolation

logger = logging.getLogger(__name__)

Probe = Callable[[], SafetyViolation | None]
Clock = Callable[[], float]


class Watchdog:
    """Heartbeat and probe checker with a trip latch.

    period: the control period [s]; max_step_overrun: how late [s] a step may be before it counts as
    missed; probe: the backend's health check; on_trip: called once per trip, in the thread that found it;
    clock: monotonic seconds; time_origin: subtracted from the clock in the logged times.
    """

    def __init__(self, period: float, max_step_overrun: float, probe: Probe,
                 on_trip: Callable[[SafetyViolation], None], *, check_interval: float = 0.01,
                 clock: Clock = time.monotonic, time_origin: float = 0.0) -> None:
        self.period = period
        self.max_step_overrun = max_step_overrun
        self.probe = probe
        self.on_trip = on_trip
        self.check_interval = check_interval
        self.clock = clock
        self.time_origin = time_origin
        self._lock = threading.Lock()
        self._armed = False
        self._last_beat = 0.0
        self._violation: SafetyViolation | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.trips: list[SafetyViolation] = []  # every trip since construction, oldest first

    # -- thread ------------------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="ttnpb-watchdog", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self.check_interval):
            try:
                self.check()
            except Exception:  # noqa: BLE001 - a probe bug must not silently end the watchdog
                logger.exception("watchdog: probe failed")

    # -- state -------------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def violation(self) -> SafetyViolation | None:
        """The violation that tripped it since the last :meth:`arm`, or None."""
        return self._violation

    def arm(self) -> None:
        """Start watching (a trial's first control step is next): clears the trip, beats once."""
        with self._lock:
            self._violation = None
            self._last_beat = self.clock()
            self._armed = True

    def disarm(self) -> None:
        """Stop watching (moving to a start pose, taring, after a lift-off); keeps the trip latched."""
        with self._lock:
            self._armed = False

    def beat(self) -> None:
        """The control loop completed a step (the backend calls this when a step's command is sent)."""
        with self._lock:
            self._last_beat = self.clock()

    def now(self) -> float:
        """[s] the watchdog's time, as logged."""
        return self.clock() - self.time_origin

    # -- checks ------------------------------------------------------------------------------------
    def check(self) -> SafetyViolation | None:
        """Run every check once (the thread does this every ``check_interval``); trips on a problem.
        Returns the latched violation, or None. Does nothing while disarmed."""
        if not self._armed:
            return self._violation
        if self._violation is not None:
            return self._violation
        gap = self.clock() - self._last_beat  # [s] since the last control step
        overdue = gap - self.period
        if overdue > self.max_step_overrun:
            self.trip(SafetyViolation("missed_control_step", overdue, self.max_step_overrun, self.now(),
                                      f"no control step for {gap:.3f} s, period {self.period:g} s"))
            return self._violation
        violation = self.probe()
        if violation is not None:
            self.trip(violation)
        return self._violation

    def trip(self, violation: SafetyViolation) -> None:
        """Latch ``violation`` (the first one wins), log it and call ``on_trip`` once."""
        with self._lock:
            if self._violation is not None or not self._armed:
                return
            self._violation = violation
            self._armed = False
            self.trips.append(violation)
        logger.warning("watchdog: %s; lifting the pad off and stopping", violation)
        self.on_trip(violation)

    def raise_if_tripped(self) -> None:
        """:class:`SafetyStop` if it has tripped since the last :meth:`arm`."""
        violation = self._violation
        if violation is not None:
            raise SafetyStop(violation)

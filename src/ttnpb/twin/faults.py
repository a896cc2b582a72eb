"""Faults the twin injects into its wire protocols, switched at run time (thread-safe plain attributes).

Each is what a real set-up does when something goes wrong: a slow USB hub or a loaded host (latency),
a lossy CAN bus or a busy XELA server (dropped frames), a firmware that stops answering (stalled serial
reply), a cable pulled out of the USB-CAN adapter (unplugged sensor). The hardware watchdog must lift the
pad off for each once it exceeds the run's limits (tests/test_twin.py).
"""

from __future__ import annotations

import random
import threading
from dataclasses import dataclass, field

from ttnpb.config import ConfigError, check_field_types, check_seed, is_integer
from ttnpb.errors import TTNPBError

FAULT_NAMES = ("stall_serial", "unplug_sensor")


class FaultError(TTNPBError, ValueError):
    """A fault setting is out of range."""


@dataclass
class Faults:
    """The twin's current faults. ``latency`` and ``drop_rate`` act from the moment they are set."""

    latency: float = 0.0  # [s] added before every serial reply and to every skin frame's delivery
    drop_rate: float = 0.0  # share of skin frames (0..1) never sent, drawn independently per frame
    serial_stalled: bool = False  # the arm stops answering joint-angle reads (commands still move it)
    sensor_unplugged: bool = False  # the skin stream closes and new connections are refused
    seed: int = 0  # of the frame drops
    _rng: random.Random = field(init=False, repr=False)
    _lock: threading.Lock = field(init=False, repr=False, default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.check()
        self._rng = random.Random(self.seed)

    def check(self) -> None:
        try:
            check_field_types(self, "")
        except ConfigError as err:
            raise FaultError(str(err)) from None
        if not self.latency >= 0:
            raise FaultError(f"latency = {self.latency!r}: expected seconds >= 0")
        if not 0.0 <= self.drop_rate <= 1.0:
            raise FaultError(f"drop rate = {self.drop_rate!r}: expected a share in 0..1")
        check_seed("seed", self.seed, FaultError)

    def drop_this_frame(self) -> bool:
        """Draw whether the next skin frame is dropped."""
        if self.drop_rate <= 0.0:
            return False
        with self._lock:
            return self._rng.random() < self.drop_rate


@dataclass(frozen=True)
class ScheduledFault:
    """Switch ``name`` ("stall_serial" or "unplug_sensor") on once the arm has received ``after``
    joint commands (the start move is the first; each control step sends one)."""

    name: str
    after: int

    def __post_init__(self) -> None:
        if self.name not in FAULT_NAMES:
            raise FaultError(f"fault {self.name!r}: expected one of {list(FAULT_NAMES)}")
        if not is_integer(self.after) or self.after < 0:
            raise FaultError(f"fault {self.name} after {self.after!r} commands: expected an integer >= 0")

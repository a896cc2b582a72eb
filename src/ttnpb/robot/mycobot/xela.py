"""uSkin client for the XELA server's WebSocket stream (``xela_server``, configured by ``xServ.ini``).

The server sends a welcome message first, then about 100 messages a second::

    {"message": 1234, "time": 1700000000.12, "sensors": 2,
     "1": {"sensor": "1", "model": "XR1946", "taxels": 24, "data": "7f12,80a0,...", "temp": [...]},
     "2": {...}}

Sensor entries are the keys that are integers. ``data`` is x, y, z per taxel, as a comma-separated string
of hexadecimal counts (server 1.7.6) or as a list of integers (1.7.7); raw counts sit near 32768.

:class:`XelaClient` runs a reader thread that keeps only the newest frame of the configured sensor, with
its arrival time, and reconnects after a drop. :meth:`XelaClient.read_latest` returns that frame in the
pad frame of :mod:`ttnpb.sensor.layout` and in the project's sensor units, or raises
:class:`StaleFrameError` when it is older than the allowed age: a stale frame is an error, not a value.
A frame's age counts from its arrival, plus its lag: how much later than the stream's fastest frame it
arrived by the server's ``time`` stamps, so that a backlog shows even while frames keep arriving.

Mapping onto the pad (``XelaConfig.rotation``, ``axis_signs``): the server streams taxels row by row from
the top left. With rotation r the streamed grid is ``numpy.rot90(pad_grid, r)`` (shape (4, 6) for even
r, (6, 4) for odd r) and each taxel's in-plane force is turned by the same quarter turns; the client turns
both back, then applies ``axis_signs``. Units: ``gain * (raw - baseline)``, see
:mod:`ttnpb.robot.mycobot.config` and docs/hardware.md.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ttnpb.errors import TTNPBError
from ttnpb.robot.mycobot.config import XelaConfig
from ttnpb.sensor.layout import N_AXES, N_COLS, N_ROWS, N_TAXELS

logger = logging.getLogger(__name__)

RAW_ZERO = 32768  # [raw count] the middle of the 16-bit range, where an unloaded taxel reads
LATE_FRAME = 0.05  # [s] a frame's lag (see XelaClient._lag) that is named in the stream's problems


class XelaError(TTNPBError, RuntimeError):
    """The XELA stream cannot be used: no server, no frame, no such sensor."""


class XelaFrameError(XelaError, ValueError):
    """A message from the server is malformed; the message names the field."""


class StaleFrameError(XelaError):
    """The newest frame is older than allowed (or none has arrived)."""

    def __init__(self, age: float, max_age: float, detail: str = "") -> None:
        self.age = age  # [s] inf when no frame has arrived
        self.max_age = max_age  # [s]
        what = ("no uSkin frame has arrived" if age == float("inf")
                else f"newest uSkin frame is {age * 1e3:.0f} ms old")
        super().__init__(f"{what} (max {max_age * 1e3:.0f} ms){detail}")


# --------------------------------------------------------------------------------------------------
# Parsing and mapping (pure functions, also used by the fake server's tests)
# --------------------------------------------------------------------------------------------------


def is_welcome(message: dict[str, Any]) -> bool:
    """The server's first message: ``{"message": "Welcome", ...}`` or ``{"type": "welcome", ...}``."""
    return (isinstance(message.get("message"), str) and message["message"].lower().startswith("welcome")) or \
        str(message.get("type", "")).lower() == "welcome"


def decode_data(data: Any, where: str) -> np.ndarray:
    """``data`` of one sensor entry -> (24, 3) raw counts, in the server's order.

    Accepts the hex string of server 1.7.6 (``"7f12,80a0,..."``) and the integer list of 1.7.7.
    """
    if isinstance(data, str):
        items = [item.strip() for item in data.split(",") if item.strip()]
        try:
            values = [int(item, 16) for item in items]
        except ValueError:
            bad = next(item for item in items if not _is_hex(item))
            raise XelaFrameError(f"{where}.data: {bad!r} is not a hexadecimal count") from None
    elif isinstance(data, list):
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in data):
            bad = next(v for v in data if not isinstance(v, int) or isinstance(v, bool))
            raise XelaFrameError(f"{where}.data: {bad!r} is not an integer count")
        values = data
    else:
        raise XelaFrameError(f"{where}.data: expected a hex string or a list of integers, "
                             f"got {type(data).__name__}")
    if len(values) != N_TAXELS * N_AXES:
        raise XelaFrameError(f"{where}.data: expected {N_TAXELS * N_AXES} values (24 taxels x 3 axes), "
                             f"got {len(values)}")
    raw = np.asarray(values, dtype=np.float64).reshape(N_TAXELS, N_AXES)  # (24, 3) [raw count]
    if raw.min() < 0 or raw.max() > 0xFFFF:
        raise XelaFrameError(f"{where}.data: counts must lie in 0..65535, "
                             f"got {raw.min():.0f}..{raw.max():.0f}")
    return raw


def _is_hex(item: str) -> bool:
    try:
        int(item, 16)
    except ValueError:
        return False
    return True


def parse_message(text: str | bytes, sensor_id: int) -> tuple[np.ndarray, float | None, int | None] | None:
    """One server message -> (raw (24, 3) in server order, server time [s] or None, sequence or None).

    Returns None for the welcome message. Raises :class:`XelaFrameError` naming the bad field.
    """
    try:
        message = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise XelaFrameError(f"message is not JSON: {err}") from None
    if not isinstance(message, dict):
        raise XelaFrameError(f"message: expected a JSON object, got {type(message).__name__}")
    if is_welcome(message):
        return None
    key = str(sensor_id)
    if key not in message:
        available = sorted(k for k in message if k.isdigit())
        raise XelaFrameError(f"message: no sensor {key!r} in this frame; sensors present: {available}")
    entry = message[key]
    where = f"message[{key!r}]"
    if not isinstance(entry, dict):
        raise XelaFrameError(f"{where}: expected an object, got {type(entry).__name__}")
    taxels = entry.get("taxels", N_TAXELS)
    if taxels != N_TAXELS:
        raise XelaFrameError(f"{where}.taxels = {taxels!r}: expected {N_TAXELS} (a 4 x 6 uSkin)")
    if "data" not in entry:
        raise XelaFrameError(f"{where}: missing field 'data'")
    raw = decode_data(entry["data"], where)
    server_time = message.get("time")
    is_number = isinstance(server_time, (int, float)) and not isinstance(server_time, bool)
    if server_time is not None and not is_number:
        raise XelaFrameError(f"message.time = {server_time!r}: expected a number (unix seconds)")
    sequence = message.get("message")
    return raw, (float(server_time) if server_time is not None else None), \
        (sequence if isinstance(sequence, int) and not isinstance(sequence, bool) else None)


def _rotate_in_plane(xy: np.ndarray, quarter_turns: int) -> np.ndarray:
    """Turn (..., 2) vectors by ``quarter_turns`` x 90 deg (counter-clockwise, x towards y)."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    rot = np.array([[c, -s], [s, c]], dtype=np.float64)  # (2, 2)
    return xy @ rot.T


def to_pad_order(raw: np.ndarray, rotation: int) -> np.ndarray:
    """(24, 3) values in the server's streamed order -> (24, 3) in the pad order of ``sensor.layout``.

    The streamed grid is ``rot90(pad_grid, rotation)``: undo the grid turn and the in-plane force turn.
    A quarter turn of the grid as displayed (row down, column right) is a quarter turn the other way in
    the pad's (x, y), because display right is −x and display down is −y; forces turn like the taxels'
    positions (tests/test_xela.py checks this).
    """
    shape = (N_ROWS, N_COLS) if rotation % 2 == 0 else (N_COLS, N_ROWS)
    grid = raw.reshape(*shape, N_AXES)  # (rows, cols, 3) as streamed
    pad = np.rot90(grid, k=-rotation, axes=(0, 1)).reshape(N_TAXELS, N_AXES).copy()  # (24, 3)
    pad[:, :2] = _rotate_in_plane(pad[:, :2], rotation)
    return pad


def from_pad_order(pad: np.ndarray, rotation: int) -> np.ndarray:
    """Inverse of :func:`to_pad_order`: what a server configured with ``rotation`` streams."""
    turned = pad.astype(np.float64, copy=True)  # (24, 3)
    turned[:, :2] = _rotate_in_plane(turned[:, :2], -rotation)
    grid = np.rot90(turned.reshape(N_ROWS, N_COLS, N_AXES), k=rotation, axes=(0, 1))
    return grid.reshape(N_TAXELS, N_AXES).copy()


# --------------------------------------------------------------------------------------------------
# The client
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SkinFrame:
    """One uSkin reading in the pad frame."""

    forces: np.ndarray  # (24, 3) [sensor unit], baseline removed, pad frame
    raw: np.ndarray  # (24, 3) [raw count] in pad order, before baseline removal
    received: float  # time.monotonic() when it arrived [s]
    age: float  # [s] when read
    sequence: int | None  # the server's message counter


@dataclass
class StreamStats:
    """Counters of the reader thread (for ``ttnpb hw check`` and the logs)."""

    frames: int = 0  # good frames of the configured sensor
    malformed: int = 0
    reconnects: int = 0
    last_error: str = ""
    lag: float = 0.0  # [s] newest frame's delay beyond the stream's fastest, by the server's time stamps
    first_frame: float | None = None  # monotonic [s]
    last_frame: float | None = None  # monotonic [s]

    @property
    def rate(self) -> float:
        """[Hz] mean good-frame rate since the first frame."""
        if self.first_frame is None or self.last_frame is None or self.frames < 2:
            return 0.0
        span = self.last_frame - self.first_frame
        return (self.frames - 1) / span if span > 0 else 0.0


class XelaClient:
    """Connects to ``xela_server``, keeps the newest frame of one sensor, tares, converts units.

    Use as a context manager or call :meth:`connect` / :meth:`close`. Thread-safe: the reader thread
    writes the newest frame under a lock; :meth:`read_latest` copies it out.
    """

    def __init__(self, config: XelaConfig | None = None) -> None:
        self.config = config or XelaConfig()
        self._lock = threading.Lock()
        self._raw: np.ndarray | None = None  # (24, 3) newest raw frame, pad order
        self._received: float | None = None  # monotonic time of that frame
        self._sequence: int | None = None
        self._min_transit: float | None = None  # [s] least (arrival - server time stamp) since connecting
        self._baseline = np.full((N_TAXELS, N_AXES), float(RAW_ZERO))  # (24, 3) [raw count]
        self._tared = False
        self._frame_event = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._websocket: Any = None
        self.stats = StreamStats()
        self.server_welcome: dict[str, Any] | None = None

    # -- lifecycle ---------------------------------------------------------------------------------
    def connect(self) -> None:
        """Start the reader thread and wait for the first frame of the configured sensor."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._frame_event.clear()
        self._thread = threading.Thread(target=self._run, name="xela-reader", daemon=True)
        self._thread.start()
        if not self._frame_event.wait(self.config.connect_timeout):
            problem = self.stats.last_error or "no frame arrived"
            self.close()
            raise XelaError(f"uSkin: no frame of sensor {self.config.sensor_id} from {self.config.url} "
                            f"within {self.config.connect_timeout:g} s ({problem}); is xela_server running?")

    def close(self) -> None:
        self._stop.set()
        websocket = self._websocket
        if websocket is not None:
            try:
                websocket.close()
            except Exception:  # noqa: BLE001 - closing a broken socket must not mask the caller's error
                pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> XelaClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_running(self) -> bool:
        return self._thread is not None

    # -- reading -----------------------------------------------------------------------------------
    def age(self) -> float:
        """[s] age of the newest frame; inf when none has arrived."""
        with self._lock:
            received = self._received
        return float("inf") if received is None else time.monotonic() - received

    def read_latest(self, max_age: float) -> SkinFrame:
        """The newest frame in the pad frame and sensor units; :class:`StaleFrameError` if older than
        ``max_age`` [s]."""
        with self._lock:
            raw = None if self._raw is None else self._raw.copy()
            received, sequence = self._received, self._sequence
            baseline = self._baseline.copy()
        now = time.monotonic()
        age = float("inf") if received is None else now - received
        if raw is None or age > max_age:
            detail = f"; last stream problem: {self.stats.last_error}" if self.stats.last_error else ""
            raise StaleFrameError(age, max_age, detail)
        assert received is not None
        return SkinFrame(self.to_units(raw, baseline), raw, received, age, sequence)

    def to_units(self, raw: np.ndarray, baseline: np.ndarray | None = None) -> np.ndarray:
        """(24, 3) raw counts in pad order -> (24, 3) [sensor unit]: ``gain * sign * (raw - baseline)``."""
        base = self._baseline if baseline is None else baseline
        signs = np.asarray(self.config.axis_signs, dtype=np.float64)  # (3,)
        return self.config.gain * signs * (raw - base)

    # -- taring ------------------------------------------------------------------------------------
    @property
    def is_tared(self) -> bool:
        return self._tared

    @property
    def baseline(self) -> np.ndarray:
        """(24, 3) [raw count] the no-contact average removed from every frame (pad order)."""
        with self._lock:
            return self._baseline.copy()

    def tare(self, duration: float | None = None) -> np.ndarray:
        """Average the frames of ``duration`` [s] (default ``config.tare_duration``) with nothing touching
        the skin into the new baseline; returns it, (24, 3) [raw count]."""
        duration = self.config.tare_duration if duration is None else duration
        with self._lock:
            self._min_transit = None  # a new reference for the lag (a step of the server's clock ends here)
        frames: list[np.ndarray] = []
        last_sequence: object = object()
        last_received: float | None = None
        end = time.monotonic() + duration
        while time.monotonic() < end:
            self._frame_event.clear()
            with self._lock:
                raw, received, sequence = self._raw, self._received, self._sequence
            is_new = received != last_received and (sequence is None or sequence != last_sequence)
            if raw is not None and is_new:
                frames.append(raw.copy())
                last_received, last_sequence = received, sequence
            self._frame_event.wait(min(0.05, max(0.0, end - time.monotonic())))
        if len(frames) < self.config.min_tare_frames:
            raise XelaError(f"uSkin taring: only {len(frames)} frames in {duration:g} s (need "
                            f"{self.config.min_tare_frames}); stream problem: "
                            f"{self.stats.last_error or 'none'}")
        baseline = np.mean(frames, axis=0)  # (24, 3) [raw count]
        with self._lock:
            self._baseline = baseline
        self._tared = True
        logger.info("uSkin tared over %.1f s (%d frames); baseline z %.0f..%.0f counts", duration,
                    len(frames), baseline[:, 2].min(), baseline[:, 2].max())
        return baseline.copy()

    # -- reader thread -----------------------------------------------------------------------------
    def _run(self) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        first = True
        while not self._stop.is_set():
            if not first:
                self.stats.reconnects += 1
                if self._stop.wait(self.config.reconnect_interval):
                    break
            first = False
            try:
                with connect(self.config.url, open_timeout=self.config.connect_timeout, proxy=None,
                             max_size=2**22, compression=None) as websocket:
                    self._websocket = websocket
                    with self._lock:
                        self._min_transit = None
                    logger.info("uSkin: connected to %s", self.config.url)
                    while not self._stop.is_set():
                        try:
                            text = websocket.recv(timeout=0.5)
                        except TimeoutError:
                            continue
                        self._handle(text)
            except ConnectionClosed as err:
                if not self._stop.is_set():
                    self._note(f"connection to {self.config.url} closed ({err})")
            except (OSError, TimeoutError) as err:
                self._note(f"cannot connect to {self.config.url} ({err})")
            except Exception as err:  # noqa: BLE001 - the reader must survive any handshake failure
                self._note(f"connection to {self.config.url} failed ({type(err).__name__}: {err})")
            finally:
                self._websocket = None

    def _handle(self, text: str | bytes) -> None:
        try:
            parsed = parse_message(text, self.config.sensor_id)
        except XelaFrameError as err:
            self.stats.malformed += 1
            self._note(f"malformed frame: {err}")
            return
        if parsed is None:
            self.server_welcome = json.loads(text)
            return
        raw, server_time, sequence = parsed
        pad_raw = to_pad_order(raw, self.config.rotation)  # (24, 3)
        now = time.monotonic()
        lag = self._lag(server_time)
        with self._lock:  # a frame that arrives late is as old as its delay
            self._raw, self._received, self._sequence = pad_raw, now - lag, sequence
        self.stats.frames += 1
        if self.stats.first_frame is None:
            self.stats.first_frame = now
        self.stats.last_frame = now
        self._frame_event.set()

    def _lag(self, server_time: float | None) -> float:
        """[s] how much later than the stream's fastest frame (since connecting or the last taring) this
        one arrived, by the server's time stamps: a backlog in the server or the network, which frames
        that keep arriving hide from their arrival time. The offset between the two machines' clocks
        cancels out; a delay as large since connecting does not show. 0 without a time stamp."""
        if server_time is None or not math.isfinite(server_time):
            return 0.0
        transit = time.time() - server_time  # [s] the delay plus the clocks' offset
        with self._lock:
            if self._min_transit is None or transit < self._min_transit:
                self._min_transit = transit
            lag = transit - self._min_transit
        self.stats.lag = lag
        if lag > LATE_FRAME:
            self._note("frames arrive later than the server stamped them (a backlog in the server or "
                       "the network, or a step back of the server's clock: taring again takes a new "
                       "reference)")
        return lag

    def _note(self, problem: str) -> None:
        if problem != self.stats.last_error:
            logger.warning("uSkin: %s", problem)
        self.stats.last_error = problem

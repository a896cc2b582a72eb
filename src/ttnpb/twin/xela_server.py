"""A XELA-compatible server on 127.0.0.1: what ``xela_server`` streams, from any source of raw counts.

The welcome message first, then about ``rate`` messages a second, each
``{"message": <seq>, "time": <unix s>, "sensors": N, "1": {...}, ...}`` with one entry per sensor whose
``data`` is x, y, z per taxel in the server's order, as the 1.7.6 comma-separated hex string
(``encoding="hex"``) or the 1.7.7 integer list (``"list"``). ``source(sensor_id)`` gives the (24, 3) raw
counts in the pad order of :mod:`ttnpb.sensor.layout`; ``rotation`` turns them into the order a server
configured with that ``rotation`` in ``xServ.ini`` streams (the inverse of the client's mapping).

Switches for tests and fault injection (all thread-safe): :meth:`pause` (a gap, the connection stays
open), :meth:`drop_connections` (clients must reconnect), :meth:`inject` (a verbatim message, e.g. a
malformed frame), ``accepting`` (False: every new connection is closed at once) and the shared
:class:`~ttnpb.twin.faults.Faults` (latency, dropped frames, an unplugged sensor).
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from ttnpb.config import ConfigError, check_positive, check_value, convert_value
from ttnpb.robot.mycobot.xela import from_pad_order
from ttnpb.twin.faults import Faults

Source = Callable[[int], np.ndarray]  # sensor id -> (24, 3) raw counts in pad order
ENCODINGS = ("hex", "list")
SERVER_VERSION = "1.7.7"  # what the welcome message announces
SENSOR_MODEL = "XR1946"  # the 4 x 6 uSkin


def check_encoding(encoding: str) -> None:
    """Raise :class:`~ttnpb.config.ConfigError` unless ``encoding`` is one of ``ENCODINGS``."""
    if encoding not in ENCODINGS:
        raise ConfigError(f"unknown XELA data encoding {encoding!r}; expected one of {list(ENCODINGS)}")


def encode_data(raw_streamed: np.ndarray, encoding: str) -> str | list[int]:
    """(24, 3) raw counts in server order -> one sensor entry's ``data`` (rounded, clipped to 16 bits)."""
    check_encoding(encoding)
    counts = np.clip(np.rint(raw_streamed), 0, 0xFFFF).astype(int).reshape(-1)
    if encoding == "hex":
        return ",".join(f"{c:04x}" for c in counts)
    return [int(c) for c in counts]


class XelaServer:
    """``with XelaServer(source=...) as server: ... server.port`` (an ephemeral port unless given).
    A bad setting raises :class:`~ttnpb.config.ConfigError` naming it."""

    def __init__(self, source: Source, sensors: tuple[int, ...] = (1,), encoding: str = "hex",
                 rate: float = 100.0, rotation: int = 0, welcome: bool = True,
                 faults: Faults | None = None, port: int = 0) -> None:
        check_encoding(encoding)
        rate = convert_value(float, rate, "XelaServer rate")
        check_positive("XelaServer rate", rate)
        rotation = convert_value(int, rotation, "XelaServer rotation")
        check_value(rotation in (0, 1, 2, 3), "XelaServer rotation", rotation, "0, 1, 2 or 3 quarter turns")
        port = convert_value(int, port, "XelaServer port")
        check_value(0 <= port <= 65535, "XelaServer port", port, "a TCP port in 0..65535 (0: any free one)")
        self.sensors = sensors
        self.encoding = encoding
        self.rate = rate  # [Hz]
        self.rotation = rotation  # as in xServ.ini: the streamed grid is rot90(pad grid, rotation)
        self.source = source
        self.welcome = welcome
        self.faults = faults or Faults()
        self.requested_port = port
        self.port = port
        self.sequence = 0
        self.connections = 0  # accepted so far
        self.frames_sent = 0
        self.frames_dropped = 0
        self.accepting = True  # False: close every new connection at once (the sensor is gone)
        self._paused_until = 0.0  # monotonic [s]
        self._drop = threading.Event()
        self._injected: queue.Queue[str] = queue.Queue()
        self._server = None
        self._thread: threading.Thread | None = None

    # -- switches ----------------------------------------------------------------------------------
    def pause(self, seconds: float) -> None:
        """Send nothing for ``seconds`` (the connection stays open): a gap in the stream."""
        self._paused_until = time.monotonic() + seconds

    def drop_connections(self) -> None:
        """Close every open connection once (clients are expected to reconnect)."""
        self._drop.set()

    def inject(self, text: str) -> None:
        """Send ``text`` verbatim as the next message (malformed frames)."""
        self._injected.put(text)

    def unplug(self) -> None:
        """The sensor is gone: close the stream and refuse new connections until :meth:`replug`."""
        self.faults.sensor_unplugged = True
        self.drop_connections()

    def replug(self) -> None:
        self.faults.sensor_unplugged = False

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> XelaServer:
        self._server = serve(self._handle, "127.0.0.1", self.requested_port, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="xela-server", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> XelaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- protocol ----------------------------------------------------------------------------------
    def frame(self) -> str:
        """The next data message."""
        self.sequence += 1
        message: dict[str, object] = {"message": self.sequence, "time": time.time(),
                                      "sensors": len(self.sensors)}
        for sensor_id in self.sensors:
            streamed = from_pad_order(self.source(sensor_id), self.rotation)  # (24, 3) server order
            message[str(sensor_id)] = {"sensor": str(sensor_id), "model": SENSOR_MODEL, "taxels": 24,
                                       "data": encode_data(streamed, self.encoding), "temp": [25.0] * 24}
        return json.dumps(message)

    def _refusing(self) -> bool:
        return not self.accepting or self.faults.sensor_unplugged

    def _handle(self, connection: ServerConnection) -> None:
        self.connections += 1
        self._drop.clear()
        if self._refusing():
            connection.close()
            return
        try:
            if self.welcome:
                welcome = {"message": "Welcome", "version": SERVER_VERSION, "sensors": len(self.sensors)}
                connection.send(json.dumps(welcome))
            period = 1.0 / self.rate
            next_send = time.monotonic()
            delayed: deque[tuple[float, str]] = deque()  # (monotonic time due [s], message) under latency
            while not self._drop.is_set() and not self.faults.sensor_unplugged:
                now = time.monotonic()
                if now < next_send:
                    time.sleep(next_send - now)
                next_send += period
                if time.monotonic() < self._paused_until:
                    continue
                try:
                    message = self._injected.get_nowait()
                except queue.Empty:
                    message = self.frame()
                    if self.faults.drop_this_frame():
                        self.frames_dropped += 1
                        continue
                delayed.append((time.monotonic() + self.faults.latency, message))
                while delayed and delayed[0][0] <= time.monotonic():
                    connection.send(delayed.popleft()[1])
                    self.frames_sent += 1
            connection.close()
        except ConnectionClosed:
            pass

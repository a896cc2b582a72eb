"""A fake ``xela_server`` on 127.0.0.1: the welcome message, then frames of one or more 4 x 6 sensors in
either ``data`` encoding (1.7.6 hex string, 1.7.7 integer list), with switches for gaps, drops and
malformed frames. It streams whatever ``source(sensor_id)`` returns, so a test can couple it to a fake
arm's pose."""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable

import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import ServerConnection, serve

from ttnpb.robot.mycobot.xela import RAW_ZERO, from_pad_order

Source = Callable[[int], np.ndarray]  # sensor id -> (24, 3) raw counts in pad order


def idle_source(sensor_id: int) -> np.ndarray:
    """An unloaded sensor: counts near 32768 with a fixed per-sensor offset pattern."""
    pattern = (np.arange(72).reshape(24, 3) * 7 + 11 * sensor_id) % 200 - 100
    return (RAW_ZERO + pattern).astype(np.float64)


def encode_data(raw_streamed: np.ndarray, encoding: str) -> str | list[int]:
    counts = np.clip(np.rint(raw_streamed), 0, 0xFFFF).astype(int).reshape(-1)
    if encoding == "hex":
        return ",".join(f"{c:04x}" for c in counts)
    if encoding == "list":
        return [int(c) for c in counts]
    raise ValueError(f"unknown encoding {encoding!r}")


class FakeXelaServer:
    """``with FakeXelaServer() as server: ... server.port``. All switches are thread-safe."""

    def __init__(self, sensors: tuple[int, ...] = (1,), encoding: str = "hex", rate: float = 100.0,
                 rotation: int = 0, source: Source = idle_source, welcome: bool = True) -> None:
        self.sensors = sensors
        self.encoding = encoding
        self.rate = rate  # [Hz]
        self.rotation = rotation  # as in xServ.ini: the streamed grid is rot90(pad grid, rotation)
        self.source = source
        self.welcome = welcome
        self.sequence = 0
        self.connections = 0  # accepted so far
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

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> FakeXelaServer:
        self._server = serve(self._handle, "127.0.0.1", 0, compression=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="fake-xela", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> FakeXelaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- protocol ----------------------------------------------------------------------------------
    def frame(self) -> str:
        self.sequence += 1
        message: dict[str, object] = {"message": self.sequence, "time": time.time(),
                                      "sensors": len(self.sensors)}
        for sensor_id in self.sensors:
            streamed = from_pad_order(self.source(sensor_id), self.rotation)  # (24, 3) server order
            message[str(sensor_id)] = {"sensor": str(sensor_id), "model": "XR1946", "taxels": 24,
                                       "data": encode_data(streamed, self.encoding), "temp": [25.0] * 24}
        return json.dumps(message)

    def _handle(self, connection: ServerConnection) -> None:
        self.connections += 1
        self._drop.clear()
        if not self.accepting:
            connection.close()
            return
        try:
            if self.welcome:
                welcome = {"message": "Welcome", "version": "1.7.7", "sensors": len(self.sensors)}
                connection.send(json.dumps(welcome))
            period = 1.0 / self.rate
            next_send = time.monotonic()
            while not self._drop.is_set():
                now = time.monotonic()
                if now < next_send:
                    time.sleep(next_send - now)
                next_send += period
                if time.monotonic() < self._paused_until:
                    continue
                try:
                    connection.send(self._injected.get_nowait())
                except queue.Empty:
                    connection.send(self.frame())
            connection.close()
        except ConnectionClosed:
            pass

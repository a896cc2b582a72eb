"""A fake myCobot 280 on a pseudo-terminal that speaks the real serial frame format, so pymycobot's own
code (framing, retries, parsing, its ~1.5 s give-up on a missing reply) runs in the tests.

Frames are ``FE FE <len> <cmd> <payload> FA`` with ``len = len(payload) + 2`` (pymycobot ``common.py``):

- GET_ANGLES (0x20): reply ``FE FE 0E 20`` + six big-endian int16 (degrees x 100) + ``FA``;
- SEND_ANGLES (0x22): six int16 (degrees x 100) and a speed byte; no reply (sent asynchronously);
- SET_FRESH_MODE (0x16) / GET_FRESH_MODE (0x17): the mode byte; IS_POWER_ON (0x12): 1.

The joints move towards the last target at ``rate_per_speed * speed`` [deg/s]. Switches make it stop
answering angle reads (``silent``) or answer them late (``reply_delay``).
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty

import numpy as np

HEADER, FOOTER = 0xFE, 0xFA
GET_ANGLES, SEND_ANGLES = 0x20, 0x22
IS_POWER_ON, SET_FRESH_MODE, GET_FRESH_MODE = 0x12, 0x16, 0x17


def frame(cmd: int, payload: bytes = b"") -> bytes:
    return bytes([HEADER, HEADER, len(payload) + 2, cmd]) + payload + bytes([FOOTER])


class FakeMyCobot:
    """``with FakeMyCobot(start_angles) as arm: MyCobot280(arm.port, 115200)``."""

    def __init__(self, start_angles: np.ndarray | None = None, rate_per_speed: float = 10.0) -> None:
        start = np.zeros(6) if start_angles is None else start_angles
        self.angles = np.asarray(start, dtype=np.float64).copy()  # (6,) [deg]
        self.target = self.angles.copy()  # (6,) [deg]
        self.speed = 1
        self.rate_per_speed = rate_per_speed  # [deg/s per pymycobot speed unit]
        self.fresh_mode = 0
        self.silent = False  # no reply to GET_ANGLES
        self.reply_delay = 0.0  # [s] before answering GET_ANGLES
        self.sent: list[tuple[float, np.ndarray, int]] = []  # (monotonic [s], angles (6,) [deg], speed)
        self.angle_reads = 0
        self.unknown: list[int] = []  # command bytes it does not implement
        self._lock = threading.Lock()
        self._last_update = time.monotonic()
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name="fake-mycobot", daemon=True)

    def __enter__(self) -> FakeMyCobot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        os.close(self._master)
        os.close(self._slave)

    # -- state -------------------------------------------------------------------------------------
    def current_angles(self) -> np.ndarray:
        """(6,) [deg] where the joints are now (moving towards the target)."""
        with self._lock:
            now = time.monotonic()
            step = self.rate_per_speed * self.speed * (now - self._last_update)
            self.angles += np.clip(self.target - self.angles, -step, step)
            self._last_update = now
            return self.angles.copy()

    def last_sent(self) -> np.ndarray:
        with self._lock:
            return self.sent[-1][1].copy()

    # -- wire --------------------------------------------------------------------------------------
    def _serve(self) -> None:
        buffer = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.02)
            if not ready:
                continue
            try:
                buffer += os.read(self._master, 1024)
            except OSError:
                continue
            while True:
                start = buffer.find(bytes([HEADER, HEADER]))
                if start < 0 or len(buffer) < start + 4:
                    break
                length = buffer[start + 2]
                end = start + 3 + length  # index one past the footer
                if len(buffer) < end:
                    break
                packet = bytes(buffer[start:end])
                del buffer[:end]
                if packet[-1] == FOOTER:
                    self._answer(packet[3], packet[4:-1])

    def _answer(self, cmd: int, payload: bytes) -> None:
        if cmd == GET_ANGLES:
            self.angle_reads += 1
            if self.silent:
                return
            if self.reply_delay:
                time.sleep(self.reply_delay)
            counts = np.rint(self.current_angles() * 100).astype(int)
            self._write(frame(GET_ANGLES, struct.pack(">6h", *counts)))
        elif cmd == SEND_ANGLES:
            values = struct.unpack(">6h", payload[:12])
            angles = np.array(values, dtype=np.float64) / 100.0
            self.current_angles()  # settle the motion so far before the target changes
            with self._lock:
                self.target = angles
                self.speed = payload[12]
                self.sent.append((time.monotonic(), angles, payload[12]))
        elif cmd == SET_FRESH_MODE:
            self.fresh_mode = payload[0]
            self._write(frame(SET_FRESH_MODE, bytes([1])))
        elif cmd == GET_FRESH_MODE:
            self._write(frame(GET_FRESH_MODE, bytes([self.fresh_mode])))
        elif cmd == IS_POWER_ON:
            self._write(frame(IS_POWER_ON, bytes([1])))
        else:
            self.unknown.append(cmd)

    def _write(self, data: bytes) -> None:
        try:
            os.write(self._master, data)
        except OSError:
            pass

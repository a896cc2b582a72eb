"""A myCobot 280 on a pseudo-terminal that speaks the real serial frame format, so pymycobot's own code
(framing, retries, parsing, its ~1.5 s give-up on a missing reply) runs against it.

Frames are ``FE FE <len> <cmd> <payload> FA`` with ``len = len(payload) + 2`` (pymycobot ``common.py``):

- GET_ANGLES (0x20): reply ``FE FE 0E 20`` + six big-endian int16 (degrees x 100) + ``FA``;
- SEND_ANGLES (0x22): six int16 (degrees x 100) and a speed byte; no reply (sent asynchronously);
- SET_FRESH_MODE (0x16) / GET_FRESH_MODE (0x17): the mode byte; IS_POWER_ON (0x12): 1.

What the joints do is the :class:`ArmModel`'s business (the twin's MuJoCo arm, or a kinematic stand-in
in the unit tests). Faults (:class:`~ttnpb.twin.faults.Faults`): ``latency`` delays every reply,
``serial_stalled`` leaves angle reads unanswered; :meth:`MyCobotSerial.unplug` closes the port for good.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
import tty
from typing import Protocol

import numpy as np

from ttnpb.twin.faults import Faults

HEADER, FOOTER = 0xFE, 0xFA
GET_ANGLES, SEND_ANGLES = 0x20, 0x22
IS_POWER_ON, SET_FRESH_MODE, GET_FRESH_MODE = 0x12, 0x16, 0x17


def frame(cmd: int, payload: bytes = b"") -> bytes:
    """One serial frame of command ``cmd``."""
    return bytes([HEADER, HEADER, len(payload) + 2, cmd]) + payload + bytes([FOOTER])


class ArmModel(Protocol):
    """What the serial server drives."""

    def measured_angles(self) -> np.ndarray: ...  # (6,) [deg] what the encoders read now

    def command(self, angles: np.ndarray, speed: int) -> None: ...  # (6,) [deg] joint targets, 1..100


class MyCobotSerial:
    """``with MyCobotSerial(arm) as serial: MyCobot280(serial.port, "115200")``."""

    def __init__(self, arm: ArmModel, faults: Faults | None = None) -> None:
        self.arm = arm
        self.faults = faults or Faults()
        self.fresh_mode = 0
        self.sent: list[tuple[float, np.ndarray, int]] = []  # (monotonic [s], angles (6,) [deg], speed)
        self.angle_reads = 0
        self.unknown: list[int] = []  # command bytes it does not implement
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name="mycobot-serial-twin", daemon=True)

    def start(self) -> MyCobotSerial:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_master()
        if self._slave >= 0:
            try:
                os.close(self._slave)
            except OSError:
                pass
            self._slave = -1

    def unplug(self) -> None:
        """The USB cable pulled: the arm stops serving and its end of the port closes, so that every read
        and write of the client's port fails (EIO), as when the device node vanishes."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._close_master()

    def _close_master(self) -> None:
        if self._master >= 0:
            try:
                os.close(self._master)
            except OSError:
                pass
            self._master = -1  # never close the number twice: it may belong to another file by then

    def __enter__(self) -> MyCobotSerial:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def last_sent(self) -> np.ndarray:
        """(6,) [deg] the newest joint targets received."""
        with self._lock:
            return self.sent[-1][1].copy()

    @property
    def commands_received(self) -> int:
        with self._lock:
            return len(self.sent)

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

    def _reply(self, data: bytes) -> None:
        if self.faults.latency > 0:
            time.sleep(self.faults.latency)
        try:
            os.write(self._master, data)
        except OSError:
            pass

    def _answer(self, cmd: int, payload: bytes) -> None:
        if cmd == GET_ANGLES:
            self.angle_reads += 1
            if self.faults.serial_stalled:
                return
            counts = np.rint(self.arm.measured_angles() * 100).astype(int)
            self._reply(frame(GET_ANGLES, struct.pack(">6h", *counts)))
        elif cmd == SEND_ANGLES and len(payload) >= 13:
            angles = np.array(struct.unpack(">6h", payload[:12]), dtype=np.float64) / 100.0  # (6,) [deg]
            self.arm.command(angles, payload[12])
            with self._lock:
                self.sent.append((time.monotonic(), angles, payload[12]))
        elif cmd == SET_FRESH_MODE and payload:
            self.fresh_mode = payload[0]
            self._reply(frame(SET_FRESH_MODE, bytes([1])))
        elif cmd == GET_FRESH_MODE:
            self._reply(frame(GET_FRESH_MODE, bytes([self.fresh_mode])))
        elif cmd == IS_POWER_ON:
            self._reply(frame(IS_POWER_ON, bytes([1])))
        else:
            self.unknown.append(cmd)

"""The package's XELA-compatible server (:class:`ttnpb.twin.xela_server.XelaServer`) with a fixed,
unloaded sensor as its default source, for the client's tests."""

from __future__ import annotations

import numpy as np

from ttnpb.robot.mycobot.xela import RAW_ZERO
from ttnpb.twin.xela_server import Source, XelaServer, encode_data

__all__ = ["FakeXelaServer", "Source", "encode_data", "idle_source"]


def idle_source(sensor_id: int) -> np.ndarray:
    """An unloaded sensor: counts near 32768 with a fixed per-sensor offset pattern."""
    pattern = (np.arange(72).reshape(24, 3) * 7 + 11 * sensor_id) % 200 - 100
    return (RAW_ZERO + pattern).astype(np.float64)


class FakeXelaServer(XelaServer):
    """``with FakeXelaServer() as server: ... server.port``; streams :func:`idle_source` by default."""

    def __init__(self, sensors: tuple[int, ...] = (1,), encoding: str = "hex", rate: float = 100.0,
                 rotation: int = 0, source: Source = idle_source, welcome: bool = True) -> None:
        super().__init__(source, sensors=sensors, encoding=encoding, rate=rate, rotation=rotation,
                         welcome=welcome)

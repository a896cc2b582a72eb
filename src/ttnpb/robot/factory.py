"""Make a robot backend by name, so commands and experiments never import a backend directly."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ttnpb.errors import TTNPBError
from ttnpb.robot.base import Robot
from ttnpb.robot.surface import SurfaceLike, surface_ref

BACKENDS = ("sim", "mycobot")


class UnknownBackendError(TTNPBError, ValueError):
    pass


def create_robot(backend: str = "sim", *, surface: SurfaceLike | None = None, sim_config: Any = None,
                 hardware_config: str | Path | Any = None, shape: Any = None) -> Robot:
    """``backend`` "sim" (default): the MuJoCo myCobot 280 on ``surface`` (a
    :class:`~ttnpb.robot.surface.SurfaceRef`, a preset name, a YAML path, a
    :class:`ttnpb.sim.materials.SurfaceSpec`, or None for Desk). "mycobot": the real arm and skin
    described by ``hardware_config`` (a YAML path or a config object), whatever the surface names;
    pymycobot is imported only then. ``shape`` (sim only): the surface's shape
    (:func:`ttnpb.sim.shapes.get_shape`), None for flat."""
    if backend == "sim":
        from ttnpb.robot.sim import SimRobot

        return SimRobot(surface=surface_ref(surface if surface is not None else "desk"), config=sim_config,
                        shape=shape)
    if backend == "mycobot":
        from ttnpb.robot.mycobot.robot import MyCobotRobot

        if hardware_config is None:
            raise UnknownBackendError("backend 'mycobot' needs a hardware config (--config hw.yaml)")
        return MyCobotRobot.from_config(hardware_config)
    raise UnknownBackendError(f"unknown backend {backend!r}; valid backends are {list(BACKENDS)}")

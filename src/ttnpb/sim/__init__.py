"""The MuJoCo simulation of the myCobot 280 with the uSkin pad: materials, parameters, model, skin.

The backend that uses them is :class:`ttnpb.robot.sim.SimRobot`.
"""

from ttnpb.sim.config import ArmConfig, SensorConfig, SimConfig
from ttnpb.sim.materials import (
    PRESETS,
    TRAINING_SURFACES,
    SurfaceSpec,
    UnknownSurfaceError,
    get_surface,
    load_surface,
)

__all__ = [
    "PRESETS",
    "TRAINING_SURFACES",
    "ArmConfig",
    "SensorConfig",
    "SimConfig",
    "SurfaceSpec",
    "UnknownSurfaceError",
    "get_surface",
    "load_surface",
]

"""The two fakes coupled into a desk set-up: the fake XELA server streams taxel forces computed from the
fake myCobot's joint angles (rigid FK of the pad, a flat elastic surface), so a closed loop through the
real drivers presses, feels and reacts as on the desk."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fakes.mycobot import FakeMyCobot
from fakes.xela_server import FakeXelaServer, idle_source
from ttnpb.arm.kinematics import ArmKinematics
from ttnpb.arm.pose import PoseTarget, start_pose
from ttnpb.config import WipeConfig, from_dict
from ttnpb.robot.mycobot.config import HardwareConfig
from ttnpb.sensor.layout import TAXEL_XY_MM

# joint angles [deg] of a level pad in front of the base, as the IK's warm start for the start pose
NEAR_START = np.array([19.5, -26.8, -118.7, 55.5, 0.0, 19.5])
GAP = 8.0  # [mm] between the pad at the start pose and the fake surface


@dataclass
class Surface:
    """A flat elastic surface: each taxel reads ``stiffness`` counts per mm it is pressed in."""

    height: float  # [mm] world z of the top
    stiffness: float = 40.0  # [raw count / mm]
    shear_ratio: float = 0.1  # Fy per Fz (the pad sliding along y)


class FakeRig:
    """``with FakeRig() as rig: MyCobotRobot(rig.config(...))``."""

    def __init__(self, surface: Surface | None = None, start: PoseTarget | None = None,
                 encoding: str = "hex") -> None:
        start = start or start_pose(WipeConfig())  # the trials' start pose
        self.start = start
        self.surface_height = start.z - GAP  # [mm] the nominal surface top, GAP below the start pose
        self.surface = surface or Surface(self.surface_height)
        self.kinematics = ArmKinematics()
        start_angles = self.kinematics.ik(start, NEAR_START) + 2.0  # a short move to the start pose
        self.arm = FakeMyCobot(start_angles, rate_per_speed=10.0)
        self.skin = FakeXelaServer(sensors=(1, 2), encoding=encoding, source=self.raw_counts)

    def __enter__(self) -> FakeRig:
        self.arm.__enter__()
        self.skin.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.skin.stop()
        self.arm.__exit__(*exc)

    def pad_taxels_world(self) -> np.ndarray:
        """(24, 3) [mm] taxel centres in the world for the fake arm's current angles."""
        position, rotation = self.kinematics.fk(self.arm.current_angles())
        local = np.zeros((24, 3))
        local[:, :2] = TAXEL_XY_MM
        return position + local @ rotation.T

    def raw_counts(self, sensor_id: int) -> np.ndarray:
        raw = idle_source(sensor_id)  # (24, 3) [raw count] pad order
        if sensor_id != 1:
            return raw
        depth = np.clip(self.surface.height - self.pad_taxels_world()[:, 2], 0.0, None)  # (24,) [mm]
        fz = self.surface.stiffness * depth
        raw[:, 2] += fz
        raw[:, 1] += self.surface.shear_ratio * fz
        return raw

    def config(self, **sections: dict) -> HardwareConfig:
        """A hardware config pointing at the fakes, fast enough for tests; ``sections`` override."""
        data: dict = {
            "control_period": 0.1,
            "robot": {"port": self.arm.port, "read_rate": 50.0, "max_read_age": 0.3, "move_speed": 20,
                      "start_timeout": 5.0, "settle_time": 0.05},
            "skin": {"port": self.skin.port, "sensor_id": 1, "tare_duration": 0.2, "min_tare_frames": 5,
                     "reconnect_interval": 0.05},
        }
        for name, values in sections.items():
            data[name] = {**data.get(name, {}), **values} if isinstance(values, dict) else values
        return from_dict(HardwareConfig, data, "hw")

""":class:`DigitalTwin`: the simulator behind a XELA server and a myCobot serial port, and the
``hw.yaml`` that points the hardware backend at both.

``with DigitalTwin("foam") as twin: create_robot("mycobot", hardware_config=twin.hardware_config())``
runs the real drivers (pymycobot over the pseudo-terminal, the XELA client over the WebSocket) on the
simulated arm. The arm starts at rest at the trials' start pose; the skin streams from the first moment,
untared (the client tares, as on the desk).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ttnpb.arm.pose import start_pose
from ttnpb.config import WipeConfig, from_dict, to_dict
from ttnpb.robot.mycobot.config import HardwareConfig
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import SurfaceSpec
from ttnpb.twin.faults import Faults, ScheduledFault
from ttnpb.twin.mycobot_serial import MyCobotSerial
from ttnpb.twin.physics import DEFAULT_SERVO_RATE, TwinPhysics
from ttnpb.twin.xela_server import XelaServer

TWIN_BAUDRATE = 115200  # what the hw.yaml names; a pseudo-terminal ignores it


class _CommandCounter:
    """The ArmModel the serial port drives: the physics, plus the faults scheduled after N commands."""

    def __init__(self, twin: DigitalTwin) -> None:
        self.twin = twin
        self.count = 0

    def measured_angles(self) -> np.ndarray:
        return self.twin.physics.measured_angles()

    def command(self, angles: np.ndarray, speed: int) -> None:
        self.twin.physics.command(angles, speed)
        self.count += 1
        self.twin._apply_schedule(self.count)


class DigitalTwin:
    """The simulated myCobot 280 and uSkin on ``surface``, served over the real wire protocols."""

    def __init__(self, surface: str | Path | SurfaceSpec = "desk", *, sim_config: SimConfig | None = None,
                 wipe_config: WipeConfig | None = None, encoding: str = "hex", seed: int = 0,
                 faults: Faults | None = None, schedule: Sequence[ScheduledFault] = (),
                 skin_port: int = 0, servo_rate: float = DEFAULT_SERVO_RATE) -> None:
        self.sim_config = sim_config or SimConfig()
        self.wipe_config = wipe_config or WipeConfig()
        self.faults = faults or Faults()
        self.schedule = list(schedule)
        self.physics = TwinPhysics(SimRobot(surface, self.sim_config, self.wipe_config),
                                   start_pose(self.wipe_config), seed=seed, servo_rate=servo_rate)
        self.arm = _CommandCounter(self)
        self.serial = MyCobotSerial(self.arm, self.faults)
        self.skin = XelaServer(self.physics.raw_counts, sensors=(1,), encoding=encoding,
                               rate=self.sim_config.sensor.sample_rate, faults=self.faults, port=skin_port)
        self._started = False

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> DigitalTwin:
        self.physics.start()
        try:
            self.serial.start()
            self.skin.start()
        except BaseException:
            self.stop()
            raise
        self._started = True
        return self

    def stop(self) -> None:
        self.skin.stop()
        self.serial.stop()
        self.physics.stop()
        self._started = False

    def __enter__(self) -> DigitalTwin:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults ------------------------------------------------------------------------------------
    def stall_serial(self, stalled: bool = True) -> None:
        """The arm stops (or resumes) answering joint-angle reads."""
        self.faults.serial_stalled = stalled

    def unplug_sensor(self) -> None:
        """The skin's stream closes and stays closed (new connections are refused)."""
        self.skin.unplug()

    def replug_sensor(self) -> None:
        self.skin.replug()

    def _apply_schedule(self, commands: int) -> None:
        for fault in self.schedule:
            if commands == fault.after:
                {"stall_serial": self.stall_serial, "unplug_sensor": self.unplug_sensor}[fault.name]()

    # -- the hardware config -----------------------------------------------------------------------
    def hardware_config_dict(self, **sections: Any) -> dict[str, Any]:
        """hw.yaml as data: the serial port and the skin's URL of this twin, the simulator's control
        period, tool offset and sensor gain; ``sections`` (e.g. ``skin={"tare_duration": 0.5}``) override."""
        data: dict[str, Any] = to_dict(HardwareConfig())
        data["control_period"] = self.sim_config.control_period
        data["robot"].update(port=self.serial.port, baudrate=TWIN_BAUDRATE,
                             tool_offset=self.sim_config.arm.tool_offset_mm)  # the simulated pad's
        data["skin"].update(host="127.0.0.1", port=self.skin.port, sensor_id=1, rotation=0, gain=1.0,
                            units_per_newton=self.sim_config.sensor.gain)
        for name, values in sections.items():
            data[name] = {**data.get(name, {}), **values} if isinstance(values, dict) else values
        return data

    def hardware_config(self, **sections: Any) -> HardwareConfig:
        return from_dict(HardwareConfig, self.hardware_config_dict(**sections), "twin hw.yaml")

    def hw_yaml(self, **sections: Any) -> str:
        header = (f"# hw.yaml of the digital twin (ttnpb hw twin): myCobot on {self.serial.port}, "
                  f"uSkin at ws://127.0.0.1:{self.skin.port}\n")
        return header + yaml.safe_dump(self.hardware_config_dict(**sections), sort_keys=False)

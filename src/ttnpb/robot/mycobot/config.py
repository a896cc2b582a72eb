"""Typed configuration of the real set-up: the myCobot 280, the uSkin behind the XELA server, the watchdog.

Loaded from YAML with :func:`ttnpb.config.from_dict` (``examples/hw.yaml`` documents every field); an
unknown key or a bad value raises :class:`ttnpb.config.ConfigError` naming the field path. The safety
limits themselves (force, depth, sensor age, step overrun) are the run's :class:`ttnpb.config.SafetyConfig`,
which the wiping loop hands to the backend; this file holds only what is specific to the hardware.

Sensor units (docs/hardware.md, "Units"): a taxel value in the project's units is
``gain * axis_sign * (raw - baseline)``, raw being the XELA server's 16-bit count and baseline the
no-contact average taken at taring. With ``gain = 1`` (default) the units are the paper's: raw counts
with the offset removed. ``units_per_newton`` converts the vendor's force limit (about 3 N of normal
force per taxel) into those units; calibrate it with a known weight. Its default, 960 units per newton,
is the simulator's sensor gain (:class:`ttnpb.sim.config.SensorConfig`): the paper's mean Fz of 200 is
then 5 N of total normal force, about what the 280's servos can press with.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from ttnpb.config import ConfigError, check_field_types, check_positive, check_value, from_dict, load_yaml

#: (port, baud rate) of each myCobot 280 variant (the vendor's defaults): the M5 over its USB serial adapter
#: (base set to "Transponder -> USB UART"), the Pi on its own UART.
VARIANT_SERIAL: dict[str, tuple[str, int]] = {
    "m5": ("/dev/ttyUSB0", 115200),
    "pi": ("/dev/ttyAMA0", 1000000),
}


@dataclass(frozen=True)
class MyCobotConfig:
    """The arm: serial link, command speeds, the pad's tool offset and the background angle reads."""

    variant: str = "m5"  # "m5" or "pi": gives the default port and baud rate
    port: str | None = None  # serial device; None: the variant's default
    baudrate: int | None = None  # [baud]; None: the variant's default
    serial_timeout: float = 0.05  # [s] pyserial's per-byte read timeout
    speed: int = 50  # pymycobot speed (1..100, no unit) of the joint targets streamed each step
    move_speed: int = 20  # pymycobot speed of the slow move to a trial's start pose
    lift_speed: int = 80  # pymycobot speed of a safety lift-off
    read_rate: float = 20.0  # [Hz] background get_angles() rate (the firmware manages about 50)
    max_read_age: float = 0.3  # [s] newest good joint reading older than this: a failed robot read
    tool_offset: float | None = None  # [mm] flange to the skin's surface along the flange z; None: the
    #   kinematic model's default (ttnpb.arm.kinematics.DEFAULT_TOOL_OFFSET_MM, 35 mm)
    start_tolerance: float = 2.0  # [deg] every joint this close to its target ends the start move
    start_timeout: float = 15.0  # [s] longest wait for the start move
    settle_time: float = 0.5  # [s] pause after the start move before taring (the resin arm rattles,
    #   and get_angles() is reported to echo the target on some firmware)

    def __post_init__(self) -> None:
        check_field_types(self, "robot")
        check_value(self.variant in VARIANT_SERIAL, "robot.variant", self.variant,
                    f"one of {sorted(VARIANT_SERIAL)}")
        if self.port is not None:
            check_value(bool(self.port.strip()), "robot.port", self.port, "a serial device path")
        if self.baudrate is not None:
            check_value(self.baudrate > 0, "robot.baudrate", self.baudrate, "a positive integer")
        for name in ("speed", "move_speed", "lift_speed"):
            value = getattr(self, name)
            check_value(1 <= value <= 100, f"robot.{name}", value, "an integer in 1..100")
        if self.tool_offset is not None:
            check_positive("robot.tool_offset", self.tool_offset)
        for name in ("serial_timeout", "read_rate", "max_read_age", "start_tolerance", "start_timeout"):
            check_positive(f"robot.{name}", getattr(self, name))
        check_value(self.settle_time >= 0, "robot.settle_time", self.settle_time, ">= 0")

    @property
    def serial_port(self) -> str:
        return self.port if self.port is not None else VARIANT_SERIAL[self.variant][0]

    @property
    def serial_baudrate(self) -> int:
        return self.baudrate if self.baudrate is not None else VARIANT_SERIAL[self.variant][1]


@dataclass(frozen=True)
class XelaConfig:
    """The uSkin as streamed by ``xela_server``: where, which sensor, how its taxels map onto the pad."""

    host: str = "127.0.0.1"  # machine running xela_server
    port: int = 5000  # its WebSocket port (xServ.ini)
    sensor_id: int = 1  # which sensor of the stream (the integer keys of each message)
    rotation: int = 0  # quarter turns (0..3) from the pad frame's grid to the order the server streams
    axis_signs: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-axis sign after rotation (x, y, z)
    gain: float = 1.0  # [sensor unit / raw count]; 1 keeps the paper's raw units
    units_per_newton: float = 960.0  # [sensor unit / N] normal force per taxel; calibrate (docs/hardware.md)
    max_taxel_newton: float = 3.0  # [N] the vendor's normal-force limit per taxel
    tare_duration: float = 2.0  # [s] of no-contact frames averaged into the baseline
    min_tare_frames: int = 10  # fewer frames than this during taring is an error
    connect_timeout: float = 3.0  # [s] for the WebSocket handshake and the first frame
    reconnect_interval: float = 0.5  # [s] between reconnection attempts after a drop

    def __post_init__(self) -> None:
        check_field_types(self, "skin")
        check_value(bool(self.host.strip()), "skin.host", self.host, "a host name or address")
        check_value(0 < self.port < 65536, "skin.port", self.port, "a TCP port in 1..65535")
        check_value(self.sensor_id >= 1, "skin.sensor_id", self.sensor_id, "a sensor number >= 1")
        check_value(self.rotation in (0, 1, 2, 3), "skin.rotation", self.rotation, "0, 1, 2 or 3")
        for i, sign in enumerate(self.axis_signs):
            check_value(sign in (1.0, -1.0), f"skin.axis_signs[{i}]", sign, "1 or -1")
        for name in ("gain", "units_per_newton", "max_taxel_newton", "tare_duration", "connect_timeout",
                     "reconnect_interval"):
            check_positive(f"skin.{name}", getattr(self, name))
        check_value(self.min_tare_frames >= 1, "skin.min_tare_frames", self.min_tare_frames, ">= 1")

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def max_taxel_force(self) -> float:
        """[sensor unit] the vendor's per-taxel limit converted with the calibratable factor."""
        return self.max_taxel_newton * self.units_per_newton


@dataclass(frozen=True)
class WatchdogConfig:
    """The background checker that lifts the pad off between and during control steps."""

    check_interval: float = 0.01  # [s] how often it looks at sensor age, read age, forces, heartbeats

    def __post_init__(self) -> None:
        check_field_types(self, "watchdog")
        check_positive("watchdog.check_interval", self.check_interval)


@dataclass(frozen=True)
class HardwareConfig:
    """Everything ``--backend mycobot --config hw.yaml`` needs."""

    robot: MyCobotConfig = field(default_factory=MyCobotConfig)
    skin: XelaConfig = field(default_factory=XelaConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    control_period: float = 0.2  # [s] 5 Hz, as in the paper

    def __post_init__(self) -> None:
        check_field_types(self, "")
        check_positive("control_period", self.control_period)
        if 1.0 / self.robot.read_rate > self.control_period:
            raise ConfigError(f"robot.read_rate = {self.robot.read_rate!r}: expected at least one joint "
                              f"reading per control period ({1.0 / self.control_period:g} Hz)")

    @classmethod
    def from_yaml(cls, path: str | Path) -> HardwareConfig:
        if not isinstance(path, (str, os.PathLike)):
            raise ConfigError(f"hardware config {path!r}: expected the path of a YAML file (hw.yaml)")
        return from_dict(cls, load_yaml(path), where=str(path))

"""Parameters of the simulated myCobot 280 and uSkin: arm compliance, sensor model, physics, surface.

Every number has its unit beside it. ``SimConfig.from_yaml`` reads a YAML file whose keys are these field
names (nested for ``arm`` and ``sensor``); an unknown key or a bad value raises
:class:`ttnpb.config.ConfigError` naming the field.

The arm is compliant on purpose: the P-controller settles only if the force rises slowly enough with the
commanded depth and tilt (a total stiffness from pose target to pad below about 0.8 N/mm), and the real
resin arm is that soft. ``docs/simulator.md`` gives every parameter with its reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ttnpb.arm.kinematics import DEFAULT_TOOL_OFFSET_MM
from ttnpb.config import ConfigError, PathConfig, check_field_types, from_dict, load_yaml
from ttnpb.sensor.layout import PAD_SIZE_MM

Six = tuple[float, float, float, float, float, float]


def _check_all(where: str, values: tuple[float, ...], minimum: float, strict: bool) -> None:
    """Every value of ``values`` at least (``strict``: above) ``minimum``; a scalar field passes a 1-tuple
    and is named without an index."""
    for i, value in enumerate(values):
        if value < minimum or (strict and value == minimum):
            relation = ">" if strict else ">="
            name = where if len(values) == 1 else f"{where}[{i}]"
            raise ConfigError(f"{name} = {value!r}: expected a number {relation} {minimum}")


@dataclass(frozen=True)
class ArmConfig:
    """Low rigidity of the resin arm: servo compliance, backlash, link and mount flex, masses."""

    link_masses: Six = (0.20, 0.17, 0.14, 0.09, 0.09, 0.05)  # [kg] links 1..6 (moving parts, ~0.74 kg)
    pad_mass: float = 0.05  # [kg] the printed holder on the flange
    skin_mass: float = 0.03  # [kg] the uSkin module, on the skin mount (arm + pad about 0.82 kg)
    skin_mount_stiffness: float = 2.0  # [N / mm] the soft skin and holder along the pad normal
    skin_mount_damping: float = 8.0  # [N s / m] along the pad normal
    skin_mount_travel: float = 8.0  # [mm] how far the skin can be pushed in before it bottoms out
    # the holder also tilts about the skin's centre (pad x: roll, pad y: pitch); this keeps the tilt loop
    # (k_θ = 0.01 deg per unit of τ) from ringing on rigid surfaces: τ must rise by well under 100 units
    # per degree of commanded tilt, i.e. well under 1.4 N m / rad from pose target to pad
    skin_tilt_stiffness: tuple[float, float] = (0.5, 0.8)  # [N m / rad] about pad x, pad y
    skin_tilt_damping: float = 0.004  # [N m s / rad]
    servo_kp: Six = (60.0, 90.0, 90.0, 60.0, 60.0, 20.0)  # [N m / rad] position servo stiffness
    servo_kv: Six = (0.6, 0.6, 0.5, 0.3, 0.3, 0.15)  # [N m s / rad] servo velocity feedback
    torque_limit: Six = (2.5, 2.5, 2.0, 1.0, 1.0, 0.6)  # [N m] servo force range
    joint_damping: Six = (0.15, 0.15, 0.12, 0.05, 0.05, 0.03)  # [N m s / rad] gear friction, viscous
    armature: Six = (0.004, 0.004, 0.003, 0.001, 0.001, 0.0005)  # [kg m^2] reflected rotor inertia
    frictionloss: Six = (0.02, 0.02, 0.02, 0.01, 0.01, 0.005)  # [N m] dry friction of the gears
    # [deg] half-width of the free play per joint (0: none, no extra hinge); by default on the shoulder and
    # elbow, which carry the pressing load and where it shows most in the pad pose (every extra hinge
    # costs physics time)
    backlash_deg: Six = (0.0, 0.3, 0.3, 0.0, 0.0, 0.0)
    link_flex_stiffness: tuple[float, float] = (120.0, 150.0)  # [N m / rad] bending of links 2 and 3
    lateral_flex_stiffness: float = 80.0  # [N m / rad] out-of-plane bending of link 2
    # [N m / rad] forward nod of the base mount about world y; None: a rigid mount (the default, the link
    # flex already gives the arm its give, and each hinge costs physics time)
    mount_stiffness: float | None = None
    flex_damping: float = 0.3  # [N m s / rad] on every flex hinge
    tool_offset_mm: float = DEFAULT_TOOL_OFFSET_MM  # [mm] flange to the skin surface
    # share of the arm's own weight the servos hold without deflecting (their firmware's slow integral
    # action, modelled as a gravity feed-forward on the actuated joints, updated every sensor sample);
    # the pressing load is taken by the servos' proportional stiffness alone
    servo_gravity_hold: float = 1.0  # [-]

    def __post_init__(self) -> None:
        check_field_types(self, "arm")
        _check_all("arm.link_masses", self.link_masses, 0.0, True)
        _check_all("arm.servo_kp", self.servo_kp, 0.0, True)
        _check_all("arm.torque_limit", self.torque_limit, 0.0, True)
        for name in ("servo_kv", "joint_damping", "armature", "frictionloss", "backlash_deg"):
            _check_all(f"arm.{name}", getattr(self, name), 0.0, False)
        _check_all("arm.link_flex_stiffness", self.link_flex_stiffness, 0.0, True)
        _check_all("arm.lateral_flex_stiffness", (self.lateral_flex_stiffness,), 0.0, True)
        _check_all("arm.skin_tilt_stiffness", self.skin_tilt_stiffness, 0.0, True)
        if self.mount_stiffness is not None:
            _check_all("arm.mount_stiffness", (self.mount_stiffness,), 0.0, True)
        for name in ("pad_mass", "skin_mass", "skin_mount_stiffness", "skin_mount_travel"):
            _check_all(f"arm.{name}", (getattr(self, name),), 0.0, True)
        _check_all("arm.skin_mount_damping", (self.skin_mount_damping,), 0.0, False)
        _check_all("arm.skin_tilt_damping", (self.skin_tilt_damping,), 0.0, False)
        _check_all("arm.flex_damping", (self.flex_damping,), 0.0, False)
        _check_all("arm.tool_offset_mm", (self.tool_offset_mm,), 0.0, True)
        if not 0.0 <= self.servo_gravity_hold <= 1.0:
            raise ConfigError(f"arm.servo_gravity_hold = {self.servo_gravity_hold!r}: "
                              "expected a share in [0, 1]")


@dataclass(frozen=True)
class SensorConfig:
    """The simulated uSkin: contact force [N] -> gain -> offset + drift -> noise -> skin lag, at its rate.

    ``gain`` is the one conversion from newtons to the dimensionless sensor unit: 960 units per newton on
    a taxel, so 5 N spread over the 24 taxels reads as a mean Fz of 200.
    """

    gain: float = 960.0  # [sensor unit / N] per taxel and axis
    offset_spread: float = 300.0  # [sensor unit] std of the per-taxel, per-axis no-contact offsets
    noise_std: float = 1.5  # [sensor unit] white noise on each sample
    drift_rate: float = 0.3  # [sensor unit / sqrt(s)] random-walk drift of each offset
    sample_rate: float = 100.0  # [Hz] the sensor's own sampling rate (XELA server ~100 Hz)
    lag_time_constant: float = 0.01  # [s] first-order lag of the silicone skin (0: none)
    baseline_samples: int = 20  # no-contact samples averaged for the offset in start_trial

    def __post_init__(self) -> None:
        check_field_types(self, "sensor")
        _check_all("sensor.gain", (self.gain,), 0.0, True)
        _check_all("sensor.sample_rate", (self.sample_rate,), 0.0, True)
        for name in ("offset_spread", "noise_std", "drift_rate", "lag_time_constant"):
            _check_all(f"sensor.{name}", (getattr(self, name),), 0.0, False)
        if self.baseline_samples < 1:
            raise ConfigError(f"sensor.baseline_samples = {self.baseline_samples!r}: expected >= 1")


MAX_SUBSTEPS = 10_000  # physics steps per control step (100 at the defaults): beyond, a step takes minutes
MAX_SETTLE_TIME = 60.0  # [s] of physics before each trial's offset is taken (0.4 by default)
# [mm] the patch must reach this far beyond the pad's outline on the wiping path: the compliant arm misses
# its pose targets by a few millimetres, and the tilt loop tilts the pad by up to 5 degrees
PATCH_MARGIN_MM = 10.0

Bounds = tuple[float, float, float, float]  # (x_min, x_max, y_min, y_max) [mm] in the robot base frame


def path_footprint(path: PathConfig, margin: float = PATCH_MARGIN_MM) -> Bounds:
    """Where the pad's outline goes on the wiping path, ``margin`` [mm] added on every side: its centre
    sweeps ``path.center_y ± path.amplitude`` at ``path.center_x`` (the region a depth scan of a curved
    sheet is fitted over too)."""
    half_x = PAD_SIZE_MM[0] / 2.0 + margin
    half_y = path.amplitude + PAD_SIZE_MM[1] / 2.0 + margin
    return (path.center_x - half_x, path.center_x + half_x, path.center_y - half_y, path.center_y + half_y)


@dataclass(frozen=True)
class SimConfig:
    """Everything the MuJoCo backend needs beyond the surface."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    physics_timestep: float = 0.002  # [s]
    control_period: float = 0.2  # [s] one call of wait_next_step (5 Hz)
    surface_height: float = 0.0  # [mm] top of the desk in the robot base frame (the base stands on it)
    surface_center: tuple[float, float] = (190.0, -63.4)  # [mm] centre of the surface patch (x, y)
    surface_size: tuple[float, float] = (160.0, 240.0)  # [mm] extent of the surface patch (x, y)
    skin_friction: float = 0.05  # [-] the slippery tape; the surface's friction is the one that acts
    # the uSkin's silicone over each taxel, in series with every surface (composed like a layer, see
    # ttnpb.sim.materials): it lets a slightly tilted pad spread its load over the taxels on a rigid desk
    skin_timeconst: float = 0.008  # [s] solref time constant of the silicone
    skin_depth: float = 0.6  # [mm] solimp width of the silicone
    settle_time: float = 0.4  # [s] physics run at start_trial before the offset is taken

    def __post_init__(self) -> None:
        check_field_types(self, "")
        _check_all("physics_timestep", (self.physics_timestep,), 0.0, True)
        _check_all("control_period", (self.control_period,), 0.0, True)
        ratio = self.control_period / self.physics_timestep
        if ratio > MAX_SUBSTEPS:  # each control step would run (and hold the skin's samples of) that many
            raise ConfigError(f"control_period = {self.control_period!r} over physics_timestep = "
                              f"{self.physics_timestep!r}: {ratio:.3g} physics steps per control step, "
                              f"expected at most {MAX_SUBSTEPS}")
        if abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError(f"control_period = {self.control_period!r}: expected a whole multiple of "
                              f"physics_timestep = {self.physics_timestep!r}")
        _check_all("surface_size", self.surface_size, 0.0, True)
        _check_all("skin_friction", (self.skin_friction,), 0.0, False)
        _check_all("skin_timeconst", (self.skin_timeconst,), 0.0, False)
        _check_all("skin_depth", (self.skin_depth,), 0.0, False)
        _check_all("settle_time", (self.settle_time,), 0.0, False)
        if self.settle_time > MAX_SETTLE_TIME:
            raise ConfigError(f"settle_time = {self.settle_time!r}: expected at most {MAX_SETTLE_TIME} s")

    @property
    def substeps(self) -> int:
        """Physics steps per control step (100 at 2 ms and 5 Hz)."""
        return round(self.control_period / self.physics_timestep)

    @property
    def patch_bounds(self) -> Bounds:
        """(x_min, x_max, y_min, y_max) [mm] of the surface patch: ``surface_size`` about
        ``surface_center``, the only place the simulated sheet is."""
        (cx, cy), (sx, sy) = self.surface_center, self.surface_size
        return (cx - sx / 2.0, cx + sx / 2.0, cy - sy / 2.0, cy + sy / 2.0)

    def check_on_patch(self, region: Bounds, what: str) -> None:
        """Raise :class:`ConfigError` naming ``surface_center``, ``surface_size`` and their values unless
        ``region`` (x_min, x_max, y_min, y_max) [mm], where the skin may touch the surface (``what``
        says which), lies on the patch. The simulated sheet has no edge: a flat one's contact is a
        plane, which would touch the taxels beyond the patch as well, so nothing may go there."""
        x0, x1, y0, y1 = self.patch_bounds
        if region[0] >= x0 and region[1] <= x1 and region[2] >= y0 and region[3] <= y1:
            return
        raise ConfigError(
            f"surface_center = {self.surface_center!r}, surface_size = {self.surface_size!r}: the surface "
            f"patch spans x {x0:g}..{x1:g}, y {y0:g}..{y1:g} mm, but {what} reaches x {region[0]:g}.."
            f"{region[1]:g}, y {region[2]:g}..{region[3]:g} mm; move or enlarge the patch to cover it")

    def check_path_on_patch(self, path: PathConfig, margin: float = PATCH_MARGIN_MM) -> None:
        """:meth:`check_on_patch` of the pad's footprint on the wiping path (:func:`path_footprint`)."""
        self.check_on_patch(path_footprint(path, margin),
                            f"the pad on the wiping path (path.center_x = {path.center_x!r}, path.center_y = "
                            f"{path.center_y!r}, path.amplitude = {path.amplitude!r} mm, {margin:g} mm "
                            "margin)")

    @classmethod
    def from_yaml(cls, path: str | Path) -> SimConfig:
        return from_dict(cls, load_yaml(path), where=str(path))

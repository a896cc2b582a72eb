"""MJCF of the simulated system: the low-rigidity myCobot 280, the uSkin pad and one surface.

The arm's frames are the nominal DH frames of :mod:`ttnpb.arm.kinematics` (one definition), with
compliance added around them:

* the actuated hinge ``joint{i}`` (what the encoder measures) is driven by a ``position`` actuator with a
  limited ``kp``, velocity gain ``kv`` and ``forcerange`` (servo compliance and torque limit), plus joint
  damping, armature and dry friction;
* in series with it, an unactuated hinge ``backlash{i}`` about the same axis with a soft ``range`` of
  ±backlash (the free play of the gears; gravity and load push it to one side);
* the two long links bend: passive stiff hinges ``flex{2,3}`` (in the arm's plane) at the link roots and
  ``lateral2`` (out of it), and, where configured, the base mount nods forward (``mount_y``);
* the printed holder and the uSkin's silicone give along the pad normal (slide ``skin_mount``) and tilt
  about the skin's centre (``skin_roll``, ``skin_pitch``).

Backlash, flex, mount and holder are invisible to the encoder, so FK of the measured angles misses them.

The pad is a rigid 51.5 x 31 mm plate on the flange (``tool_offset_mm`` to the skin surface, rotated by
:data:`ttnpb.arm.kinematics.PAD_IN_FLANGE`), carrying 24 taxel spheres (radius 3.5 mm) at
:data:`ttnpb.sensor.layout.TAXEL_XY_MM`, their tips on the pad frame's z = 0 plane. Each taxel has a
``contact`` sensor (``data="force"``, ``reduce="netforce"``). Only taxels collide, and only with the
surface (contype 2 / conaffinity 2): the arm links carry inertia and visuals only.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ttnpb.arm.kinematics import DH_TABLE, JOINT_LIMITS_DEG, PAD_IN_FLANGE, dh_child_frame, fmt, mat_to_quat
from ttnpb.config import ConfigError
from ttnpb.sensor.layout import N_TAXELS, PAD_SIZE_MM, TAXEL_XY_MM
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import SurfaceSpec
from ttnpb.sim.shapes import MIN_FEATURE_CELLS, PlacedShape, SurfaceShape, Tilted

TAXEL_RADIUS_MM = 3.5  # [mm] one collider per taxel
PAD_THICKNESS_MM = 6.0  # [mm] the rigid plate behind the taxels (visual)
SKIN_GROUP_BITS = 2  # contype/conaffinity bit shared by the taxels and the surface only
SURFACE_BODY = "surface"
FLEX_LINKS = (2, 3)
# [kg m^2] rotor-side inertia of the free play: the stop's stiffness scales with the inertia of the
# relative motion across it (MuJoCo's soft constraints), so the play needs some to end in a firm stop
BACKLASH_ARMATURE = 0.002
# contact impedance (solimp) of every taxel contact: it rises from SOLIMP_D0 at first touch to SOLIMP_DMAX
# at the compliant depth, so a layer stiffens as it is compressed through its thickness (foam densifying)
SOLIMP_D0 = 0.6
SOLIMP_DMAX = 0.95  # the long links that bend
SHAPE_GRID_MM = 1.0  # [mm] spacing of the heightfield that shows a curved surface (what a camera sees)
SHAPE_BASE_MM = 5.0  # [mm] the heightfield's solid base below its lowest point


def _link_inertial(index: int, mass: float) -> str:
    """Inertial of link ``index`` (1..6): a slender rod from the hinge to the next frame [m, kg]."""
    position, _ = dh_child_frame(DH_TABLE[index - 1])
    length = max(float(np.linalg.norm(position)) / 1000.0, 0.04)  # [m]
    centre = position / 2000.0  # [m] half way along the link
    transverse = mass * length**2 / 12.0 + mass * 0.02**2 / 4.0  # rod of radius ~2 cm
    axial = mass * 0.02**2 / 2.0
    direction = position / max(np.linalg.norm(position), 1e-9)
    # inertia tensor of the rod about its centre, in the link frame
    inertia = transverse * np.eye(3) + (axial - transverse) * np.outer(direction, direction)
    full = fmt(inertia[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]])  # xx yy zz xy xz yz
    return f'<inertial pos="{fmt(centre)}" mass="{mass!r}" fullinertia="{full}"/>'


def _arm_xml(config: SimConfig) -> tuple[str, str, str]:
    """(worldbody arm, actuators, sensors) MJCF fragments."""
    arm = config.arm
    limits = [float(v) for v in np.deg2rad(JOINT_LIMITS_DEG)]  # [rad] vendor limits
    fd = arm.flex_damping
    mount = ""
    if arm.mount_stiffness is not None:
        mount = (f'<joint name="mount_y" type="hinge" axis="0 1 0" stiffness="{arm.mount_stiffness!r}" '
                 f'damping="{fd!r}"/>')
    parts = [
        '<body name="mount">'
        '<inertial pos="0 0 0.03" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>'
        f"{mount}"
        '<geom type="cylinder" size="0.035 0.035" pos="0 0 0.035" rgba="0.9 0.9 0.9 1" '
        'contype="0" conaffinity="0"/>'
    ]
    closing = ["</body>"]
    for i in range(1, 7):
        k = i - 1
        position, rotation = dh_child_frame(DH_TABLE[k])
        parts.append(f'<body name="link{i}">')
        parts.append(_link_inertial(i, arm.link_masses[k]))
        parts.append(
            f'<joint name="joint{i}" type="hinge" axis="0 0 1" range="{-limits[k]!r} {limits[k]!r}" '
            f'damping="{arm.joint_damping[k]!r}" armature="{arm.armature[k]!r}" '
            f'frictionloss="{arm.frictionloss[k]!r}"/>'
        )
        play = float(np.deg2rad(arm.backlash_deg[k]))
        if play > 0:
            parts.append(
                f'<joint name="backlash{i}" type="hinge" axis="0 0 1" range="{-play!r} {play!r}" '
                f'damping="0.01" armature="{BACKLASH_ARMATURE!r}" solreflimit="0.004 1" '
                f'solimplimit="0.95 0.99 0.0005"/>'
            )
        if i in FLEX_LINKS:
            j = FLEX_LINKS.index(i)
            parts.append(f'<joint name="flex{i}" type="hinge" axis="0 0 1" '
                         f'stiffness="{arm.link_flex_stiffness[j]!r}" damping="{fd!r}"/>')
            if i == 2:
                direction = position / np.linalg.norm(position)
                across = np.cross([0.0, 0.0, 1.0], direction)  # out-of-plane bending axis
                parts.append(f'<joint name="lateral{i}" type="hinge" axis="{fmt(across)}" '
                             f'stiffness="{arm.lateral_flex_stiffness!r}" damping="{fd!r}"/>')
        parts.append(
            f'<geom type="capsule" fromto="0 0 0 {fmt(position / 1000.0)}" size="0.018" '
            f'rgba="0.95 0.95 0.95 1" contype="0" conaffinity="0" mass="0"/>'
        )
        parts.append(f'<body name="frame{i}" pos="{fmt(position / 1000.0)}" '
                     f'quat="{fmt(mat_to_quat(rotation))}">')
        closing.extend(["</body>", "</body>"])
    # the pad on the flange (frame 6)
    tool = arm.tool_offset_mm / 1000.0
    r = TAXEL_RADIUS_MM / 1000.0
    pad = [
        f'<body name="pad" pos="0 0 {tool!r}" quat="{fmt(mat_to_quat(PAD_IN_FLANGE))}">',
        f'<inertial pos="0 0 {-tool / 2!r}" mass="{arm.pad_mass!r}" diaginertia="4e-5 4e-5 4e-5"/>',
        f'<body name="skin"><inertial pos="0 0 {-r!r}" mass="{arm.skin_mass!r}" '
        'diaginertia="1e-5 1e-5 1e-5"/>',
        f'<joint name="skin_mount" type="slide" axis="0 0 1" '
        f'stiffness="{arm.skin_mount_stiffness * 1000.0!r}" '
        f'damping="{arm.skin_mount_damping!r}" range="{-arm.skin_mount_travel / 1000.0!r} '
        f'{arm.skin_mount_travel / 1000.0!r}"/>',
        f'<joint name="skin_roll" type="hinge" axis="1 0 0" stiffness="{arm.skin_tilt_stiffness[0]!r}" '
        f'damping="{arm.skin_tilt_damping!r}" armature="1e-5" range="-0.2 0.2"/>',
        f'<joint name="skin_pitch" type="hinge" axis="0 1 0" stiffness="{arm.skin_tilt_stiffness[1]!r}" '
        f'damping="{arm.skin_tilt_damping!r}" armature="1e-5" range="-0.2 0.2"/>',
        '<site name="pad" pos="0 0 0" size="0.004"/>',
        f'<geom type="box" size="{PAD_SIZE_MM[0] / 2000.0!r} {PAD_SIZE_MM[1] / 2000.0!r} '
        f'{PAD_THICKNESS_MM / 2000.0!r}" pos="0 0 {-(2 * r + PAD_THICKNESS_MM / 2000.0)!r}" '
        'rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0" mass="0"/>',
    ]
    for k in range(N_TAXELS):
        x, y = (float(v) for v in TAXEL_XY_MM[k] / 1000.0)
        pad.append(
            f'<geom name="taxel{k}" type="sphere" size="{r!r}" pos="{x!r} {y!r} {-r!r}" mass="0" '
            f'contype="{SKIN_GROUP_BITS}" conaffinity="0" condim="3" '
            f'friction="{config.skin_friction!r} 0.001 0.0001" rgba="0.85 0.75 0.2 1"/>'
        )
    pad.append("</body></body>")  # skin, pad
    parts.extend(pad)
    parts.extend(closing)
    actuators = "".join(
        f'<position name="servo{i}" joint="joint{i}" kp="{arm.servo_kp[i - 1]!r}" '
        f'kv="{arm.servo_kv[i - 1]!r}" '
        f'forcerange="{-arm.torque_limit[i - 1]!r} {arm.torque_limit[i - 1]!r}" '
        f'ctrlrange="{-limits[i - 1]!r} {limits[i - 1]!r}"/>'
        for i in range(1, 7)
    )
    sensors = "".join(
        f'<contact name="taxel{k}" geom1="taxel{k}" data="force" reduce="netforce" num="1"/>'
        for k in range(N_TAXELS)
    )
    return "".join(parts), actuators, sensors


def surface_top(config: SimConfig, surface: SurfaceSpec) -> float:
    """[mm] height of the surface's top (the ridge crests for a textured one) in the base frame."""
    return config.surface_height + surface.total_thickness


def contact_softness(config: SimConfig, surface: SurfaceSpec) -> tuple[float, float]:
    """(solref time constant [s], solimp width [mm]) of a taxel's contact: the surface stack in series
    with the skin's silicone (the same composition as a layer, :mod:`ttnpb.sim.materials`)."""
    timeconst = float(np.hypot(surface.effective_timeconst, config.skin_timeconst))
    return timeconst, surface.effective_depth + config.skin_depth


def ridge_radius(surface: SurfaceSpec) -> float:
    """[mm] radius of a textured surface's ridges: circular arcs ``texture_wavelength`` wide whose
    valleys lie ``texture_amplitude`` below their crests, R - sqrt(R² - (λ/2)²) = A."""
    half, amplitude = surface.texture_wavelength / 2.0, surface.texture_amplitude
    return (half**2 + amplitude**2) / (2.0 * amplitude)


def check_texture(config: SimConfig, surface: SurfaceSpec, shaped: bool) -> None:
    """Raise :class:`~ttnpb.config.ConfigError`, naming the setting, if the simulator cannot represent
    ``surface``'s texture (none: nothing to check).

    On a flat sheet (``shaped`` False) the ridges are capsules of radius R (:func:`ridge_radius`). A
    taxel midway between two of them, level with their axes, overlaps each by R + r - λ/2 (r the taxel
    radius); the soft contact lets a taxel sink that far into them where it is within the contact's
    compliant depth d (the stack's with the skin's, :func:`contact_softness`), and the taxel then slips
    between the ridges and under them. That needs λ > 2A + 2 sqrt(2A (d - r)) (any λ where d < r).
    On a curved sheet (``shaped``) the texture is part of the height the simulator samples on its
    ``SHAPE_GRID_MM`` grid, so its wavelength must span ``MIN_FEATURE_CELLS`` cells, as a shape's must
    (:meth:`ttnpb.sim.shapes.SurfaceShape.check_resolution`)."""
    amplitude, wavelength = surface.texture_amplitude, surface.texture_wavelength
    if amplitude <= 0:
        return
    where = f"surface {surface.name!r}: texture_wavelength = {wavelength!r} mm"
    if shaped:
        shortest = MIN_FEATURE_CELLS * SHAPE_GRID_MM
        if wavelength < shortest:
            raise ConfigError(f"{where} is shorter than {MIN_FEATURE_CELLS} cells of the {SHAPE_GRID_MM:g} "
                              f"mm grid the simulator samples a curved sheet on (at least {shortest:g} mm), "
                              "which would alias the ridges")
        return
    _, depth = contact_softness(config, surface)  # [mm]
    overlap = ridge_radius(surface) + TAXEL_RADIUS_MM - wavelength / 2.0  # [mm] to slip between two ridges
    if overlap <= depth:
        shortest = 2.0 * amplitude + 2.0 * math.sqrt(2.0 * amplitude * (depth - TAXEL_RADIUS_MM))
        raise ConfigError(
            f"{where} with texture_amplitude = {amplitude!r} mm: a {TAXEL_RADIUS_MM:g} mm taxel slips "
            f"between two of its ridges after sinking {overlap:.3g} mm into them, within the contact's "
            f"compliant depth of {depth:.3g} mm (the stack's compliant_depth and the skin's skin_depth); "
            f"expected a wavelength above {shortest:.3g} mm for this amplitude and softness")


def _surface_xml(config: SimConfig, surface: SurfaceSpec) -> str:
    """The surface: visual boxes for its layers and the colliding top (a plane, or capsule ridges)."""
    check_texture(config, surface, shaped=False)
    cx, cy = (v / 1000.0 for v in config.surface_center)
    sx, sy = (v / 2000.0 for v in config.surface_size)  # half extents [m]
    timeconst, depth = contact_softness(config, surface)
    contact = (
        f'priority="1" condim="3" friction="{surface.friction!r} 0.005 0.0001" '
        f'solref="{timeconst!r} {surface.dampratio!r}" '
        f'solimp="{SOLIMP_D0!r} {SOLIMP_DMAX!r} {depth / 1000.0!r} 0.5 2" '
        f'contype="0" conaffinity="{SKIN_GROUP_BITS}"'
    )
    parts = [f'<body name="{SURFACE_BODY}" pos="{cx!r} {cy!r} {config.surface_height / 1000.0!r}">',
             '<geom name="desk_top" type="box" size="0.3 0.3 0.01" pos="0 0 -0.01" rgba="0.55 0.45 0.35 1" '
             'contype="0" conaffinity="0"/>']
    colours = ("0.3 0.6 0.9 1", "0.9 0.9 0.95 1", "0.75 0.6 0.4 1")
    bottom = 0.0
    for n, layer in enumerate(surface.layers()):
        if layer.thickness > 0:
            half = layer.thickness / 2000.0
            parts.append(f'<geom name="layer{n}" type="box" size="{sx!r} {sy!r} {half!r}" '
                         f'pos="0 0 {bottom + half!r}" rgba="{colours[n % 3]}" contype="0" conaffinity="0"/>')
        bottom += layer.thickness / 1000.0
    top = bottom  # [m] above the desk top
    amplitude = surface.texture_amplitude / 1000.0
    if amplitude > 0:
        # ridges along x repeating along y; overlapping capsules of radius R whose valleys are
        # `amplitude` below their crests: R - sqrt(R^2 - (λ/2)^2) = amplitude
        half_wave = surface.texture_wavelength / 2000.0
        radius = (half_wave**2 + amplitude**2) / (2.0 * amplitude)
        count = int(np.ceil(sy / (2.0 * half_wave)))
        for n in range(-count, count + 1):
            y = n * 2.0 * half_wave
            parts.append(f'<geom name="ridge{n + count}" type="capsule" size="{radius!r}" '
                         f'fromto="{-sx!r} {y!r} {top - radius!r} {sx!r} {y!r} {top - radius!r}" '
                         f'rgba="0.75 0.6 0.4 1" {contact}/>')
    else:
        # a plane: the cheapest sphere collision (a box's costs about twice as much per taxel)
        parts.append(f'<geom name="contact_top" type="plane" size="{sx!r} {sy!r} 0.01" '
                     f'pos="0 0 {top!r}" rgba="0 0 0 0" {contact}/>')
    parts.append("</body>")
    return "".join(parts)


def place_shape(config: SimConfig, surface: SurfaceSpec, shape: SurfaceShape | None) -> PlacedShape:
    """The shape on the desk under ``surface``: its top follows the shape, with the material's texture
    (``shape`` None: the flat sheet, as a level plane)."""
    if shape is not None:  # a flat sheet's texture is capsules, checked where they are built
        check_texture(config, surface, shaped=True)
    shape = shape if shape is not None else Tilted(angle=0.0, name="flat")
    half = (config.surface_size[0] / 2.0, config.surface_size[1] / 2.0)
    shape.check_patch(half, f"surface {surface.name!r}", TAXEL_RADIUS_MM, SHAPE_GRID_MM)
    return PlacedShape(shape, config.surface_center, surface_top(config, surface),
                       (surface.texture_amplitude, surface.texture_wavelength))


def tangent_plane_name(taxel: int) -> str:
    """The mocap body (and its plane geom) that carries taxel ``taxel``'s contact on a curved surface."""
    return f"tangent{taxel}"


def _shaped_surface_xml(config: SimConfig, surface: SurfaceSpec, placed: PlacedShape) -> tuple[str, str, str]:
    """(asset, worldbody, contact) MJCF of a curved surface: a heightfield to see (visual only, what a
    camera renders) and one tangent plane per taxel (mocap, moved by the backend every sensor sample) in
    an explicit contact pair with its taxel, with the material's contact parameters."""
    sx, sy = config.surface_size  # [mm]
    cols = int(round(sx / SHAPE_GRID_MM)) + 1
    rows = int(round(sy / SHAPE_GRID_MM)) + 1
    x = config.surface_center[0] + np.linspace(-sx / 2.0, sx / 2.0, cols)  # (cols,) [mm]
    y = config.surface_center[1] + np.linspace(-sy / 2.0, sy / 2.0, rows)  # (rows,) [mm]
    heights = placed.height(x[None, :], y[:, None])  # (rows, cols) [mm] world z; row 0 at -y
    low, high = float(heights.min()), float(heights.max())
    span = max(high - low, 1e-3)  # [mm] MuJoCo needs a positive elevation range
    elevation = (heights[::-1] - low) / span  # MuJoCo's first elevation row lies at +y
    asset = (f'<hfield name="shape" nrow="{rows}" ncol="{cols}" '
             f'size="{sx / 2000.0!r} {sy / 2000.0!r} {span / 1000.0!r} {SHAPE_BASE_MM / 1000.0!r}" '
             f'elevation="{" ".join(f"{e:.6g}" for e in elevation.ravel())}"/>')
    cx, cy = (v / 1000.0 for v in config.surface_center)
    colours = ("0.3 0.6 0.9 1", "0.9 0.9 0.95 1", "0.75 0.6 0.4 1")
    colour = colours[(len(surface.layers()) - 1) % 3]
    body = (f'<body name="{SURFACE_BODY}" pos="{cx!r} {cy!r} {config.surface_height / 1000.0!r}">'
            # the desk (visual) below the heightfield's base, so that it hides no part of the shape
            '<geom name="desk_top" type="box" size="0.3 0.3 0.01" '
            f'pos="0 0 {(low - config.surface_height - SHAPE_BASE_MM) / 1000.0 - 0.01!r}" '
            'rgba="0.55 0.45 0.35 1" contype="0" conaffinity="0"/>'
            f'<geom name="shape" type="hfield" hfield="shape" '
            f'pos="0 0 {(low - config.surface_height) / 1000.0!r}" rgba="{colour}" '
            'contype="0" conaffinity="0"/></body>')
    timeconst, depth = contact_softness(config, surface)
    f = surface.friction
    pairs = []
    for k in range(N_TAXELS):
        name = tangent_plane_name(k)
        body += (f'<body name="{name}" mocap="true" pos="{cx!r} {cy!r} {placed.top / 1000.0!r}">'
                 f'<geom name="{name}" type="plane" size="0.01 0.01 0.01" group="3" rgba="0 0 0 0" '
                 'contype="0" conaffinity="0"/></body>')
        pairs.append(f'<pair geom1="taxel{k}" geom2="{name}" condim="3" '
                     f'friction="{f!r} {f!r} 0.005 0.0001 0.0001" '
                     f'solref="{timeconst!r} {surface.dampratio!r}" '
                     f'solimp="{SOLIMP_D0!r} {SOLIMP_DMAX!r} {depth / 1000.0!r} 0.5 2"/>')
    return asset, body, "".join(pairs)


def surface_parts(config: SimConfig, surface: SurfaceSpec,
                  shape: SurfaceShape | None = None) -> tuple[str, str, str]:
    """(asset, worldbody, contact) MJCF of the surface alone (the flat sheet where ``shape`` is None:
    no asset, no contact pairs); the scene a depth camera renders is made of it too."""
    if shape is None:
        return "", _surface_xml(config, surface), ""
    asset, body, pairs = _shaped_surface_xml(config, surface, place_shape(config, surface, shape))
    return f"<asset>{asset}</asset>", body, f"<contact>{pairs}</contact>"


def build_xml(config: SimConfig, surface: SurfaceSpec, shape: SurfaceShape | None = None) -> str:
    """The whole MJCF as a string; ``shape`` None: the flat sheet."""
    arm, actuators, sensors = _arm_xml(config)
    asset, surface_body, contact = surface_parts(config, surface, shape)
    return (
        '<mujoco model="mycobot280_uskin">'
        '<compiler angle="radian" autolimits="true"/>'
        f'<option timestep="{config.physics_timestep!r}" integrator="implicitfast" cone="elliptic"/>'
        '<visual><global offwidth="640" offheight="480"/></visual>'
        f"{asset}"
        '<worldbody><light pos="0.2 0 1" dir="0 0 -1"/>'
        f"{surface_body}{arm}"
        "</worldbody>"
        f"{contact}<actuator>{actuators}</actuator><sensor>{sensors}</sensor>"
        "</mujoco>"
    )


def build_model(config: SimConfig, surface: SurfaceSpec, shape: SurfaceShape | None = None) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_xml(config, surface, shape))


def contact_off_patch(config: SimConfig, data: mujoco.MjData) -> tuple[float, float, float] | None:
    """``(x, y, distance)`` [mm] of the contact of the last physics step in ``data`` (of a model
    :func:`build_model` built: only the taxels and the surface collide) that lies farthest outside the
    surface patch, and how far outside it lies; None when every contact lies on it. A flat sheet's top is
    a plane and a curved sheet's contacts are tangent planes, which both reach beyond the patch, where the
    simulated sheet has no edge: a contact there is one the sheet could not give."""
    count = data.ncon
    if count == 0:
        return None
    xy = data.contact.pos[:count, :2] * 1000.0  # (n, 2) [mm]
    x0, x1, y0, y1 = config.patch_bounds
    outside = np.maximum.reduce([x0 - xy[:, 0], xy[:, 0] - x1, y0 - xy[:, 1], xy[:, 1] - y1])  # (n,) [mm]
    worst = int(np.argmax(outside))
    if outside[worst] <= 0:
        return None
    return float(xy[worst, 0]), float(xy[worst, 1]), float(outside[worst])

"""Curved surfaces: shape presets, YAML and heightfield shapes, their validation, and contact behaviour."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from ttnpb.config import ConfigError
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import PRESETS
from ttnpb.sim.model_builder import build_xml
from ttnpb.sim.shapes import (
    SHAPE_PRESETS,
    Cylinder,
    Heightfield,
    PlacedShape,
    ShapeError,
    Tilted,
    Wave,
    get_shape,
    load_shape,
)


def test_presets_have_the_stated_geometry() -> None:
    assert set(SHAPE_PRESETS) == {"cylinder", "bowl", "wave", "tilted"}
    cylinder, bowl, wave, tilted = (SHAPE_PRESETS[k] for k in ("cylinder", "bowl", "wave", "tilted"))
    # convex across the path: falls along y, constant along x
    assert cylinder.height(np.array(0.0), np.array(40.0)) == pytest.approx(np.sqrt(150**2 - 40**2) - 150)
    assert cylinder.height(np.array(30.0), np.array(0.0)) == 0.0
    assert bowl.height(np.array(30.0), np.array(40.0)) > 0.0  # concave: rises away from the centre
    heights = wave.height(np.zeros(81), np.linspace(-40, 40, 81))
    assert heights.max() - heights.min() == pytest.approx(10.0)  # peak to valley over one wavelength
    normal = tilted.normal(np.array(0.0), np.array(0.0))
    assert np.degrees(np.arccos(normal[2])) == pytest.approx(10.0)
    assert normal[1] < 0  # rises towards +y


def test_gradients_match_finite_differences() -> None:
    u, v = np.meshgrid(np.linspace(-50, 50, 7), np.linspace(-80, 80, 9))
    for shape in [*SHAPE_PRESETS.values(), Cylinder(axis="y"), Wave(direction="x")]:
        gu, gv = shape.gradient(u, v)
        h = 1e-4  # [mm]
        assert np.allclose(gu, (shape.height(u + h, v) - shape.height(u - h, v)) / (2 * h), atol=1e-6)
        assert np.allclose(gv, (shape.height(u, v + h) - shape.height(u, v - h)) / (2 * h), atol=1e-6)


def test_unknown_shape_and_bad_parameters() -> None:
    with pytest.raises(ShapeError, match="valid names are.*cylinder"):
        get_shape("saddle")
    assert get_shape(None) is None
    with pytest.raises(Exception, match="radius"):
        Cylinder(radius=-1.0)
    with pytest.raises(Exception, match="axis"):
        Cylinder(axis="z")
    with pytest.raises(ShapeError, match="radius = 100.0 mm must exceed 120.0 mm"):
        SimRobot("foam", shape=Cylinder(radius=100.0))


def test_a_hollow_tighter_than_a_taxel_is_refused(tmp_path: Path) -> None:
    # a wave's valleys bend with radius 1 / ((A / 2) k²), k = 2π / λ: 2.03 mm for A = 10, λ = 20,
    # tighter than the 3.5 mm taxel; 3.65 mm for A = 2, λ = 12, which the simulator represents
    with pytest.raises(ShapeError, match=r"surface 'foam': shape 'wave' bends concavely with a radius of "
                                         r"2\.0\d mm at .* tighter than the 3\.5 mm taxel"):
        SimRobot("foam", shape=Wave(amplitude=10.0, wavelength=20.0))
    with pytest.raises(ShapeError, match="bends concavely"):
        SimRobot("foam", shape=Wave(amplitude=1e6))  # a kilometre-high wave, once accepted
    assert SimRobot("foam", shape=Wave(amplitude=2.0, wavelength=12.0)).shape.name == "wave"
    # a heightfield's hollow too (a narrow trough along x, one 2 mm sample deep)
    heights = np.zeros((41, 41))
    heights[:, 20] = -2.0
    np.save(tmp_path / "trough.npy", heights)
    (tmp_path / "trough.yaml").write_text("type: heightfield\nfile: trough.npy\nspacing: 2.0\n")
    with pytest.raises(ShapeError, match="shape 'trough' bends concavely"):
        SimRobot("foam", shape=load_shape(tmp_path / "trough.yaml"))


def test_yaml_shapes_and_their_errors(tmp_path: Path) -> None:
    good = tmp_path / "big_cylinder.yaml"
    good.write_text("type: cylinder\nradius: 200\n")
    shape = load_shape(good)
    assert shape == Cylinder(radius=200.0, name="big_cylinder")
    assert get_shape(str(good)) == shape
    for text, message in [("type: saddle\n", "type = 'saddle'"),
                          ("type: wave\nwavelenght: 60\n", "wavelenght"),
                          ("type: wave\namplitude: -2\n", "amplitude"),
                          ("[1, 2]\n", "expected a mapping"),
                          ("type: heightfield\nspacing: 2\n", "needs 'file'"),
                          ("type: heightfield\nfile: missing.npy\nspacing: 2\n", "cannot read"),
                          ("type: heightfield\nfile: h.npy\nspacing: 0\n", "spacing")]:
        np.save(tmp_path / "h.npy", np.zeros((5, 5)))
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ShapeError, match=message) as err:
            load_shape(bad)
        assert str(bad) in str(err.value)
    np.save(tmp_path / "small.npy", np.zeros((3, 8)))
    (tmp_path / "small.yaml").write_text("type: heightfield\nfile: small.npy\nspacing: 2\n")
    with pytest.raises(ShapeError, match=r"shape \(3, 8\)"):
        load_shape(tmp_path / "small.yaml")


@pytest.mark.parametrize(("heights", "dtype"), [(np.full((5, 5), "a"), "<U1"),
                                              (np.zeros((5, 5), dtype=complex), "complex128"),
                                              (np.zeros((5, 5), dtype=bool), "bool")])
def test_heightfield_of_what_is_not_real_numbers_is_refused(tmp_path: Path, heights, dtype) -> None:
    np.save(tmp_path / "h.npy", heights)
    (tmp_path / "h.yaml").write_text("type: heightfield\nfile: h.npy\nspacing: 2\n")
    with pytest.raises(ShapeError, match=rf"h\.yaml.*heights have dtype {dtype}, expected real numbers"):
        load_shape(tmp_path / "h.yaml")


def test_heightfield_from_an_array_file_reproduces_the_shape(tmp_path: Path) -> None:
    cylinder = Cylinder()
    u = np.arange(-80, 81, 2.0)
    v = np.arange(-120, 121, 2.0)
    np.save(tmp_path / "cyl.npy", cylinder.height(u[None, :], v[:, None]))  # rows along v
    (tmp_path / "cyl.yaml").write_text("type: heightfield\nfile: cyl.npy\nspacing: 2.0\n")
    shape = load_shape(tmp_path / "cyl.yaml")
    assert isinstance(shape, Heightfield) and shape.name == "cyl"
    uq, vq = np.array([0.0, 11.0, -33.0]), np.array([0.0, 37.0, -51.0])
    assert np.allclose(shape.height(uq, vq), cylinder.height(uq, vq), atol=1e-3)
    assert np.allclose(shape.normal(uq, vq), cylinder.normal(uq, vq), atol=1e-4)


def test_nearest_points_lie_on_the_surface_along_the_normal() -> None:
    placed = PlacedShape(Cylinder(), (190.0, -63.4), 2.0)
    axis = np.array([190.0, -63.4, 2.0 - 150.0])  # [mm] a point on the cylinder's axis
    centres = np.array([[190.0, -63.4 + 30.0, 4.0], [200.0, -63.4 - 45.0, -3.0]])  # [mm] a taxel radius off
    points, normals = placed.nearest_points(centres)
    for c, p, n in zip(centres, points, normals, strict=True):
        assert p[2] == pytest.approx(float(placed.height(p[0], p[1])), abs=1e-9)
        assert np.allclose(np.cross(c - p, n), 0.0, atol=1e-4)  # c - p along the normal [mm]
        radial = np.hypot(c[1] - axis[1], c[2] - axis[2])
        assert np.linalg.norm(c - p) == pytest.approx(abs(radial - 150.0), abs=1e-4)


def test_flat_model_is_unchanged_without_a_shape() -> None:
    config = SimConfig()
    xml = build_xml(config, PRESETS["foam"])
    assert xml == build_xml(config, PRESETS["foam"], None)
    assert "hfield" not in xml and "<pair" not in xml


def _mean_fz(shape: object, steps: int = 60, surface: str = "foam") -> tuple[np.ndarray, object]:
    with SimRobot(surface, shape=shape) as robot:
        result = run_wipe(robot, ConstantInput(), steps, seed=0)
    return np.array([r.forces[:, 2].mean() for r in result.records]), result  # (T,)


def test_zero_curvature_shape_gives_the_flat_sheets_forces() -> None:
    flat, _ = _mean_fz(None)
    level, _ = _mean_fz(Tilted(angle=0.0))
    assert np.allclose(level, flat, atol=1e-6)


@pytest.mark.parametrize("shape", ["cylinder", "wave"])
def test_curved_contact_does_not_chatter(shape: str) -> None:
    flat, _ = _mean_fz(None, steps=100)
    curved, result = _mean_fz(shape, steps=100)
    assert result.violation is None
    # after first contact: the step-to-step change of F^ave_z stays within 1.5x the flat sheet's
    assert np.std(np.diff(curved[40:])) < 1.5 * np.std(np.diff(flat[40:]))
    assert np.mean(curved[40:]) == pytest.approx(200.0, abs=15.0)


def test_textured_material_on_a_shape() -> None:
    forces, result = _mean_fz("cylinder", steps=60, surface="cardboard")
    assert result.violation is None and forces[-20:].mean() > 100.0


@pytest.mark.parametrize("wavelength", [1.0, 2.0, 3.0])
def test_a_wave_shorter_than_the_grid_can_show_is_refused(wavelength: float) -> None:
    # gentle enough for the taxel (valleys of radius >= 7.6 mm), but on the 1 mm grid a 1 or 2 mm wave
    # is sampled at its crests or zero crossings: the curvature check saw a flat sheet and the run went on
    with pytest.raises(ShapeError) as err:
        SimRobot("foam", shape=Wave(amplitude=0.03, wavelength=wavelength))
    assert str(err.value) == (
        f"surface 'foam': shape 'wave': wavelength = {wavelength!r} mm: its features, {wavelength:g} mm "
        "long, are shorter than 4 cells of the 1 mm grid the simulator samples a shape on (at least 4 mm), "
        "which would alias them (so would the heightfield a depth camera sees)")
    assert SimRobot("foam", shape=Wave(amplitude=0.03, wavelength=4.0)).shape.wavelength == 4.0


@pytest.mark.parametrize(("amplitude", "wavelength", "radius"), [(0.5, 5.0, "2.53"), (0.5, 4.0, "1.62"),
                                                                 (2.0, 8.0, "1.62")])
def test_a_wave_of_a_few_millimetres_is_refused_by_its_valleys_exact_radius(amplitude, wavelength, radius):
    # on the 1 mm grid the first slipped through (its valleys fall between the points) and the others were
    # mis-measured (differenced over a quarter wave: radii of 2.55 and 1.80 mm)
    with pytest.raises(ShapeError) as err:
        SimRobot("foam", shape=Wave(amplitude=amplitude, wavelength=wavelength))
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"surface 'foam': shape 'wave' bends concavely with a radius of {radius} mm at "
                              f"(u, v) = (0, {wavelength / 2:.0f}) mm, tighter than the 3.5 mm taxel (the "
                              f"valleys of amplitude = {amplitude!r} mm and wavelength = {wavelength!r} mm")
    # a valley of radius wavelength² / (2π² amplitude) = 3.5 mm passes just above it, and fails just below
    limit = wavelength**2 / (2 * np.pi**2 * 3.5)
    SimRobot("foam", shape=Wave(amplitude=0.99 * limit, wavelength=wavelength))
    with pytest.raises(ShapeError, match="bends concavely"):
        SimRobot("foam", shape=Wave(amplitude=1.01 * limit, wavelength=wavelength))


def test_a_heightfield_finer_than_the_grid_can_show_is_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "fine.npy", np.zeros((41, 41)))
    (tmp_path / "fine.yaml").write_text("type: heightfield\nfile: fine.npy\nspacing: 1.0\n")
    with pytest.raises(ShapeError, match=r"^surface 'foam': shape 'fine': spacing = 1\.0 mm, features two "
                                         r"samples long: its features, 2 mm long, are shorter than 4 cells"):
        SimRobot("foam", shape=load_shape(tmp_path / "fine.yaml"))
    (tmp_path / "fine.yaml").write_text("type: heightfield\nfile: fine.npy\nspacing: [2.0, 1.5]\n")
    with pytest.raises(ShapeError, match=r"spacing = \(2\.0, 1\.5\) mm, features two samples long: its "
                                         r"features, 3 mm long"):
        SimRobot("foam", shape=load_shape(tmp_path / "fine.yaml"))


def test_a_texture_on_a_curved_sheet_shorter_than_the_grid_is_refused() -> None:
    ribbed = dataclasses.replace(PRESETS["foam"], name="ribbed", texture_amplitude=0.2,
                                 texture_wavelength=3.0)
    with pytest.raises(ConfigError) as err:
        SimRobot(ribbed, shape="cylinder")
    assert str(err.value) == (
        "surface 'ribbed': texture_wavelength = 3.0 mm is shorter than 4 cells of the 1 mm grid the "
        "simulator samples a curved sheet on (at least 4 mm), which would alias the ridges")
    SimRobot(dataclasses.replace(ribbed, texture_wavelength=4.0), shape="cylinder")  # accepted
    with SimRobot(ribbed) as robot:  # the flat sheet's ridges are capsules, exact at any wavelength
        assert robot.model.ngeom > 24


def test_the_presets_pass_every_check() -> None:
    for name in PRESETS:
        for shape in [None, *SHAPE_PRESETS]:
            build_xml(SimConfig(), PRESETS[name], get_shape(shape))  # the texture's checks and the shape's
    assert Wave().check_resolution("wave") == 1.0 and Cylinder().check_resolution("cylinder") == 1.0
    assert Wave(amplitude=0.1, wavelength=4.0).check_resolution("wave") == 0.5  # an eighth of the wavelength

"""Surface specs: presets, validation, YAML, layering, and the proxies' orderings (the paper's table)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from ttnpb.config import ConfigError
from ttnpb.experiments.surface_proxies import check_orderings, measure_surface_proxies
from ttnpb.sim.materials import (
    FOAM,
    PRESETS,
    TRAINING_SURFACES,
    SurfaceSpec,
    UnknownSurfaceError,
    get_surface,
    load_surface,
    same_material,
)


def test_presets_and_training_set() -> None:
    assert set(PRESETS) == {"desk", "foam", "plastic", "paper", "cardboard", "thin_cardboard"}
    assert TRAINING_SURFACES == ("desk", "foam", "plastic", "paper", "cardboard")
    assert PRESETS["plastic"].base is FOAM and PRESETS["paper"].base is FOAM
    assert PRESETS["thin_cardboard"].base is FOAM and PRESETS["cardboard"].base is None


def test_unknown_surface_lists_the_valid_names() -> None:
    with pytest.raises(UnknownSurfaceError) as err:
        get_surface("marble")
    assert isinstance(err.value, ValueError)
    for name in PRESETS:
        assert name in str(err.value)


@pytest.mark.parametrize(("field", "value"), [("friction", -0.2), ("timeconst", 0.001), ("thickness", -1.0),
                                              ("compliant_depth", 0.0), ("base_transmission", 1.5),
                                              ("friction", float("nan"))])
def test_bad_parameter_names_the_field_and_value(field: str, value: float) -> None:
    with pytest.raises(ConfigError) as err:
        dataclasses.replace(PRESETS["desk"], **{field: value})
    assert field in str(err.value) and repr(value) in str(err.value)


def test_layer_adds_thickness_and_shows_the_base_softness() -> None:
    plastic = PRESETS["plastic"]
    assert plastic.total_thickness == pytest.approx(plastic.thickness + FOAM.thickness)
    assert plastic.timeconst < plastic.effective_timeconst < FOAM.timeconst
    stiff_plate = dataclasses.replace(plastic, base_transmission=0.0)
    assert stiff_plate.effective_timeconst == pytest.approx(plastic.timeconst)
    assert [layer.name for layer in plastic.layers()] == ["foam", "plastic"]


def test_surface_from_yaml(tmp_path: Path) -> None:
    path = tmp_path / "rubber_mat.yaml"
    path.write_text("friction: 1.1\ntimeconst: 0.03\ncompliant_depth: 1.5\nthickness: 3\nbase: foam\n")
    spec = get_surface(str(path))
    assert spec == load_surface(path)
    assert spec.name == "rubber_mat" and spec.base == FOAM and spec.friction == 1.1


def test_surface_yaml_errors_name_the_field(tmp_path: Path) -> None:
    unknown = tmp_path / "a.yaml"
    unknown.write_text("friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\nroughness: 3\n")
    with pytest.raises(ConfigError, match="roughness"):
        load_surface(unknown)
    bad = tmp_path / "b.yaml"
    bad.write_text("friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\ntexture_amplitude: -1\n")
    with pytest.raises(ConfigError, match=r"texture_amplitude = -1"):
        load_surface(bad)
    bad_base = tmp_path / "c.yaml"
    bad_base.write_text("friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\nbase: granite\n")
    with pytest.raises(ConfigError, match="base.*granite"):
        load_surface(bad_base)
    with pytest.raises(ConfigError, match="cannot read"):
        load_surface(tmp_path / "missing.yaml")


def test_spec_object_is_accepted_as_it_is() -> None:
    spec = SurfaceSpec("felt", friction=0.6, timeconst=0.05, compliant_depth=2.0, thickness=3.0)
    assert get_surface(spec) is spec


def test_proxies_follow_the_table() -> None:
    """Friction in |Fy|/Fz, softness in how far the pad sinks, texture in the F^ave_z changes."""
    proxies = {name: measure_surface_proxies(name, steps=60) for name in PRESETS}
    failed = [statement for statement, holds in check_orderings(proxies) if not holds]
    assert not failed, f"{failed}: {proxies}"


def test_too_short_a_run_is_a_clear_error() -> None:
    from ttnpb.experiments.surface_proxies import ProxyMeasurementError

    with pytest.raises(ProxyMeasurementError, match="desk"):
        measure_surface_proxies("desk", steps=8)


def test_thin_cardboard_is_a_thinner_sheet_of_cardboards_material() -> None:
    thin, thick = PRESETS["thin_cardboard"], PRESETS["cardboard"]
    assert thin.friction == thick.friction and thin.dampratio == thick.dampratio
    assert thin.thickness < thick.thickness and thin.texture_amplitude < thick.texture_amplitude
    # the same give per mm of the layer: compliance (~ timeconst²) and working depth scale with thickness
    assert thin.timeconst**2 / thin.thickness == pytest.approx(thick.timeconst**2 / thick.thickness)
    assert thin.compliant_depth / thin.thickness == pytest.approx(thick.compliant_depth / thick.thickness)
    # on foam: softer than the rigid sheets on foam, less soft than Cardboard
    assert max(PRESETS[s].effective_timeconst for s in ("paper", "plastic")) < thin.effective_timeconst
    assert thin.effective_timeconst < thick.effective_timeconst
    with pytest.raises(ConfigError, match="thickness > 0"):
        same_material(PRESETS["desk"], "desk2", thickness=1.0)


def test_a_surface_that_is_its_own_base_is_refused(tmp_path: Path) -> None:
    anchored = tmp_path / "anchored.yaml"
    anchored.write_text("friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\n"
                        "base: &a {name: x, friction: 0.5, timeconst: 0.02, compliant_depth: 1, base: *a}\n")
    with pytest.raises(ConfigError, match=r"anchored\.yaml\.base\.base: the surface is its own base"):
        load_surface(anchored)
    itself = tmp_path / "itself.yaml"
    itself.write_text(f"friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\nbase: {itself}\n")
    with pytest.raises(ConfigError, match=r"itself\.yaml: the surface is its own base"):
        load_surface(itself)


@pytest.mark.parametrize("amplitude", [1e-300, 1e-6, 0.0009])
def test_a_texture_below_a_micrometre_is_refused(tmp_path: Path, amplitude: float) -> None:
    path = tmp_path / "tiny.yaml"
    path.write_text(f"friction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\ntexture_amplitude: {amplitude}\n")
    with pytest.raises(ConfigError, match=r"tiny\.yaml: surface 'tiny': texture_amplitude = .*: expected 0 "
                                          r"\(flat\) or an amplitude in \[0\.001, 5\] mm"):
        load_surface(path)
    assert SurfaceSpec("ok", 0.5, 0.02, 1.0, texture_amplitude=0.001).texture_amplitude == 0.001


@pytest.mark.parametrize("name", ["a/b", "/", ".", "..", "a\0b"])
def test_a_surface_name_that_cannot_name_a_dataset_mask_is_refused(tmp_path: Path, name: str) -> None:
    with pytest.raises(ConfigError, match=r"surface name = .*: expected a name without '/'"):
        SurfaceSpec(name, 0.5, 0.02, 1.0)
    path = tmp_path / "named.yaml"
    path.write_text('name: "a/b"\nfriction: 0.5\ntimeconst: 0.02\ncompliant_depth: 1\n')
    with pytest.raises(ConfigError, match=r"named\.yaml: surface name = 'a/b'"):
        load_surface(path)


@pytest.mark.parametrize(("wavelength", "amplitude", "depth", "sunk", "needed"),
                         [(2.0, 0.5, 4.0, "3.75", "3.1"),  # cardboard's softness, fine ridges
                          (7.2, 0.5, 20.0, "13.1", "9.27")])  # cardboard's ridges, a far softer layer
def test_a_texture_a_taxel_slips_through_is_refused(tmp_path: Path, wavelength, amplitude, depth, sunk,
                                                     needed) -> None:
    """A taxel between two capsule ridges overlaps each by R + r - λ/2; within the contact's compliant
    depth it sank through them (the run stopped later on the depth limit, or went on under the ridges)."""
    from ttnpb.sim.config import SimConfig
    from ttnpb.sim.model_builder import build_xml

    spec = dataclasses.replace(PRESETS["cardboard"], name="ribbed", texture_wavelength=wavelength,
                               texture_amplitude=amplitude, compliant_depth=depth)
    with pytest.raises(ConfigError) as err:
        build_xml(SimConfig(), spec)
    assert str(err.value) == (
        f"surface 'ribbed': texture_wavelength = {wavelength!r} mm with texture_amplitude = {amplitude!r} "
        f"mm: a 3.5 mm taxel slips between two of its ridges after sinking {sunk} mm into them, within the "
        f"contact's compliant depth of {depth + 0.6:.3g} mm (the stack's compliant_depth and the skin's "
        f"skin_depth); expected a wavelength above {needed} mm for this amplitude and softness")
    wide_enough = dataclasses.replace(spec, texture_wavelength=float(needed) + 0.01)
    assert "ridge" in build_xml(SimConfig(), wide_enough)


def test_the_skins_silicone_counts_in_a_textures_depth() -> None:
    from ttnpb.sim.config import SimConfig
    from ttnpb.sim.model_builder import build_xml

    for name in ("cardboard", "thin_cardboard"):  # the textured presets: far from the limit
        build_xml(SimConfig(), PRESETS[name])
    with pytest.raises(ConfigError, match=r"^surface 'cardboard': texture_wavelength = 7\.2 mm .* "
                                          r"sinking 13\.1 mm into them, within the contact's compliant "
                                          r"depth of 14 mm"):
        build_xml(SimConfig(skin_depth=10.0), PRESETS["cardboard"])

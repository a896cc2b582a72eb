"""One surface reference from the command line down: its name, its simulated material and its source."""

from __future__ import annotations

from pathlib import Path

import pytest

from ttnpb.data.collection import _resolve_surfaces
from ttnpb.robot.factory import create_robot
from ttnpb.robot.surface import (
    LABEL,
    PRESET,
    PYTHON,
    SurfaceRef,
    SurfaceRefError,
    simulated_spec,
    surface_ref,
)
from ttnpb.sim.materials import PRESETS, UnknownSurfaceError


def test_a_preset_is_referred_to_by_its_name() -> None:
    ref = surface_ref("foam")
    assert ref == SurfaceRef("foam", PRESETS["foam"], PRESET)
    assert ref.path is None and ref.simulated and str(ref) == "foam"
    assert surface_ref(ref) is ref


def test_a_yaml_surface_keeps_the_name_it_declares(tmp_path: Path) -> None:
    path = tmp_path / "my_sheet_v2.yaml"
    path.write_text("name: felt\nfriction: 0.6\ntimeconst: 0.05\ncompliant_depth: 2\n")
    for given in (path, str(path)):
        ref = surface_ref(given)
        assert ref.name == "felt" and ref.spec.name == "felt" and ref.spec.friction == 0.6
        assert ref.path == path and ref.source == str(path)
    # the data file names its trials' surface by that name, not by the file
    (name, resolved, params), = _resolve_surfaces([str(path)], "sim")
    assert name == "felt" and resolved.spec.friction == 0.6 and params["name"] == "felt"


def test_a_yaml_surface_without_a_name_is_named_after_its_file(tmp_path: Path) -> None:
    path = tmp_path / "rubber.yml"
    path.write_text("friction: 1.1\ntimeconst: 0.03\ncompliant_depth: 1.5\n")
    assert surface_ref(path).name == "rubber"


def test_a_spec_given_in_python_is_its_own_source() -> None:
    ref = surface_ref(PRESETS["paper"])
    assert ref.source == PYTHON and ref.name == "paper" and ref.spec is PRESETS["paper"]


def test_a_real_surface_is_a_label_and_has_no_simulated_material() -> None:
    ref = surface_ref("kitchen_towel", simulated=False)
    assert ref == SurfaceRef("kitchen_towel", None, LABEL) and not ref.simulated
    assert surface_ref("foam", simulated=False).spec is None  # on the real arm a preset's name is a label
    with pytest.raises(SurfaceRefError, match="kitchen_towel.*label"):
        simulated_spec(ref)
    (name, resolved, params), = _resolve_surfaces("kitchen_towel", "mycobot")
    assert name == "kitchen_towel" and resolved.spec is None and params == {}


def test_bad_surfaces_fail_with_the_valid_names() -> None:
    with pytest.raises(UnknownSurfaceError, match="granite.*thin_cardboard"):
        surface_ref("granite")
    with pytest.raises(SurfaceRefError, match="expected a preset name"):
        surface_ref("  ")
    with pytest.raises(SurfaceRefError, match="expected a preset name"):
        surface_ref(3)  # type: ignore[arg-type]


def test_the_simulator_is_built_on_the_referenced_material(tmp_path: Path) -> None:
    path = tmp_path / "x.yaml"
    path.write_text("name: felt\nfriction: 0.6\ntimeconst: 0.05\ncompliant_depth: 2\n")
    robot = create_robot("sim", surface=surface_ref(path))
    assert robot.surface.name == "felt" and robot.surface.friction == 0.6
    robot.set_surface(surface_ref("desk"))
    assert robot.surface is PRESETS["desk"]

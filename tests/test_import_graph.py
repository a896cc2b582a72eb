"""scripts/import_graph.py reads its layer order from the import-linter contract, and that contract places
every package and module of ``ttnpb`` (lint-imports alone does not check that none is left out)."""

from __future__ import annotations

from pathlib import Path

from repo_scripts import ROOT, load_script

import_graph = load_script("scripts/import_graph.py")


def test_every_package_of_ttnpb_has_a_layer_in_the_contract() -> None:
    source = ROOT / "src" / "ttnpb"
    children = {p.name for p in source.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    children |= {p.stem for p in source.glob("*.py") if p.name != "__init__.py"}
    layered = set(import_graph.LAYER_OF) - {"hardware"}  # the robot layer's name in the older tree
    assert children - layered == set(), "packages the layers contract in pyproject.toml leaves out"
    assert layered - children == set(), "layers naming no package of src/ttnpb"


def test_the_layers_are_read_bottom_up_with_shared_layers_split(tmp_path: Path) -> None:
    pyproject = tmp_path / "pyproject.toml"
    pyproject.write_text('[[tool.importlinter.contracts]]\nname = "a"\ntype = "forbidden"\n'
                         '[[tool.importlinter.contracts]]\nname = "layers"\ntype = "layers"\n'
                         'layers = ["ttnpb.cli", "ttnpb.robot | ttnpb.perception", "ttnpb.errors"]\n')
    assert import_graph.contract_layers(pyproject) == [["errors"], ["robot", "perception", "hardware"],
                                                       ["cli"]]

"""Measure ttnpb's import graph: import cycles and imports that go up the layers.

    PYTHONPATH=src python scripts/import_graph.py [--verbose]

The graph is built by grimp (installed with import-linter) from the source under ``src/``, counting every
import, including those inside functions. A cycle is a strongly connected component of more than one
module; a package cycle is one between the top-level packages (``ttnpb.model``, ``ttnpb.sim``, ...). An
upward import is a direct import from a module to one in a higher layer, where the layers are those of
docs/architecture.md, read from the ``[tool.importlinter]`` layers contract in pyproject.toml (the order
``lint-imports`` enforces).
``hardware`` (the myCobot's code before it moved under ``robot/``) counts as the robot layer, so that the
script also measures the tree from before the re-layering.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import grimp
import numpy as np
from scipy.sparse import csr_array
from scipy.sparse.csgraph import connected_components

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def contract_layers(pyproject: Path = PYPROJECT) -> list[list[str]]:
    """The layers of the ``[tool.importlinter]`` layers contract, bottom to top, each a list of top-level
    package names (``"ttnpb.robot | ttnpb.perception"`` -> ``["robot", "perception"]``): one definition of
    the order, the one ``lint-imports`` enforces. ``hardware`` joins ``robot``'s layer."""
    contracts = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]["contracts"]
    (layers,) = [c["layers"] for c in contracts if c.get("type") == "layers"]
    bottom_up = [[name.strip().removeprefix("ttnpb.") for name in layer.split("|")]
                 for layer in reversed(layers)]
    for names in bottom_up:
        if "robot" in names:
            names.append("hardware")
    return bottom_up


LAYERS = contract_layers()
LAYER_OF = {name: rank for rank, names in enumerate(LAYERS) for name in names}
COMMAND_LINE = {"commands", "cli"}


def top_package(module: str) -> str | None:
    """``ttnpb.model.training`` -> ``model``; the root package ``ttnpb`` -> None."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def cycles(nodes: list[str], edges: set[tuple[str, str]]) -> list[list[str]]:
    """Strongly connected components of more than one node, each sorted."""
    index = {node: i for i, node in enumerate(nodes)}
    rows = [index[a] for a, _ in edges]
    cols = [index[b] for _, b in edges]
    adjacency = csr_array((np.ones(len(rows)), (rows, cols)), shape=(len(nodes), len(nodes)))
    _, labels = connected_components(adjacency, directed=True, connection="strong")
    groups: dict[int, list[str]] = {}
    for node, label in zip(nodes, labels, strict=True):
        groups.setdefault(int(label), []).append(node)
    return sorted(sorted(group) for group in groups.values() if len(group) > 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--verbose", action="store_true", help="list each cycle and upward import")
    args = parser.parse_args()

    graph = grimp.build_graph("ttnpb", cache_dir=None)
    modules = sorted(graph.modules)
    edges = {(a, b) for a in modules for b in graph.find_modules_directly_imported_by(a)
             if b.startswith("ttnpb") and a != b}
    module_cycles = cycles(modules, edges)

    packages = sorted({p for m in modules if (p := top_package(m)) is not None})
    package_edges = {(top_package(a), top_package(b)) for a, b in edges
                     if top_package(a) and top_package(b) and top_package(a) != top_package(b)}
    package_cycles = cycles(packages, package_edges)

    unknown = [p for p in packages if p not in LAYER_OF]
    upward = sorted((a, b) for a, b in edges
                    if (pa := top_package(a)) in LAYER_OF and (pb := top_package(b)) in LAYER_OF
                    and pa not in COMMAND_LINE and LAYER_OF[pb] > LAYER_OF[pa])

    print(f"modules: {len(modules)}  imports: {len(edges)}")
    print(f"module cycles: {len(module_cycles)}  package cycles: {len(package_cycles)}  "
          f"upward imports (outside the command line): {len(upward)}")
    if unknown:
        print(f"packages in no layer: {', '.join(unknown)}")
    if args.verbose:
        for group in module_cycles:
            print("  module cycle:", " <-> ".join(group))
        for group in package_cycles:
            print("  package cycle:", " <-> ".join(group))
        for a, b in upward:
            print(f"  upward: {a} -> {b}")


if __name__ == "__main__":
    main()

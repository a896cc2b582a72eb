"""The surface under the pad, as every layer from the command line down refers to it.

A :class:`SurfaceRef` carries the name that runs, logs and data files use, the simulator's material
(:class:`ttnpb.sim.materials.SurfaceSpec`; None for a surface on the real arm, which is only a label for
what lies under the pad), and where it came from: a preset, a surface YAML file (its path), a spec made in
Python, or a label. A YAML surface is called by the ``name`` it declares (its file's stem if it declares
none), never by its path.

The surface is the simulated *material* only. Which trained PB a controller uses is a separate choice
(``--pb`` / ``--pb-surface`` of ``ttnpb control``, :func:`ttnpb.planning.policies.resolve_pb`); by default
it is the trained PB of the surface with the same name.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Union

from ttnpb.errors import TTNPBError

if TYPE_CHECKING:  # the simulator package loads MuJoCo; a command's --help and the real arm need neither
    from ttnpb.sim.materials import SurfaceSpec

PRESET = "preset"  # SurfaceRef.source of a preset
PYTHON = "python"  # ... of a SurfaceSpec given in code
LABEL = "label"  # ... of a real surface named on the command line (hardware)


class SurfaceRefError(TTNPBError, ValueError):
    """A surface that cannot be referred to (empty name, wrong type)."""


@dataclass(frozen=True)
class SurfaceRef:
    """One surface: ``name`` (what runs and files call it), ``spec`` (the simulated material, None on
    hardware) and ``source`` (``"preset"``, ``"python"``, ``"label"`` or the YAML file's path)."""

    name: str
    spec: SurfaceSpec | None
    source: str

    @property
    def path(self) -> Path | None:
        """The YAML file the surface was read from, if it was."""
        return None if self.source in (PRESET, PYTHON, LABEL) else Path(self.source)

    @property
    def simulated(self) -> bool:
        return self.spec is not None

    def __str__(self) -> str:
        return self.name


SurfaceLike = Union[str, Path, "SurfaceSpec", SurfaceRef]


def surface_ref(surface: SurfaceLike, *, simulated: bool = True) -> SurfaceRef:
    """The reference for a preset name, a surface YAML path, a :class:`SurfaceSpec` or a ref (as it is).

    ``simulated=False`` (a real arm): a name that is not a YAML file is a label for what lies under the
    pad. On the simulator a name must be a preset, or :class:`ttnpb.sim.materials.UnknownSurfaceError`
    (listing the valid names) is raised.
    """
    if isinstance(surface, SurfaceRef):
        return surface
    from ttnpb.sim.materials import SurfaceSpec, get_surface

    if isinstance(surface, SurfaceSpec):
        return SurfaceRef(surface.name, surface, PYTHON)
    is_file = isinstance(surface, str) and surface.strip().endswith((".yaml", ".yml"))
    if isinstance(surface, Path) or is_file:
        path = Path(str(surface).strip())
        spec = get_surface(path)
        return SurfaceRef(spec.name, spec, str(path))
    if not isinstance(surface, str) or not surface.strip():
        raise SurfaceRefError(f"surface {surface!r}: expected a preset name, a surface YAML file or a "
                              "SurfaceSpec")
    name = surface.strip()
    if not simulated:
        return SurfaceRef(name, None, LABEL)
    return SurfaceRef(name, get_surface(name), PRESET)  # UnknownSurfaceError lists the valid names


def simulated_spec(surface: SurfaceLike) -> SurfaceSpec:
    """The simulator's material of ``surface``; a label of a real surface has none."""
    ref = surface_ref(surface)
    if ref.spec is None:
        raise SurfaceRefError(f"surface {ref.name!r} is a label of a real surface; the simulator needs a "
                              "preset, a surface YAML file or a SurfaceSpec")
    return ref.spec

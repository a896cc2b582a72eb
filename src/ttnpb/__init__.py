"""ttnpb: learning-based wiping with a tactile skin on a low-rigidity arm (TTNPB, online surface
recognition, gradient MPC), with a MuJoCo simulation of the myCobot 280 and the XELA uSkin."""

from ttnpb.version import __version__

__all__ = ["__version__", "load_model"]


def __getattr__(name: str):
    """Lazy ``ttnpb.load_model``: torch is imported on first use, not at ``import ttnpb``."""
    if name == "load_model":
        from ttnpb.model.checkpoint import load_model

        return load_model
    raise AttributeError(f"module 'ttnpb' has no attribute {name!r}")

"""ttnpb: learning-based wiping with a tactile skin on a low-rigidity arm (TTNPB, online surface
recognition, gradient MPC), with a MuJoCo simulation of the myCobot 280 and the XELA uSkin."""

__version__ = "0.1.0"

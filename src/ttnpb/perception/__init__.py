"""Shape from a depth camera: the simulated camera, point-cloud files from real ones, the surface fit."""

from ttnpb.perception.depth_camera import DepthCameraConfig, RenderError, scan_surface
from ttnpb.perception.point_cloud import PointCloudError, load_point_cloud
from ttnpb.perception.surface_fit import (
    FitConfig,
    FittedSurface,
    SurfaceFitError,
    fit_errors,
    fit_surface,
)
from ttnpb.sim.config import path_footprint  # the pad's region on the wiping path, where a fit goes

__all__ = [
    "DepthCameraConfig",
    "FitConfig",
    "FittedSurface",
    "PointCloudError",
    "RenderError",
    "SurfaceFitError",
    "fit_errors",
    "fit_surface",
    "load_point_cloud",
    "path_footprint",
    "scan_surface",
]

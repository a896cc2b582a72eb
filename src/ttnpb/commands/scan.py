"""``ttnpb scan``: the surface under the wiping path from a depth camera (simulated) or a point-cloud file.

Writes ``surface.npz`` (the fitted heights and gradients, :class:`ttnpb.perception.FittedSurface`, what
``ttnpb sim --follow`` takes), ``points.npy`` (the cloud [mm], base frame) and ``fit.json``; in the
simulator also ``depth.npy`` (the noisy depth image [mm]) and the fit's errors against the true surface.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ttnpb.commands.common import make_output_folder, wipe_config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    scan = subparsers.add_parser(
        "scan", help="fit the surface under the wiping path from a depth camera or a point cloud",
        description="Render the simulated surface with a depth camera at a fixed pose (MuJoCo offscreen, "
                    "EGL or OSMesa) and add its noise, or read a point cloud (.npy/.ply) from a real "
                    "camera; fit height and normal over the wiping path and write surface.npz.")
    scan.add_argument("--surface", default="foam", help="material preset or YAML (sim; default foam)")
    scan.add_argument("--shape", default=None, help="shape preset (cylinder, bowl, wave, tilted) or YAML "
                                                    "(sim; flat if omitted)")
    scan.add_argument("--camera", type=Path, default=None, metavar="YAML",
                      help="depth camera pose, optics and noise (DepthCameraConfig fields); defaults "
                           "if omitted")
    scan.add_argument("--points", type=Path, default=None, metavar="FILE",
                      help="fit this point cloud (.npy or .ply) instead of rendering the simulator")
    scan.add_argument("--units", choices=("mm", "m"), default="mm", help="units of --points (default mm)")
    scan.add_argument("--transform", type=Path, default=None, metavar="FILE",
                      help="4 x 4 camera-to-base matrix (.npy or text) for --points; omit if the points are "
                           "in the base frame already")
    scan.add_argument("--sim-config", type=Path, default=None, metavar="YAML", help="simulator parameters")
    scan.add_argument("--wipe-config", type=Path, default=None, metavar="YAML",
                      help="the wiping path whose region is fitted")
    scan.add_argument("--seed", type=int, default=0, help="seed of the camera noise (default 0)")
    scan.add_argument("--out", type=Path, default=Path("runs/scan"), help="output folder (default runs/scan)")
    scan.set_defaults(func=run_scan)


def _plot_depth(depth: np.ndarray, path: Path, title: str) -> Path:
    """The depth image [mm] as a picture (NaN: no return)."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()
    figure, axes = plt.subplots(figsize=(5.0, 3.9), constrained_layout=True)
    image = axes.imshow(depth, cmap="viridis")
    figure.colorbar(image, ax=axes, label="depth [mm]")
    axes.set_title(title, fontsize=9)
    axes.axis("off")
    return save_figure(figure, path, dpi=100)


def run_scan(args: argparse.Namespace) -> int:
    from ttnpb.perception import (
        DepthCameraConfig,
        fit_errors,
        fit_surface,
        load_point_cloud,
        path_footprint,
        scan_surface,
    )
    from ttnpb.perception.surface_fit import FitConfig

    wipe = wipe_config_from_args(args)
    fit_config = FitConfig()
    report: dict = {"path_region_mm": list(path_footprint(wipe.path, fit_config.margin))}
    truth = None
    if args.points is not None:
        points = load_point_cloud(args.points, units=args.units, transform=args.transform)
        report["source"] = str(args.points)
        depth = None
    else:
        from ttnpb.sim.config import SimConfig
        from ttnpb.sim.materials import get_surface
        from ttnpb.sim.model_builder import place_shape
        from ttnpb.sim.shapes import get_shape

        camera = DepthCameraConfig.from_yaml(args.camera) if args.camera else DepthCameraConfig()
        sim_config = SimConfig.from_yaml(args.sim_config) if args.sim_config else SimConfig()
        surface, shape = get_surface(args.surface), get_shape(args.shape)
        truth = place_shape(sim_config, surface, shape)  # checks the shape before the camera renders it
        depth, points = scan_surface(surface, shape, sim_config=sim_config, camera=camera, seed=args.seed)
        report.update(source="simulated depth camera", surface=surface.name,
                      shape=None if shape is None else shape.name, seed=args.seed)
    # the fit first: points it refuses (too few, none on the path) leave no output folder behind
    fitted = fit_surface(points, path_footprint(wipe.path, fit_config.margin), fit_config)
    make_output_folder(args.out)
    if depth is not None:
        np.save(args.out / "depth.npy", depth.astype(np.float32))
        _plot_depth(depth, args.out / "depth.png", f"{report['surface']} on {report['shape'] or 'flat'}, "
                    f"seed {args.seed}")
    np.save(args.out / "points.npy", points.astype(np.float32))
    fitted.save(args.out / "surface.npz")
    print(f"{len(points)} points; fitted {fitted.heights.size} grid nodes over the wiping path")
    if truth is not None:
        errors = fit_errors(fitted, truth, wipe.path)
        report["errors"] = errors.as_dict()
        print(f"on the path: height error max {errors.height_max:.3f} mm (rms {errors.height_rms:.3f}), "
              f"normal error max {errors.normal_max:.2f} deg (rms {errors.normal_rms:.2f})")
    (args.out / "fit.json").write_text(json.dumps(report, indent=2) + "\n")
    for name in ("surface.npz", "points.npy", "fit.json", *(("depth.npy", "depth.png") if truth else ())):
        print(f"wrote {args.out / name}")
    return 0

"""Curved surfaces, measured: the depth-camera fit and the surface-following path against the flat one.

For each shape and seed: render the simulated depth camera (noise drawn from the seed), fit the surface
and measure its height and normal errors on the path; then wipe Foam on that shape with the Basic input
(and, with ``--model``, the MPC on task 1 with Foam's PB), once along the fitted surface and once along
the flat-plane path. Per run: the share of steps in contact after first contact, the safety stop (if
any), the spread of F^ave_z and the largest taxel Fz; for the MPC also E_ave, with the flat sheet of
Foam as its reference. Writes ``curved.json`` and prints a Markdown table.

    PYTHONPATH=src python benchmarks/bench_curved.py --out runs/bench_curved [--model model/ttnpb.pt]

``--smoke``: one shape, one seed, 15 steps, no MPC: does it run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from ttnpb.config import WipeConfig
from ttnpb.control.loop import ConstantInput, run_wipe
from ttnpb.control.surface_path import SurfacePath
from ttnpb.perception import fit_errors, fit_surface, path_region, scan_surface
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.config import SimConfig
from ttnpb.sim.materials import get_surface
from ttnpb.sim.model_builder import place_shape
from ttnpb.sim.shapes import get_shape


def contact_figures(forces: np.ndarray, threshold: float) -> dict:
    """forces (T, 24, 3) -> contact share after first contact, F^ave_z spread, largest taxel Fz."""
    mean_fz = forces[:, :, 2].mean(axis=1)  # (T,)
    touching = np.nonzero(mean_fz > threshold)[0]
    if len(touching) == 0:
        return {"contact_share": 0.0, "fz_std": float("nan"), "max_taxel_fz": float(forces[:, :, 2].max())}
    after = mean_fz[touching[0]:]
    return {"contact_share": float(np.mean(after > threshold)), "fz_std": float(np.std(after[10:])),
            "max_taxel_fz": float(forces[:, :, 2].max())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", default="cylinder,wave")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200, help="Basic-input steps per run")
    parser.add_argument("--model", type=Path, default=None, help="a trained TTNPB model: also run the MPC")
    parser.add_argument("--mpc-steps", type=int, default=150)
    parser.add_argument("--out", type=Path, default=Path("runs/bench_curved"))
    parser.add_argument("--smoke", action="store_true", help="cylinder, 1 seed, 15 steps, no MPC")
    args = parser.parse_args()
    if args.smoke:
        args.shapes, args.seeds, args.steps, args.model = "cylinder", 1, 15, None
    args.out.mkdir(parents=True, exist_ok=True)
    wipe = WipeConfig()
    threshold = wipe.safety.contact_threshold
    model = None
    if args.model is not None:
        import torch

        from ttnpb.experiments.control import run_control
        from ttnpb.model.checkpoint import load_model

        torch.set_num_threads(1)
        model = load_model(args.model)
    rows = []

    def mpc(shape: object, path: SurfacePath | None, seed: int) -> dict:
        run = run_control(model, "foam", 1, "correct", steps=args.mpc_steps, seed=seed, shape=shape,
                          surface_path=path, wipe_config=wipe)
        return {"e_ave": float(run.e_ave), "stopped": run.stopped, **contact_figures(run.forces, threshold)}

    flat_reference = {}
    if model is not None:
        for seed in range(args.seeds):
            flat_reference[seed] = mpc(None, None, seed)
            rows.append({"shape": "flat", "seed": seed, "mpc_flat_path": flat_reference[seed]})
            print(f"flat foam seed {seed}: MPC E_ave {flat_reference[seed]['e_ave']:.2f}", flush=True)
    for name in args.shapes.split(","):
        shape = get_shape(name)
        truth = place_shape(SimConfig(), get_surface("foam"), shape)
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            _, points = scan_surface("foam", shape, seed=seed)
            fitted = fit_surface(points, path_region(wipe.path))
            row = {"shape": name, "seed": seed, "fit": fit_errors(fitted, truth, wipe.path).as_dict()}
            follow = SurfacePath(fitted)
            for label, surface_path in (("follow", follow), ("flat_path", None)):
                with SimRobot("foam", shape=shape, wipe=wipe) as robot:
                    result = run_wipe(robot, ConstantInput(), args.steps, wipe, seed=seed,
                                      surface_path=surface_path)
                forces = np.stack([r.forces for r in result.records])
                stopped = None if result.violation is None else result.violation.limit
                row[f"basic_{label}"] = {"steps": result.steps, "stopped": stopped,
                                         **contact_figures(forces, threshold)}
                if model is not None:
                    row[f"mpc_{label}"] = mpc(shape, surface_path, seed)
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
            print(json.dumps(row), flush=True)
            (args.out / "curved.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("\n| shape | seed | fit height max [mm] | fit normal max [deg] | path | input | contact share | "
          "stop | F^ave_z std | max taxel Fz | E_ave |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        fit = row.get("fit")
        for key, value in row.items():
            if not isinstance(value, dict) or key == "fit":
                continue
            controller, _, path = key.partition("_")
            e_ave = f"{value['e_ave']:.2f}" if "e_ave" in value else ""
            fit_cells = f"{fit['height_max_mm']:.3f} | {fit['normal_max_deg']:.2f}" if fit else " | "
            print(f"| {row['shape']} | {row['seed']} | {fit_cells} | ", end="")
            print(f"{path} | {controller} | {value['contact_share']:.3f} | {value['stopped'] or '-'} | "
                  f"{value['fz_std']:.1f} | {value['max_taxel_fz']:.0f} | {e_ave} |")


if __name__ == "__main__":
    main()

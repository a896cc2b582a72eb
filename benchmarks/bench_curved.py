"""Curved surfaces, measured: the depth-camera fit and the surface-following path against the flat one.

For each seed, :func:`ttnpb.experiments.curved.run_curved_study` (what the reproduction's ``curved``
stage runs for one replica): render the simulated depth camera on each shape (noise drawn from the
seed), fit the surface and measure its height and normal errors on the path; then wipe Foam on that
shape with the Basic input (and, with ``--model``, the MPC on task 1 with Foam's PB), once along the
fitted surface and once along the flat-plane path, with the flat sheet of Foam as E_ave's reference.
Writes ``seed<k>/curved.json`` (and its figures), ``curved.json`` (the figures pooled over the seeds,
:func:`ttnpb.experiments.curved.pool_curved`, with the aims judged) and prints Markdown tables.

    PYTHONPATH=src python benchmarks/bench_curved.py --out runs/bench_curved [--model model/ttnpb.pt]

``--replica runs/demo/replica0``: that replica's model, and its control stage's task-1 Correct logs as the
flat reference, as the reproduction's ``curved`` stage takes them; each seed's time is then the stage's
cost, printed beside one control-stage unit (the flat MPC run, timed in the same process).

``--pb``: the PB of the MPC on the curved sheets: ``flat`` (default: the flat sheet's trained PB, as the
reproduction runs it), ``own`` (the curved sheet's own trained PB, e.g. ``foam@cylinder``'s: the model must
have been trained on it, as ``scripts/pb_map_shapes.py``'s models are), ``x,y`` or a trained surface's
name. The flat reference run always takes the flat sheet's PB.

    PYTHONPATH=src python benchmarks/bench_curved.py --model runs/pb_map_shapes/ttnpb_seed0.pt --pb own \
        --out runs/bench_curved_own

``--smoke``: one shape, one seed, 15 steps, no MPC: does it run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from ttnpb.experiments.curved import RUN_LABELS, CurvedSettings, curved_aims, pool_curved, run_curved_study


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shapes", default="cylinder,wave")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=200, help="Basic-input steps per run")
    parser.add_argument("--model", type=Path, default=None, help="a trained TTNPB model: also run the MPC")
    parser.add_argument("--mpc-steps", type=int, default=150)
    parser.add_argument("--pb", default="flat", metavar="SPEC",
                        help="the MPC's PB on the curved sheets: flat (the flat sheet's, default), own (the "
                        "curved sheet's own trained PB), x,y or a trained surface")
    parser.add_argument("--replica", type=Path, default=None,
                        help="a reproduction's replica folder: its model and control logs, as the curved "
                             "stage takes them")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_curved"))
    parser.add_argument("--smoke", action="store_true", help="cylinder, 1 seed, 15 steps, no MPC")
    args = parser.parse_args()
    if args.smoke:
        args.shapes, args.seeds, args.steps, args.model = "cylinder", 1, 15, None
    shapes = tuple(args.shapes.split(","))
    settings = CurvedSettings(shapes=shapes, pictures=shapes, basic_steps=args.steps)
    if args.replica is not None:
        args.model = args.replica / "model" / "ttnpb.pt"
    if args.model is not None:
        import torch

        torch.set_num_threads(1)
    sections, seconds, unit_seconds = [], [], []
    for seed in range(args.seeds):
        reference = None
        if args.replica is not None:
            from ttnpb.experiments.curved import mpc_run
            from ttnpb.experiments.recognition import cached_model

            reference = args.replica / "control" / "runs" / f"task1_correct_seed{seed}.npz"
            t0 = time.perf_counter()
            mpc_run(cached_model(str(args.model)), settings.surface, args.mpc_steps, seed, 20)
            unit_seconds.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        section = run_curved_study(args.out / f"seed{seed}", settings, seed=seed, model_path=args.model,
                                   mpc_steps=args.mpc_steps, reference_log=reference, curved_pb=args.pb)
        seconds.append(time.perf_counter() - t0)
        if "reason" in section:
            raise SystemExit(f"error: {section['reason']}")
        sections.append(section)
        print(f"seed {seed}: {seconds[-1]:.1f} s"
              + (f"; one control-stage unit {unit_seconds[-1]:.1f} s" if unit_seconds else ""), flush=True)
    if unit_seconds:
        median, unit = statistics.median(seconds), statistics.median(unit_seconds)
        print(f"median over seeds: {median:.1f} s, {median / unit:.1f} x one control-stage unit "
              f"({unit:.1f} s)")
    pooled = pool_curved(sections)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "curved.json").write_text(json.dumps({"seeds": sections, "pooled": pooled,
                                                      "seconds": seconds}, indent=2) + "\n")
    print("\n| shape | seed | fit height max [mm] | fit normal max [deg] | path | input | contact share | "
          "stop | F^ave_z std | max taxel Fz | E_ave |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")

    def cell(value: float | None, spec: str) -> str:
        return "n/a" if value is None else format(value, spec)

    for section in sections:
        reference = section.get("reference")
        if reference:
            print(f"| flat | {section['seed']} | | | flat | MPC | {reference['contact_share']:.3f} | "
                  f"{reference['stopped'] or '-'} | {cell(reference['fz_std'], '.1f')} | "
                  f"{reference['max_taxel_fz']:.0f} | {reference['e_ave']:.2f} |")
        for name, entry in section["shapes"].items():
            fit = entry["fit"]
            for key, run in entry["runs"].items():
                controller, path = RUN_LABELS[key]
                e_ave = f"{run['e_ave']:.2f}" if "e_ave" in run else ""
                print(f"| {name} | {section['seed']} | {fit['height_max_mm']:.3f} | "
                      f"{fit['normal_max_deg']:.2f} | "
                      f"{path} | {controller} | {run['contact_share']:.3f} | {run['stopped'] or '-'} | "
                      f"{cell(run['fz_std'], '.1f')} | {run['max_taxel_fz']:.0f} | {e_ave} |")
    print(f"\nthe MPC's PB on the curved sheets: {args.pb}; task-1 E_ave along the surface "
          "(its ratio to flat Foam's):")
    for section in sections:
        e_ave = [aim for aim in curved_aims(section) if aim["key"] == "e_ave"]
        if e_ave:
            print(f"seed {section['seed']}: {e_ave[0]['measured']}")
    print("\n| aim | rule | measured | holds |\n|---|---|---|---|")
    for aim in pooled["aims"]:
        print(f"| {aim['aim']} | {aim['rule']} | {aim['measured']} | {aim['holds']} |")


if __name__ == "__main__":
    from ttnpb.errors import TTNPBError

    try:
        main()
    except TTNPBError as err:  # a bad model file, PB choice or shape: one line, no traceback
        raise SystemExit(f"bench_curved: {err}") from None

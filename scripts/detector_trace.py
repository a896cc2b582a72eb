"""What the change detector sees, step by step, on one simulated run of random motion.

    PY scripts/detector_trace.py --model runs/demo/replica0/model/ttnpb.pt --surface foam --seed 4 \
        --steps 300 [--encoder FILE] [--estimator hybrid] [--change-to foam --change-at 60] \
        [--from 100 --to 160] --out trace.png [--json trace.json]

The run is the recognition experiment's motion (the data-collection random walk with the paper's large
σ through the closed wiping loop, as ``ttnpb recognize`` drives it); the motion is open loop, so the
estimator is fed the recorded steps afterwards, exactly as the loop would have fed them. Per step it
records the detector's evidence z_t and CUSUM sum S_t, and the distance to the surface's trained PB of
(a) the estimator's PB, (b) the encoder's PB of the newest ``window`` transitions and (c) the encoder's PB
of the newest ``recent`` transitions (the detector's alternative), with the pad's y position, whose
triangle wave is the stroke's phase (reversals every 20 steps), and the trained surface nearest the
estimator's PB. With a change of surface it prints the steps after the change where that is not the new
surface. The figure has three panels over the
steps ``--from``..``--to``: S_t and z_t with the threshold and the alarms, the three distances, y.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ttnpb.config import PAPER_SIGMAS, ExplorationConfig, WipeConfig
from ttnpb.control.loop import run_wipe
from ttnpb.data.exploration import RandomWalkInput
from ttnpb.errors import TTNPBError
from ttnpb.model.checkpoint import load_model
from ttnpb.model.encoder import load_encoder_for
from ttnpb.model.recognition import make_estimator, nearest_surface, surface_distances
from ttnpb.plotting import pyplot, save_figure
from ttnpb.robot.factory import create_robot
from ttnpb.robot.surface import surface_ref


def record_motion(surface: str, steps: int, seed: int, change_to: str | None, change_at: int | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F (T, 24, 3), x (T, 3) [mm], u (T, 3) of the recognition experiment's random motion."""
    ref, target = surface_ref(surface), None if change_to is None else surface_ref(change_to)
    wipe = WipeConfig()
    sigma_theta, sigma_z = PAPER_SIGMAS["large"]
    walk = RandomWalkInput(ExplorationConfig(sigma_theta=sigma_theta, sigma_z=sigma_z), wipe.input_range,
                           seed=seed)
    robot = create_robot("sim", surface=ref)
    robot.connect()
    forces, positions, inputs = [], [], []

    def on_step(record) -> None:
        forces.append(record.forces)
        positions.append(record.hand_position)
        inputs.append(record.u)
        if target is not None and record.step == change_at - 1:
            robot.set_surface(target)

    try:
        run_wipe(robot, walk, steps, wipe, seed=seed, on_step=on_step, keep_records=False)
    finally:
        robot.disconnect()
    return np.stack(forces), np.stack(positions), np.stack(inputs)


def trace(model, encoder, kind: str, own: str, forces: np.ndarray, positions: np.ndarray,
          inputs: np.ndarray) -> dict[str, list]:
    """Feed the recorded steps to the estimator ``kind``; the per-step record (see the module docstring)."""
    estimator = make_estimator(kind, model.network, encoder)
    recent = estimator.detector_config.recent
    keys = ("z", "S", "alarm", "d_estimate", "d_window", "d_recent", "y", "nearest")
    rows: dict[str, list] = {key: [] for key in keys}
    for t in range(len(forces)):
        fired = len(estimator.alarms)
        estimator.observe(forces[t], positions[t], inputs[t])
        if t == 0:
            continue  # the first step only completes no transition
        rows["z"].append(estimator.evidence[-1])
        statistic = estimator.detector.statistic  # S_t after each tested step, before the reset of an alarm
        rows["S"].append(statistic[-1] if statistic else 0.0)
        rows["alarm"].append(len(estimator.alarms) > fired)
        rows["d_estimate"].append(surface_distances(model, estimator.pb)[own])
        rows["nearest"].append(nearest_surface(model, estimator.pb))
        for key, count in (("d_window", encoder.window), ("d_recent", recent)):
            rows[key].append(surface_distances(model, encoder.estimate(*estimator.paper.newest(count)))[own])
        rows["y"].append(float(positions[t][1]))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--encoder", default=None, help="encoder file (default: beside the model)")
    parser.add_argument("--estimator", default="hybrid", choices=("encoder", "hybrid"))
    parser.add_argument("--surface", default="foam")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--change-to", default=None)
    parser.add_argument("--change-at", type=int, default=None)
    parser.add_argument("--from", dest="first", type=int, default=0, help="first step drawn")
    parser.add_argument("--to", dest="last", type=int, default=None, help="last step drawn")
    parser.add_argument("--out", required=True, help="figure (.png)")
    parser.add_argument("--json", default=None, help="also write the per-step record here")
    args = parser.parse_args()
    if (args.change_to is None) != (args.change_at is None) or args.steps < 2 or (
            args.change_at is not None and not 0 < args.change_at < args.steps):
        parser.error("--change-to and --change-at go together, with 0 < --change-at < --steps (>= 2)")
    torch.set_num_threads(1)
    try:
        model = load_model(args.model)
        encoder = load_encoder_for(args.model, model, args.encoder)
        own = surface_ref(args.change_to or args.surface).name
        rows = trace(model, encoder, args.estimator, own,
                     *record_motion(args.surface, args.steps, args.seed, args.change_to, args.change_at))
    except TTNPBError as err:
        print(f"detector_trace: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps(rows))
    steps = np.arange(1, len(rows["z"]) + 1)  # the transition t-1 -> t completes at step t
    shown = (steps >= args.first) & (steps <= (args.last if args.last is not None else steps[-1]))
    alarms = steps[np.asarray(rows["alarm"])]
    print(f"alarms at steps {alarms.tolist()}; largest S {max(rows['S']):.2f}")
    if args.change_at is not None:
        after = steps >= args.change_at
        elsewhere = steps[after & (np.asarray(rows["nearest"]) != own)]
        print(f"after the change at step {args.change_at}: the estimate is nearest {own} on "
              f"{int(after.sum()) - elsewhere.size} of {int(after.sum())} steps; nearest another surface at "
              f"steps {elsewhere.tolist()}")
    plt = pyplot()
    figure, (top, middle, bottom) = plt.subplots(3, 1, figsize=(7.5, 6.6), sharex=True,
                                                 constrained_layout=True)
    top.plot(steps[shown], np.asarray(rows["S"])[shown], label="CUSUM sum S_t")
    top.plot(steps[shown], np.asarray(rows["z"])[shown], linewidth=0.8, label="evidence z_t")
    top.axhline(make_estimator(args.estimator, model.network, encoder).detector_config.threshold,
                color="black", linestyle="--", linewidth=0.8, label="threshold")
    for a in alarms[(alarms >= args.first) & (alarms <= steps[shown][-1])]:
        for axes in (top, middle, bottom):
            axes.axvline(a, color="red", linewidth=0.8)
    top.set_ylabel("log e")
    top.legend(fontsize=7)
    top.set_title(f"{args.estimator} on {args.surface}{' -> ' + args.change_to if args.change_to else ''}, "
                  f"seed {args.seed}: alarms (red) at {alarms.tolist()}", fontsize=9)
    for key, label in (("d_estimate", f"{args.estimator}'s PB"),
                       ("d_window", f"encoder's PB of the newest {encoder.window}"),
                       ("d_recent", "encoder's PB of the newest 3 (the alternative)")):
        middle.plot(steps[shown], np.asarray(rows[key])[shown], linewidth=1.0, label=label)
    middle.set_ylabel(f"distance to {own}'s PB")
    middle.legend(fontsize=7)
    bottom.plot(steps[shown], np.asarray(rows["y"])[shown], color="grey")
    bottom.set_ylabel("pad y [mm]")
    bottom.set_xlabel("step (5 Hz)")
    for axes in (top, middle, bottom):
        axes.grid(alpha=0.3)
    save_figure(figure, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

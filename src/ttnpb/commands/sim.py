"""``ttnpb sim``, ``ttnpb compliance`` and ``ttnpb surfaces``: the simulator on its own.

* ``sim``: one Basic-controller wipe (constant u) on a surface; writes ``log.npz`` and two plots.
* ``compliance``: true pad pose against FK of the measured joint angles, at rest and while pressing at
  f_ref_z = 200 at three points of the path (the low rigidity of the simulated arm, in numbers).
* ``surfaces``: the friction, softness and texture proxies of every preset under the same wipe, and
  whether their orderings match the paper's surface table (docs/simulator.md).
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import numpy as np

from ttnpb.commands.common import make_output_folder, wipe_config_from_args
from ttnpb.config import BASIC_INPUT, WipeConfig
from ttnpb.errors import TTNPBError


def _add_sim_options(parser: argparse.ArgumentParser, surface_default: str | None = "desk") -> None:
    if surface_default is not None:
        parser.add_argument("--surface", default=surface_default,
                            help=f"preset name (desk, foam, plastic, paper, cardboard, thin_cardboard) or a "
                                 f"surface YAML file (default {surface_default})")
    parser.add_argument("--sim-config", type=Path, default=None, metavar="YAML",
                        help="simulator parameters (arm compliance, sensor model); defaults if omitted")
    parser.add_argument("--wipe-config", type=Path, default=None, metavar="YAML",
                        help="controller gains, input range, wiping path, safety limits")
    parser.add_argument("--shape", default=None, metavar="SHAPE",
                        help="the surface's shape: a preset (cylinder, bowl, wave, tilted) or a shape YAML "
                             "file (a type with parameters, or a heightfield array); flat if omitted")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (default 0)")


def register(subparsers: argparse._SubParsersAction) -> None:
    sim = subparsers.add_parser(
        "sim", help="run a simulated wipe with the Basic controller and plot it",
        description="Run the P-controller with constant u (τ_ref = 0, f_ref_z = 200) on the simulated "
                    "myCobot 280 with the uSkin pad; write log.npz and plots to --out.")
    _add_sim_options(sim)
    sim.add_argument("--steps", type=int, default=300, help="control steps of 0.2 s (default 300)")
    sim.add_argument("--out", type=Path, default=Path("runs/sim"), help="output folder (default runs/sim)")
    sim.add_argument("--no-plots", action="store_true", help="write the log only")
    sim.add_argument("--follow", type=Path, default=None, metavar="SURFACE_NPZ",
                     help="wipe along this fitted surface (from ttnpb scan): the path, the pad's tilt and "
                          "the press direction follow it; the flat-plane path if omitted")
    sim.set_defaults(func=run_sim)

    compliance = subparsers.add_parser(
        "compliance", help="true pad pose vs FK of the measured angles (arm compliance)",
        description="Press at f_ref_z = 200 with the Basic controller and print, at rest and at three "
                    "points of the wiping path, the pose target, FK of the measured joint angles and the "
                    "true pad pose.")
    _add_sim_options(compliance)
    compliance.add_argument("--steps", type=int, default=60, help="control steps to run (default 60)")
    compliance.set_defaults(func=run_compliance)

    surfaces = subparsers.add_parser(
        "surfaces", help="friction, softness and texture proxies of the surface presets",
        description="Run the same constant-u wipe on every preset and print the friction proxy "
                    "(mean |F^ave_y| / mean F^ave_z while sliding), the softness proxy (how far the pad "
                    "sinks from first contact to f_ref_z) and the texture proxy (std of the step-to-step "
                    "change of F^ave_z), and whether their orderings match the paper's surface table.")
    _add_sim_options(surfaces, surface_default=None)
    surfaces.add_argument("--steps", type=int, default=150, help="control steps per surface (default 150)")
    surfaces.add_argument("--extra", nargs="*", default=[], metavar="SURFACE",
                          help="more surfaces (names or YAML files) to measure alongside the presets")
    surfaces.set_defaults(func=run_surfaces)


def _sim_config(args: argparse.Namespace):  # noqa: ANN202 (SimConfig | None)
    from ttnpb.sim.config import SimConfig

    return SimConfig.from_yaml(args.sim_config) if args.sim_config else None


def _check_steps(steps: int) -> None:
    if steps < 1:
        raise TTNPBError(f"--steps = {steps}: expected at least 1")


def _wipe(args: argparse.Namespace, steps: int, desc: str, *, measurement: bool = False,
          out: Path | None = None):  # noqa: ANN202
    """Run the Basic wipe with a progress bar; returns (robot surface top, WipeResult, WipeConfig). A
    ``measurement`` (compliance) is ended by Ctrl-C (``KeyboardInterrupt``) rather than computed from the
    steps before it; a plain run keeps them. ``out``: the output folder, made once every input has been read
    and the robot built, before the first step (so a bad input leaves none behind)."""
    from tqdm import tqdm

    from ttnpb.control.loop import ConstantInput, interruption_ends_the_study, run_wipe
    from ttnpb.robot.sim import SimRobot

    wipe = wipe_config_from_args(args)
    follow = getattr(args, "follow", None)
    surface_path = None
    if follow is not None:
        from ttnpb.control.surface_path import SurfacePath

        surface_path = SurfacePath.from_file(follow)
    with SimRobot(surface=args.surface, config=_sim_config(args), wipe=wipe, shape=args.shape) as robot:
        if out is not None:
            make_output_folder(out)
        with (tqdm(total=steps, desc=desc, unit="step", leave=False) as bar,
              interruption_ends_the_study() if measurement else contextlib.nullcontext()):
            result = run_wipe(robot, ConstantInput(), steps, wipe, seed=args.seed, progress=bar.update,
                              surface_path=surface_path)
        return robot, result, wipe


# --------------------------------------------------------------------------------------------------
# ttnpb sim
# --------------------------------------------------------------------------------------------------


def records_to_arrays(records: list) -> dict[str, np.ndarray]:
    """Step records as arrays, one row per control step (the layout of ``log.npz``)."""
    return {
        "step": np.array([r.step for r in records], dtype=np.int64),  # (T,)
        "time": np.array([r.time for r in records]),  # (T,) [s]
        "forces": np.array([r.forces for r in records]).reshape(-1, 24, 3),  # (T, 24, 3) [sensor unit]
        "hand_position": np.array([r.hand_position for r in records]).reshape(-1, 3),  # (T, 3) [mm]
        "u": np.array([r.u for r in records]).reshape(-1, 3),  # (T, 3)
        "joint_angles": np.array([r.joint_angles for r in records]).reshape(-1, 6),  # (T, 6) [deg]
        "joint_targets": np.array([r.joint_targets for r in records]).reshape(-1, 6),  # (T, 6) [deg]
        "pose_target": np.array([r.pose_target for r in records]).reshape(-1, 5),  # (T, 5) [mm, deg]
        "true_pad_pose": np.array([r.true_pad_pose for r in records]).reshape(-1, 6),  # (T, 6) [mm, deg]
    }


def plot_run(arrays: dict[str, np.ndarray], out: Path, title: str, frames: int = 12) -> list[Path]:
    """taxels.png: a 4 x 6 heat map of Fx, Fy, Fz at ``frames`` times; poses.png: target vs FK vs true."""
    from ttnpb.plotting import pyplot, save_figure

    plt = pyplot()

    from ttnpb.sensor.layout import as_grid

    forces, time = arrays["forces"], arrays["time"]
    picks = np.unique(np.linspace(0, len(forces) - 1, min(frames, len(forces))).round().astype(int))
    fig, axes = plt.subplots(3, len(picks), figsize=(1.4 * len(picks) + 1.2, 4.6), squeeze=False)
    for axis, name in enumerate(("Fx", "Fy", "Fz")):
        values = forces[:, :, axis]
        limit = float(np.max(np.abs(values))) or 1.0
        for col, t in enumerate(picks):
            ax = axes[axis, col]
            image = ax.imshow(as_grid(values[t]), cmap="RdBu_r" if axis < 2 else "viridis",
                              vmin=-limit if axis < 2 else 0.0, vmax=limit)
            ax.set_xticks([])
            ax.set_yticks([])
            if axis == 0:
                ax.set_title(f"{time[t] - time[0]:.1f} s", fontsize=8)
            if col == 0:
                ax.set_ylabel(name)
        fig.colorbar(image, ax=axes[axis, :].tolist(), fraction=0.02, pad=0.01, label="sensor unit")
    fig.suptitle(f"{title}: taxel forces (rows: lines 0 left .. 3 right; columns: front .. back)", fontsize=9)
    paths = [out / "taxels.png"]
    save_figure(fig, paths[0], dpi=110)

    target, true = arrays["pose_target"], arrays["true_pad_pose"]
    from ttnpb.arm.kinematics import ArmKinematics

    kinematics = ArmKinematics()
    fk = np.array([kinematics.pad_pose(q) for q in arrays["joint_angles"]])  # (T, 6)
    t = time - time[0]
    labels = ("x [mm]", "y [mm]", "z [mm]", "roll [deg]", "pitch [deg]")
    fig, axes = plt.subplots(len(labels) + 1, 1, figsize=(8, 11), sharex=True)
    for i, label in enumerate(labels):
        axes[i].plot(t, target[:, i], label="pose target", lw=1)
        axes[i].plot(t, fk[:, i], label="FK(measured)", lw=1)
        axes[i].plot(t, true[:, i], label="true pad", lw=1, ls="--")
        axes[i].set_ylabel(label)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].plot(t, forces[:, :, 2].mean(axis=1), label="F^ave_z")
    axes[-1].plot(t, arrays["u"][:, 2], label="f_ref_z", ls=":")
    axes[-1].set_ylabel("force [unit]")
    axes[-1].set_xlabel("time [s]")
    axes[-1].legend(fontsize=8)
    fig.suptitle(f"{title}: pad pose and normal force", fontsize=10)
    fig.tight_layout()
    paths.append(out / "poses.png")
    save_figure(fig, paths[1], dpi=110)
    return paths


def run_sim(args: argparse.Namespace) -> int:
    _check_steps(args.steps)
    robot, result, _ = _wipe(args, args.steps, f"sim {args.surface}", out=args.out)
    if not result.records:
        raise TTNPBError("the wipe recorded no step")
    arrays = records_to_arrays(result.records)
    name = robot.surface.name
    log = args.out / "log.npz"
    np.savez_compressed(log, **arrays, surface=np.array(name), seed=np.array(args.seed),
                        backend=np.array("sim"))
    written = [log]
    if not args.no_plots:
        written += plot_run(arrays, args.out, f"{name}, seed {args.seed}")
    mean_fz = arrays["forces"][:, :, 2].mean(axis=1)  # (T,)
    in_contact = np.nonzero(mean_fz > WipeConfig().safety.contact_threshold)[0]
    print(f"surface {name}: {result.steps} steps ({result.steps * robot.control_period:.1f} s simulated)")
    if len(in_contact):
        after = mean_fz[in_contact[0]:]
        print(f"first contact at step {in_contact[0]}; mean F^ave_z after contact {after.mean():.1f} "
              f"(std {after.std():.1f}); last 20 steps {mean_fz[-20:].mean():.1f}")
    else:
        print("no contact")
    if result.violation is not None:
        print(f"safety stop: {result.violation}")
    if result.interrupted:
        print(f"stopped early: interrupted (Ctrl-C) after {result.steps} of {args.steps} steps; the pad "
              "was lifted off")
    for path in written:
        print(f"wrote {path}")
    return 1 if result.violation is not None or result.interrupted else 0


# --------------------------------------------------------------------------------------------------
# ttnpb compliance
# --------------------------------------------------------------------------------------------------


def _pose_row(label: str, target: np.ndarray, fk: np.ndarray, true: np.ndarray, mean_fz: float) -> str:
    error = true - fk
    return (f"{label:<22}{mean_fz:>7.0f}  " + " ".join(f"{v:7.1f}" for v in target[:5]) + "  |"
            + " ".join(f"{v:7.2f}" for v in error[:5]) + f"  {np.linalg.norm(error[:3]):6.2f}")


def compliance_rows(records: list, wipe: WipeConfig) -> list[tuple[str, int]]:
    """(label, step index) of the rows ``ttnpb compliance`` prints: at rest, and pressing near f_ref_z at the
    path's centre and both ends (fewer when the pad did not press long enough)."""
    mean_fz = np.array([r.forces[:, 2].mean() for r in records])
    pressing = np.nonzero(mean_fz > 0.8 * BASIC_INPUT[2])[0]  # near f_ref_z
    rows = [("at rest (no contact)", 0)]
    if len(pressing):
        start = int(pressing[0]) + 5
        path_y = np.array([r.pose_target[1] for r in records])
        centre, amplitude = wipe.path.center_y, wipe.path.amplitude
        for label, y in (("pressing, path centre", centre), ("pressing, path +y end", centre + amplitude),
                         ("pressing, path -y end", centre - amplitude)):
            later = np.arange(start, len(records))
            if len(later) == 0:
                break
            best = later[np.argmin(np.abs(path_y[later] - y))]
            rows.append((label, int(best)))
    return rows


def run_compliance(args: argparse.Namespace) -> int:
    from ttnpb.arm.kinematics import ArmKinematics

    _check_steps(args.steps)
    _, result, wipe = _wipe(args, args.steps, f"compliance {args.surface}", measurement=True)
    records = result.records
    if result.violation is not None:
        print(f"safety stop: {result.violation}")
    kinematics = ArmKinematics()
    rows = compliance_rows(records, wipe)
    print("pose target (x, y, z [mm], roll, pitch [deg]) and true pad pose minus FK(measured angles)")
    print(f"{'':<22}{'Fz_ave':>7}  {'x':>7} {'y':>7} {'z':>7} {'roll':>7} {'pitch':>7}  |"
          f"{'dx':>7} {'dy':>7} {'dz':>7} {'droll':>7} {'dpitch':>7}  {'|dxyz|':>6}")
    for label, i in rows:
        record = records[i]
        fk = kinematics.pad_pose(record.joint_angles)
        print(_pose_row(f"{label} t={record.time:.1f}s", record.pose_target, fk, record.true_pad_pose,
                        record.forces[:, 2].mean()))
    if len(rows) < 3:
        print("the pad did not press at f_ref_z long enough: run more --steps")
        return 1
    return 0


# --------------------------------------------------------------------------------------------------
# ttnpb surfaces
# --------------------------------------------------------------------------------------------------


def run_surfaces(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ttnpb.experiments.surface_proxies import check_orderings, measure_surface_proxies
    from ttnpb.sim.materials import PRESETS, get_surface

    _check_steps(args.steps)
    wipe = wipe_config_from_args(args)
    sim_config = _sim_config(args)
    surfaces = [PRESETS[name] for name in PRESETS] + [get_surface(s) for s in args.extra]
    names = [spec.name for spec in surfaces]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:  # as collect: a second "foam" would replace the preset's row
        raise TTNPBError(f"--extra: surfaces {repeated} appear twice; each surface may appear once (an "
                         "--extra surface's name may not be a preset's or another's)")
    proxies = {}
    for spec in tqdm(surfaces, desc="surfaces", unit="surface", leave=False):
        proxies[spec.name] = measure_surface_proxies(spec, args.steps, sim_config=sim_config,
                                                     wipe_config=wipe, seed=args.seed)
    print(f"constant-u wipe (τ_ref = 0, f_ref_z = 200), {args.steps} steps per surface, seed {args.seed}")
    print(f"{'surface':<16}{'friction':>9}{'softness':>10}{'texture':>9}{'cmd travel':>12}{'F^ave_z':>9}")
    print(f"{'':<16}{'|Fy|/Fz':>9}{'[mm]':>10}{'[unit]':>9}{'[mm]':>12}{'[unit]':>9}")
    for name, p in proxies.items():
        print(f"{name:<16}{p.friction:>9.3f}{p.softness:>10.2f}{p.texture:>9.2f}{p.commanded_travel:>12.2f}"
              f"{p.mean_fz:>9.1f}")
    checks = check_orderings(proxies)
    print("orderings of the paper's surface table:")
    for statement, holds in checks:
        print(f"  [{'ok' if holds else 'NO'}] {statement}")
    matches = all(holds for _, holds in checks)
    print("all orderings match" if matches else "some orderings do not match")
    return 0 if matches else 1

"""``ttnpb hw check``: connect to the arm and the skin, show a live 4 x 6 table of the taxel forces and the
joint angles, and report rates and latencies. The arm does not move (unless ``--start-pose``)."""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ttnpb.arm.pose import start_pose
from ttnpb.commands.common import output_file_argument
from ttnpb.config import WipeConfig
from ttnpb.errors import TTNPBError
from ttnpb.files import atomic_write_text
from ttnpb.sensor.layout import N_COLS, N_ROWS, as_grid

if TYPE_CHECKING:
    from ttnpb.robot.mycobot.robot import MyCobotRobot

AXES = {"x": 0, "y": 1, "z": 2}


def register(subparsers: argparse._SubParsersAction) -> None:
    hw = subparsers.add_parser("hw", help="real hardware: check the myCobot 280 and the uSkin",
                               description="Tools for the real set-up (docs/hardware.md).")
    actions = hw.add_subparsers(dest="hw_command", metavar="ACTION", required=True)
    check = actions.add_parser(
        "check", help="connect to arm and skin, show live taxel forces and joint angles, report rates",
        description="Connect to the myCobot 280 and the XELA server named in the hardware config, tare the "
        "skin (keep it free), then show a live 4 x 6 table of one force axis in the pad frame (row 0 is "
        "the left line, column 0 the front) with the joint angles and the pad position from FK, and "
        "finish with the measured rates and latencies. The arm does not move unless --start-pose is given.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    check.add_argument("--config", type=Path, required=True, metavar="HW_YAML",
                       help="hardware config (see examples/hw.yaml)")
    check.add_argument("--duration", type=float, default=10.0, metavar="S",
                       help="[s] how long to watch; 0 runs until Ctrl-C")
    check.add_argument("--refresh", type=float, default=5.0, metavar="HZ", help="[Hz] table refresh rate")
    check.add_argument("--axis", choices=sorted(AXES), default="z", help="force axis shown in the table")
    check.add_argument("--no-tare", action="store_true",
                       help="show raw counts minus 32768 instead of taring first (the skin may be touched)")
    check.add_argument("--start-pose", action="store_true",
                       help="first move slowly to the trials' start pose (pad level, above the surface) and "
                       "tare there, to check the taxel orientation in the pose the trials use")
    check.add_argument("--wipe-config", type=Path, default=None, metavar="YAML",
                       help="wiping path (start pose) and safety limits; defaults if omitted")
    check.set_defaults(func=run_check)

    twin = actions.add_parser(
        "twin", help="serve the simulated arm and skin over the real wire protocols (a dry run)",
        description="Start the digital twin: the MuJoCo arm and uSkin on --surface, stepped in real time, "
        "behind a XELA-compatible WebSocket server on 127.0.0.1 and a pseudo-terminal that answers "
        "pymycobot. Prints a hw.yaml pointing at both (and writes it with --out), so that hw check, "
        "collect, recognize and control --backend mycobot --config HW_YAML run unchanged against it. "
        "Runs until Ctrl-C or --duration. Faults can be injected to see the watchdog act.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    twin.add_argument("--surface", default="desk", help="preset name or surface YAML")
    twin.add_argument("--out", type=output_file_argument("twin.yaml"), default=None, metavar="HW_YAML",
                      help="also write the hw.yaml here")
    twin.add_argument("--encoding", choices=("hex", "list"), default="hex",
                      help="XELA data encoding: hex (server 1.7.6) or list (1.7.7)")
    twin.add_argument("--port", type=int, default=0, help="skin server's TCP port; 0 picks a free one")
    twin.add_argument("--seed", type=int, default=0, help="seed of the simulated skin's offsets and noise")
    twin.add_argument("--duration", type=float, default=0.0, metavar="S",
                      help="[s] run time; 0: until Ctrl-C")
    twin.add_argument("--sim-config", type=Path, default=None, metavar="YAML", help="simulator parameters")
    twin.add_argument("--wipe-config", type=Path, default=None, metavar="YAML",
                      help="wiping path: the arm starts at rest at its start pose")
    faults = twin.add_argument_group("fault injection")
    faults.add_argument("--latency", type=float, default=0.0, metavar="S",
                        help="[s] added to every serial reply and every skin frame")
    faults.add_argument("--drop-rate", type=float, default=0.0, metavar="P",
                        help="share of skin frames (0..1) never sent")
    faults.add_argument("--stall-serial-after", type=int, default=None, metavar="N",
                        help="stop answering joint-angle reads after N joint commands")
    faults.add_argument("--unplug-sensor-after", type=int, default=None, metavar="N",
                        help="close the skin stream for good after N joint commands")
    twin.set_defaults(func=run_twin)


def force_table(values: np.ndarray, axis: str, units_per_newton: float) -> str:
    """(24,) values of one axis [sensor unit] as the 4 x 6 pad grid, with the largest also in newtons."""
    grid = as_grid(values)  # (4, 6)
    header = "          " + "".join(f"{'front' if c == 0 else ('back' if c == N_COLS - 1 else ''):>8}"
                                    for c in range(N_COLS))
    lines = [f"F{axis} [sensor unit], pad frame (x forward, y left)", header]
    for r in range(N_ROWS):
        label = {0: "left", N_ROWS - 1: "right"}.get(r, "")
        lines.append(f"row {r} {label:<5}" + "".join(f"{v:8.0f}" for v in grid[r]))
    peak, total = float(np.max(np.abs(values))), float(np.sum(values))
    lines.append(f"max |F{axis}| {peak:.0f} = {peak / units_per_newton:.2f} N, sum {total:.0f} = "
                 f"{total / units_per_newton:.2f} N (skin.units_per_newton = {units_per_newton:g})")
    return "\n".join(lines)


def _milliseconds(values: list[float]) -> str:
    if not values:
        return "n/a"
    ordered = sorted(values)
    p95 = ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))]
    return (f"median {statistics.median(ordered) * 1e3:.1f} ms, p95 {p95 * 1e3:.1f} ms, "
            f"max {ordered[-1] * 1e3:.1f} ms")


def check_duration(duration: float) -> None:
    """--duration of hw check and hw twin: finite seconds >= 0 (0 runs until Ctrl-C); a NaN would end the
    run at once, an inf or a negative run it forever unasked."""
    if not math.isfinite(duration) or duration < 0:
        raise TTNPBError(f"--duration = {duration}: expected seconds >= 0 (0: until Ctrl-C)")


def run_check(args: argparse.Namespace) -> int:
    from ttnpb.robot.mycobot.robot import MyCobotRobot  # imports pymycobot only now

    check_duration(args.duration)
    if not math.isfinite(args.refresh) or args.refresh <= 0:
        raise TTNPBError(f"--refresh = {args.refresh}: expected a positive rate [Hz]")
    wipe = WipeConfig.from_yaml(args.wipe_config) if args.wipe_config else WipeConfig()
    robot = MyCobotRobot.from_config(args.config)
    interactive = sys.stdout.isatty()
    sensor_ages: list[float] = []
    problems: list[str] = []
    with robot:
        arm, skin_config = robot.config.robot, robot.config.skin
        print(f"connected: myCobot on {arm.serial_port} at {arm.serial_baudrate} baud, uSkin sensor "
              f"{skin_config.sensor_id} at {skin_config.url}")
        if args.start_pose:
            start = start_pose(wipe)
            print(f"moving to the start pose x {start.x:g} y {start.y:g} z {start.z:g} mm and taring for "
                  f"{robot.config.skin.tare_duration:g} s: keep the skin free ...", flush=True)
            robot.configure_safety(wipe.safety)
            robot.start_trial(start)
            robot.watchdog.disarm()  # the arm holds still from here: no control steps to watch
        elif not args.no_tare:
            print(f"taring for {robot.config.skin.tare_duration:g} s: keep the skin free ...", flush=True)
            robot.skin.tare()
        started = time.monotonic()
        try:
            while args.duration <= 0 or time.monotonic() - started < args.duration:
                tick = time.monotonic()
                text, problem = _snapshot(robot, args.axis)
                if problem:
                    problems.append(problem)
                else:
                    sensor_ages.append(robot.skin.age())
                if interactive:
                    sys.stdout.write("\x1b[H\x1b[J")  # redraw in place
                print(text + "\n", flush=True)
                time.sleep(max(0.0, 1.0 / args.refresh - (time.monotonic() - tick)))
        except KeyboardInterrupt:
            print("stopped (Ctrl-C)")
        elapsed = time.monotonic() - started
        skin, link = robot.skin.stats, robot.link.stats
        print(f"uSkin: {skin.rate:.1f} frames/s, frame age when read {_milliseconds(sensor_ages)}, "
              f"{skin.malformed} malformed, {skin.reconnects} reconnects")
        print(f"myCobot: {link.read_rate:.1f} joint readings/s, get_angles latency "
              f"{_milliseconds(list(link.latencies))}, {link.failed_reads} failed reads, "
              f"{link.failed_writes} failed writes")
        print(f"watched {elapsed:.1f} s")
    if problems:
        print(f"{len(problems)} problem(s); last: {problems[-1]}", file=sys.stderr)
        return 1
    return 0


def _snapshot(robot: MyCobotRobot, axis: str) -> tuple[str, str]:
    """The live table, and a problem line ('' when both streams are fresh). Before any taring the
    skin's baseline is the mid-range count 32768, so untared values are raw counts minus 32768."""
    try:
        obs = robot.get_observation()
    except TTNPBError as err:
        return f"PROBLEM: {err}", str(err)
    joints = " ".join(f"J{i + 1} {a:7.2f}" for i, a in enumerate(obs.joint_angles))
    x, y, z = obs.hand_position
    lines = [force_table(obs.forces[:, AXES[axis]], axis, robot.config.skin.units_per_newton),
             f"joints [deg] {joints}",
             f"pad centre from FK [mm] x {x:7.1f} y {y:7.1f} z {z:7.1f}",
             f"frame age {obs.sensor_age * 1e3:.0f} ms, "
             f"joint reading age {robot.link.read_age() * 1e3:.0f} ms"]
    return "\n".join(lines), ""


def check_twin_output(args: argparse.Namespace) -> None:
    """Refuse ``hw twin --out`` where the hw.yaml cannot go, before the twin starts: a folder (--out names
    the file to write, ``--out twin.yaml``), or a file the twin reads (--sim-config, --wipe-config, a
    surface YAML), which writing it would destroy."""
    from ttnpb.commands.common import check_output_file

    surface = Path(args.surface)
    check_output_file("--out", args.out, args.sim_config, args.wipe_config,
                      surface if surface.is_file() else None, needed="the hw.yaml file to write",
                      example="twin.yaml")


def run_twin(args: argparse.Namespace) -> int:
    from ttnpb.twin.faults import Faults, ScheduledFault
    from ttnpb.twin.rig import DigitalTwin

    check_duration(args.duration)
    if not 0 <= args.port < 65536:
        raise TTNPBError(f"--port = {args.port}: expected a TCP port in 0..65535")
    if args.out is not None:  # before the twin starts: the file is written once it runs
        check_twin_output(args)
    faults = Faults(latency=args.latency, drop_rate=args.drop_rate, seed=args.seed)
    schedule = [ScheduledFault(name, after) for name, after in
                (("stall_serial", args.stall_serial_after), ("unplug_sensor", args.unplug_sensor_after))
                if after is not None]
    sim_config = None
    if args.sim_config:
        from ttnpb.sim.config import SimConfig

        sim_config = SimConfig.from_yaml(args.sim_config)
    wipe = WipeConfig.from_yaml(args.wipe_config) if args.wipe_config else WipeConfig()
    twin = DigitalTwin(args.surface, sim_config=sim_config, wipe_config=wipe, encoding=args.encoding,
                       seed=args.seed, faults=faults, schedule=schedule, skin_port=args.port)
    try:
        twin.start()
    except OSError as err:
        raise TTNPBError(f"hw twin: cannot open the skin server on 127.0.0.1:{args.port} ({err})") from None
    try:
        text = twin.hw_yaml()
        if args.out is not None:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(args.out, text)  # whole file or none: a waiting script may read it at once
        print(text, flush=True)
        where = f" (written to {args.out})" if args.out is not None else ""
        print(f"# twin running on {twin.physics.robot.surface.name}{where}; Ctrl-C stops it", file=sys.stderr,
              flush=True)
        started = time.monotonic()
        try:
            while args.duration <= 0 or time.monotonic() - started < args.duration:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
    finally:
        twin.stop()
    physics, skin, serial = twin.physics, twin.skin, twin.serial
    print(f"# twin: {serial.commands_received} joint commands, {serial.angle_reads} angle reads, "
          f"{skin.frames_sent} skin frames sent, {skin.frames_dropped} dropped, "
          f"{physics.lag_events} times behind real time", file=sys.stderr)
    return 0

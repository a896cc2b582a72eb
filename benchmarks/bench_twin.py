"""What the wire adds to a control step: the same Basic-controller trial on the simulator backend and
through the real drivers on the digital twin (``ttnpb.twin``), one process, one machine.

Per control step it times the host work of the step (``get_observation`` + the P-controller + IK +
``send_action``) on both backends, and on the twin also: the age of the skin frame and of the joint
reading the step acts on, and how long after ``send_action`` returned the joint command reached the
(simulated) servos over the pseudo-terminal. Prints medians and p95; quote the ratio of the two host
times, which is robust to a busy machine, together with the ages.

    .venv/bin/python benchmarks/bench_twin.py [--steps 50] [--surface desk] [--smoke]

``--smoke`` runs 5 steps only, to check the script runs (the test suite runs this).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ttnpb.config import BASIC_INPUT, WipeConfig, from_dict
from ttnpb.control.loop import WipeSession
from ttnpb.robot.factory import create_robot
from ttnpb.twin.rig import DigitalTwin


def _stats(samples: list[float]) -> str:
    ordered = sorted(samples)
    p95 = ordered[min(len(ordered) - 1, int(0.95 * len(ordered)))]
    return f"median {statistics.median(ordered) * 1e3:6.2f} ms, p95 {p95 * 1e3:6.2f} ms"


def run_steps(robot, steps: int, wipe: WipeConfig, twin: DigitalTwin | None = None) -> dict[str, list[float]]:
    times: dict[str, list[float]] = {"host": [], "frame_age": [], "joint_age": [], "transit": []}
    session = WipeSession(robot, wipe)
    session.start(seed=0)
    u = np.asarray(BASIC_INPUT, dtype=np.float64)
    for step in range(steps):
        started = time.perf_counter()
        obs = session.observe() if step > 0 else session.observation
        if session.check() is not None or session.apply(u) is None:
            raise SystemExit(f"step {step}: stopped by the safety layer ({session.violation})")
        done = time.perf_counter()
        times["host"].append(done - started)
        if twin is not None:
            times["frame_age"].append(obs.sensor_age)
            times["joint_age"].append(robot.link.read_age())
            sent = time.monotonic()
            expected = step + 2  # the start move, then one command per step
            while twin.serial.commands_received < expected and time.monotonic() - sent < 0.5:
                time.sleep(0.0005)
            times["transit"].append(twin.serial.sent[-1][0] - sent)
        session.wait()
    session.lift_off()
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--surface", default="desk")
    parser.add_argument("--smoke", action="store_true", help="5 steps only")
    args = parser.parse_args()
    if args.smoke:
        args.steps = 5
    wipe = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.25, "max_step_overrun": 0.25}})
    with create_robot("sim", surface=args.surface) as sim:
        sim_times = run_steps(sim, args.steps, wipe)
    with DigitalTwin(args.surface, wipe_config=wipe) as twin:
        config = twin.hardware_config(skin={"tare_duration": 0.5}, robot={"settle_time": 0.2})
        with create_robot("mycobot", hardware_config=config) as robot:
            wire_times = run_steps(robot, args.steps, wipe, twin)
    sim_host, wire_host = statistics.median(sim_times["host"]), statistics.median(wire_times["host"])
    print(f"{args.steps} Basic-controller steps on {args.surface}, control period {config.control_period} s")
    print(f"host work per step, simulator backend: {_stats(sim_times['host'])}")
    print(f"host work per step, twin (real drivers): {_stats(wire_times['host'])} "
          f"({wire_host / sim_host:.2f}x the simulator's)")
    print(f"skin frame age when read:   {_stats(wire_times['frame_age'])}")
    print(f"joint reading age when read: {_stats(wire_times['joint_age'])}")
    print(f"send_action -> command at the servos: {_stats(wire_times['transit'])}")
    print(f"twin physics fell behind real time {twin.physics.lag_events} times")


if __name__ == "__main__":
    main()

"""Host-side cost of the hardware backend, measured against the loopback fakes (tests/fakes).

Prints medians of: parsing one XELA message in each encoding, one control step's host work on the
myCobot backend (get_observation + send_action with host IK), the age of the skin frame when read, and
pymycobot's get_angles latency over a pseudo-terminal. The real devices add their own latencies (USB
serial, the firmware's ~50 Hz angle reads, the XELA server's ~100 Hz); run ``ttnpb hw check`` on the rig
for those.

    PYTHONPATH=tests .venv/bin/python benchmarks/bench_hardware.py [--smoke]

``--smoke`` runs a few messages and steps only, to check the script runs (the test suite runs this).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from fakes.rig import FakeRig
from fakes.xela_server import encode_data, idle_source
from ttnpb.arm.pose import start_pose
from ttnpb.config import WipeConfig, from_dict
from ttnpb.robot.mycobot.robot import MyCobotRobot
from ttnpb.robot.mycobot.xela import parse_message

N_PARSE = 2000
N_STEPS = 50


def _median_us(samples: list[float]) -> str:
    return f"{statistics.median(samples) * 1e6:8.1f} us"


def bench_parse(n_parse: int = N_PARSE) -> None:
    import json

    for encoding in ("hex", "list"):
        text = json.dumps({"message": 1, "time": 0.0, "sensors": 1,
                           "1": {"sensor": "1", "taxels": 24, "data": encode_data(idle_source(1), encoding)}})
        samples = []
        for _ in range(n_parse):
            started = time.perf_counter()
            parse_message(text, 1)
            samples.append(time.perf_counter() - started)
        print(f"parse one XELA message ({encoding:4} data)       median {_median_us(samples)}")


def bench_control_step(n_steps: int = N_STEPS) -> None:
    wipe = from_dict(WipeConfig, {"safety": {"max_sensor_age": 0.5, "max_step_overrun": 0.5}})
    with FakeRig() as rig, MyCobotRobot(rig.config()) as robot:
        robot.configure_safety(wipe.safety)
        start = start_pose(wipe)
        robot.start_trial(start)
        observe, send, ages = [], [], []
        for step in range(n_steps):
            started = time.perf_counter()
            obs = robot.get_observation()
            observe.append(time.perf_counter() - started)
            ages.append(obs.sensor_age)
            target = start.replace(y=start.y + 0.5 * step, z=start.z - 0.1 * step, roll=np.sin(step / 5.0))
            started = time.perf_counter()
            robot.send_action(target)
            send.append(time.perf_counter() - started)
            robot.wait_next_step()
        latencies = list(robot.link.stats.latencies)
    print(f"get_observation (skin frame + FK)          median {_median_us(observe)}")
    print(f"send_action (host IK + queue the command)  median {_median_us(send)}")
    print(f"skin frame age when read                   median {_median_us(ages)}")
    print(f"pymycobot get_angles over a pty            median {_median_us(latencies)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--smoke", action="store_true", help="a few messages and steps only")
    args = parser.parse_args()
    bench_parse(20 if args.smoke else N_PARSE)
    bench_control_step(5 if args.smoke else N_STEPS)


if __name__ == "__main__":
    main()

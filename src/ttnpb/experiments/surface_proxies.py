"""Surface proxies: friction, softness and texture of a simulated surface, measured by wiping it.

The proxies are what the Basic controller (constant u, f_ref_z = 200) feels on a surface: the mean
tangential-to-normal force ratio while sliding (friction), how far the pad sinks below the surface top
(softness), the travel commanded from first contact to the reached depth, and the step-to-step spread of
F^ave_z while sliding straight (texture). :func:`check_orderings` states the presets' expected orderings
on them. Measuring runs a whole wipe on the simulated robot, so this sits above the simulator and the
robot, among the experiments.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ttnpb.config import WipeConfig
from ttnpb.control.loop import ConstantInput, interruption_ends_the_study, run_wipe
from ttnpb.errors import TTNPBError
from ttnpb.robot.sim import SimRobot
from ttnpb.sim.materials import SurfaceSpec, get_surface


class ProxyMeasurementError(TTNPBError, ValueError):
    """The proxies cannot be measured from a run (too short, no contact, stopped by safety)."""


@dataclass(frozen=True)
class SurfaceProxies:
    """What one surface looks like in the forces (the paper's surface table, measured)."""

    surface: str
    friction: float  # [-] mean |F^ave_y| / mean F^ave_z while sliding
    softness: float  # [mm] how far the pad sinks from first touching the top to pressing at f_ref_z
    commanded_travel: float  # [mm] commanded z from first contact to f_ref_z (arm compliance included)
    texture: float  # [sensor unit] std of the step-to-step change of F^ave_z while sliding
    mean_fz: float  # [sensor unit] mean F^ave_z while sliding

    def as_dict(self) -> dict[str, float | str]:
        return dataclasses.asdict(self)


def _crossing(z: np.ndarray, f: np.ndarray, level: float) -> float | None:
    """Commanded z [mm] at which the force first rises through ``level`` (linear interpolation)."""
    above = np.nonzero(f >= level)[0]
    if len(above) == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(z[0])
    share = (level - f[i - 1]) / (f[i] - f[i - 1])
    return float(z[i - 1] + share * (z[i] - z[i - 1]))


def proxies_from_records(surface: str, records: list, f_ref: float, contact_threshold: float,
                         surface_top: float, settle_steps: int = 10, turn_margin: int = 3) -> SurfaceProxies:
    """The three proxies from the step records of a constant-u wipe (:class:`ttnpb.control.loop.StepRecord`).

    Softness is the z travel of the pad itself from first contact (its skin at the surface's top,
    ``surface_top`` [mm]) to pressing at f_ref_z: the mean depth of the true pad z below the top while
    sliding. (The commanded z travel, also returned, adds the arm's own compliance, about 10 mm, and
    depends on where the 5 mm approach steps happen to meet the surface, so it separates the surfaces
    less well.) F_t is the response to the pose target sent at step t-1, so forces are paired with the
    previous step's commanded z. "Sliding" is every step from ``settle_steps`` after F^ave_z first
    reached ``f_ref`` to the end; the texture proxy also leaves out ``turn_margin`` steps either side of
    each turn of the path, where the reversing friction shakes the force whatever the texture.
    """
    if len(records) < 3:
        raise ProxyMeasurementError(f"surface {surface!r}: {len(records)} steps recorded, need at least 3")
    mean_f = np.array([r.forces.mean(axis=0) for r in records])  # (T, 3) F^ave per step
    commanded = np.array([r.pose_target for r in records])  # (T, 5) [mm, deg]
    fz = mean_f[1:, 2]  # (T-1,) response to commanded z of the step before
    z = commanded[:-1, 2]
    z_contact = _crossing(z, fz, contact_threshold)
    z_reached = _crossing(z, fz, f_ref)
    if z_contact is None or z_reached is None:
        raise ProxyMeasurementError(f"surface {surface!r}: F^ave_z never reached {f_ref} "
                                    f"in {len(records)} steps")
    first = int(np.nonzero(fz >= f_ref)[0][0]) + 1 + settle_steps  # first sliding step
    if len(records) - first < 5:
        raise ProxyMeasurementError(f"surface {surface!r}: too few sliding steps; run more steps")
    sliding = mean_f[first:]  # (S, 3)
    pad_z = np.array([r.true_pad_pose[2] for r in records[first:]])  # (S,) [mm]
    if not np.all(np.isfinite(pad_z)):
        raise ProxyMeasurementError(f"surface {surface!r}: the records carry no true pad pose "
                                    "(simulator only)")
    direction = np.sign(np.diff(commanded[:, 1]))  # (T-1,) sign of the path's y step
    turns = np.nonzero(direction[1:] != direction[:-1])[0] + 1  # steps where the path reverses
    near_turn = np.zeros(len(records), dtype=bool)
    for turn in turns:
        near_turn[max(turn - turn_margin, 0):turn + turn_margin + 2] = True
    change = np.diff(mean_f[:, 2])  # (T-1,) F^ave_z(t+1) - F^ave_z(t)
    steady = ~(near_turn[:-1] | near_turn[1:])
    steady[: first] = False
    if steady.sum() < 3:
        raise ProxyMeasurementError(f"surface {surface!r}: too few steady sliding steps; run more steps")
    return SurfaceProxies(
        surface=surface,
        friction=float(np.mean(np.abs(sliding[:, 1])) / np.mean(sliding[:, 2])),
        softness=float(surface_top - np.mean(pad_z)),
        commanded_travel=float(z_contact - z_reached),
        texture=float(np.std(change[steady])),
        mean_fz=float(np.mean(sliding[:, 2])),
    )


def measure_surface_proxies(surface: str | Path | SurfaceSpec, steps: int = 150, *, sim_config: Any = None,
                            wipe_config: Any = None, seed: int = 0) -> SurfaceProxies:
    """Run the Basic controller (constant u, f_ref_z = 200) on ``surface`` and measure its proxies."""
    spec = get_surface(surface)
    wipe = wipe_config or WipeConfig()
    policy = ConstantInput()
    # a measurement: Ctrl-C ends it rather than leave proxies of a partial wipe
    with SimRobot(surface=spec, config=sim_config, wipe=wipe) as robot, interruption_ends_the_study():
        result = run_wipe(robot, policy, steps, wipe, seed=seed)
        top = robot.surface_top
    if result.violation is not None:
        raise ProxyMeasurementError(f"surface {spec.name!r}: the wipe stopped: {result.violation}")
    return proxies_from_records(spec.name, result.records, f_ref=float(policy.u[2]),
                                contact_threshold=wipe.safety.contact_threshold, surface_top=top)


def check_orderings(proxies: Mapping[str, SurfaceProxies]) -> list[tuple[str, bool]]:
    """The paper's surface table as checks on the presets' proxies: (statement, holds) for each."""
    f = {k: v.friction for k, v in proxies.items()}
    s = {k: v.softness for k, v in proxies.items()}
    t = {k: v.texture for k, v in proxies.items()}
    low_friction = ("desk", "paper", "cardboard", "thin_cardboard")
    flat = ("desk", "foam", "plastic", "paper")
    return [
        ("friction: foam, plastic (high) > desk, paper, cardboard, thin_cardboard (low)",
         min(f["foam"], f["plastic"]) > max(f[k] for k in low_friction)),
        ("softness: desk (rigid) < plastic, paper (rigid-ish)", s["desk"] < min(s["plastic"], s["paper"])),
        ("softness: plastic, paper (rigid-ish) < foam (soft)", max(s["plastic"], s["paper"]) < s["foam"]),
        ("softness: plastic, paper < thin_cardboard (between) < cardboard (softest)",
         max(s["plastic"], s["paper"]) < s["thin_cardboard"] < s["cardboard"]),
        ("softness: cardboard is the softest", s["cardboard"] == max(s.values())),
        ("texture: cardboard (wavy) > thin_cardboard (slightly wavy) > desk, foam, plastic, paper (flat)",
         t["cardboard"] > t["thin_cardboard"] > max(t[k] for k in flat)),
    ]

"""Generated trials for the model tests: a known dynamical system whose dynamics depend on a per-surface
parameter (how fast the normal force follows f_ref_z, and the friction ratio Fy/Fz), so a PB has something
to learn. Not the simulator: a small, exact system the tests can reason about."""

from __future__ import annotations

import numpy as np

from ttnpb.data.trial import Trial
from ttnpb.sensor.layout import N_TAXELS, TAXEL_XY_CM

# surface -> (response rate of the normal force per step in (0, 1], friction ratio |Fy| / Fz)
SURFACES: dict[str, tuple[float, float]] = {
    "stiff_slippery": (0.8, 0.1),
    "soft_grippy": (0.25, 0.6),
    "stiff_grippy": (0.8, 0.6),
}
SIGMAS = ((10.0, 30.0), (3.0, 10.0))


def make_trial(surface: str, sigma: tuple[float, float], steps: int, seed: int, name: str,
               noise: float = 1.0) -> Trial:
    """One trial of ``steps`` control steps of the generated system on ``surface``."""
    rate, friction = SURFACES[surface]
    rng = np.random.default_rng(seed)
    u = np.array([0.0, 0.0, 200.0])
    low, high = np.array([-50.0, -50.0, 50.0]), np.array([50.0, 50.0, 300.0])
    f_normal, tau = 0.0, np.zeros(2)  # [sensor unit], (τ_roll, τ_pitch) [sensor unit * cm]
    period = 40  # [steps] of the back-and-forth path y = 40 sin(2π t / period) [mm]
    x_cm, y_cm = TAXEL_XY_CM[:, 0], TAXEL_XY_CM[:, 1]
    forces, position, inputs = (np.zeros((steps, N_TAXELS, 3)), np.zeros((steps, 3)), np.zeros((steps, 3)))
    for t in range(steps):
        fz = f_normal + tau[0] * y_cm / np.mean(y_cm**2) - tau[1] * x_cm / np.mean(x_cm**2)  # (24,)
        forces[t, :, 2] = fz
        phase = 2.0 * np.pi * t / period
        forces[t, :, 1] = friction * fz * np.cos(phase)  # friction follows the sliding velocity
        forces[t, :, 0] = 0.2 * fz
        forces[t] += rng.normal(0.0, noise, size=(N_TAXELS, 3))
        position[t] = (190.0, 40.0 * np.sin(phase), 20.0 - 0.02 * f_normal / rate)
        inputs[t] = u
        # dynamics to t + 1
        f_normal += rate * (u[2] - f_normal)
        tau += 0.5 * rate * (u[:2] - tau)
        u = np.clip(u + rng.normal(0.0, [sigma[0], sigma[0], sigma[1]]), low, high)
    return Trial(name=name, surface=surface, sigma=sigma, forces=forces, position=position, inputs=inputs,
                 attrs={"seed": seed, "backend": "generated"})


def make_trials(steps: int = 200, seed: int = 0, surfaces: tuple[str, ...] = tuple(SURFACES),
                noise: float = 1.0) -> list[Trial]:
    """One trial per (surface, σ setting), named trial_000, trial_001, ..."""
    trials = []
    for surface in surfaces:
        for sigma in SIGMAS:
            index = len(trials)
            trials.append(make_trial(surface, sigma, steps, seed * 1000 + index, f"trial_{index:03d}", noise))
    return trials


def write_dataset(path, trials: list[Trial]):
    """Write generated trials to a dataset file with the real store (ttnpb.data.dataset)."""
    from ttnpb.data.dataset import DatasetWriter, TrialHeader

    headers = [TrialHeader(name=t.name, index=i, surface=t.surface, surface_params={}, sigma_name=f"s{i % 2}",
                           sigma=t.sigma, seed=int(t.attrs.get("seed", i)), steps_requested=len(t),
                           backend="generated") for i, t in enumerate(trials)]
    root = {"backend": "generated", "split": "train", "collection_seed": 0,
            "steps_requested": max(len(t) for t in trials), "wipe_config": ""}
    with DatasetWriter.create(path, headers, root, masks={"train": [t.name for t in trials]}) as writer:
        writer.start_recording()
        for trial in trials:
            n = len(trial)
            writer.begin_segment(trial.name, 0, np.zeros((N_TAXELS, 3)))
            writer.append(trial.name, {
                "obs/forces": trial.forces, "obs/hand_position": trial.position,
                "obs/joint_angles": np.zeros((n, 6)), "obs/joint_targets": np.zeros((n, 6)),
                "obs/true_pad_pose": np.full((n, 6), np.nan), "actions": trial.inputs,
                "pose_targets": np.zeros((n, 5)) if trial.pose_targets is None else trial.pose_targets,
                "time": 0.2 * np.arange(n), "step": np.arange(n),
            })
            writer.set_status(trial.name, "complete")
    return path

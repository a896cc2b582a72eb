"""The paper's exploration for data collection: a clipped Gaussian random walk of u.

At every control step

    τ_ref_roll  ← clip(τ_ref_roll  + N(0, σ_θ), −τ_max, τ_max)
    τ_ref_pitch ← clip(τ_ref_pitch + N(0, σ_θ), −τ_max, τ_max)
    f_ref_z     ← clip(f_ref_z     + N(0, σ_z), f_min, f_max)

with (σ_θ, σ_z) = (10, 30) or (3, 10), τ in [−50, 50] and f in [50, 300]. The walk starts at
``ExplorationConfig.start`` (the Basic input τ_ref = 0, f_ref_z = 200): u_0 is the start, u_1 the first
step of the walk. u never depends on the observation, so the whole sequence is a pure function of
(config, range, seed): step t of a trial can be recomputed without the robot, which is what lets a
collection resume in the middle of a trial.

Seeds: a trial's seed is :func:`trial_seed` of the collection seed and the trial's index, so a serial run
and a run with several worker processes give the same trials. The walk draws from its own stream,
``numpy.random.default_rng([trial_seed, WALK_STREAM])``, independent of the stream the backend seeds
from the same trial seed (the simulator's sensor noise).
"""

from __future__ import annotations

import numpy as np

from ttnpb.config import ExplorationConfig, InputRange
from ttnpb.robot.base import Observation

WALK_STREAM = 1  # second word of the walk's seed, so it never shares a stream with the backend's noise
_BLOCK = 256  # [steps] increments are drawn in fixed blocks: the prefix of a walk never depends on its length


def trial_seed(collection_seed: int, trial_index: int) -> int:
    """The seed of trial ``trial_index`` in a collection seeded with ``collection_seed`` (a 32-bit int).

    Independent streams for every (seed, index) pair via :class:`numpy.random.SeedSequence`.
    """
    if collection_seed < 0 or trial_index < 0:
        raise ValueError(f"seeds and trial indices must be >= 0, got {collection_seed}, {trial_index}")
    state = np.random.SeedSequence([collection_seed, trial_index]).generate_state(1, dtype=np.uint32)
    return int(state[0])


class RandomWalkInput:
    """The random-walk u as an :class:`ttnpb.control.loop.InputPolicy`.

    ``first_step`` shifts the step index the loop passes in: a trial continued at step k on hardware
    runs the loop from 0 with ``first_step=k`` and gets the same u_k, u_{k+1}, ... as an unbroken run.
    """

    def __init__(self, exploration: ExplorationConfig | None = None, input_range: InputRange | None = None,
                 seed: int = 0, first_step: int = 0) -> None:
        self.exploration = exploration or ExplorationConfig()
        self.input_range = input_range or InputRange()
        self.seed = int(seed)
        if first_step < 0:
            raise ValueError(f"first_step must be >= 0, got {first_step}")
        self.first_step = int(first_step)
        self._low = np.asarray(self.input_range.low, dtype=np.float64)  # (3,)
        self._high = np.asarray(self.input_range.high, dtype=np.float64)  # (3,)
        self._sigma = np.array([self.exploration.sigma_theta, self.exploration.sigma_theta,
                                self.exploration.sigma_z], dtype=np.float64)  # (3,)
        self._rng = np.random.default_rng([self.seed, WALK_STREAM])
        self._values = np.clip(np.asarray(self.exploration.start, dtype=np.float64), self._low,
                               self._high)[None, :]  # (n, 3) u_0 .. u_{n-1}, grown in blocks

    def values(self, steps: int) -> np.ndarray:
        """(steps, 3) u_0 .. u_{steps-1} of this walk (a copy)."""
        self._extend(steps)
        return self._values[:steps].copy()

    def _extend(self, steps: int) -> None:
        while len(self._values) < steps:
            increments = self._rng.standard_normal((_BLOCK, 3)) * self._sigma  # (B, 3)
            block = np.empty_like(increments)
            u = self._values[-1]
            for i, du in enumerate(increments):
                u = np.clip(u + du, self._low, self._high)
                block[i] = u
            self._values = np.concatenate([self._values, block])

    def reset(self, obs: Observation) -> None:
        """Nothing to do: u depends only on the step index."""

    def __call__(self, step: int, obs: Observation | None = None) -> np.ndarray:
        index = step + self.first_step
        self._extend(index + 1)
        return self._values[index].copy()  # (3,)


def random_walk(steps: int, exploration: ExplorationConfig | None = None,
                input_range: InputRange | None = None, seed: int = 0) -> np.ndarray:
    """(steps, 3) the random-walk u of one trial: u_t = (τ_ref_roll, τ_ref_pitch, f_ref_z)."""
    return RandomWalkInput(exploration, input_range, seed).values(steps)

"""The simulated uSkin: true taxel forces [N] -> a reading in sensor units, as the real device gives it.

Built like robosuite's observables: a chain of small stages, each with a
``reset(rng)`` and a ``__call__(samples, dt)``, applied to every sample at the sensor's own rate (a batch
of consecutive samples at a time, oldest first, shape (n, 24, 3)):

    SkinLag (silicone, first order) -> Gain (N -> sensor unit) -> Offset (per taxel and axis)
    -> Drift (random walk of the offsets) -> WhiteNoise

The reading therefore sits on a per-taxel offset that wanders slowly, as the real skin does with
temperature and nearby motors. :class:`BaselineRemoval` is what the driver does at the start of a trial:
average a few no-contact readings and subtract them from then on (offsets removed, no force
calibration, as the method works in sensor units).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from ttnpb.sensor.layout import N_AXES, N_TAXELS
from ttnpb.sim.config import SensorConfig

SHAPE = (N_TAXELS, N_AXES)  # (24, 3)


class SensorStage(Protocol):
    def reset(self, rng: np.random.Generator) -> None: ...

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray: ...  # (n, 24, 3) -> (n, 24, 3)


class SkinLag:
    """First-order lag of the skin's silicone: y += (x - y) * dt / (tau + dt). tau = 0 passes through."""

    def __init__(self, time_constant: float) -> None:
        self.time_constant = time_constant  # [s]
        self._state = np.zeros(SHAPE)

    def reset(self, rng: np.random.Generator) -> None:
        self._state = np.zeros(SHAPE)

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray:
        share = dt / (self.time_constant + dt)
        out = np.empty_like(samples)
        state = self._state
        for i in range(len(samples)):
            state = state + (samples[i] - state) * share
            out[i] = state
        self._state = state
        return out


class Gain:
    """Newtons to the dimensionless sensor unit: one gain for every taxel and axis."""

    def __init__(self, gain: float) -> None:
        self.gain = gain  # [sensor unit / N]

    def reset(self, rng: np.random.Generator) -> None:
        pass

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray:
        return samples * self.gain


class Offset:
    """The no-contact reading of each taxel and axis, drawn once per reset: N(0, spread)."""

    def __init__(self, spread: float) -> None:
        self.spread = spread  # [sensor unit]
        self.offsets = np.zeros(SHAPE)

    def reset(self, rng: np.random.Generator) -> None:
        self.offsets = rng.normal(0.0, self.spread, SHAPE) if self.spread > 0 else np.zeros(SHAPE)

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray:
        return samples + self.offsets


class Drift:
    """A random walk added to the reading: std ``rate * sqrt(t)`` after t seconds."""

    def __init__(self, rate: float) -> None:
        self.rate = rate  # [sensor unit / sqrt(s)]
        self.drift = np.zeros(SHAPE)
        self._rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self.drift = np.zeros(SHAPE)
        self._rng = rng

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray:
        if self.rate <= 0:
            return samples + self.drift
        steps = self._rng.normal(0.0, self.rate * np.sqrt(dt), samples.shape)  # (n, 24, 3)
        walk = self.drift + np.cumsum(steps, axis=0)
        self.drift = walk[-1].copy()
        return samples + walk


class WhiteNoise:
    """Independent Gaussian noise on every sample."""

    def __init__(self, std: float) -> None:
        self.std = std  # [sensor unit]
        self._rng = np.random.default_rng(0)

    def reset(self, rng: np.random.Generator) -> None:
        self._rng = rng

    def __call__(self, samples: np.ndarray, dt: float) -> np.ndarray:
        if self.std > 0:
            return samples + self._rng.normal(0.0, self.std, samples.shape)
        return samples


class SimulatedSkin:
    """Applies the stages to each sample; :attr:`reading` is the newest raw reading (24, 3)."""

    def __init__(self, stages: Sequence[SensorStage], sample_period: float) -> None:
        self.stages = list(stages)
        self.sample_period = sample_period  # [s]
        self.reading = np.zeros(SHAPE)  # (24, 3) [sensor unit], raw (offset included)

    @classmethod
    def from_config(cls, config: SensorConfig) -> SimulatedSkin:
        stages: list[SensorStage] = [SkinLag(config.lag_time_constant), Gain(config.gain),
                                     Offset(config.offset_spread), Drift(config.drift_rate),
                                     WhiteNoise(config.noise_std)]
        return cls(stages, 1.0 / config.sample_rate)

    def reset(self, rng: np.random.Generator) -> None:
        for stage in self.stages:
            stage.reset(rng)
        self.reading = np.zeros(SHAPE)

    def process(self, true_forces: np.ndarray) -> np.ndarray:
        """Readings (n, 24, 3) [sensor unit] for consecutive samples of the true taxel forces (n, 24, 3)
        [N, pad frame], one sample period apart; :attr:`reading` becomes the last of them."""
        samples = np.asarray(true_forces, dtype=np.float64)
        if samples.ndim != 3 or samples.shape[1:] != SHAPE:
            raise ValueError(f"skin samples have shape {samples.shape}, expected (n, 24, 3)")
        for stage in self.stages:
            samples = stage(samples, self.sample_period)
        self.reading = samples[-1].copy()
        return samples


class BaselineRemoval:
    """The driver's offset removal: the mean of no-contact readings, subtracted from every reading."""

    def __init__(self) -> None:
        self.baseline = np.zeros(SHAPE)  # (24, 3) [sensor unit]

    def calibrate(self, readings: np.ndarray | Sequence[np.ndarray]) -> None:
        """``readings``: (n, 24, 3) no-contact readings [sensor unit]."""
        if len(readings) == 0:
            raise ValueError("offset removal needs at least one no-contact reading")
        self.baseline = np.mean(np.asarray(readings, dtype=np.float64), axis=0)

    def __call__(self, reading: np.ndarray) -> np.ndarray:
        return reading - self.baseline

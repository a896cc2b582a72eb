"""Knowing when the surface changed: a one-sided CUSUM test on the model's one-step prediction error.

Each new transition F_t, x_t, u_t -> F_{t+1} is predicted twice by the frozen TTNPB, from the newest
``rows`` transitions of the estimator's buffer: with the current PB estimate (the hypothesis "no
change") and with the encoder's PB from only the newest ``recent`` transitions (the hypothesis "the
surface is now the one these few steps show"). With e the MSE of each prediction in the normaliser's units,
the evidence of one step is z_t = log e_t(current PB) - log e_t(recent PB), a log ratio of the two
fits, as in Page's CUSUM on the log-likelihood ratio. The test::

    S_t = max(0, S_{t-1} + z_t - drift),  alarm when S_t > threshold

Both predictions see the same data, so the errors they share (sensor noise, a transient no PB explains,
the model's larger errors on some surfaces) cancel in z_t; only a PB that explains the newest steps
better than the current one builds S up. After an alarm the change time is estimated as the step after
the last S = 0 (the CUSUM estimate of the change point), so the caller keeps the transitions after it and
drops the stale ones; the sum then starts again from 0.

**choices** (their false alarms and delays are measured in docs/recognition.md): drift 0.5 and threshold
3.0 in units of log e, with ``recent`` = 3 transitions and ``rows`` = 10. They were chosen on the
training trials, played through the estimator on their own surface (``ttnpb train-encoder`` reports the
largest S each estimator reaches there, ``cusum_max_training``): the threshold is above those maxima,
and a change Desk -> Foam in the simulator gives z of several units in the steps right after it.
"""

from __future__ import annotations

from dataclasses import dataclass

from ttnpb.config import ConfigError, check_field_types


@dataclass(frozen=True)
class ChangeDetectorConfig:
    """Settings of the CUSUM test (see the module docstring)."""

    drift: float = 0.5  # [log e] slack per step before evidence accumulates
    threshold: float = 3.0  # [log e] alarm level of the CUSUM sum
    recent: int = 3  # [transitions] the encoder's PB of the alternative reads these newest ones
    rows: int = 10  # [transitions] both predictions run over the newest this many, from the zero state

    def __post_init__(self) -> None:
        check_field_types(self, "change_detector")
        if not self.drift >= 0:
            raise ConfigError(f"change_detector.drift = {self.drift!r}: expected a number >= 0")
        if not self.threshold > 0:
            raise ConfigError(f"change_detector.threshold = {self.threshold!r}: expected a positive number")
        for name in ("recent", "rows"):
            value = getattr(self, name)
            if value < 1:  # an integer: check_field_types
                raise ConfigError(f"change_detector.{name} = {value!r}: expected an integer >= 1")


class CusumDetector:
    """Page's one-sided CUSUM on the per-step evidence z_t. Feed it with :meth:`update`."""

    def __init__(self, config: ChangeDetectorConfig | None = None) -> None:
        self.config = config or ChangeDetectorConfig()
        self.steps = 0  # evidence values fed since construction
        self.alarms: list[int] = []  # index (0-based count of values fed) of each alarm
        self.statistic: list[float] = []  # S_t after each step (0 after an alarm)
        self.reset()

    def reset(self) -> None:
        """Start the sum again from 0."""
        self.sum = 0.0  # S_t
        self._since_zero = 0  # steps since S was last 0

    def update(self, evidence: float) -> int | None:
        """Feed one step's evidence z_t. Returns None, or on an alarm the number of newest steps that the
        change-point estimate places after the change (>= 1); the sum then restarts from 0."""
        self.steps += 1
        self.sum = max(0.0, self.sum + float(evidence) - self.config.drift)
        if self.sum == 0.0:
            self._since_zero = 0
            self.statistic.append(0.0)
            return None
        self._since_zero += 1
        if self.sum > self.config.threshold:
            after_change = self._since_zero
            self.alarms.append(self.steps - 1)
            self.statistic.append(self.sum)
            self.reset()
            return after_change
        self.statistic.append(self.sum)
        return None

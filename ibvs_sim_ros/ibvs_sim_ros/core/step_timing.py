"""How long each simulated step lasts: the nominal period, or one that jitters.

A real camera's frames do not come at exactly ``1/rate``: with ``jitter`` A > 0 step k lasts
``period + uniform(-A, A)`` seconds, drawn from a generator seeded by ``(seed, k)``, so a run is
reproducible and step k's length does not depend on how often it is asked. Durations are whole
nanoseconds (the stamps' unit). No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_STREAM = 0x7137  # keeps these draws apart from the noise and the frame drops of the same seed


@dataclass(frozen=True)
class StepTiming:
    """``period`` (s) and ``jitter`` (s, in [0, period)); ``seed`` < 0: unseeded."""

    period: float
    jitter: float = 0.0
    seed: int = 0
    _base: int = field(init=False, repr=False, compare=False, default=0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period) and self.period > 0.0):
            raise ValueError(f'period must be > 0, got {self.period}')
        if not (math.isfinite(self.jitter) and 0.0 <= self.jitter < self.period):
            raise ValueError(
                f'period_jitter must be in [0, {self.period:g}) s (below the period), '
                f'got {self.jitter}'
            )
        base = self.seed if self.seed >= 0 else int(np.random.SeedSequence().entropy % 2**31)
        object.__setattr__(self, '_base', base)

    def step_ns(self, step: int) -> int:
        """Duration (ns) of the step from frame ``step`` to the next."""
        dt = self.period
        if self.jitter > 0.0:
            rng = np.random.default_rng([self._base, step, _STREAM])
            dt += float(rng.uniform(-self.jitter, self.jitter))
        return round(dt * 1e9)

"""Which camera frames go missing: at random, at a rate, and in one burst.

A real camera (or its link) loses frames: the image of a step is never published while the
robot moves on. Each frame is dropped with probability ``rate``, drawn from a generator seeded
by ``(seed, step)``, so whether frame k is dropped does not depend on how often or in which
order it is asked (a lock-step start repeat asks again for frame 0); and the ``burst`` frames
from the first step at or after ``burst_start`` seconds of simulated time are dropped as one
burst. Frame 0 is never dropped: the lock-step start gate waits for its answer. No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# A third word of the seed keeps these draws apart from any other stream of the same seed.
_STREAM = 0x0D509


@dataclass(frozen=True)
class FrameDrops:
    """``rate``: probability in [0, 1) that a frame is dropped; ``burst``: frames dropped in a
    row once, from the first step at or after ``burst_start`` (s); ``seed`` < 0: unseeded."""

    rate: float = 0.0
    burst: int = 0
    burst_start: float = 0.0
    seed: int = 0
    _base: int = field(init=False, repr=False, compare=False, default=0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and 0.0 <= self.rate < 1.0):
            raise ValueError(f'frame_drop_rate must be in [0, 1), got {self.rate}')
        if self.burst < 0:
            raise ValueError(f'frame_drop_burst must be >= 0, got {self.burst}')
        if not (math.isfinite(self.burst_start) and self.burst_start >= 0.0):
            raise ValueError(f'frame_drop_burst_start must be >= 0, got {self.burst_start}')
        base = self.seed if self.seed >= 0 else int(np.random.SeedSequence().entropy % 2**31)
        object.__setattr__(self, '_base', base)

    def burst_steps(self, period: float) -> range:
        """The steps of the burst for a step period (s): never step 0."""
        first = max(1, math.ceil(self.burst_start / period - 1e-9))
        return range(first, first + self.burst)

    def dropped(self, step: int, period: float) -> bool:
        """Whether the frame of ``step`` (0 = the first) is not published."""
        if step <= 0:
            return False
        if step in self.burst_steps(period):
            return True
        if self.rate <= 0.0:
            return False
        return bool(np.random.default_rng([self._base, step, _STREAM]).random() < self.rate)

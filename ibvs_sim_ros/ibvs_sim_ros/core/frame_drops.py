"""Which camera frames go missing: at random, at a rate, and in one burst.

A real camera (or its link) loses frames: the image of a step is never published while the
robot moves on. Each frame is dropped with probability ``rate``: frame k when the k-th draw of
the seed's stream is below it (``ibvs_ilqg_ros/ibvs_ilqg_ros/common/frame_loss.py``, the draws of
the ROS-free loop: with the same seed both lose the same frames), so whether frame k is dropped
does not depend on how often or in which order it is asked (a lock-step start repeat asks again
for frame 0); and the ``burst`` frames
from the first step at or after ``burst_start`` seconds of simulated time are dropped as one
burst. Frame 0 is never dropped: the lock-step start gate waits for its answer. No rclpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ibvs_ilqg_ros.common.frame_loss import frame_draws


@dataclass(frozen=True)
class FrameDrops:
    """``rate``: probability in [0, 1) that a frame is dropped; ``burst``: frames dropped in a
    row once, from the first step at or after ``burst_start`` (s); ``seed`` < 0: unseeded."""

    rate: float = 0.0
    burst: int = 0
    burst_start: float = 0.0
    seed: int = 0
    _base: int = field(init=False, repr=False, compare=False, default=0)
    # the draws of frames 0.. so far (grown on demand: each a prefix of any longer draw)
    _draws: np.ndarray = field(
        init=False, repr=False, compare=False, default_factory=lambda: np.empty(0)
    )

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
        if step >= len(self._draws):
            object.__setattr__(self, '_draws', frame_draws(self._base, max(2 * step, 512)))
        return bool(self._draws[step] < self.rate)

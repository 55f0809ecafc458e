"""Keeping the lock on the one disc among look-alikes: acquisition, gating, ambiguity.

:func:`feature.detect` answers "which blobs look like the feature"; in a real scene several do
(distractors of the same size and brightness, bright floor patches). This tracker decides which
one is the feature:

- *Acquisition* (no lock): the whole frame's candidates. One: locked. None: not found. Several:
  **ambiguous** (reported, nothing is picked), unless ``initial_pixel`` says where the feature
  is (the candidate nearest it within the gate is taken).
- *Tracking*: the next position is predicted from the track's image velocity (the motion the
  last commands produced, constant over a frame); only candidates within ``gate_px`` (plus half
  the predicted step) of the prediction can continue the track, the nearest wins. A frame
  without one is coasted through unless the whole frame holds exactly one candidate (an
  unambiguous frame, as for the first lock: the feature moved faster than predicted); after
  ``max_coast`` such frames the lock is dropped and acquisition starts again (where several
  candidates are again ambiguous, never a silent jump to a distractor).

No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_ilqg_ros.perception.feature import Blob, DetectorConfig, _search_frame, _search_window

TRACKED, NOT_FOUND, AMBIGUOUS, COASTING = 'tracked', 'not_found', 'ambiguous', 'coasting'


@dataclass(frozen=True)
class GateConfig:
    """``gate_px``: radius around the predicted position; ``max_coast``: frames without a
    detection before the lock is dropped; ``initial_pixel``: raw pixel hint for the first lock
    (None: resolve only an unambiguous first frame)."""

    gate_px: float = 12.0
    max_coast: int = 5
    initial_pixel: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gate_px) and self.gate_px > 0.0):
            raise ValueError(f'gate_px = {self.gate_px!r}: must be > 0')
        if self.max_coast < 0:
            raise ValueError(f'max_coast = {self.max_coast!r}: must be >= 0')


@dataclass(frozen=True)
class TrackResult:
    """This frame's answer: the feature (or None), why, and how many candidates were seen."""

    blob: Blob | None
    status: str
    candidates: int


class GatedTracker:
    """The disc feature, frame after frame, gated by its predicted motion."""

    def __init__(self, config: DetectorConfig, gate: GateConfig | None = None) -> None:
        self.config = config
        self.gate = gate or GateConfig()
        self.reset()

    def reset(self) -> None:
        """Drop the lock (e.g. a new image size); the initial pixel applies again."""
        self.last: Blob | None = None
        self.velocity = np.zeros(2)
        self.missed = 0
        self.locked_once = False

    @property
    def locked(self) -> bool:
        return self.last is not None

    def predicted(self) -> np.ndarray | None:
        """Where the feature should be in this frame (None: no lock)."""
        if self.last is None:
            return None
        return np.array([self.last.u, self.last.v]) + (self.missed + 1) * self.velocity

    def update(self, gray: np.ndarray) -> TrackResult:
        """The feature in this mono8 frame."""
        if self.last is None:
            return self._acquire(gray)
        pred = self.predicted()
        step = float(np.hypot(*self.velocity)) * (self.missed + 1)
        radius = self.gate.gate_px * (1 + self.missed) + 0.5 * step
        size = max(self.last.bbox[2], self.last.bbox[3])
        half = max(self.config.roi_half_size, math.ceil(radius + 2 * size))
        h, w = gray.shape
        cu, cv = round(pred[0]), round(pred[1])
        x0, y0 = max(0, cu - half), max(0, cv - half)
        x1, y1 = min(w, cu + half + 1), min(h, cv + half + 1)
        blobs = _search_window(gray, self.config, x0, y0, x1, y1)[0] if x0 < x1 and y0 < y1 else []
        near = [b for b in blobs if math.hypot(b.u - pred[0], b.v - pred[1]) <= radius]
        if not near:
            whole = _search_frame(gray, self.config)
            if len(whole) == 1:  # one candidate in the whole frame: unambiguous, re-acquired
                self.last, self.velocity, self.missed = whole[0], np.zeros(2), 0
                return TrackResult(whole[0], TRACKED, 1)
            self.missed += 1
            if self.missed > self.gate.max_coast:
                self.last = None
                self.missed = 0
                return TrackResult(None, NOT_FOUND, len(blobs))
            return TrackResult(None, COASTING, len(blobs))
        best = min(near, key=lambda b: math.hypot(b.u - pred[0], b.v - pred[1]))
        frames = self.missed + 1
        new_v = np.array([best.u - self.last.u, best.v - self.last.v]) / frames
        self.velocity = new_v
        self.last, self.missed = best, 0
        return TrackResult(best, TRACKED, len(near))

    def _acquire(self, gray: np.ndarray) -> TrackResult:
        blobs = _search_frame(gray, self.config)
        hint = None if self.locked_once else self.gate.initial_pixel
        if hint is not None:
            near = [
                b for b in blobs if math.hypot(b.u - hint[0], b.v - hint[1]) <= self.gate.gate_px
            ]
            if not near:
                return TrackResult(None, NOT_FOUND, len(blobs))
            blobs = [min(near, key=lambda b: math.hypot(b.u - hint[0], b.v - hint[1]))]
        if not blobs:
            return TrackResult(None, NOT_FOUND, 0)
        if len(blobs) > 1:
            return TrackResult(None, AMBIGUOUS, len(blobs))
        self.last, self.velocity, self.missed = blobs[0], np.zeros(2), 0
        self.locked_once = True
        return TrackResult(blobs[0], TRACKED, 1)

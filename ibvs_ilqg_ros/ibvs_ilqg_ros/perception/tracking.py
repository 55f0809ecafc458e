"""Keeping the lock on the one disc among look-alikes: acquisition, gating, ambiguity.

:func:`feature.detect` answers "which blobs look like the feature"; in a real scene several do
(distractors of the same size and brightness, bright floor patches). This tracker decides which
one is the feature:

- *Acquisition* (no lock): the whole frame's candidates. One: locked. None: not found. Several:
  **ambiguous** (reported, nothing is picked), unless ``initial_pixel`` says where the feature
  is (the candidate nearest it within the gate is taken). ``initial_pixel`` is where the
  feature is in the first frame: until the first lock it is moved with the robot's motion as
  a prediction is (a feature out of view at the start is found where it enters).
- *Tracking*: the next position is predicted from the robot's motion since the last frame
  (the velocities of the commands being executed, or odometry's: :func:`motion_shift`) plus
  the rest of the track's image velocity (what that model misses); only candidates within
  the gate (``gate_px``, plus half the predicted step) of the prediction can continue the
  track, the nearest wins. A frame without one is coasted through: the prediction goes on,
  the gate grows by ``gate_px`` a frame for ``max_coast`` frames (then the status is "not
  found"); while the prediction lies outside the image the feature is out of view and it
  follows the robot's motion alone. Once locked, the tracker never takes a candidate outside
  its gate: a jump to a distractor cannot happen, a feature lost for good stays lost until
  :meth:`reset`.

No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.geometry import Pose, camera_point, integrate_unicycle
from ibvs_ilqg_ros.perception.feature import (
    EDGE_PX,
    Blob,
    DetectorConfig,
    _search_frame,
    _search_window,
)

TRACKED, NOT_FOUND, AMBIGUOUS, COASTING = 'tracked', 'not_found', 'ambiguous', 'coasting'


def motion_shift(
    camera: PinholeCamera, u: float, v: float, lin: float, ang: float, dt: float, h: float
) -> tuple[float, float]:
    """Raw-pixel displacement of the ground point at raw ``(u, v)`` while the robot drives
    ``(lin, ang)`` (the paper's ``(v, w)``, docs/spec.md §1) for ``dt`` s, the camera ``h`` m
    above the ground.

    The point's depth is ``h / y`` (eq (1) on the ground plane); the robot's motion is the
    exact unicycle arc (``common/geometry.integrate_unicycle``) and the point is seen from
    the new pose (``camera_point``), then through the lens. A wrong ``h`` scales only the
    translation's part; the turn's part is exact.
    """
    if dt <= 0.0 or (lin == 0.0 and ang == 0.0):
        return 0.0, 0.0
    iu, iv = camera.undistort(u, v)
    x, y = (float(c) for c in camera.normalize(iu, iv))
    if not y > 1e-6:  # at or above the horizon: no ground depth
        return 0.0, 0.0
    zc = h / y
    moved = integrate_unicycle(Pose(0.0, 0.0, 0.0), lin, ang, dt)
    p = camera_point(moved, np.array([x * zc, zc]), h)
    if not p[2] > 1e-6:
        return 0.0, 0.0
    ru, rv = camera.project_rays(p[0] / p[2], p[1] / p[2])
    return float(ru) - u, float(rv) - v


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
        self.reset_lock()
        self.locked_once = False
        self.hint_moved = np.zeros(2)  # the robot's motion's shift of the initial pixel

    def pending_hint(self) -> np.ndarray | None:
        """Where the initial pixel's feature should be now (None: no hint, or it is spent)."""
        if self.locked_once or self.gate.initial_pixel is None:
            return None
        return np.asarray(self.gate.initial_pixel, dtype=float) + self.hint_moved

    @property
    def locked(self) -> bool:
        return self.last is not None

    def predicted(self) -> np.ndarray | None:
        """Where the feature should be in this frame (None: no lock)."""
        if self.last is None:
            return None
        return np.array([self.last.u, self.last.v]) + self.turn + (self.missed + 1) * self.velocity

    def update(self, gray: np.ndarray, turn_px: tuple[float, float] = (0.0, 0.0)) -> TrackResult:
        """The feature in this mono8 frame; ``turn_px``: the shift the robot's motion since the
        previous frame predicts for the feature (:func:`motion_shift`)."""
        if self.last is None:
            if self.pending_hint() is not None:
                self.hint_moved = self.hint_moved + np.asarray(turn_px, dtype=float)
            return self._acquire(gray)
        self.turn = self.turn + np.asarray(turn_px, dtype=float)
        pred = self.predicted()
        step = float(np.hypot(*(np.asarray(turn_px, dtype=float) + self.velocity)))  # this frame
        radius = self.gate.gate_px * (1 + min(self.missed, self.gate.max_coast)) + 0.5 * step
        size = max(self.last.bbox[2], self.last.bbox[3])
        half = max(self.config.roi_half_size, math.ceil(radius + 2 * size))
        h, w = gray.shape
        cu, cv = round(pred[0]), round(pred[1])
        x0, y0 = max(0, cu - half), max(0, cv - half)
        x1, y1 = min(w, cu + half + 1), min(h, cv + half + 1)
        blobs = _search_window(gray, self.config, x0, y0, x1, y1)[0] if x0 < x1 and y0 < y1 else []
        near = [b for b in blobs if math.hypot(b.u - pred[0], b.v - pred[1]) <= radius]
        if not near:
            edge = 0.5 * size + EDGE_PX + 1  # nearer the border a blob is cut (reject_border)
            if not (edge <= pred[0] < w - edge and edge <= pred[1] < h - edge):
                # out of view: follow the robot's motion alone
                self.velocity = np.zeros(2)
                return TrackResult(None, COASTING, len(blobs))
            self.missed += 1
            status = COASTING if self.missed <= self.gate.max_coast else NOT_FOUND
            return TrackResult(None, status, len(blobs))
        best = min(near, key=lambda b: math.hypot(b.u - pred[0], b.v - pred[1]))
        frames = self.missed + 1
        moved = np.array([best.u - self.last.u, best.v - self.last.v])
        self.velocity = (moved - self.turn) / frames
        self.last, self.missed, self.turn = best, 0, np.zeros(2)
        return TrackResult(best, TRACKED, len(near))

    def _lock(self, blob: Blob) -> None:
        self.last, self.velocity, self.missed, self.turn = blob, np.zeros(2), 0, np.zeros(2)
        self.locked_once = True

    def reset_lock(self) -> None:
        """Drop the lock but not the memory of a first one (the initial pixel is spent)."""
        self.last, self.velocity, self.missed, self.turn = None, np.zeros(2), 0, np.zeros(2)

    def _acquire(self, gray: np.ndarray) -> TrackResult:
        blobs = _search_frame(gray, self.config)
        hint = self.pending_hint()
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
        self._lock(blobs[0])
        return TrackResult(blobs[0], TRACKED, 1)

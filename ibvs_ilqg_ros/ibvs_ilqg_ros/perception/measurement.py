"""From a raw camera frame to the feature's pixel in the ideal image: what the node publishes.

The feature is a disc (:class:`tracking.GatedTracker`) or an ArUco marker
(:class:`marker.MarkerDetector`). Its raw pixel is undistorted with the camera's lens model
(``common/camera.py``: ``cv2.undistortPoints``), so the controller's pixel bounds and target,
which are in the ideal image of eq (1), hold whatever the lens. A marker's centre is taken
from its undistorted corners. No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.perception.feature import DetectorConfig
from ibvs_ilqg_ros.perception.marker import (
    MarkerConfig,
    MarkerDetector,
    diagonal_centre,
    polygon_area,
)
from ibvs_ilqg_ros.perception.tracking import (
    AMBIGUOUS,
    NOT_FOUND,
    TRACKED,
    GateConfig,
    GatedTracker,
    motion_shift,
)

FEATURE_TYPES = ('disc', 'aruco')


@dataclass(frozen=True)
class Measurement:
    """The feature in one frame: ideal pixel (``u``, ``v``), raw pixel, area (px), box."""

    u: float
    v: float
    raw_u: float
    raw_v: float
    area: float
    bbox: tuple[int, int, int, int]


@dataclass(frozen=True)
class Outcome:
    """``measurement`` (None unless ``status`` is tracked) and the candidates seen."""

    measurement: Measurement | None
    status: str
    candidates: int


class FeaturePerception:
    """One frame in, the feature's ideal pixel out; keeps the disc tracker's lock."""

    def __init__(
        self,
        feature_type: str,
        detector: DetectorConfig,
        gate: GateConfig | None = None,
        marker: MarkerConfig | None = None,
        camera_height: float = 1.0,
    ) -> None:
        if not (math.isfinite(camera_height) and camera_height > 0.0):
            raise ValueError(f'camera_height = {camera_height!r}: must be > 0 m')
        self.camera_height = float(camera_height)
        if feature_type not in FEATURE_TYPES:
            raise ValueError(f'feature_type = {feature_type!r}: one of {FEATURE_TYPES}')
        self.feature_type = feature_type
        self.tracker = GatedTracker(detector, gate)
        self.marker = MarkerDetector(marker or MarkerConfig()) if feature_type == 'aruco' else None

    def reset(self) -> None:
        self.tracker.reset()

    def update(
        self,
        gray: np.ndarray,
        camera: PinholeCamera | None,
        motion: tuple[float, float, float] | None = None,
    ) -> Outcome:
        """The feature in this mono8 frame; ``camera`` None: raw pixels (no lens known);
        ``motion``: the robot's paper ``(v, w)`` and the seconds since the previous frame."""
        if self.marker is not None:
            return self._marker(gray, camera)
        shift = (0.0, 0.0)
        pred = self.tracker.predicted()
        if pred is not None and camera is not None and motion is not None:
            lin, ang, dt = motion
            if all(math.isfinite(c) for c in motion):
                shift = motion_shift(camera, pred[0], pred[1], lin, ang, dt, self.camera_height)
        r = self.tracker.update(gray, shift)
        if r.blob is None:
            return Outcome(None, r.status, r.candidates)
        b = r.blob
        u, v = (b.u, b.v) if camera is None else (float(c) for c in camera.undistort(b.u, b.v))
        if not (math.isfinite(u) and math.isfinite(v)):
            return Outcome(None, NOT_FOUND, r.candidates)
        return Outcome(Measurement(u, v, b.u, b.v, b.area, b.bbox), TRACKED, r.candidates)

    def _marker(self, gray: np.ndarray, camera: PinholeCamera | None) -> Outcome:
        corners = self.marker.corners(gray)
        if corners is None:
            return Outcome(None, NOT_FOUND, 0)
        ideal = corners
        if camera is not None:
            ideal = np.column_stack(camera.undistort(corners[:, 0], corners[:, 1]))
        centre = diagonal_centre(ideal)
        raw_centre = diagonal_centre(corners)
        if centre is None or raw_centre is None:
            return Outcome(None, NOT_FOUND, 1)
        x0, y0 = np.floor(corners.min(axis=0)).astype(int)
        x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
        m = Measurement(
            centre[0],
            centre[1],
            raw_centre[0],
            raw_centre[1],
            polygon_area(corners),
            (int(x0), int(y0), int(x1 - x0), int(y1 - y0)),
        )
        return Outcome(m, TRACKED, 1)


__all__ = ['AMBIGUOUS', 'FEATURE_TYPES', 'FeaturePerception', 'Measurement', 'Outcome']

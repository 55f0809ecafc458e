"""From a raw camera frame to the feature's pixel in the ideal image: what the node publishes.

The feature is a disc (:class:`tracking.GatedTracker`) or an ArUco marker
(:class:`marker.MarkerDetector`). Its raw pixel is undistorted with the camera's lens model
(``common/camera.py``: ``cv2.undistortPoints``), so the controller's pixel bounds and target,
which are in the ideal image of eq (1), hold whatever the lens. A disc is measured in the ideal
image (:func:`ideal_centroid`): the lens bends it, and the centroid of its raw image is not
the raw image of its centre (by 0.07 px p99 for a 12 px disc at 1280 x 720 behind
[-0.30, 0.10, ...], docs/benchmarks.md). A marker's centre is taken from its undistorted
corners. No rclpy import.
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
    edge_corners,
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


def ideal_centroid(
    camera: PinholeCamera, weights: np.ndarray, origin: tuple[int, int]
) -> tuple[float, float]:
    """The centroid in the ideal image of grey-level ``weights`` measured in the raw image
    (``weights[0, 0]`` at raw pixel ``origin``).

    Each raw pixel is the square between its corners (pixel centres at integers); the lens
    maps it to a quadrilateral of the ideal image (its corners through ``camera.undistort``).
    A pixel's weight is the share of it the feature covers, so the feature's ideal centroid is
    the mean of the quadrilaterals' centroids weighted by weight times area: the moments of
    the feature where the controller's pixels are, not its raw centroid moved by the lens.
    """
    h, w = weights.shape
    x0, y0 = origin
    cu, cv = np.meshgrid(np.arange(w + 1) + (x0 - 0.5), np.arange(h + 1) + (y0 - 0.5))
    iu, iv = camera.undistort(cu, cv)
    corners = np.stack((iu, iv), axis=-1)
    a, b = corners[:-1, :-1], corners[:-1, 1:]
    c, d = corners[1:, 1:], corners[1:, :-1]

    def triangle(p, q, r):  # signed area and centroid
        e1, e2 = q - p, r - p
        area = 0.5 * (e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])
        return area, (p + q + r) / 3.0

    a1, c1 = triangle(a, b, c)
    a2, c2 = triangle(a, c, d)
    area = a1 + a2
    with np.errstate(invalid='ignore', divide='ignore'):
        centre = (a1[..., None] * c1 + a2[..., None] * c2) / area[..., None]
    mass = weights.astype(np.float64) * np.abs(area)
    total = float(mass.sum())
    if not total > 0.0:
        return math.nan, math.nan
    ok = mass > 0.0
    u = float((mass[ok] * centre[ok][:, 0]).sum()) / total
    v = float((mass[ok] * centre[ok][:, 1]).sum()) / total
    return u, v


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
        if pred is None:  # not locked yet: the initial pixel moves with the robot too
            pred = self.tracker.pending_hint()
        if pred is not None and camera is not None and motion is not None:
            lin, ang, dt = motion
            if all(math.isfinite(c) for c in motion):
                shift = motion_shift(camera, pred[0], pred[1], lin, ang, dt, self.camera_height)
        r = self.tracker.update(gray, shift)
        if r.blob is None:
            return Outcome(None, r.status, r.candidates)
        b = r.blob
        if camera is None:
            u, v = b.u, b.v
        elif camera.distorted and b.weights is not None:
            u, v = ideal_centroid(camera, b.weights, b.weights_origin)
        else:
            u, v = (float(c) for c in camera.undistort(b.u, b.v))
        if not (math.isfinite(u) and math.isfinite(v)):
            return Outcome(None, NOT_FOUND, r.candidates)
        return Outcome(Measurement(u, v, b.u, b.v, b.area, b.bbox), TRACKED, r.candidates)

    def _marker(self, gray: np.ndarray, camera: PinholeCamera | None) -> Outcome:
        corners = self.marker.corners(gray)
        if corners is None:
            return Outcome(None, NOT_FOUND, 0)
        ideal = edge_corners(gray, corners, camera, self.marker.cells)
        if ideal is None:  # no edge where the detector put a side: its corners as they are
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

"""The marker feature: an ArUco marker of one id, its corners sub-pixel, its centre.

``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement finds the marker of the configured
id (any other marker, or clutter, is not it: an id cannot be confused). The centre is the
intersection of the diagonals of the corners *after* undistortion: a perspective image keeps
straight lines and the square's centre on its diagonals, a lens does not. No rclpy import.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ibvs_ilqg_ros.common.markers import aruco_dictionary, check_marker_id


@dataclass(frozen=True)
class MarkerConfig:
    """Which marker is the feature."""

    dictionary: str = '4X4_50'
    marker_id: int = 0

    def __post_init__(self) -> None:
        check_marker_id(self.dictionary, self.marker_id)


class MarkerDetector:
    """Finds the configured marker's corners (raw pixels) in a mono8 image."""

    def __init__(self, config: MarkerConfig) -> None:
        self.config = config
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 3
        params.minMarkerPerimeterRate = 0.02  # small, far markers too (20 px across at 640)
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(config.dictionary), params)

    def corners(self, gray: np.ndarray) -> np.ndarray | None:
        """The (4, 2) corners of the marker with the configured id, or None."""
        found, ids, _ = self._detector.detectMarkers(gray)
        if ids is None:
            return None
        for c, i in zip(found, ids.ravel(), strict=True):
            if int(i) == self.config.marker_id:
                return np.asarray(c, dtype=np.float64).reshape(4, 2)
        return None


def diagonal_centre(corners: np.ndarray) -> tuple[float, float] | None:
    """Intersection of the diagonals (0-2, 1-3) of a quadrilateral; None when parallel."""
    p0, p1, p2, p3 = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    d1, d2 = p2 - p0, p3 - p1
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < 1e-12:
        return None
    r = p1 - p0
    t = (r[0] * d2[1] - r[1] * d2[0]) / den
    c = p0 + t * d1
    return float(c[0]), float(c[1])


def polygon_area(corners: np.ndarray) -> float:
    """Area (px^2) of the quadrilateral (shoelace formula)."""
    x, y = np.asarray(corners, dtype=np.float64).reshape(4, 2).T
    return float(0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1)))

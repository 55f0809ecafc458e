"""The marker feature: an ArUco marker of one id, its corners sub-pixel, its centre.

``cv2.aruco.ArucoDetector`` finds the marker of the configured id (any other marker, or
clutter, is not it: an id cannot be confused) and its corners to about a pixel. They are then
refined from the marker's four edges (:func:`edge_corners`): each side of the black square
is a line fitted, in the ideal image, to the pixels of its dark-to-bright edge weighted by
their gradient, and the corners are the lines' intersections. A corner alone is a poor
measurement of a marker seen at a grazing angle (a few pixels of an acute angle, next to the
bits' edges, which pull ``cornerSubPix``); an edge uses every pixel along a side. The centre
is the intersection of the diagonals of the ideal corners: a perspective image keeps straight
lines and the square's centre on its diagonals, a lens does not. No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.markers import aruco_dictionary, check_marker_id, square_cells

# Edge refinement: the part of a side fitted (its ends are near the other sides' edges), the
# band around the side searched (a share of a cell, within px bounds: it must not reach the
# bits' edge one cell inside), and the passes (each re-centres the bands on the fitted lines).
EDGE_SPAN = (0.12, 0.88)
EDGE_BAND_CELLS = 0.45
EDGE_BAND_PX = (1.0, 3.0)
EDGE_PASSES = 2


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
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # edge_corners refines
        params.minMarkerPerimeterRate = 0.02  # small, far markers too (20 px across at 640)
        # the white margin of a marker on a darker floor is a square outline one cell outside
        # the black one: with the default (0.125 of the perimeter) the two are merged into the
        # margin's, which has no bits, and a near marker is missed
        params.minMarkerDistanceRate = 0.01
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(config.dictionary), params)
        self.cells = square_cells(config.dictionary)

    def corners(self, gray: np.ndarray) -> np.ndarray | None:
        """The (4, 2) corners of the marker with the configured id, or None."""
        found, ids, _ = self._detector.detectMarkers(gray)
        if ids is None:
            return None
        for c, i in zip(found, ids.ravel(), strict=True):
            if int(i) == self.config.marker_id:
                return np.asarray(c, dtype=np.float64).reshape(4, 2)
        return None


def _side_pixels(
    shape: tuple[int, int], a: np.ndarray, b: np.ndarray, band: float
) -> tuple[np.ndarray, np.ndarray]:
    """Integer pixels (u, v) within about ``band`` px of the segment a-b, inside ``shape``:
    per column (a flat side) or row (a steep one), the pixels across the line."""
    h, w = shape
    d = b - a
    steep = abs(d[1]) > abs(d[0])
    if steep:  # swap the axes: walk the rows
        a, b, d, (h, w) = a[::-1], b[::-1], d[::-1], (w, h)
    lo, hi = sorted((a[0], b[0]))
    cols = np.arange(max(math.ceil(lo), 1), min(math.floor(hi), w - 2) + 1)
    if cols.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    centre = a[1] + (cols - a[0]) * d[1] / d[0]
    half = band * math.hypot(d[0], d[1]) / abs(d[0])  # the band's height in this column
    k = int(2 * math.ceil(half) + 1)
    rows = np.floor(centre - half + 0.5).astype(int)[:, None] + np.arange(k)[None, :]
    cols = np.broadcast_to(cols[:, None], rows.shape)
    keep = (rows >= 1) & (rows <= h - 2)
    u, v = cols[keep], rows[keep]
    return (v, u) if steep else (u, v)


@lru_cache(maxsize=4)
def ideal_pixel_map(camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """The ideal pixel (u, v) of every raw pixel (height, width) of a distorting camera, once
    per camera: the edges' thousands of pixels are then looked up, not iterated."""
    u, v = np.meshgrid(
        np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64)
    )
    iu, iv = camera.undistort(u, v)
    return iu, iv


def _intersect(
    l1: tuple[np.ndarray, np.ndarray], l2: tuple[np.ndarray, np.ndarray], tol: float = 1e-9
):
    """Intersection of two lines (point, direction); None when parallel (``|d x e| < tol``)."""
    (p, d), (q, e) = l1, l2
    den = d[0] * e[1] - d[1] * e[0]
    if abs(den) < tol:
        return None
    r = q - p
    return p + (r[0] * e[1] - r[1] * e[0]) / den * d


def edge_corners(
    gray: np.ndarray, corners: np.ndarray, camera: PinholeCamera | None, cells: int
) -> np.ndarray | None:
    """The black square's corners (4, 2) in the ideal image (raw without ``camera``), from its
    edges; ``corners``: the detector's raw corners in order; ``cells``: cells across the square.

    Per side and pass: the pixels within the band of the current side (a share of a cell,
    ``EDGE_BAND_CELLS``, so the bits' edges one cell inside stay out) and along its middle
    (``EDGE_SPAN``), weighted by the square of their grey-level gradient across the side from
    the dark square to the bright margin (the bits' and the margin's own edges go the other
    way and weigh nothing), are undistorted and fitted with a line (weighted total least
    squares: an anti-aliased or blurred edge's gradient is symmetric about it). None when a
    side has no edge (the square is not where the detector put it, or it is cut).
    """
    raw = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    if camera is not None and camera.distorted:
        ideal = np.column_stack(camera.undistort(raw[:, 0], raw[:, 1]))
    else:
        ideal = raw.copy()
    # the gradient in the marker's box (with room for the bands and the passes' moves)
    h, w = gray.shape
    pad = int(4 * EDGE_BAND_PX[1]) + 2
    x0, y0 = (max(int(c) - pad, 0) for c in np.floor(raw.min(axis=0)))
    x1, y1 = (int(c) + pad for c in np.ceil(raw.max(axis=0)))
    x1, y1 = min(x1, w), min(y1, h)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    g = np.asarray(gray[y0:y1, x0:x1], dtype=np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    origin = np.array([x0, y0], dtype=np.float64)
    lut = None
    if camera is not None and camera.distorted and camera.size == (w, h):
        lut = ideal_pixel_map(camera)
    for _ in range(EDGE_PASSES):
        centre = ideal.mean(axis=0)
        lines = []
        for i in range(4):
            a, b = ideal[i], ideal[(i + 1) % 4]
            length = float(np.hypot(*(b - a)))
            if length < 4.0:
                return None
            d = (b - a) / length
            n = np.array([d[1], -d[0]])
            if n @ (0.5 * (a + b) - centre) < 0.0:
                n = -n  # outward: from the dark square to the bright margin
            # the square's size across this side: the other corners' distance to it
            across = max(abs((ideal[(i + 2) % 4] - a) @ n), abs((ideal[(i + 3) % 4] - a) @ n))
            band = float(np.clip(EDGE_BAND_CELLS * across / cells, *EDGE_BAND_PX))
            ra, rb = raw[i], raw[(i + 1) % 4]
            u, v = _side_pixels(g.shape, ra - origin, rb - origin, band + 1.5)  # raw: bent
            if u.size < 8:
                return None
            gu, gv = gx[v, u], gy[v, u]
            u, v = u + x0, v + y0
            if lut is not None:
                pu, pv = lut[0][v, u], lut[1][v, u]
            elif camera is not None and camera.distorted:
                pu, pv = camera.undistort(u.astype(np.float64), v.astype(np.float64))
            else:
                pu, pv = u.astype(np.float64), v.astype(np.float64)
            t = (pu - a[0]) * d[0] + (pv - a[1]) * d[1]
            s = (pu - a[0]) * n[0] + (pv - a[1]) * n[1]
            keep = (np.abs(s) <= band) & (t >= EDGE_SPAN[0] * length)
            keep &= t <= EDGE_SPAN[1] * length
            across_grad = gu * n[0] + gv * n[1]
            wgt = np.where(keep, np.maximum(across_grad, 0.0), 0.0) ** 2
            total = float(wgt.sum())
            if not total > 0.0 or np.count_nonzero(wgt) < 4:
                return None
            m = np.array([wgt @ pu, wgt @ pv]) / total
            du, dv = pu - m[0], pv - m[1]
            cov = np.array([[wgt @ (du * du), wgt @ (du * dv)], [wgt @ (du * dv), wgt @ (dv * dv)]])
            evals, evecs = np.linalg.eigh(cov)
            lines.append((m, evecs[:, 1]))
        new = []
        for i in range(4):
            c = _intersect(lines[(i - 1) % 4], lines[i])
            if c is None:
                return None
            new.append(c)
        new = np.array(new)
        if not np.all(np.isfinite(new)) or np.abs(new - ideal).max() > 3.0 * EDGE_BAND_PX[1]:
            return None
        ideal = new
        if camera is not None and camera.distorted:
            raw = np.column_stack(camera.distort(ideal[:, 0], ideal[:, 1]))
        else:
            raw = ideal.copy()
    return ideal


def diagonal_centre(corners: np.ndarray) -> tuple[float, float] | None:
    """Intersection of the diagonals (0-2, 1-3) of a quadrilateral; None when parallel."""
    p0, p1, p2, p3 = np.asarray(corners, dtype=np.float64).reshape(4, 2)
    c = _intersect((p0, p2 - p0), (p1, p3 - p1), tol=1e-12)
    return None if c is None else (float(c[0]), float(c[1]))


def polygon_area(corners: np.ndarray) -> float:
    """Area (px^2) of the quadrilateral (shoelace formula)."""
    x, y = np.asarray(corners, dtype=np.float64).reshape(4, 2).T
    return float(0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1)))

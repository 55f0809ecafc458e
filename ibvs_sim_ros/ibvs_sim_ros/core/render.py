"""Camera images of world points: OpenCV's pinhole projection and anti-aliased discs.

The simulator must give the perception node what a real camera would: pixels through eq (1)
(docs/spec.md §1, ``px = cx + fx x``, ``py = cy + fy y``), computed by ``cv2.projectPoints`` so the
same code path a real pipeline uses is exercised, with the paper's negative focal lengths or a real
camera's positive ones. Discs are drawn with analytic (or super-sampled) pixel coverage, so the
intensity centroid is sub-pixel accurate; a point behind the camera or off the image is simply
absent. Pixel centres are at integer coordinates (OpenCV's convention). No rclpy import.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ibvs_ilqg_ros.common.conventions import pixel_to_normalized

ENCODINGS = ('mono8', 'bgr8', 'rgb8')
# Points closer than this in front of the camera (m) are treated as behind it.
MIN_DEPTH = 1e-9
# Samples per pixel axis for a ground disc (its outline is a conic, coverage is sampled).
GROUND_SUPERSAMPLE = 4
# Samples per pixel axis for a disc of fixed pixel radius (anti-aliased edge ramp on each).
DISC_SUPERSAMPLE = 4
# A drawn disc's pixel box (first row, last row, first column, last column), inclusive.
Box = tuple[int, int, int, int]


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) of camera-frame points (n, 3) via ``cv2.projectPoints``, eq (1).

    Rows of points with ``zc <= 0`` (or non-finite coordinates) are NaN.
    """
    p = np.atleast_2d(np.asarray(points_cam, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f'points_cam must have shape (n, 3), got {np.shape(points_cam)}')
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f'K must have shape (3, 3), got {K.shape}')
    out = np.full((len(p), 2), np.nan)
    ok = np.all(np.isfinite(p), axis=1) & (p[:, 2] > MIN_DEPTH)
    if np.any(ok):
        pix, _ = cv2.projectPoints(
            p[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.zeros(5)
        )
        out[ok] = pix.reshape(-1, 2)
    return out


def _disc_coverage(cov: np.ndarray, center: np.ndarray, radius: float) -> Box | None:
    """Max-composite the pixel coverage of a disc of ``radius`` px centred at ``center``.

    Coverage is the mean over ``DISC_SUPERSAMPLE``^2 sub-pixel samples of an edge ramp
    ``clip((r - d) s + 0.5, 0, 1)`` one sample wide (``d`` the sample's distance to the centre):
    a close approximation of the exact area coverage whose intensity centroid stays within a
    few hundredths of a pixel of the sub-pixel centre.
    """
    h, w = cov.shape
    u0, v0 = float(center[0]), float(center[1])
    reach = radius + 1.0
    c0, c1 = max(0, math.floor(u0 - reach)), min(w - 1, math.ceil(u0 + reach))
    r0, r1 = max(0, math.floor(v0 - reach)), min(h - 1, math.ceil(v0 + reach))
    if c0 > c1 or r0 > r1:
        return None
    s = DISC_SUPERSAMPLE
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(c0, c1 + 1)[:, None] + offs[None, :]).ravel()[None, :]
    vs = (np.arange(r0, r1 + 1)[:, None] + offs[None, :]).ravel()[:, None]
    d = np.hypot(us - u0, vs - v0)
    a = np.clip((radius - d) * s + 0.5, 0.0, 1.0)
    a = a.reshape(r1 - r0 + 1, s, c1 - c0 + 1, s).mean(axis=(1, 3))
    patch = cov[r0 : r1 + 1, c0 : c1 + 1]
    np.maximum(patch, a, out=patch)
    return r0, r1, c0, c1


def _ground_disc_coverage(
    cov: np.ndarray, point: np.ndarray, K: np.ndarray, radius_m: float
) -> Box | None:
    """Max-composite the coverage of a horizontal disc of ``radius_m`` around ``point``.

    The disc lies in the camera-frame plane ``yc = point.yc`` (the camera is level, y down),
    so it shrinks with distance and is foreshortened. Each sample's ray is intersected with
    that plane and tested against the disc; ``GROUND_SUPERSAMPLE``^2 samples per pixel.
    """
    h, w = cov.shape
    xc, yc, zc = (float(c) for c in point)
    if abs(yc) < MIN_DEPTH or zc + radius_m <= MIN_DEPTH:
        return None
    # Bounding box from the visible part of the outline.
    a = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)
    ring = np.column_stack(
        (xc + radius_m * np.cos(a), np.full_like(a, yc), zc + radius_m * np.sin(a))
    )
    if np.all(ring[:, 2] > MIN_DEPTH):
        pix = project(ring, K)
        c0, c1 = math.floor(np.min(pix[:, 0])) - 1, math.ceil(np.max(pix[:, 0])) + 1
        r0, r1 = math.floor(np.min(pix[:, 1])) - 1, math.ceil(np.max(pix[:, 1])) + 1
    else:  # the disc reaches behind the camera: its image is unbounded, test the whole frame
        c0, c1, r0, r1 = 0, w - 1, 0, h - 1
    c0, c1, r0, r1 = max(0, c0), min(w - 1, c1), max(0, r0), min(h - 1, r1)
    if c0 > c1 or r0 > r1:
        return None
    s = GROUND_SUPERSAMPLE
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(c0, c1 + 1)[:, None] + offs[None, :]).ravel()
    vs = (np.arange(r0, r1 + 1)[:, None] + offs[None, :]).ravel()
    xn, yn = pixel_to_normalized(us, vs, K)
    # Ray (xn, yn, 1) t meets the plane yc at t = yc / yn (in front when t > 0).
    with np.errstate(divide='ignore', invalid='ignore'):
        t = yc / yn
    t = np.where(np.isfinite(t) & (t > MIN_DEPTH), t, np.nan)
    dx = xn[None, :] * t[:, None] - xc
    dz = t[:, None] - zc
    with np.errstate(invalid='ignore'):
        inside = (dx * dx + dz * dz <= radius_m * radius_m).astype(np.float64)
    nr, nc = r1 - r0 + 1, c1 - c0 + 1
    a_pix = inside.reshape(nr, s, nc, s).mean(axis=(1, 3))
    patch = cov[r0 : r1 + 1, c0 : c1 + 1]
    np.maximum(patch, a_pix, out=patch)
    return r0, r1, c0, c1


def render(
    points_cam: np.ndarray,
    K: np.ndarray,
    width: int = 640,
    height: int = 480,
    radius_px: float = 6.0,
    encoding: str = 'mono8',
    background: int = 0,
    foreground: int = 255,
    noise_sigma: float = 0.0,
    rng: np.random.Generator | None = None,
    disc_radius_m: float | None = None,
) -> np.ndarray:
    """A uint8 image of the points: (height, width) for mono8, (height, width, 3) otherwise.

    Each visible point is a filled anti-aliased disc of ``radius_px`` pixels or, when
    ``disc_radius_m`` is given, the perspective image of a horizontal ground disc of that
    radius. Gaussian noise of ``noise_sigma`` grey levels is added from ``rng`` (a fresh
    unseeded generator when None). A disc partly inside the image is drawn partly; points
    behind the camera or off the image are absent, never an error. Bad settings raise
    ValueError.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f'encoding must be one of {ENCODINGS}, got {encoding!r}')
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f'image size must be positive, got {width} x {height}')
    for name, val in (('background', background), ('foreground', foreground)):
        if not 0 <= val <= 255:
            raise ValueError(f'{name} must be in [0, 255], got {val}')
    if not (math.isfinite(radius_px) and radius_px > 0.0):
        raise ValueError(f'radius_px must be > 0, got {radius_px}')
    if disc_radius_m is not None and not (math.isfinite(disc_radius_m) and disc_radius_m > 0.0):
        raise ValueError(f'disc_radius_m must be > 0 or None, got {disc_radius_m}')
    if not (math.isfinite(noise_sigma) and noise_sigma >= 0.0):
        raise ValueError(f'noise_sigma must be >= 0, got {noise_sigma}')
    K = np.asarray(K, dtype=np.float64)
    pts = np.atleast_2d(np.asarray(points_cam, dtype=np.float64)).reshape(-1, 3)
    h, w = int(height), int(width)
    cov = np.zeros((h, w), dtype=np.float32)
    boxes = []
    for p, uv in zip(pts, project(pts, K), strict=True):
        box = None
        if disc_radius_m is not None:
            if np.all(np.isfinite(p)):
                box = _ground_disc_coverage(cov, p, K, float(disc_radius_m))
        elif np.all(np.isfinite(uv)):
            box = _disc_coverage(cov, uv, float(radius_px))
        if box is not None:
            boxes.append(box)
    bg, gain = np.float32(background), np.float32(foreground) - np.float32(background)
    if noise_sigma > 0.0:
        gen = rng if rng is not None else np.random.default_rng()
        noise = gen.standard_normal((h, w), dtype=np.float32) * np.float32(noise_sigma)
        out = np.clip(np.rint(bg + gain * cov + noise), 0, 255).astype(np.uint8)
    else:
        # only the discs' union box differs from the background: convert just that
        out = np.full((h, w), int(round(float(background))), dtype=np.uint8)
        if boxes:
            r0, c0 = min(b[0] for b in boxes), min(b[2] for b in boxes)
            r1, c1 = max(b[1] for b in boxes) + 1, max(b[3] for b in boxes) + 1
            out[r0:r1, c0:c1] = np.clip(np.rint(bg + gain * cov[r0:r1, c0:c1]), 0, 255)
    if encoding != 'mono8':
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)  # grey: BGR and RGB are the same bytes
    return out

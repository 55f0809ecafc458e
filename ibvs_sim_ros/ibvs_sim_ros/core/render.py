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
from ibvs_ilqg_ros.common.markers import aruco_dictionary, check_marker_id, square_cells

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


# --- a camera in a room: lens, floor, light, clutter, sensor --------------------------------
SCENES = ('plain', 'cluttered')
FEATURE_TYPES = ('disc', 'aruco')
# flat: the marker on the ground; upright: standing, facing the heading marker_heading
MARKER_ORIENTATIONS = ('flat', 'upright')
# The cluttered scene (grey levels): a floor textured at a few cm (mean +- texture, seen in
# perspective), a light gradient across the image, and the sensor's read and shot noise
# (variance READ_NOISE^2 + SHOT_GAIN * signal).
FLOOR_GREY = 70.0
FLOOR_TEXTURE = 25.0
FLOOR_CELL_M = 0.02  # m per texel of the floor texture
FLOOR_TILE = 512  # texels per side of the (wrapped) texture
WALL_GREY = 55.0  # above the horizon
LIGHT_GRADIENT = 30.0  # grey levels from the image centre to its left / right edge
READ_NOISE = 3.0
SHOT_GAIN = 0.25
MARKER_BLACK, MARKER_WHITE = 25.0, 230.0
MARKER_SUPERSAMPLE = 4


def marker_texture(dictionary: str, marker_id: int, cell_px: int = 8) -> np.ndarray:
    """The marker's grey texture: black border and bits from ``generateImageMarker`` inside
    a white quiet zone of one cell on each side (the marker's printed square)."""
    check_marker_id(dictionary, marker_id)
    d = aruco_dictionary(dictionary)
    cells = square_cells(dictionary)
    img = cv2.aruco.generateImageMarker(d, marker_id, cells * cell_px, borderBits=1)
    img = cv2.copyMakeBorder(
        img, cell_px, cell_px, cell_px, cell_px, cv2.BORDER_CONSTANT, value=255
    )
    return np.where(img > 127, MARKER_WHITE, MARKER_BLACK).astype(np.float32)


class Lens:
    """The raw image of a distorting camera from an ideal render: for each raw pixel its ideal
    pixel (``camera.undistort``), computed once; ``canvas`` is the ideal region it reads."""

    def __init__(self, camera) -> None:
        self.camera = camera
        w, h = camera.width, camera.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        iu, iv = camera.undistort(u, v)
        self.x0 = math.floor(float(np.nanmin(iu))) - 3
        self.y0 = math.floor(float(np.nanmin(iv))) - 3
        self.canvas_w = math.ceil(float(np.nanmax(iu))) + 4 - self.x0
        self.canvas_h = math.ceil(float(np.nanmax(iv))) + 4 - self.y0
        self.map_x = (iu - self.x0).astype(np.float32)
        self.map_y = (iv - self.y0).astype(np.float32)

    def canvas_K(self, K: np.ndarray) -> np.ndarray:
        """K of the ideal canvas (its pixel (0, 0) is the ideal pixel (x0, y0))."""
        Kc = np.array(K, dtype=np.float64)
        Kc[0, 2] -= self.x0
        Kc[1, 2] -= self.y0
        return Kc

    def apply(self, canvas: np.ndarray) -> np.ndarray:
        """The raw image: each raw pixel samples its ideal pixel (bilinear)."""
        return cv2.remap(canvas, self.map_x, self.map_y, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)


def floor_texture(seed: int) -> np.ndarray:
    """A seeded, wrapped texture (2, n, n): patches of about 0.3 m and grain of a few cm, each
    of zero mean, together of unit standard deviation (the grain fades with distance where a
    pixel would average it, as a real pixel does, instead of aliasing)."""
    rng = np.random.default_rng(seed)
    n = FLOOR_TILE

    def wrapped_blur(sigma: float) -> np.ndarray:  # blur of a 3 x 3 tiling: seamless wrap
        tile = np.tile(rng.standard_normal((n, n)).astype(np.float32), (3, 3))
        return cv2.GaussianBlur(tile, (0, 0), sigma)[n : 2 * n, n : 2 * n]

    coarse = wrapped_blur(12.0)
    fine = wrapped_blur(1.5)
    coarse, fine = coarse - coarse.mean(), fine - fine.mean()
    coarse, fine = coarse / coarse.std(), 0.5 * fine / fine.std()
    scale = float(np.hypot(1.0, 0.5))
    return np.stack((coarse / scale, fine / scale)).astype(np.float32)


def floor_image(K: np.ndarray, w: int, h: int, pose, cam_height: float, tex: np.ndarray):
    """Grey levels of the textured floor seen from ``pose`` (the world's ground plane, the
    texture fixed to it) and of the wall above the horizon, for an ideal image ``K``."""
    u = np.arange(w, dtype=np.float32)
    v = np.arange(h, dtype=np.float32)
    xn = (u - np.float32(K[0, 2])) / np.float32(K[0, 0])
    yn = (v - np.float32(K[1, 2])) / np.float32(K[1, 1])
    ground = yn > 1e-3  # rays below the horizon (camera y points down)
    t = np.where(ground, cam_height / np.where(ground, yn, 1.0), 0.0).astype(np.float32)
    xc = xn[None, :] * t[:, None]
    zc = np.broadcast_to(t[:, None], xc.shape)
    s, c = np.float32(math.sin(pose.theta)), np.float32(math.cos(pose.theta))
    X = c * xc + s * zc + np.float32(pose.X)
    Z = -s * xc + c * zc + np.float32(pose.Z)
    cell = np.float32(1.0 / FLOOR_CELL_M)
    n = np.float32(FLOOR_TILE)
    mx = np.mod(X * cell, n).astype(np.float32)
    my = np.mod(Z * cell, n).astype(np.float32)
    floor = cv2.remap(tex[0], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    grain = cv2.remap(tex[1], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    # texels per pixel along the depth (dZ/dv = t^2 / (h |fy|)): the grain fades beyond 2
    footprint = t * t / (cam_height * abs(float(K[1, 1])) * FLOOR_CELL_M)
    floor += grain * np.clip(2.0 / np.maximum(footprint, 1e-6), 0.0, 1.0)[:, None]
    out = np.where(ground[:, None], FLOOR_GREY + FLOOR_TEXTURE * floor, WALL_GREY)
    return out.astype(np.float32)


def light_gradient(w: int, h: int) -> np.ndarray:
    """Additive light falling off from left to right (+- LIGHT_GRADIENT), a slight vignette."""
    u = (np.arange(w, dtype=np.float32) - 0.5 * w) / (0.5 * w)
    v = (np.arange(h, dtype=np.float32) - 0.5 * h) / (0.5 * h)
    return -LIGHT_GRADIENT * u[None, :] - 0.3 * LIGHT_GRADIENT * (u[None, :] ** 2 + v[:, None] ** 2)


def _marker_layer(canvas: np.ndarray, corners_px: np.ndarray, texture: np.ndarray) -> None:
    """Composite the marker texture onto ``canvas`` (in place) where its corners (4, 2)
    (texture's top-left, top-right, bottom-right, bottom-left) project; super-sampled."""
    h, w = canvas.shape
    c0, r0 = np.floor(corners_px.min(axis=0)).astype(int) - 1
    c1, r1 = np.ceil(corners_px.max(axis=0)).astype(int) + 2
    c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, w), min(r1, h)
    if c0 >= c1 or r0 >= r1:
        return
    s = MARKER_SUPERSAMPLE
    n = texture.shape[0]
    src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32) - 0.5
    dst = ((corners_px - [c0, r0]) * s + (s - 1) / 2.0).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    size = ((c1 - c0) * s, (r1 - r0) * s)
    img = cv2.warpPerspective(texture, H, size, flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.ones_like(texture), H, size, flags=cv2.INTER_LINEAR)
    img = cv2.resize(img, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask, (c1 - c0, r1 - r0), interpolation=cv2.INTER_AREA)
    patch = canvas[r0:r1, c0:c1]
    patch *= 1.0 - mask
    patch += img  # img is already weighted by the coverage (zero outside the marker)


def _lens_disc_coverage(
    cov: np.ndarray, point: np.ndarray, camera, radius_px: float, radius_m: float
) -> None:
    """Max-composite, in the *raw* image, the coverage of a disc seen through the lens: each of
    GROUND_SUPERSAMPLE^2 samples per raw pixel is undistorted (``camera.undistort``) and tested
    against the disc of ``radius_px`` around the point's ideal pixel or, with ``radius_m`` > 0,
    the ground disc around the point. Exact where resampling an ideal render would alias."""
    h, w = cov.shape
    xc, yc, zc = (float(c) for c in point)
    if zc <= MIN_DEPTH:
        return
    iu, iv = camera.project(xc / zc, yc / zc)
    if radius_m > 0.0:
        a = np.linspace(0.0, 2.0 * math.pi, 36, endpoint=False)
        ring = np.column_stack(
            (xc + radius_m * np.cos(a), np.full_like(a, yc), zc + radius_m * np.sin(a))
        )
        if not np.all(ring[:, 2] > MIN_DEPTH):
            return
        ru, rv = camera.project_rays(ring[:, 0] / ring[:, 2], ring[:, 1] / ring[:, 2])
    else:
        a = np.linspace(0.0, 2.0 * math.pi, 36, endpoint=False)
        ru, rv = camera.distort(iu + (radius_px + 1) * np.cos(a), iv + (radius_px + 1) * np.sin(a))
    c0, c1 = max(0, math.floor(np.min(ru)) - 2), min(w - 1, math.ceil(np.max(ru)) + 2)
    r0, r1 = max(0, math.floor(np.min(rv)) - 2), min(h - 1, math.ceil(np.max(rv)) + 2)
    if c0 > c1 or r0 > r1:
        return
    s = GROUND_SUPERSAMPLE
    offs = (np.arange(s) + 0.5) / s - 0.5
    us = (np.arange(c0, c1 + 1)[:, None] + offs[None, :]).ravel()
    vs = (np.arange(r0, r1 + 1)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(us, vs)
    su, sv = camera.undistort(uu, vv)
    if radius_m > 0.0:
        xn, yn = camera.normalize(su, sv)
        with np.errstate(divide='ignore', invalid='ignore'):
            t = yc / yn
        t = np.where(np.isfinite(t) & (t > MIN_DEPTH), t, np.nan)
        with np.errstate(invalid='ignore'):
            inside = ((xn * t - xc) ** 2 + (t - zc) ** 2 <= radius_m * radius_m).astype(np.float64)
    else:
        inside = np.clip((radius_px - np.hypot(su - iu, sv - iv)) * s + 0.5, 0.0, 1.0)
    nr, nc = r1 - r0 + 1, c1 - c0 + 1
    a_pix = inside.reshape(nr, s, nc, s).mean(axis=(1, 3)).astype(np.float32)
    patch = cov[r0 : r1 + 1, c0 : c1 + 1]
    np.maximum(patch, a_pix, out=patch)


def _blur(img: np.ndarray, du: float, dv: float) -> np.ndarray:
    """Linear motion blur over a displacement ``(du, dv)`` px, centred (mid-exposure)."""
    length = math.hypot(du, dv)
    if length < 0.5:
        return img
    n = 2 * math.ceil(length / 2) + 1
    kernel = np.zeros((n, n), np.float32)
    c = n // 2
    steps = max(8, 4 * n)
    for t in np.linspace(-0.5, 0.5, steps):
        x, y = c + t * du, c + t * dv
        ix, iy = math.floor(x), math.floor(y)
        fx, fy = x - ix, y - iy
        for ddx, ddy, wgt in (
            (0, 0, (1 - fx) * (1 - fy)),
            (1, 0, fx * (1 - fy)),
            (0, 1, (1 - fx) * fy),
            (1, 1, fx * fy),
        ):
            if 0 <= ix + ddx < n and 0 <= iy + ddy < n:
                kernel[iy + ddy, ix + ddx] += wgt
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def render_scene(
    spec,
    camera,
    lens: Lens | None,
    pose,
    cam_height: float,
    feature_points_cam: np.ndarray,
    distractor_points_cam: np.ndarray,
    marker_corners_cam: np.ndarray | None,
    blur_px: tuple[float, float],
    rng: np.random.Generator,
    texture: np.ndarray | None,
    marker_tex: np.ndarray | None,
) -> np.ndarray:
    """One raw mono8 frame of the scene ``spec`` (a ``simulator.Camera``): the floor (or the
    plain background), the feature discs and distractors (or the marker, its corners in the
    camera frame), the light, motion blur over the exposure, the lens, then sensor noise.

    Rendered in the ideal image (a canvas covering what the lens sees), then mapped through the
    lens, so every part of the scene is distorted by the one model of ``camera``.
    """
    w, h = camera.width, camera.height
    K = camera.K
    if lens is not None:
        K, cw, ch = lens.canvas_K(K), lens.canvas_w, lens.canvas_h
    else:
        cw, ch = w, h
    if spec.scene == 'cluttered' and texture is not None:
        canvas = floor_image(K, cw, ch, pose, cam_height, texture)
    else:
        canvas = np.full((ch, cw), float(spec.background), np.float32)
    # the discs: in the ideal canvas, or (through a lens) directly in the raw image
    cov = np.zeros((ch, cw) if lens is None else (h, w), np.float32)
    points = [feature_points_cam] if spec.feature_type == 'disc' else []
    points.append(distractor_points_cam)
    for p in np.concatenate([np.atleast_2d(q).reshape(-1, 3) for q in points]):
        if not np.all(np.isfinite(p)):
            continue
        if lens is not None:
            _lens_disc_coverage(cov, p, camera, spec.radius_px, spec.disc_radius_m)
        elif spec.disc_radius_m > 0.0:
            _ground_disc_coverage(cov, p, K, spec.disc_radius_m)
        else:
            uv = project(p[None, :], K)[0]
            if np.all(np.isfinite(uv)):
                _disc_coverage(cov, uv, spec.radius_px)
    if lens is None:
        canvas += cov * (np.float32(spec.foreground) - canvas)
    if marker_corners_cam is not None and marker_tex is not None:
        if np.all(marker_corners_cam[:, 2] > 0.05):
            _marker_layer(canvas, project(marker_corners_cam, K), marker_tex)
    if spec.occlusion > 0.0:
        _occlude(canvas, feature_points_cam, K, spec)
    if spec.scene == 'cluttered':
        # the light falls on the floor and the objects alike: a gain about 1, plus the
        # gradient as an offset scaled by the brightness
        canvas += light_gradient(cw, ch) * (canvas / np.float32(FLOOR_GREY + 60.0))
    if lens is not None:
        canvas = lens.apply(canvas)
        bright = np.float32(spec.foreground)
        if spec.scene == 'cluttered':  # the same light on the discs
            bright = bright + light_gradient(w, h) * (bright / np.float32(FLOOR_GREY + 60.0))
        canvas += cov * (bright - canvas)
    raw = _blur(canvas, *blur_px)
    sigma = spec.noise_sigma if spec.scene == 'plain' else math.hypot(spec.noise_sigma, READ_NOISE)
    if spec.scene == 'cluttered':
        std = np.sqrt(sigma * sigma + SHOT_GAIN * np.maximum(raw, 0.0))
        raw = raw + rng.standard_normal(raw.shape, dtype=np.float32) * std
    elif sigma > 0.0:
        raw = raw + rng.standard_normal(raw.shape, dtype=np.float32) * np.float32(sigma)
    out = np.clip(np.rint(raw), 0, 255).astype(np.uint8)
    if spec.encoding != 'mono8':
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    return out


def _occlude(canvas: np.ndarray, feature_cam: np.ndarray, K: np.ndarray, spec) -> None:
    """Cover the fraction ``spec.occlusion`` of the feature's image width from its left with a
    vertical bar of the wall's grey (an object between the camera and the feature)."""
    p = np.atleast_2d(feature_cam)[0]
    uv = project(p[None, :], K)[0]
    if not np.all(np.isfinite(uv)):
        return
    if spec.feature_type == 'aruco':
        half = abs(K[0, 0]) * 0.5 * spec.marker_size_m / max(p[2], 1e-6)
    elif spec.disc_radius_m > 0.0:
        half = abs(K[0, 0]) * spec.disc_radius_m / max(p[2], 1e-6)
    else:
        half = spec.radius_px
    x1 = uv[0] - half + 2.0 * half * spec.occlusion
    c0, c1 = max(0, math.floor(uv[0] - half - 3)), min(canvas.shape[1], math.floor(x1))
    if c1 > c0:
        canvas[:, c0:c1] = WALL_GREY

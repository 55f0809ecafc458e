"""Feature extraction: the one disc in a camera image -> its sub-pixel centroid and area.

The controller needs the feature's pixel coordinates ``(px, py)`` of eq (1) (docs/spec.md §1, 7).
This module finds them in an 8-bit image: threshold (fixed or Otsu, bright or dark blobs), connected
components, then grey-level image moments around each component, which is what makes the
centroid sub-pixel accurate (an anti-aliased edge pixel carries its coverage as intensity).
Area, circularity, contrast and signal-to-noise bounds reject noise; when several blobs
qualify the one nearest the previous detection wins, else the largest.

Speed (the node must keep up with the camera): with a previous detection only a window around
it is searched; otherwise the thresholded frame is max-pooled by ``coarse_factor`` before the
connected components, and each coarse blob is measured at full resolution in its own window.

Also here, because it is where malformed input is met first: :func:`image_from_fields` turns the
fields of a ``sensor_msgs/Image`` into an array and refuses every inconsistent message with an
:class:`ImageFormatError` naming what is wrong. No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import numpy as np

# Supported encodings and their channel counts (REP 104 / sensor_msgs image_encodings names).
ENCODINGS = {'mono8': 1, 'bgr8': 3, 'rgb8': 3}
THRESHOLD_MODES = ('fixed', 'otsu', 'local')
POLARITIES = ('bright', 'dark')
# Pixels around a component that its moments include: anti-aliased edges fall below the
# threshold, so the mask is dilated by EDGE_PX; the background is measured in the ring beyond.
EDGE_PX = 2
PAD_PX = 5
_EDGE_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * EDGE_PX + 1, 2 * EDGE_PX + 1))


class ImageFormatError(ValueError):
    """An image message whose fields disagree or whose encoding is not supported."""


def _channels(encoding: str) -> int:
    """Channel count of a supported encoding; ImageFormatError for any other."""
    if encoding not in ENCODINGS:
        raise ImageFormatError(
            f'unsupported encoding {encoding!r}: expected one of {", ".join(ENCODINGS)}'
        )
    return ENCODINGS[encoding]


def image_from_fields(encoding: str, height: int, width: int, step: int, data: Any) -> np.ndarray:
    """A uint8 view (h, w) for mono8 or (h, w, 3) of an Image message's fields, without a copy.

    ``data`` is anything with the buffer protocol (bytes, array.array('B') as rclpy gives).
    Raises ImageFormatError for an unsupported encoding, an empty image, a ``step`` shorter than
    a row, or a data length other than ``step * height`` (sensor_msgs/Image's definition).
    """
    channels = _channels(encoding)
    height, width, step = int(height), int(width), int(step)
    if height <= 0 or width <= 0:
        raise ImageFormatError(f'empty image: height {height} x width {width}')
    if step < width * channels:
        raise ImageFormatError(
            f'step {step} is shorter than a row: width {width} x {channels} channel(s) of '
            f'{encoding} = {width * channels} bytes'
        )
    try:
        buf = np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError) as exc:
        raise ImageFormatError(f'image data is not a byte buffer: {exc}') from exc
    if buf.size != step * height:
        raise ImageFormatError(
            f'data length {buf.size} != step {step} x height {height} = {step * height}'
        )
    rows = buf.reshape(height, step)[:, : width * channels]
    return rows if channels == 1 else rows.reshape(height, width, channels)


def to_gray(image: np.ndarray, encoding: str) -> np.ndarray:
    """The mono8 image the detector works on (a view for mono8, a conversion for colour)."""
    channels = _channels(encoding)
    expect = 2 if channels == 1 else 3
    if image.dtype != np.uint8 or image.ndim != expect or (expect == 3 and image.shape[2] != 3):
        raise ImageFormatError(
            f'{encoding} needs a uint8 array of {expect} dimensions'
            f'{" with 3 channels" if expect == 3 else ""}, got {image.dtype} {image.shape}'
        )
    if image.size == 0:
        raise ImageFormatError(f'empty image: shape {image.shape}')
    if channels == 1:
        return image
    code = cv2.COLOR_BGR2GRAY if encoding == 'bgr8' else cv2.COLOR_RGB2GRAY
    return cv2.cvtColor(image, code)


@dataclass(frozen=True)
class DetectorConfig:
    """How a feature is recognised; the node's parameters (config/perception.yaml) fill it.

    ``threshold``: grey level, a bright blob is ``> threshold`` (dark: ``<= threshold``);
    ignored by ``otsu``, which picks it per searched region. ``min_contrast``: grey levels
    between a blob's mean and its surroundings' median. ``min_snr``: that contrast over the
    standard deviation of the surroundings, which rejects clusters of pixel noise that pass
    the shape bounds. ``roi_half_size``: half side (px) of
    the window searched around the previous detection, 0 = always search the whole frame.
    ``coarse_factor``: max-pooling factor of the whole-frame search, 1 = none.
    ``local`` (threshold_mode): the threshold is halfway between the searched region's median
    grey level and full scale (bright; dark: half the median), so it follows the floor's light
    where the feature is (the window around the prediction when tracking).
    """

    threshold_mode: str
    threshold: int
    polarity: str
    min_area: float
    max_area: float
    min_circularity: float
    min_contrast: float
    min_snr: float
    roi_half_size: int
    coarse_factor: int
    reject_border: bool

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> None:
            raise ValueError(f'{name} = {getattr(self, name)!r}: {rule}')

        if self.threshold_mode not in THRESHOLD_MODES:
            bad('threshold_mode', f'must be one of {THRESHOLD_MODES}')
        if self.polarity not in POLARITIES:
            bad('polarity', f'must be one of {POLARITIES}')
        if not 0 <= self.threshold <= 254:
            bad('threshold', 'must be in [0, 254]')
        if not (math.isfinite(self.min_area) and self.min_area >= 1.0):
            bad('min_area', 'must be >= 1 px')
        if not (math.isfinite(self.max_area) and self.max_area >= self.min_area):
            bad('max_area', f'must be finite and >= min_area ({self.min_area})')
        if not 0.0 <= self.min_circularity <= 1.0:
            bad('min_circularity', 'must be in [0, 1]')
        if not 0.0 <= self.min_contrast <= 255.0:
            bad('min_contrast', 'must be in [0, 255]')
        if not (math.isfinite(self.min_snr) and self.min_snr >= 0.0):
            bad('min_snr', 'must be finite and >= 0')
        if self.roi_half_size < 0:
            bad('roi_half_size', 'must be >= 0')
        if not 1 <= self.coarse_factor <= 16:
            bad('coarse_factor', 'must be in [1, 16]')

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DetectorConfig:
        """The config from a mapping holding (at least) every field, e.g. node parameters."""
        missing = [f.name for f in fields(cls) if f.name not in values]
        if missing:
            raise KeyError(f'detector settings missing: {", ".join(missing)}')
        return cls(**{f.name: values[f.name] for f in fields(cls)})


@dataclass(frozen=True)
class Blob:
    """A detected feature: centroid (px, OpenCV convention: pixel centres at integers)."""

    u: float  # column, px
    v: float  # row, px
    area: float  # pixels of the thresholded component
    circularity: float  # 4 pi A / P^2 of its outer contour, 1 for a disc
    contrast: float  # grey levels between the blob's mean and its surroundings
    bbox: tuple[int, int, int, int]  # x, y, width, height in the image
    # the grey-level weights the centroid is the mean of, and the image pixel of their (0, 0):
    # through a lens the same weights are measured again in the ideal image
    # (measurement.ideal_centroid)
    weights: np.ndarray | None = field(default=None, compare=False, repr=False)
    weights_origin: tuple[int, int] = (0, 0)


def _otsu(gray: np.ndarray) -> tuple[int, float]:
    """Otsu's threshold of a region and the gap (grey levels) between its two class means."""
    hist = cv2.calcHist([np.ascontiguousarray(gray)], [0], None, [256], [0, 256]).ravel()
    levels = np.arange(256, dtype=np.float64)
    w0 = np.cumsum(hist)
    s0 = np.cumsum(hist * levels)
    total, mass = w0[-1], s0[-1]
    w1 = total - w0
    with np.errstate(divide='ignore', invalid='ignore'):
        mu0 = s0 / w0
        mu1 = (mass - s0) / w1
        between = w0 * w1 * (mu1 - mu0) ** 2
    between = np.where(np.isfinite(between), between, -1.0)
    t = int(np.argmax(between))
    if between[t] <= 0.0:
        return t, 0.0
    return t, float(mu1[t] - mu0[t])


def _threshold(gray: np.ndarray, config: DetectorConfig) -> np.ndarray | None:
    """The foreground mask (0/255) of a region, or None when Otsu finds no contrast in it."""
    t = config.threshold
    if config.threshold_mode == 'local':
        # halfway between the region's median (its floor, lit as it is) and full scale
        median = float(np.median(gray))
        t = int(round(0.5 * (median + 255.0))) if config.polarity == 'bright' else int(median / 2)
    if config.threshold_mode == 'otsu':
        t, gap = _otsu(gray)
        if gap < config.min_contrast:
            return None
    kind = cv2.THRESH_BINARY if config.polarity == 'bright' else cv2.THRESH_BINARY_INV
    return cv2.threshold(gray, t, 255, kind)[1]


def _measure(
    gray: np.ndarray, component: np.ndarray, x0: int, y0: int, config: DetectorConfig
) -> Blob | None:
    """Moments of one component (mask ``component`` with top-left (x0, y0)) or None if rejected.

    The window is the component's box padded by PAD_PX (clipped to the image). Weights are the
    grey levels above the surrounding ring's median inside the mask dilated by EDGE_PX, so the
    anti-aliased rim counts by its coverage and the background adds no bias.
    """
    area = float(cv2.countNonZero(component))
    if not config.min_area <= area <= config.max_area:
        return None
    h_img, w_img = gray.shape
    ch, cw = component.shape
    wx0, wy0 = max(0, x0 - PAD_PX), max(0, y0 - PAD_PX)
    wx1, wy1 = min(w_img, x0 + cw + PAD_PX), min(h_img, y0 + ch + PAD_PX)
    mask = np.zeros((wy1 - wy0, wx1 - wx0), np.uint8)
    mask[y0 - wy0 : y0 - wy0 + ch, x0 - wx0 : x0 - wx0 + cw] = component
    win = gray[wy0:wy1, wx0:wx1].astype(np.float32)
    grown = cv2.dilate(mask, _EDGE_KERNEL) > 0
    ring = win[~grown]
    inside = win[mask > 0]
    if ring.size == 0:
        return None
    background = float(np.median(ring))
    sign = 1.0 if config.polarity == 'bright' else -1.0
    contrast = sign * (float(inside.mean()) - background)
    if contrast < config.min_contrast:
        return None
    # the ring's standard deviation (not its MAD, which is 0 for salt-and-pepper noise)
    if contrast < config.min_snr * float(ring.std()):
        return None
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = max(contours, key=cv2.contourArea)
    perimeter = cv2.arcLength(outline, True)
    circularity = 4.0 * math.pi * cv2.contourArea(outline) / perimeter**2 if perimeter > 0 else 0.0
    if circularity < config.min_circularity:
        return None
    weight = np.where(grown, np.maximum(sign * (win - background), 0.0), 0.0).astype(np.float32)
    # first moments by hand: cv2.moments reads an (n, 2) array as a contour, not an image
    m00 = float(weight.sum(dtype=np.float64))
    if not m00 > 0.0:
        return None
    u = wx0 + float(weight.sum(axis=0, dtype=np.float64) @ np.arange(weight.shape[1])) / m00
    v = wy0 + float(weight.sum(axis=1, dtype=np.float64) @ np.arange(weight.shape[0])) / m00
    if not (math.isfinite(u) and math.isfinite(v)):
        return None
    return Blob(
        float(u),
        float(v),
        area,
        float(min(circularity, 1.0)),
        contrast,
        (x0, y0, cw, ch),
        weight,
        (wx0, wy0),
    )


def _blobs_in(
    gray: np.ndarray, binary: np.ndarray, x0: int, y0: int, config: DetectorConfig
) -> tuple[list[Blob], bool]:
    """Qualifying blobs of the binary region at (x0, y0); and whether any crosses its edge.

    A component touching the region's edge (where that edge is not the image's) is cut and is
    not measured; one touching the image's edge is rejected when ``config.reject_border``.
    """
    h_img, w_img = gray.shape
    rh, rw = binary.shape
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    blobs: list[Blob] = []
    crossed = False
    for k in range(1, n):
        bx, by, bw, bh, _ = (int(s) for s in stats[k])
        gx, gy = x0 + bx, y0 + by
        at_region_edge = bx == 0 or by == 0 or bx + bw == rw or by + bh == rh
        at_image_edge = gx == 0 or gy == 0 or gx + bw == w_img or gy + bh == h_img
        if at_region_edge and not at_image_edge:
            crossed = True
            continue
        if at_image_edge and config.reject_border:
            continue
        component = (labels[by : by + bh, bx : bx + bw] == k).astype(np.uint8)
        blob = _measure(gray, component, gx, gy, config)
        if blob is not None:
            blobs.append(blob)
    return blobs, crossed


def _search_window(
    gray: np.ndarray, config: DetectorConfig, x0: int, y0: int, x1: int, y1: int
) -> tuple[list[Blob], bool]:
    """Threshold and measure the window [x0, x1) x [y0, y1) of the image."""
    binary = _threshold(gray[y0:y1, x0:x1], config)
    if binary is None:
        return [], False
    return _blobs_in(gray, binary, x0, y0, config)


def _search_frame(gray: np.ndarray, config: DetectorConfig) -> list[Blob]:
    """Every qualifying blob of the whole frame, via a max-pooled coarse pass."""
    binary = _threshold(gray, config)
    if binary is None:
        return []
    f = config.coarse_factor
    if f == 1:
        return _blobs_in(gray, binary, 0, 0, config)[0]
    h, w = gray.shape
    hs, ws = -(-h // f), -(-w // f)
    if (hs * f, ws * f) != (h, w):  # pad to whole cells: INTER_AREA is then an exact box mean
        binary = cv2.copyMakeBorder(binary, 0, hs * f - h, 0, ws * f - w, cv2.BORDER_CONSTANT)
    # max-pooling: a cell holding one foreground pixel averages to >= 255 / 256, rounded to 1
    coarse = cv2.resize(binary, (ws, hs), interpolation=cv2.INTER_AREA)
    n, _, stats, _ = cv2.connectedComponentsWithStats((coarse > 0).astype(np.uint8), connectivity=8)
    found: dict[tuple[int, int, int, int], Blob] = {}
    for k in range(1, n):
        cx, cy, cw, ch, cells = (int(s) for s in stats[k])
        if cells * f * f < config.min_area:  # the cells cover every foreground pixel
            continue
        x0, y0 = max(0, cx * f - 2), max(0, cy * f - 2)
        x1, y1 = min(w, (cx + cw) * f + 2), min(h, (cy + ch) * f + 2)
        for blob in _blobs_in(gray, binary[y0:y1, x0:x1], x0, y0, config)[0]:
            found[blob.bbox] = blob
    return list(found.values())


def _pick(blobs: list[Blob], previous: Blob | None) -> Blob | None:
    """The blob nearest the previous detection, else the largest."""
    if not blobs:
        return None
    if previous is None:
        return max(blobs, key=lambda b: b.area)
    return min(blobs, key=lambda b: math.hypot(b.u - previous.u, b.v - previous.v))


def detect(gray: np.ndarray, config: DetectorConfig, previous: Blob | None = None) -> Blob | None:
    """The feature in a mono8 image, or None when no blob qualifies.

    With ``previous`` and ``config.roi_half_size > 0`` the window around it is tried first;
    its answer is kept only when the whole-frame search must choose the same blob: the nearest
    one lies within half the window and no component crosses the window's edge.
    """
    if not (isinstance(gray, np.ndarray) and gray.dtype == np.uint8 and gray.ndim == 2):
        raise ImageFormatError(
            f'detect needs a 2-D uint8 image, got {getattr(gray, "dtype", type(gray))} '
            f'{getattr(gray, "shape", "")}'
        )
    if gray.size == 0:
        raise ImageFormatError(f'empty image: shape {gray.shape}')
    if previous is not None and config.roi_half_size > 0:
        half = max(config.roi_half_size, 2 * max(previous.bbox[2], previous.bbox[3]))
        h, w = gray.shape
        cu, cv = round(previous.u), round(previous.v)
        x0, y0 = max(0, cu - half), max(0, cv - half)
        x1, y1 = min(w, cu + half + 1), min(h, cv + half + 1)
        if x0 < x1 and y0 < y1:
            blobs, crossed = _search_window(gray, config, x0, y0, x1, y1)
            best = _pick(blobs, previous)
            if (
                best is not None
                and not crossed
                and math.hypot(best.u - previous.u, best.v - previous.v) <= 0.5 * half
            ):
                return best
    return _pick(_search_frame(gray, config), previous)


def find_feature(
    image: np.ndarray, encoding: str, config: DetectorConfig, previous: Blob | None = None
) -> Blob | None:
    """:func:`detect` on an image of any supported encoding (mono8, bgr8, rgb8)."""
    return detect(to_gray(image, encoding), config, previous)


class FeatureTracker:
    """Remembers the last detection, so the next frame searches near it and prefers it."""

    def __init__(self, config: DetectorConfig) -> None:
        self.config = config
        self.previous: Blob | None = None

    def reset(self) -> None:
        """Forget the last detection (e.g. when the image size changes)."""
        self.previous = None

    def update(self, image: np.ndarray, encoding: str = 'mono8') -> Blob | None:
        """The feature in this frame, or None; a detection becomes the next frame's prior."""
        blob = find_feature(image, encoding, self.config, self.previous)
        if blob is not None:
            self.previous = blob
        return blob

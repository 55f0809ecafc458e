"""The pinhole camera of eq (1), built from the values of a ``sensor_msgs/CameraInfo``.

Like image_geometry's ``PinholeCameraModel`` (``fromCameraInfo``, ``fx()``, ``cx()``, ...), one
object holds the intrinsics and the image size, so every node and tool reads them from one
place instead of picking ``k[0]``, ``k[2]``, ... out of the message. Differences, on purpose:
it takes the plain values (``k``, ``width``, ``height``, ``distortion_model``, ``d``), not the
message, so it has no ROS import; focal lengths may be negative (the paper's are, docs/spec.md
§1), only zero is refused.

Lens distortion: the models of ``CameraInfo.distortion_model`` that OpenCV implements,
``plumb_bob`` (5 coefficients), ``rational_polynomial`` (8) and ``equidistant`` (4, OpenCV's
fisheye model). A *raw* pixel is where the lens puts a point; its *ideal* pixel is eq (1) of
the undistorted ray through ``K`` (``P = K``, no rectification). The controller works in the
ideal image; perception turns the raw measurement into it (:meth:`PinholeCamera.undistort`, by
``cv2.undistortPoints``) and the simulator renders through the same model
(:meth:`PinholeCamera.distort`, by ``cv2.projectPoints``). No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common.conventions import (
    camera_matrix,
    normalized_to_pixel,
    pixel_to_normalized,
)

# CameraInfo.distortion_model names and their coefficient counts (REP 104, OpenCV's order:
# plumb_bob k1 k2 p1 p2 k3; rational_polynomial k1 k2 p1 p2 k3 k4 k5 k6; equidistant k1..k4)
DISTORTION_MODELS = {'plumb_bob': 5, 'rational_polynomial': 8, 'equidistant': 4}
# Iterations of the undistortion: OpenCV's default (5) leaves tenths of a pixel at the border
# of a wide lens; these converge to well below 1e-3 px there.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics (px), image size (px; 0 when unknown) and lens distortion of a camera.

    ``distortion_model`` '' (or all-zero ``d``) is an ideal pinhole camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0
    distortion_model: str = ''
    d: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ('fx', 'fy', 'cx', 'cy'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f'camera {name} = {v!r}: must be a finite number')
            object.__setattr__(self, name, float(v))
        if self.fx == 0.0 or self.fy == 0.0:
            raise ValueError(
                f'camera has a zero focal length (fx {self.fx}, fy {self.fy}): eq (1) needs '
                'fx, fy != 0 (either sign)'
            )
        for name in ('width', 'height'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise ValueError(f'camera {name} = {v!r}: must be an integer >= 0 (0: unknown)')
            object.__setattr__(self, name, int(v))
        model, d = self.distortion_model, self.d
        try:
            coeffs = tuple(float(c) for c in np.asarray(d, dtype=np.float64).ravel())
        except (TypeError, ValueError):
            raise ValueError(f'distortion coefficients {d!r}: must be numbers') from None
        if not all(math.isfinite(c) for c in coeffs):
            raise ValueError(f'distortion coefficients {list(coeffs)}: must be finite')
        if not any(coeffs):  # no distortion, whatever the name (ROS: plumb_bob, d = 0)
            model, coeffs = '', ()
        elif model not in DISTORTION_MODELS:
            raise ValueError(
                f'distortion_model {model!r} with non-zero d: supported are '
                f'{", ".join(DISTORTION_MODELS)}'
            )
        else:
            n = DISTORTION_MODELS[model]
            if len(coeffs) > n and any(coeffs[n:]):
                raise ValueError(f'{model} takes {n} coefficients, got {list(coeffs)}')
            coeffs = (coeffs + (0.0,) * n)[:n]  # fewer: the missing higher orders are zero
        object.__setattr__(self, 'distortion_model', model)
        object.__setattr__(self, 'd', coeffs)

    @classmethod
    def from_camera_info(
        cls,
        k: ArrayLike,
        width: int = 0,
        height: int = 0,
        distortion_model: str = '',
        d: ArrayLike = (),
    ) -> PinholeCamera:
        """From ``CameraInfo.k`` (9 numbers, row-major), ``.width``, ``.height``,
        ``.distortion_model`` and ``.d``.

        ValueError says why the values are unusable: not 9 finite numbers, a zero focal
        length, a matrix that is not a pinhole ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
        (skew is not modelled), or a distortion OpenCV does not model.
        """
        try:
            K = np.array(k, dtype=np.float64)  # a copy: the camera outlives the message
        except (TypeError, ValueError):
            raise ValueError(f'CameraInfo.k must hold 9 finite numbers, got {k!r}') from None
        if K.size != 9 or not np.all(np.isfinite(K)):
            raise ValueError(f'CameraInfo.k must hold 9 finite numbers, got {K.ravel().tolist()}')
        K = K.reshape(3, 3)
        if K[0, 0] == 0.0 or K[1, 1] == 0.0:  # all zeros: ROS's mark of an uncalibrated camera
            raise ValueError(
                f'CameraInfo.k has a zero focal length (fx {K[0, 0]}, fy {K[1, 1]}): '
                'an uncalibrated camera'
            )
        if K[0, 1] != 0.0 or K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
            raise ValueError(
                f'CameraInfo.k is not a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: '
                f'{K.ravel().tolist()}'
            )
        return cls(
            K[0, 0],
            K[1, 1],
            K[0, 2],
            K[1, 2],
            int(width),
            int(height),
            str(distortion_model),
            tuple(np.asarray(d, dtype=np.float64).ravel()) if len(d) else (),
        )

    @classmethod
    def from_matrix(
        cls,
        K: ArrayLike,
        width: int = 0,
        height: int = 0,
        distortion_model: str = '',
        d: ArrayLike = (),
    ) -> PinholeCamera:
        """From a 3x3 camera matrix (same checks as :meth:`from_camera_info`)."""
        return cls.from_camera_info(
            np.asarray(K, dtype=float).ravel(), width, height, distortion_model, d
        )

    @property
    def distorted(self) -> bool:
        """Whether the lens distorts (raw and ideal pixels differ)."""
        return bool(self.d)

    @property
    def D(self) -> np.ndarray:
        """The distortion coefficients as OpenCV takes them (empty for none)."""
        return np.array(self.d, dtype=np.float64)

    def undistort(self, px: ArrayLike, py: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Raw pixels (where the lens puts a point) -> ideal pixels (eq (1) of the ray).

        ``cv2.undistortPoints`` iterated to convergence (``cv2.fisheye.undistortPoints`` for
        equidistant), with ``P = K`` so the answer is in the ideal image; the identity without
        distortion.
        """
        u, v = np.broadcast_arrays(np.asarray(px, float), np.asarray(py, float))
        if not self.distorted:
            return u.copy(), v.copy()
        pts = np.stack((u.ravel(), v.ravel()), axis=-1).reshape(-1, 1, 2)
        K = self.K
        if self.distortion_model == 'equidistant':
            out = cv2.fisheye.undistortPoints(
                pts, K, self.D, R=np.eye(3), P=K, criteria=_UNDISTORT_CRITERIA
            )
        else:
            out = cv2.undistortPoints(
                pts, K, self.D, R=np.eye(3), P=K, criteria=_UNDISTORT_CRITERIA
            )
        out = out.reshape(-1, 2)
        return out[:, 0].reshape(u.shape), out[:, 1].reshape(u.shape)

    def distort(self, px: ArrayLike, py: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Ideal pixels -> raw pixels: the lens model forward, by ``cv2.projectPoints``
        (``cv2.fisheye.projectPoints`` for equidistant); the identity without distortion."""
        u, v = np.broadcast_arrays(np.asarray(px, float), np.asarray(py, float))
        if not self.distorted:
            return u.copy(), v.copy()
        x, y = self.normalize(u.ravel(), v.ravel())
        return tuple(c.reshape(u.shape) for c in self.project_rays(x, y))

    def project_rays(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Normalised rays ``(x, y, 1)`` -> raw pixels through the lens (eq (1) without it)."""
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        if not self.distorted:
            return self.project(x, y)
        pts = np.stack((x.ravel(), y.ravel(), np.ones(x.size)), axis=-1).reshape(-1, 1, 3)
        zero = np.zeros((3, 1))
        if self.distortion_model == 'equidistant':
            out, _ = cv2.fisheye.projectPoints(pts, zero, zero, self.K, self.D)
        else:
            out, _ = cv2.projectPoints(pts, zero, zero, self.K, self.D)
        out = out.reshape(-1, 2)
        return out[:, 0].reshape(x.shape), out[:, 1].reshape(x.shape)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix (a new array each time: the camera stays immutable)."""
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)

    @property
    def size(self) -> tuple[int, int] | None:
        """``(width, height)``, or None when the image size is unknown."""
        return (self.width, self.height) if self.width > 0 and self.height > 0 else None

    def project(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Eq (1): normalised ``(x, y)`` -> pixels ``(px, py)`` (scalars or arrays)."""
        return normalized_to_pixel(np.asarray(x, float), np.asarray(y, float), self.K)

    def normalize(self, px: ArrayLike, py: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Eq (1) inverted: ideal pixels ``(px, py)`` -> normalised ``(x, y)`` (K only; raw
        pixels of a distorting lens go through :meth:`undistort` first)."""
        return pixel_to_normalized(np.asarray(px, float), np.asarray(py, float), self.K)

    def pixel_offset(self, dx: ArrayLike, dy: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Pixel displacement of a normalised displacement (eq (1) is affine: ``fx dx``)."""
        return self.fx * np.asarray(dx, float), self.fy * np.asarray(dy, float)

    def contains(self, px: float, py: float, margin: float = 0.0) -> bool:
        """True when the pixel lies inside the image with ``margin`` px to spare.

        Needs the image size; raises ValueError when it is unknown.
        """
        if self.size is None:
            raise ValueError('camera image size unknown (width, height = 0)')
        return bool(margin <= px <= self.width - margin and margin <= py <= self.height - margin)

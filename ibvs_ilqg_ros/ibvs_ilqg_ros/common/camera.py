"""The pinhole camera of eq (1), built from the values of a ``sensor_msgs/CameraInfo``.

Like image_geometry's ``PinholeCameraModel`` (``fromCameraInfo``, ``fx()``, ``cx()``, ...), one
object holds the intrinsics and the image size, so every node and tool reads them from one
place instead of picking ``k[0]``, ``k[2]``, ... out of the message. Differences, on purpose:
it takes the plain values (``k``, ``width``, ``height``), not the message, so it has no ROS
import; it uses ``K`` and no distortion (the feature pixels are those of an ideal, or already
rectified, image: the simulator renders one, docs/spec.md §1); focal lengths may be negative
(the paper's are, docs/spec.md §1), only zero is refused. No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common.conventions import (
    camera_matrix,
    normalized_to_pixel,
    pixel_to_normalized,
)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics (px) and image size (px; 0 when unknown) of an ideal pinhole camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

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

    @classmethod
    def from_camera_info(cls, k: ArrayLike, width: int = 0, height: int = 0) -> PinholeCamera:
        """From ``CameraInfo.k`` (9 numbers, row-major), ``.width`` and ``.height``.

        ValueError says why the values are unusable: not 9 finite numbers, a zero focal
        length, or a matrix that is not a pinhole ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
        (skew is not modelled).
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
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], int(width), int(height))

    @classmethod
    def from_matrix(cls, K: ArrayLike, width: int = 0, height: int = 0) -> PinholeCamera:
        """From a 3x3 camera matrix (same checks as :meth:`from_camera_info`)."""
        return cls.from_camera_info(np.asarray(K, dtype=float).ravel(), width, height)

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
        """Eq (1) inverted: pixels ``(px, py)`` -> normalised ``(x, y)``."""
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

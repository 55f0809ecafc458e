"""The simulated world as one object: robot pose, ground features, camera and its images.

Stepping integrates the unicycle exactly (``geometry.integrate_unicycle``) with the command held
over the period: the base executes ``linear_gain`` and ``angular_gain`` times the command (a
wheel radius or wheel base off its calibration), then the acceleration limits; observing
renders the camera image (``render.render``) and the ground truth of the first feature
(docs/spec.md §1: ``(x, y, theta)``).
Noise comes from one seeded generator drawn in a fixed order, so a run with the same seed and
the same commands is reproducible bit for bit. No rclpy import: ``sim_node`` is a thin wrapper.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ibvs_ilqg_ros.common.conventions import normalized_to_pixel, wrap_angle
from ibvs_ilqg_ros.common.geometry import (
    Pose,
    camera_point,
    integrate_unicycle,
    odom_pose,
    paper_state,
)
from ibvs_sim_ros.core.render import ENCODINGS, render
from ibvs_sim_ros.core.robot import Limits, rate_limit


@dataclass
class Camera:
    """Intrinsics and image settings; ``disc_radius_m > 0`` draws ground discs of that size."""

    K: np.ndarray
    width: int = 640
    height: int = 480
    encoding: str = 'mono8'
    radius_px: float = 6.0
    disc_radius_m: float = 0.0
    background: int = 0
    foreground: int = 255
    noise_sigma: float = 0.0
    # CameraInfo reports fx, fy times this and cx, cy plus info_principal_offset (px) while
    # images use K: a calibration error
    info_focal_scale: float = 1.0
    info_principal_offset: tuple[float, float] = (0.0, 0.0)
    # pitched down by this (deg) about its x axis; the paper's camera is level
    pitch_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.info_focal_scale) and self.info_focal_scale > 0.0):
            raise ValueError(f'camera_info_focal_scale must be > 0, got {self.info_focal_scale}')
        if not (np.isfinite(self.pitch_deg) and abs(self.pitch_deg) < 45.0):
            raise ValueError(f'camera_pitch must be within (-45, 45) deg, got {self.pitch_deg}')
        off = self.info_principal_offset
        if len(off) != 2 or not np.all(np.isfinite(off)):
            raise ValueError(f'camera_info_principal_offset must be 2 finite values, got {off}')
        self.K = np.asarray(self.K, dtype=float)
        if self.K.shape != (3, 3) or self.K[0, 0] == 0.0 or self.K[1, 1] == 0.0:
            raise ValueError(f'K must be 3x3 with non-zero focal lengths, got {self.K.tolist()}')
        if self.encoding not in ENCODINGS:
            raise ValueError(f'encoding must be one of {ENCODINGS}, got {self.encoding!r}')

    @property
    def reported_K(self) -> np.ndarray:
        """The intrinsics the CameraInfo claims: K with fx, fy scaled by info_focal_scale and
        cx, cy moved by info_principal_offset."""
        K = self.K.copy()
        K[0, 0] *= self.info_focal_scale
        K[1, 1] *= self.info_focal_scale
        K[0, 2] += float(self.info_principal_offset[0])
        K[1, 2] += float(self.info_principal_offset[1])
        return K

    @property
    def channels(self) -> int:
        """Bytes per pixel of the encoding."""
        return 1 if self.encoding == 'mono8' else 3


def pitched(points: np.ndarray, pitch_deg: float) -> np.ndarray:
    """Level camera-frame points (n, 3) in the axes of a camera pitched down by ``pitch_deg``
    about its x axis (its z axis toward the ground)."""
    if not pitch_deg:
        return points
    phi = np.radians(pitch_deg)
    c, s = np.cos(phi), np.sin(phi)
    return np.column_stack(
        (points[:, 0], c * points[:, 1] - s * points[:, 2], s * points[:, 1] + c * points[:, 2])
    )


@dataclass
class Simulator:
    """The world state and its time step; ``features``: ground points ``(X, Z)``, shape (n, 2);
    the base moves at ``linear_gain``, ``angular_gain`` times the (clamped) command."""

    pose: Pose
    features: np.ndarray
    h: float
    camera: Camera
    limits: Limits = field(default_factory=Limits)
    seed: int = 0
    linear_gain: float = 1.0
    angular_gain: float = 1.0

    def __post_init__(self) -> None:
        self.features = np.atleast_2d(np.asarray(self.features, dtype=float))
        f = self.features
        if f.ndim != 2 or f.shape[1] not in (2, 3) or not len(f):
            raise ValueError(f'features must have shape (n, 2), got {self.features.shape}')
        if not self.h > 0.0:
            raise ValueError(f'camera height must be > 0, got {self.h}')
        self.origin = self.pose
        self.v = 0.0
        self.w = 0.0
        self.rng = np.random.default_rng(self.seed if self.seed >= 0 else None)
        self.set_gains(self.linear_gain, self.angular_gain)

    def set_gains(self, linear: float, angular: float) -> None:
        """The base's response to a command: executed speed = gain x commanded speed."""
        for name, g in (('linear_gain', linear), ('angular_gain', angular)):
            if not (np.isfinite(g) and g > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {g}')
        self.linear_gain, self.angular_gain = float(linear), float(angular)

    def step(self, v_cmd: float, w_cmd: float, dt: float) -> tuple[float, float]:
        """Advance by ``dt`` under a (limit-checked) command; returns the applied ``(v, w)``.

        The gains scale the command before the acceleration limits: ``a_max``, ``alpha_max``
        bound the change of the velocity the robot really has.
        """
        v_cmd, w_cmd = self.linear_gain * v_cmd, self.angular_gain * w_cmd
        v, w = rate_limit(v_cmd, w_cmd, self.v, self.w, self.limits, dt)
        self.pose = integrate_unicycle(self.pose, v, w, dt)
        self.v, self.w = v, w
        return v, w

    def camera_points(self) -> np.ndarray:
        """Camera-frame coordinates (n, 3) of every feature, in the (pitched) camera's axes."""
        return pitched(
            np.atleast_2d(camera_point(self.pose, self.features, self.h)), self.camera.pitch_deg
        )

    def image(self) -> np.ndarray:
        """The camera image now; draws the noise of this frame from the run's generator."""
        c = self.camera
        return render(
            self.camera_points(),
            c.K,
            width=c.width,
            height=c.height,
            radius_px=c.radius_px,
            encoding=c.encoding,
            background=c.background,
            foreground=c.foreground,
            noise_sigma=c.noise_sigma,
            rng=self.rng,
            disc_radius_m=c.disc_radius_m if c.disc_radius_m > 0.0 else None,
        )

    def ground_truth(self) -> np.ndarray | None:
        """The paper's state ``(x, y, theta)`` of the first feature, theta wrapped to
        [-pi, pi) as the controller derives it from odometry; None when it is behind. Always
        the level camera's state (the robot's pose), whatever the camera's pitch."""
        s = paper_state(self.pose, self.features[0], self.h)
        if s is None:
            return None
        s[2] = wrap_angle(s[2])
        return s

    def feature_in_image(self) -> bool:
        """Whether the first feature's centre projects inside the image."""
        xc, yc, zc = self.camera_points()[0]
        if zc <= 1e-9:
            return False
        px, py = normalized_to_pixel(xc / zc, yc / zc, self.camera.K)
        return bool(0.0 <= px <= self.camera.width - 1 and 0.0 <= py <= self.camera.height - 1)

    def odometry(self) -> tuple[float, float, float]:
        """REP 103 ``(x, y, yaw)`` in the odom frame fixed at the start pose."""
        return odom_pose(self.pose, self.origin)

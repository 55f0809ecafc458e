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

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.common.geometry import (
    Pose,
    camera_point,
    integrate_unicycle,
    odom_pose,
    paper_state,
)
from ibvs_ilqg_ros.common.markers import aruco_dictionary, square_cells
from ibvs_sim_ros.core.render import (
    ENCODINGS,
    FEATURE_TYPES,
    MARKER_ORIENTATIONS,
    SCENES,
    Lens,
    floor_texture,
    marker_texture,
    render,
    render_scene,
)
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
    # the lens (common/camera.py models; '' or zero coefficients: none)
    distortion_model: str = ''
    distortion_coeffs: tuple[float, ...] = ()
    # the scene and the feature (render.render_scene)
    scene: str = 'plain'
    feature_type: str = 'disc'
    aruco_id: int = 0
    aruco_dictionary: str = '4X4_50'
    marker_size_m: float = 0.5
    # flat on the ground, or upright (vertical, its centre on the feature) facing a camera at
    # the paper heading marker_heading (rad): its normal along that camera's optical axis
    marker_orientation: str = 'flat'
    marker_heading: float = paper_scenario.TARGET[2]
    distractors: int = 0
    occlusion: float = 0.0
    exposure_s: float = 0.0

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
        if self.scene not in SCENES:
            raise ValueError(f'scene must be one of {SCENES}, got {self.scene!r}')
        if self.feature_type not in FEATURE_TYPES:
            raise ValueError(
                f'feature_type must be one of {FEATURE_TYPES}, got {self.feature_type!r}'
            )
        if self.feature_type == 'aruco':
            aruco_dictionary(self.aruco_dictionary)  # ValueError naming it
        if self.marker_orientation not in MARKER_ORIENTATIONS:
            raise ValueError(
                f'marker_orientation must be one of {MARKER_ORIENTATIONS}, '
                f'got {self.marker_orientation!r}'
            )
        if not np.isfinite(self.marker_heading):
            raise ValueError(f'marker_heading must be finite, got {self.marker_heading}')
        self.model = PinholeCamera(
            float(self.K[0, 0]),
            float(self.K[1, 1]),
            float(self.K[0, 2]),
            float(self.K[1, 2]),
            int(self.width),
            int(self.height),
            self.distortion_model,
            tuple(self.distortion_coeffs),
        )

    @property
    def simple(self) -> bool:
        """The plain scene of one disc through an ideal lens (``render.render``'s fast path)."""
        return (
            self.scene == 'plain'
            and self.feature_type == 'disc'
            and not self.model.distorted
            and not self.distractors
            and not self.occlusion
        )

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
        # the scene's own generator, so the noise stream is the same with or without clutter
        layout = np.random.default_rng([self.seed, 1] if self.seed >= 0 else None)
        self.distractors = distractor_points(self.features[0, :2], self.camera.distractors, layout)
        c = self.camera
        self._lens = Lens(c.model) if c.model.distorted else None
        self._texture = (
            floor_texture(int(layout.integers(2**31))) if c.scene == 'cluttered' else None
        )
        self._marker_tex = (
            marker_texture(c.aruco_dictionary, c.aruco_id) if c.feature_type == 'aruco' else None
        )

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

    def marker_half_m(self) -> float:
        """Half the side (m) of the marker's printed square (its quiet zone of a cell included)."""
        c = self.camera
        cells = square_cells(c.aruco_dictionary)
        return 0.5 * c.marker_size_m * (cells + 2) / cells

    def floor_drop_m(self) -> float:
        """How far (m) the floor is below the feature plane: an upright marker stands on the
        floor, so its lower edge is there (its centre, the feature, stays ``h`` below the
        camera); zero for a disc or a flat marker, which lie on it."""
        c = self.camera
        if c.feature_type == 'aruco' and c.marker_orientation == 'upright':
            return self.marker_half_m()
        return 0.0

    def marker_corners(self, pose: Pose | None = None) -> np.ndarray:
        """Camera-frame corners (4, 3) of the marker's printed square (quiet zone included),
        centred on the first feature, in the texture's corner order, in the (pitched) camera's
        axes. Flat: on the ground, its edges along world X and Z; upright: vertical, its
        normal along the optical axis of a camera at heading ``marker_heading`` (which sees it
        face-on, its top edge up)."""
        c = self.camera
        half = self.marker_half_m()
        X, Z = self.features[0, :2]
        if c.marker_orientation == 'upright':
            # that camera's x axis on the ground (geometry.py): (cos, -sin) of its heading
            ax, az = half * np.cos(c.marker_heading), -half * np.sin(c.marker_heading)
            world = np.array(
                [
                    [X - ax, Z - az, half],
                    [X + ax, Z + az, half],
                    [X + ax, Z + az, -half],
                    [X - ax, Z - az, -half],
                ]
            )
        else:
            world = np.array(
                [
                    [X - half, Z + half],
                    [X + half, Z + half],
                    [X + half, Z - half],
                    [X - half, Z - half],
                ]
            )
        return pitched(np.atleast_2d(camera_point(pose or self.pose, world, self.h)), c.pitch_deg)

    def _blur_px(self) -> tuple[float, float]:
        """Image displacement of the first feature over the exposure (the robot's motion)."""
        e = self.camera.exposure_s
        if e <= 0.0 or (self.v == 0.0 and self.w == 0.0):
            return 0.0, 0.0
        a = integrate_unicycle(self.pose, self.v, self.w, -0.5 * e)
        b = integrate_unicycle(self.pose, self.v, self.w, 0.5 * e)
        pa = camera_point(a, self.features[0], self.h)
        pb = camera_point(b, self.features[0], self.h)
        if pa[2] <= 1e-6 or pb[2] <= 1e-6:
            return 0.0, 0.0
        K = self.camera.K
        return (
            float(K[0, 0] * (pb[0] / pb[2] - pa[0] / pa[2])),
            float(K[1, 1] * (pb[1] / pb[2] - pa[1] / pa[2])),
        )

    def image(self) -> np.ndarray:
        """The camera image now; draws the noise of this frame from the run's generator."""
        c = self.camera
        if not c.simple:
            floor = self.h + self.floor_drop_m()  # the camera above the floor
            return render_scene(
                c,
                c.model,
                self._lens,
                self.pose,
                floor,
                self.camera_points()[:1],
                np.atleast_2d(camera_point(self.pose, self.distractors, floor))
                if len(self.distractors)
                else np.zeros((0, 3)),
                self.marker_corners() if c.feature_type == 'aruco' else None,
                self._blur_px(),
                self.rng,
                self._texture,
                self._marker_tex,
            )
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

    def feature_pixel(self) -> tuple[float, float] | None:
        """The raw image pixel of the first feature (through the lens); None behind."""
        xc, yc, zc = self.camera_points()[0]
        if zc <= 1e-9:
            return None
        px, py = self.camera.model.project_rays(xc / zc, yc / zc)
        return float(px), float(py)

    def feature_in_image(self) -> bool:
        """Whether the first feature's centre projects inside the (raw) image."""
        p = self.feature_pixel()
        if p is None:
            return False
        px, py = p
        return bool(0.0 <= px <= self.camera.width - 1 and 0.0 <= py <= self.camera.height - 1)

    def odometry(self) -> tuple[float, float, float]:
        """REP 103 ``(x, y, yaw)`` in the odom frame fixed at the start pose."""
        return odom_pose(self.pose, self.origin)


# Distractors: at least this far (m) across the robot's start heading from the feature, so a
# distractor and the feature never share the pixel of a ground point seen from afar.
DISTRACTOR_MIN_GAP_M = 0.6
DISTRACTOR_SPREAD_M = 2.5


def distractor_points(feature: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` seeded ground points ``(X, Z)`` around the feature, each at least
    DISTRACTOR_MIN_GAP_M from it in X and from one another."""
    out: list[np.ndarray] = []
    tries = 0
    while len(out) < n and tries < 10000:
        tries += 1
        p = feature + rng.uniform(-DISTRACTOR_SPREAD_M, DISTRACTOR_SPREAD_M, 2)
        if abs(p[0] - feature[0]) < DISTRACTOR_MIN_GAP_M:
            continue
        if any(np.hypot(*(p - q)) < DISTRACTOR_MIN_GAP_M for q in out):
            continue
        out.append(p)
    return np.array(out).reshape(-1, 2)

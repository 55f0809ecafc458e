"""The contract between the nodes, in one place: topic names, frames and sign conventions.

``msg_conventions.md`` at the repository root documents the same facts for people; this
module is the only place in code that states them (docs/spec.md §1 and §7). No rclpy import:
the ROS-free core, the scripts and the nodes all use it.
"""

from __future__ import annotations

import math

import numpy as np

# Topics (relative names, so a namespace or remapping moves them all).
CMD_VEL = 'cmd_vel'
IMAGE = 'camera/image_raw'
CAMERA_INFO = 'camera/camera_info'
ODOM = 'odom'
FEATURE = 'feature'
FEATURE_NORMALIZED = 'feature/normalized'
FEATURE_DEBUG_IMAGE = 'feature/debug_image'
GROUND_TRUTH = 'sim/ground_truth'
PREDICTED_PATH = 'ibvs/predicted_path'
ERROR = 'ibvs/error'
DIAGNOSTICS = '/diagnostics'
CLOCK = '/clock'

# Frames.
ODOM_FRAME = 'odom'
BASE_FRAME = 'base_link'
CAMERA_FRAME = 'camera_optical_frame'

# Field order of the Float64MultiArray on ERROR (see msg_conventions.md).
ERROR_FIELDS = (
    'stamp_s',
    'ex',
    'ey',
    'etheta',
    'ex_px',
    'ey_px',
    'solve_ms',
    'cost',
    'iterations',
)


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def twist_from_u(v: float, w: float) -> tuple[float, float]:
    """Paper input (v, w) -> (Twist.linear.x, Twist.angular.z); docs/spec.md §7: angular.z = -w."""
    return float(v), float(-w)


def u_from_twist(linear_x: float, angular_z: float) -> tuple[float, float]:
    """(Twist.linear.x, Twist.angular.z) -> paper input (v, w)."""
    return float(linear_x), float(-angular_z)


def theta_from_yaw(yaw: float, yaw0: float = 0.0) -> float:
    """Paper heading from an odometry yaw (REP 103, CCW positive): theta = -(yaw - yaw0)."""
    return wrap_angle(-(yaw - yaw0))


def yaw_from_theta(theta: float, yaw0: float = 0.0) -> float:
    """Odometry yaw for a paper heading, the inverse of :func:`theta_from_yaw`."""
    return wrap_angle(yaw0 - theta)


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rotation about z) of a unit quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation by yaw about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 camera matrix K; focal lengths may be negative (the paper's are, docs/spec.md §1)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_to_normalized(px: float, py: float, K: np.ndarray) -> tuple[float, float]:
    """Eq (1) inverted: x = (px - p0x) / fx, y = (py - p0y) / fy."""
    return (px - K[0, 2]) / K[0, 0], (py - K[1, 2]) / K[1, 1]


def normalized_to_pixel(x: float, y: float, K: np.ndarray) -> tuple[float, float]:
    """Eq (1): px = p0x + fx x, py = p0y + fy y."""
    return K[0, 2] + K[0, 0] * x, K[1, 2] + K[1, 1] * y

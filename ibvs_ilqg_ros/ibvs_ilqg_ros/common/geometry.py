"""The geometry of the scenario: a unicycle on the ground plane and a forward camera above it.

The controller's closed-loop tools (exact-arc prediction, evaluation) and the simulator both
build on it, so it lives in the controller package, which the simulator depends on.

World frame (docs/spec.md §6): ground-plane coordinates ``(X, Z)``, X to the right and Z forward of
the paper's ``theta = 0`` heading; the camera's y axis points down, so a ground point lies ``h``
below the camera. The robot pose is ``(X, Z, theta)`` with theta the paper's heading
(positive turns clockwise seen from above, docs/spec.md §2): the camera looks along
``(sin theta, cos theta)`` and its x axis points along ``(cos theta, -sin theta)``.
No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pose:
    """Robot pose on the ground plane: position (m) and the paper's heading theta (rad)."""

    X: float
    Z: float
    theta: float


def camera_point(pose: Pose, point: np.ndarray, h: float) -> np.ndarray:
    """Camera-frame coordinates (xc, yc, zc) of world point(s) ``(X, Z)`` or ``(X, Z, height)``.

    ``point`` has shape (2,), (3,), (n, 2) or (n, 3); the optional third column is the point's
    height above the ground. Returns shape (3,) or (n, 3).
    """
    p = np.atleast_2d(np.asarray(point, dtype=float))
    height = p[:, 2] if p.shape[1] > 2 else np.zeros(len(p))
    dX, dZ = p[:, 0] - pose.X, p[:, 1] - pose.Z
    s, c = math.sin(pose.theta), math.cos(pose.theta)
    out = np.column_stack((c * dX - s * dZ, h - height, s * dX + c * dZ))
    return out[0] if np.ndim(point) == 1 else out


def paper_state(pose: Pose, feature: np.ndarray, h: float) -> np.ndarray | None:
    """The paper's state (x, y, theta) of a ground feature, or None when it is behind the camera."""
    xc, yc, zc = camera_point(pose, feature, h)
    if zc <= 1e-9:
        return None
    return np.array([xc / zc, yc / zc, pose.theta])


def pose_from_paper_state(state: np.ndarray, feature: np.ndarray, h: float) -> Pose:
    """The robot pose that sees the ground feature at normalised (x, y) with heading theta."""
    x, y, theta = (float(v) for v in state)
    if not (y > 0.0 and math.isfinite(x) and math.isfinite(theta)):
        raise ValueError(f'paper state needs finite x, theta and y > 0, got {tuple(state)}')
    zc = h / y
    xc = x * zc
    s, c = math.sin(theta), math.cos(theta)
    X = float(feature[0]) - (c * xc + s * zc)
    Z = float(feature[1]) - (-s * xc + c * zc)
    return Pose(X, Z, theta)


def integrate_unicycle(pose: Pose, v: float, w: float, dt: float) -> Pose:
    """Exact motion over dt at constant (v, w): a straight line or a circular arc.

    ``theta_dot = w``, ``(X_dot, Z_dot) = v (sin theta, cos theta)``.
    """
    th0 = pose.theta
    th1 = th0 + w * dt
    if abs(w * dt) < 1e-9:
        # second-order series of the arc, exact to rounding for tiny turns
        thm = th0 + 0.5 * w * dt
        return Pose(pose.X + v * dt * math.sin(thm), pose.Z + v * dt * math.cos(thm), th1)
    return Pose(
        pose.X + v / w * (math.cos(th0) - math.cos(th1)),
        pose.Z + v / w * (math.sin(th1) - math.sin(th0)),
        th1,
    )


def odom_pose(pose: Pose, origin: Pose) -> tuple[float, float, float]:
    """REP 103 odometry (x forward, y left, yaw CCW) of ``pose`` in a frame fixed at ``origin``.

    The odom frame's x axis is the world's +Z (the paper's theta = 0) and its origin the
    robot's start position, so yaw = -theta and the controller's yaw_0 is 0.
    """
    return pose.Z - origin.Z, -(pose.X - origin.X), -pose.theta


def pitched_from_level(x: np.ndarray, y: np.ndarray, pitch: float):
    """The normalised image point ``(x, y)`` of a level camera seen by the same camera pitched
    down by ``pitch`` (rad) about its x axis; ``z <= 0`` (behind it) gives non-finite values.
    Arrays broadcast; returns ``(x', y')``."""
    c, s = np.cos(pitch), np.sin(pitch)
    z = s * np.asarray(y, dtype=float) + c
    with np.errstate(divide='ignore', invalid='ignore'):
        zz = np.where(z > 1e-9, z, np.nan)
        return np.asarray(x, dtype=float) / zz, (c * np.asarray(y, dtype=float) - s) / zz


def level_from_pitched(x: np.ndarray, y: np.ndarray, pitch: float):
    """The inverse of :func:`pitched_from_level`: a pitched camera's normalised point as the
    level camera at the same place would see it (the ray rotated back up by ``pitch``)."""
    c, s = np.cos(pitch), np.sin(pitch)
    z = c - s * np.asarray(y, dtype=float)
    with np.errstate(divide='ignore', invalid='ignore'):
        zz = np.where(z > 1e-9, z, np.nan)
        return np.asarray(x, dtype=float) / zz, (c * np.asarray(y, dtype=float) + s) / zz

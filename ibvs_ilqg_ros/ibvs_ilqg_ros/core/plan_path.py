"""The plan as robot poses in the odometry frame, for ``ibvs/predicted_path``.

The iLQG plan lives in image space (docs/spec.md §2): its predicted states say where the feature
will be, not where the robot goes. RViz and Foxglove show robot poses, so the planned inputs are
integrated from the current odometry pose as the robot would move: exact unicycle arcs at
constant ``(v, w)`` over each period ``T``, in REP 103 (x forward, y left, yaw CCW), with the
paper's ``w`` turned into ``Twist.angular.z`` by ``conventions.twist_from_u``. No rclpy import.
"""

from __future__ import annotations

import math

import numpy as np

from ibvs_ilqg_ros.common.conventions import twist_from_u, wrap_angle


def arc(x: float, y: float, yaw: float, vx: float, wz: float, dt: float) -> tuple[float, ...]:
    """Pose after ``dt`` at constant body velocity (linear.x = vx, angular.z = wz)."""
    yaw1 = yaw + wz * dt
    if abs(wz * dt) < 1e-9:
        mid = yaw + 0.5 * wz * dt  # the arc's chord direction; exact to rounding here
        return x + vx * dt * math.cos(mid), y + vx * dt * math.sin(mid), wrap_angle(yaw1)
    return (
        x + vx / wz * (math.sin(yaw1) - math.sin(yaw)),
        y - vx / wz * (math.cos(yaw1) - math.cos(yaw)),
        wrap_angle(yaw1),
    )


def plan_poses(x: float, y: float, yaw: float, inputs: np.ndarray, T: float) -> np.ndarray:
    """(N+1, 3) odometry poses (x, y, yaw): the current one, then one per planned input (v, w)."""
    out = np.empty((len(inputs) + 1, 3))
    out[0] = x, y, yaw
    for k, (v, w) in enumerate(np.asarray(inputs, dtype=float)):
        vx, wz = twist_from_u(v, w)
        out[k + 1] = arc(*out[k], vx, wz, T)
    return out

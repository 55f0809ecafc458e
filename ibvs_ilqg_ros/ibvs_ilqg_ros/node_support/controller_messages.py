"""The controller's outgoing messages, built from plain values (``nodes/controller_node.py``).

cmd_vel as ``Twist`` or ``TwistStamped``, the plan as a ``nav_msgs/Path`` in the odometry frame
(``core/plan_path.py``), the error array of ``msg_conventions.md`` (``conventions.ERROR_FIELDS``).
"""

from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Path
from rclpy.time import Time
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.core.plan_path import plan_poses


def twist(u: np.ndarray) -> Twist:
    """The paper's input ``u = (v, w)`` as a ROS twist (signs: ``common/conventions.py``)."""
    msg = Twist()
    msg.linear.x, msg.angular.z = conventions.twist_from_u(u[0], u[1])
    return msg


def twist_stamped(u: np.ndarray, stamp: Time) -> TwistStamped:
    """``twist(u)`` stamped (the image it answers) in the base frame."""
    msg = TwistStamped(twist=twist(u))
    msg.header.stamp = stamp.to_msg()
    msg.header.frame_id = conventions.BASE_FRAME
    return msg


def plan_path(
    stamp_ns: int, x: float, y: float, yaw: float, frame: str, inputs: np.ndarray, T: float
) -> Path | None:
    """The plan's poses from the odometry pose ``(x, y, yaw)``; None when not finite."""
    poses = plan_poses(x, y, yaw, inputs, T)
    if not np.all(np.isfinite(poses)):
        return None
    msg = Path()
    msg.header.stamp = Time(nanoseconds=stamp_ns).to_msg()
    msg.header.frame_id = frame
    for k, (px, py, pyaw) in enumerate(poses):
        p = PoseStamped()
        p.header.stamp = Time(nanoseconds=stamp_ns + round(k * T * 1e9)).to_msg()
        p.header.frame_id = frame
        p.pose.position.x, p.pose.position.y = float(px), float(py)
        qx, qy, qz, qw = conventions.quaternion_from_yaw(float(pyaw))
        o = p.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        msg.poses.append(p)
    return msg


def error_array(
    stamp: float, e: np.ndarray, e_px: np.ndarray, solve_ms: float, cost: float, iterations: int
) -> Float64MultiArray | None:
    """The error topic's row (``conventions.ERROR_FIELDS``); None when a value is not finite."""
    data = [stamp, *e, *e_px, solve_ms, cost, float(iterations)]
    if not all(math.isfinite(v) for v in data):
        return None
    msg = Float64MultiArray()
    n = len(conventions.ERROR_FIELDS)
    msg.layout.dim = [
        MultiArrayDimension(label=','.join(conventions.ERROR_FIELDS), size=n, stride=n)
    ]
    msg.data = [float(v) for v in data]
    return msg

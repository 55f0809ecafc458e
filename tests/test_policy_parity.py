"""The node runs the policy the ROS-free loop runs: same measurements, same commands.

controller_node in-process (simulated time from a test /clock) and ``core.policy.ControlPolicy``
are fed the same sequence of measurements, with a failed solve among them and one image
delivered twice (as the lock-step start gate republishes step 0); every command must agree.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.feature_filter import FEATURE
from ibvs_ilqg_ros.core.policy import FALLBACK_PLAN, ControlPolicy
from ibvs_ilqg_ros.node_support.ros_params import load_defaults
from ibvs_ilqg_ros.nodes.controller_node import (
    ControllerNode,
    build_config,
    parameter_values,
    policy_settings,
)

K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)
START = (-0.242198, 0.276881, -0.325766)  # a start whose first plan once depended on timing
STEPS = 8
FAIL_AT = 4  # this step's solve fails in both
REPEAT_AT = 0  # this step's image arrives twice


def failing(solve, calls: dict):
    def wrapped(state, *args):
        calls['n'] += 1
        res = solve(state, *args)
        if calls['n'] == FAIL_AT + 1:
            res.success = False
            res.message = 'forced failure (test)'
        return res

    return wrapped


@pytest.mark.parametrize(
    'overrides',
    [
        {'filter_gain': [0.3, 0.3, 0.3]},
        {'filter_gain': [1.0, 1.0, 1.0], 'actuation_delay': 0.15, 'a_max': 1.0, 'alpha_max': 2.0},
    ],
    ids=['filter', 'delay+accel'],
)
def test_node_and_policy_give_the_same_commands(rclpy_context, overrides):
    ctx = rclpy_context
    # a wall-time budget would make both answers depend on the machine's load: iterations only
    overrides = {**overrides, 'step_time_budget': 0.0}
    params = [Parameter('use_sim_time', value=True)]
    # the reference solve below runs between two images: on a loaded machine it may take
    # longer than the node's wall-time input timeouts, which are not what this test compares
    params += [Parameter('feature_timeout', value=60.0), Parameter('odom_timeout', value=60.0)]
    params += [Parameter(k, value=v) for k, v in overrides.items()]
    node = ControllerNode(context=ctx, parameter_overrides=params)
    io = rclpy.create_node('parity_io', context=ctx)
    clock_pub = io.create_publisher(Clock, conventions.CLOCK, 10)
    info_pub = io.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
    odom_pub = io.create_publisher(Odometry, conventions.ODOM, 10)
    feature_pub = io.create_publisher(PointStamped, conventions.FEATURE, 10)
    cmds: list[Twist] = []
    io.create_subscription(Twist, conventions.CMD_VEL, cmds.append, 100)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(io)

    def spin_until(done, timeout: float = 20.0) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.005)
        return done()

    # the ROS-free side: the same configuration as the node's parameters give
    defaults = load_defaults('ibvs_ilqg_ros', 'controller.yaml', 'controller_node')
    values = parameter_values(defaults, overrides)
    config = build_config(values, PinholeCamera(-542.5, -542.5, 320.0, 240.0, 640, 480))
    policy = ControlPolicy(config, policy_settings(values))  # the MPC the node would pick
    node_calls, ref_calls = {'n': 0}, {'n': 0}
    node.policy.controller.solve = failing(node.policy.controller.solve, node_calls)
    policy.controller.solve = failing(policy.controller.solve, ref_calls)
    try:
        info = CameraInfo()
        info.width, info.height = 640, 480
        info.k = [float(v) for v in K.ravel()]
        ns = 1_000_000_000
        clock_pub.publish(Clock(clock=rclpy.time.Time(nanoseconds=ns).to_msg()))
        info_pub.publish(info)
        assert spin_until(lambda: node._camera is not None)
        pose = pose_from_paper_state(np.array(START), FEATURE, 1.0)
        statuses = []
        for k in range(STEPS):
            ns = 1_000_000_000 + k * 150_000_000
            stamp = rclpy.time.Time(nanoseconds=ns).to_msg()
            clock_pub.publish(Clock(clock=stamp))
            assert spin_until(lambda ns=ns: node.get_clock().now().nanoseconds == ns)
            s = paper_state(pose, FEATURE, 1.0)
            px, py = conventions.normalized_to_pixel(s[0], s[1], K)
            x, y = conventions.pixel_to_normalized(px, py, K)
            yaw = conventions.yaw_from_theta(s[2])
            theta = conventions.theta_from_yaw(yaw, 0.0)
            for _ in range(2 if k == REPEAT_AT else 1):
                n = len(cmds)
                odom = Odometry()
                odom.header.stamp = stamp
                q = odom.pose.pose.orientation
                q.x, q.y, q.z, q.w = conventions.quaternion_from_yaw(yaw)
                odom_pub.publish(odom)
                feature = PointStamped()
                feature.header.stamp = stamp
                feature.point.x, feature.point.y = px, py
                feature_pub.publish(feature)
                assert spin_until(lambda n=n: len(cmds) > n), f'step {k}: no cmd_vel'
                out = policy.step(np.array([x, y, theta]), ns * 1e-9, ns * 1e-9)
                statuses.append(out.status)
                got = np.array(conventions.u_from_twist(cmds[-1].linear.x, cmds[-1].angular.z))
                np.testing.assert_allclose(got, out.u, atol=1e-9, err_msg=f'step {k}')
            pose = integrate_unicycle(pose, float(out.u[0]), float(out.u[1]), 0.15)
        assert statuses[FAIL_AT + 1] == FALLBACK_PLAN, statuses  # +1: the repeated image
        assert type(node.policy.controller) is type(policy.controller)
        assert node_calls['n'] == ref_calls['n'] == STEPS, 'one solve per new measurement'
        assert not math.isnan(float(cmds[-1].linear.x))
    finally:
        ex.remove_node(node)
        ex.remove_node(io)
        node.destroy_node()
        io.destroy_node()
        ex.shutdown()

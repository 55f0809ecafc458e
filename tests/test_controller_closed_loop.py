"""sim_node + perception_node + controller_node in one executor, simulated time, lock-step.

The loop through rendered images must do what the ROS-free loop (the core's MpcController on the
exact unicycle, the same world geometry) does: one command per image, every command bounded,
and the same states within the perception's sub-pixel error. The comparison uses paper mode
(the paper's cost) with box constraints: the paper's dual scheme (its mode's default) turns a
0.001 px difference in the measured feature into 100 px within 25 steps, which would test that
sensitivity, not the node.
Only the first steps are compared: the paper's cost later drives the feature out of the image
(docs/spec.md §6), where a camera loses it; the controller then holds (tested below).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy
import ros_harness
from geometry_msgs.msg import PointStamped, Twist
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.policy import ControlPolicy
from ibvs_ilqg_ros.node_support.ros_params import load_defaults
from ibvs_ilqg_ros.nodes.controller_node import (
    ControllerNode,
    build_config,
    parameter_values,
    policy_settings,
)
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.nodes.sim_node import SimNode

pytestmark = pytest.mark.slow  # long closed loops of the three nodes

START = paper_scenario.START
TARGET = paper_scenario.TARGET
FX = -542.5
STEPS = 45
COMPARED = {'mode': 'paper', 'constraints': 'box'}  # the paper's cost, box inputs


def reference(steps: int, overrides: dict) -> np.ndarray:
    """States (x, y, theta) of the ROS-free loop: exact feature measurement, exact arcs.

    The deployed policy (core/policy.py) with the node's configuration: the node's own
    build_config and policy_settings.
    """
    defaults = load_defaults('ibvs_ilqg_ros', 'controller.yaml', 'controller_node')
    values = parameter_values(defaults, overrides)
    camera = PinholeCamera(FX, FX, 320.0, 240.0, 640, 480)
    policy = ControlPolicy(build_config(values, camera), policy_settings(values))  # as the node
    cfg = policy.config
    feature = np.zeros(2)
    pose = pose_from_paper_state(np.array(START), feature, cfg.h)
    states = []
    for k in range(steps):
        s = paper_state(pose, feature, cfg.h)
        states.append(s)
        u = policy.step(s, 1.0 + k * cfg.T).u
        pose = integrate_unicycle(pose, float(u[0]), float(u[1]), cfg.T)
    return np.array(states)


class Loop(ros_harness.Rig):
    """The three nodes and a recorder in one SingleThreadedExecutor."""

    def __init__(
        self, ctx, lockstep_timeout: float, controller: dict | None = None, sim: dict | None = None
    ) -> None:
        sim_time = Parameter('use_sim_time', value=True)
        self.sim = SimNode(
            context=ctx,
            parameter_overrides=[
                Parameter('mode', value='lockstep'),
                Parameter('lockstep_timeout', value=lockstep_timeout),
                *(Parameter(k, value=v) for k, v in (sim or {}).items()),
            ],
        )
        self.perception = PerceptionNode(context=ctx, parameter_overrides=[sim_time])
        # a generous odometry wait: a loaded machine must not change which odometry is used
        self.controller = ControllerNode(
            context=ctx,
            parameter_overrides=[
                sim_time,
                Parameter('sync_timeout', value=1.0),
                *(Parameter(k, value=v) for k, v in (controller or {}).items()),
            ],
        )
        self.io = rclpy.create_node('closed_loop_io', context=ctx)
        self.cmds: list[Twist] = []
        self.truth: list[PointStamped] = []
        self.features: list[PointStamped] = []
        self.errors: list[Float64MultiArray] = []
        self.io.create_subscription(Float64MultiArray, conventions.ERROR, self.errors.append, 100)
        self.io.create_subscription(Twist, conventions.CMD_VEL, self.cmds.append, 100)
        self.io.create_subscription(PointStamped, conventions.GROUND_TRUTH, self.truth.append, 100)
        self.io.create_subscription(PointStamped, conventions.FEATURE, self.features.append, 100)
        super().__init__(ctx, self.sim, self.perception, self.controller, self.io)

    def spin_until(self, done, timeout: float = 60.0) -> bool:
        return super().spin_until(done, timeout, period=0.01)


def assert_bounded(cmds: list[Twist]) -> None:
    for c in cmds:
        assert math.isfinite(c.linear.x) and math.isfinite(c.angular.z)
        assert abs(c.linear.x) <= 1.0 and abs(c.angular.z) <= 1.0


def test_lockstep_closed_loop_matches_the_core_loop(rclpy_context):
    loop = Loop(rclpy_context, lockstep_timeout=10.0, controller=COMPARED)
    try:
        assert loop.spin_until(lambda: len(loop.cmds) >= STEPS), f'{len(loop.cmds)} commands'
        counts = dict(loop.sim.counts)
        misses = loop.controller.sync_misses
    finally:
        loop.close()
    assert counts['lockstep_timeouts'] == 0, 'every image was answered by a command'
    assert misses == 0, 'each feature was answered with the odometry of its own step'
    assert_bounded(loop.cmds)
    # truth k is the state that the k-th command answered (one stamp per step)
    ros = np.array([[m.point.x, m.point.y, m.point.z] for m in loop.truth[:STEPS]])
    ref = reference(STEPS, COMPARED)
    err_px = np.abs(ros[:, :2] - ref[:, :2]) * abs(FX)
    err_deg = np.degrees(np.abs(ros[:, 2] - ref[:, 2]))
    assert err_px.max() < 0.5, f'image-plane tracks differ by {err_px.max():.3f} px'
    assert err_deg.max() < 0.05, f'headings differ by {err_deg.max():.4f} deg'
    assert ros[-1, 1] > ros[0, 1] + 0.08, 'the robot approached the feature (y grows)'


def test_robust_mode_reaches_the_paper_target_in_view(rclpy_context):
    """Robust mode, processes in lock-step: the paper's start to its target, always in view."""
    steps, robust = 120, {'mode': 'robust'}
    loop = Loop(rclpy_context, lockstep_timeout=10.0, controller=robust)
    try:
        assert loop.spin_until(lambda: len(loop.cmds) >= steps), f'{len(loop.cmds)} commands'
        counts = dict(loop.sim.counts)
        misses = loop.controller.sync_misses
        at_goal = loop.controller.policy.goal.at_goal
    finally:
        loop.close()
    assert counts['lockstep_timeouts'] == 0 and misses == 0
    assert_bounded(loop.cmds)
    ros = np.array([[m.point.x, m.point.y, m.point.z] for m in loop.truth[:steps]])
    px = 320.0 + FX * ros[:, 0]
    py = 240.0 + FX * ros[:, 1]
    assert np.all((px >= 0) & (px <= 640) & (py >= 0) & (py <= 480)), 'feature left the image'
    e = ros[-1] - np.array(TARGET)
    err_px, err_deg = math.hypot(FX * e[0], FX * e[1]), math.degrees(abs(e[2]))
    assert at_goal and err_px < 1.0 and err_deg < 0.5, (err_px, err_deg)
    ref = reference(steps, robust)
    diff = np.abs(ros[:, :2] - ref[:, :2]).max() * abs(FX)
    e_ref = ref[-1] - np.array(TARGET)
    assert diff < 2.0, f'the ROS loop and the core loop differ by {diff:.3f} px'
    assert math.hypot(FX * e_ref[0], FX * e_ref[1]) < 1.0


def test_robust_mode_holds_still_at_the_goal_with_image_noise(rclpy_context):
    """Pixel noise on the images: the feature filter (default gain 0.1) and the goal hysteresis
    stop the robot instead of jittering; the filtered error the node uses varies less than the
    measured feature."""
    steps = 200
    loop = Loop(
        rclpy_context,
        lockstep_timeout=10.0,
        controller={'mode': 'robust'},
        sim={'noise_sigma': 10.0, 'seed': 3},
    )
    try:
        assert loop.spin_until(lambda: len(loop.cmds) >= steps), f'{len(loop.cmds)} commands'
        at_goal = loop.controller.policy.goal.at_goal
    finally:
        loop.close()
    assert_bounded(loop.cmds)
    assert at_goal
    assert all(c.linear.x == 0.0 and c.angular.z == 0.0 for c in loop.cmds[-50:]), 'holds still'
    e = np.array([[m.point.x, m.point.y, m.point.z] for m in loop.truth[-50:]]) - TARGET
    assert np.max(np.hypot(FX * e[:, 0], FX * e[:, 1])) < 1.0
    assert np.max(np.degrees(np.abs(e[:, 2]))) < 0.5
    # standing still: the measured feature varies by the perception's noise, the filtered
    # error (ibvs/error px columns) by a fraction of it
    measured = np.array([[m.point.x, m.point.y] for m in loop.features[-50:]])
    used = np.array([m.data[4:6] for m in loop.errors[-50:]])
    assert np.all(np.std(measured, axis=0) > 0.0), 'the noise reaches the measured feature'
    ratio = np.std(used, axis=0) / np.std(measured, axis=0)
    assert np.all(ratio < 0.6), ratio


def test_lost_feature_stops_the_robot_and_the_loop_recovers(rclpy_context):
    """Perception stops finding the feature: each missing frame is a step of its own (the
    plan from the estimate, then, once the feature counts as lost, zero: the lock-step
    simulator is answered), then recovery."""
    loop = Loop(rclpy_context, lockstep_timeout=0.1, controller={'feature_timeout': 1.0})
    try:
        assert loop.spin_until(lambda: len(loop.cmds) >= 5)
        assert loop.cmds[-1].linear.x > 0.0
        res = loop.perception.set_parameters([Parameter('min_area', value=30000.0)])
        assert res[0].successful, res[0].reason
        steps = loop.sim.counts['steps']
        # a feature and its command may be in flight: two steps later the second came from
        # the lock-step timeout, with no feature (0.3 s of sim time: not yet lost)
        loop.spin_until(lambda: loop.sim.counts['steps'] >= steps + 2)
        loop.spin_for(0.05)
        n_features, n_cmds = len(loop.features), len(loop.cmds)
        # feature_timeout (1 s of sim time) is 6.7 steps of 0.15 s; wait well past it
        assert loop.spin_until(lambda: loop.sim.counts['steps'] >= steps + 14, 30.0)
        assert len(loop.features) == n_features, 'perception found nothing'
        after = [(c.linear.x, c.angular.z) for c in loop.cmds[n_cmds:]]
        first_zero = after.index((0.0, 0.0))  # dead reckoning at most until feature_timeout
        assert first_zero <= 7, after
        assert all(u == (0.0, 0.0) for u in after[first_zero:]), 'zero once lost'
        assert loop.controller._hold.reason == 'feature stale (lost)'
        loop.perception.set_parameters([Parameter('min_area', value=20.0)])
        n_cmds = len(loop.cmds)
        assert loop.spin_until(lambda: len(loop.cmds) >= n_cmds + 3, 30.0)
        assert loop.controller._hold.reason is None, 'controlling again'
        assert any(c.linear.x != 0.0 for c in loop.cmds[n_cmds:])
        assert_bounded(loop.cmds)
    finally:
        loop.close()

"""In lock-step the controller answers every feature, also at the goal while it keeps regulating
(``stop_at_goal: false``): the simulator never waits out ``lockstep_timeout``.

The three nodes in one process, on simulated time as in the demo, the robot started at the
goal with seeded image noise so that every step solves a (small) problem.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import ros_harness
from geometry_msgs.msg import PointStamped, Twist
from rclpy.node import Node
from rclpy.parameter import Parameter
from test_controller_node import START, Rig, u_of

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.nodes.controller_node import ControllerNode
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.nodes.sim_node import SimNode

TARGET = (0.0, 0.35, math.pi / 4)  # the controller's default target (config/controller.yaml)
STEPS = 40


def test_every_feature_is_answered_at_the_goal_while_regulating(rclpy_context):
    sim_time = Parameter('use_sim_time', value=True)
    sim = SimNode(
        context=rclpy_context,
        parameter_overrides=[
            sim_time,
            Parameter('mode', value='lockstep'),
            Parameter('lockstep_timeout', value=1.0),
            Parameter('initial_state', value=list(TARGET)),
            Parameter('noise_sigma', value=4.0),
            Parameter('seed', value=3),
        ],
    )
    perception = PerceptionNode(context=rclpy_context, parameter_overrides=[sim_time])
    controller = ControllerNode(
        context=rclpy_context,
        parameter_overrides=[
            sim_time,
            Parameter('stop_at_goal', value=False),
            Parameter('sync_timeout', value=1.0),
        ],
    )
    io = Node('answers_probe', context=rclpy_context)
    features: list[int] = []
    cmds: list[Twist] = []
    io.create_subscription(
        PointStamped,
        conventions.FEATURE,
        lambda m: features.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec),
        100,
    )
    io.create_subscription(Twist, conventions.CMD_VEL, cmds.append, 100)
    rig = ros_harness.Rig(rclpy_context, sim, perception, controller, io)
    try:
        rig.spin_until(lambda: sim.counts['steps'] >= STEPS, 30.0, period=0.01)
        counts = dict(sim.counts)
        status = controller._diag_last[1]
    finally:
        rig.close()
    assert counts['steps'] >= STEPS, f'only {counts["steps"]} steps in 30 s'
    assert counts['lockstep_timeouts'] == 0, 'a feature went unanswered'
    # one feature per step, each answered, and it regulated rather than held
    assert len(set(features)) == len(features) >= STEPS
    assert len(cmds) >= len(features) - 1  # the last answer may still be in flight
    assert status is not None and status[1] == 'goal reached, regulating', status
    assert any(c.linear.x != 0.0 or c.angular.z != 0.0 for c in cmds), 'it solved at the goal'


def test_a_feature_replaced_before_its_solve_began_is_counted_and_reported(rclpy_context):
    """Solves never queue: of two features that wait for one busy solve, the newer is answered,
    and the replaced one is counted (``superseded_features``) and warned about, never silent."""
    rig = Rig(rclpy_context, {'feature_timeout': 5.0, 'diagnostics_period': 0.01})
    try:
        rig.camera_info()
        rig.step(START)
        real_solve = rig.node.policy.controller.solve
        release = threading.Event()

        def held(*args):
            release.wait(5.0)
            return real_solve(*args)

        rig.node.policy.controller.solve = held
        n = len(rig.cmds)
        for _ in range(3):  # the first is being solved, the third replaces the second
            stamp = rig.stamp()
            rig.odom(conventions.yaw_from_theta(START[2]), stamp)
            rig.feature(*START[:2], stamp)
            rig.spin_for(0.1)
        rig.node.policy.controller.solve = real_solve
        release.set()
        assert rig.spin_until(lambda: len(rig.cmds) >= n + 2)
        rig.spin_for(0.3)
        assert len(rig.cmds) == n + 2
        assert rig.node.superseded_features == 1
        rig.spin_for(0.05)  # past diagnostics_period: the next answer's status is published
        rig.step(START)
        values = {kv.key: kv.value for kv in rig.last_status().values}
        assert values['superseded_features'] == '1'
    finally:
        rig.close()


def test_the_same_feature_again_gets_the_same_answer_without_a_solve_or_a_hold(rclpy_context):
    """A lock-step simulator publishes an unanswered step again after its timeout; when the
    first answer was only late, the controller sees the same feature (stamp and value) twice.
    It answers the repeat with the command it sent, without stepping the policy again and
    without a hold, though the repeat comes later than ``odom_timeout``."""
    rig = Rig(rclpy_context, {'odom_timeout': 0.2, 'diagnostics_period': 0.01})
    try:
        rig.camera_info()
        rig.step(START)
        stamp = rig.stamp()
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)
        rig.feature(*START[:2], stamp)
        assert rig.spin_until(lambda: len(rig.cmds) >= 2)
        first = u_of(rig.cmds[-1])
        solves = []
        real_solve = rig.node._policy.step

        def counted(*args, **kwargs):
            solves.append(args)
            return real_solve(*args, **kwargs)

        rig.node._policy.step = counted
        rig.spin_for(0.3)  # past odom_timeout on wall time, as a repeat after a timeout
        n = len(rig.cmds)
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)  # republished with its step
        rig.feature(*START[:2], stamp)
        assert rig.spin_until(lambda: len(rig.cmds) > n)
        rig.spin_for(0.05)
        assert len(rig.cmds) == n + 1, 'one answer to the repeat'
        assert np.array_equal(u_of(rig.cmds[-1]), first) and np.any(first != 0.0)
        assert solves == [] and rig.node.repeated_features == 1
        assert rig.node._hold.reason is None  # not held: the next step is controlled as usual
        rig.node._policy.step = real_solve
        assert rig.step(START) is not None and rig.node.repeated_features == 1
        values = {kv.key: kv.value for kv in rig.last_status().values}
        assert values['repeated_features'] == '1'
    finally:
        rig.close()


def test_odometry_of_the_features_step_is_not_stale_however_long_ago_it_came(rclpy_context):
    """A first image nobody answered (its feature lost while the links were still being matched)
    is published again after ``lockstep_timeout``, with the same stamps; its odometry may have
    arrived with the first copy. Odometry stamped no earlier than the feature is that image's
    pose: the feature is controlled, not held as if the odometry had stopped on wall time."""
    rig = Rig(rclpy_context, {'odom_timeout': 0.2, 'feature_timeout': 5.0})
    try:
        rig.camera_info()
        stamp = rig.stamp()
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)
        assert rig.spin_until(lambda: rig.node._odom is not None)
        rig.spin_for(0.3)  # past odom_timeout before the feature of the same stamp comes
        rig.feature(*START[:2], stamp)
        assert rig.spin_until(lambda: len(rig.cmds) == 1)
        assert np.any(u_of(rig.cmds[0]) != 0.0) and rig.node._hold.reason is None
        # odometry that stopped: the next image's is older than the image, and it is stale
        rig.spin_for(0.3)
        rig.feature(*START[:2])
        assert rig.spin_until(lambda: len(rig.cmds) == 2)
        assert np.all(u_of(rig.cmds[1]) == 0.0) and rig.node._hold.reason is not None
    finally:
        rig.close()


def test_a_repeat_after_a_hold_is_fresh_input_not_the_old_answer(rclpy_context):
    """The watchdog's zero came after the last answer: the same feature again after a hold is
    controlled afresh (the hold released), never answered with the command from before it."""
    rig = Rig(rclpy_context, {'feature_timeout': 0.2, 'odom_timeout': 0.2})
    try:
        rig.camera_info()
        stamp = rig.stamp()
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)
        rig.feature(*START[:2], stamp)
        assert rig.spin_until(lambda: len(rig.cmds) == 1)
        assert rig.spin_until(lambda: len(rig.cmds) == 2)  # the watchdog's zero: feature lost
        assert np.all(u_of(rig.cmds[1]) == 0.0) and rig.node._hold.reason is not None
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)
        rig.feature(*START[:2], stamp)
        assert rig.spin_until(lambda: len(rig.cmds) == 3)
        assert rig.node.repeated_features == 0 and rig.node._hold.reason is None
    finally:
        rig.close()

"""cmd_vel as TwistStamped: the controller stamps the image it answers; the sim takes both types
and, in lock-step, steps only on the answer to its current image."""

from __future__ import annotations

import math
import time

import rclpy
from geometry_msgs.msg import PointStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.nodes.controller_node import ControllerNode
from ibvs_sim_ros.nodes.sim_node import SimNode

PAPER_K = paper_scenario.K


def spin_until(ex: SingleThreadedExecutor, done, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while not done() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)
    return done()


def stamp_ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def test_controller_stamps_cmd_vel_with_the_answered_image(rclpy_context):
    ctl = ControllerNode(
        context=rclpy_context,
        parameter_overrides=[
            Parameter('cmd_vel_stamped', value=True),
            Parameter('filter_gain', value=[1.0, 1.0, 1.0]),
        ],
    )
    io = rclpy.create_node('stamped_io', context=rclpy_context)
    cmds: list[TwistStamped] = []
    io.create_subscription(TwistStamped, conventions.CMD_VEL, cmds.append, 10)
    info_pub = io.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
    odom_pub = io.create_publisher(Odometry, conventions.ODOM, 10)
    feat_pub = io.create_publisher(PointStamped, conventions.FEATURE, 10)
    ex = SingleThreadedExecutor(context=rclpy_context)
    ex.add_node(ctl)
    ex.add_node(io)
    try:
        info = CameraInfo(width=640, height=480)
        info.k = [float(v) for v in PAPER_K.ravel()]
        info_pub.publish(info)
        assert spin_until(ex, lambda: ctl._camera is not None)
        sent = []
        for k in range(3):
            stamp = io.get_clock().now().to_msg()
            stamp.nanosec = (stamp.nanosec // 1000) * 1000 + k  # distinct, recognisable
            odom = Odometry()
            odom.header.stamp = stamp
            odom.pose.pose.orientation.w = 1.0
            odom_pub.publish(odom)
            f = PointStamped()
            f.header.stamp = stamp
            f.point.x, f.point.y = conventions.normalized_to_pixel(0.5, 0.1, PAPER_K)
            feat_pub.publish(f)
            sent.append(stamp_ns(stamp))
            assert spin_until(ex, lambda k=k: len(cmds) > k), 'no TwistStamped answered'
        assert [stamp_ns(c.header.stamp) for c in cmds[:3]] == sent
        assert all(c.header.frame_id == conventions.BASE_FRAME for c in cmds)
        assert all(math.isfinite(c.twist.linear.x) and c.twist.linear.x > 0 for c in cmds[:3])
    finally:
        for n in (ctl, io):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()


def _lockstep(ctx, kind, answer):
    """A lock-step sim (cmd_vel_type auto) answered by ``answer(image) -> msg or None``;
    returns the sim's step count and late-answer count after 4 images."""
    sim = SimNode(
        context=ctx,
        parameter_overrides=[
            Parameter('mode', value='lockstep'),
            Parameter('lockstep_timeout', value=0.3),
        ],
    )
    drv = rclpy.create_node('driver', context=ctx)
    pub = drv.create_publisher(kind, conventions.CMD_VEL, 10)
    images: list[Image] = []

    def on_image(msg: Image) -> None:
        images.append(msg)
        out = answer(msg)
        if out is not None:
            pub.publish(out)

    drv.create_subscription(Image, conventions.IMAGE, on_image, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sim)
    ex.add_node(drv)
    try:
        assert spin_until(ex, lambda: len(images) >= 4, 20.0)
        return sim.cmd_type, dict(sim.counts), images
    finally:
        for n in (sim, drv):
            ex.remove_node(n)
            n.destroy_node()
        ex.shutdown()


def test_sim_takes_twist_and_twist_stamped(rclpy_context):
    def twist(_img: Image) -> Twist:
        t = Twist()
        t.linear.x = 0.2
        return t

    kind, counts, images = _lockstep(rclpy_context, Twist, twist)
    assert kind == 'twist' and counts['lockstep_timeouts'] == 0
    assert [stamp_ns(i.header.stamp) for i in images[:4]] == sorted(
        {stamp_ns(i.header.stamp) for i in images[:4]}
    ), 'one image per step'

    def stamped(img: Image) -> TwistStamped:
        t = TwistStamped()
        t.header.stamp = img.header.stamp  # the answer to this image
        t.twist.linear.x = 0.2
        return t

    kind, counts, _ = _lockstep(rclpy_context, TwistStamped, stamped)
    assert kind == 'stamped' and counts['lockstep_timeouts'] == 0 and counts['late_answers'] == 0


def test_lockstep_steps_only_on_the_answer_to_the_current_image(rclpy_context):
    """An answer stamped with an earlier image (a late one) does not step: the sim waits for
    its timeout instead, so a late answer cannot shift the run by one step."""

    answered: list[int] = []

    def late(img: Image) -> TwistStamped:
        t = TwistStamped()
        t.header.stamp = img.header.stamp
        answered.append(stamp_ns(img.header.stamp))
        if len(answered) > 2:  # the first two in time, then each a second late
            t.header.stamp.sec -= 1
        return t

    _, counts, images = _lockstep(rclpy_context, TwistStamped, late)
    assert counts['late_answers'] >= 1
    # the two answers in time stepped; after them every step came from the timeout
    assert counts['steps'] == 2 + counts['lockstep_timeouts'] and counts['lockstep_timeouts'] >= 1


def _type_statuses(diags: list, node_name: str) -> list:
    name = f'/{node_name}: {conventions.CMD_VEL} type'
    return [s for a in diags for s in a.status if s.name == name]


def test_a_cmd_vel_type_mismatch_is_named_by_the_side_that_sees_it(rclpy_context):
    """TwistStamped from the controller, a base that subscribes Twist: the controller names
    the base and its type in a warning and on /diagnostics; the simulator set to Twist names
    the controller. The controller says so once it is gone. (One DDS participant takes one
    type per topic: the other sides have contexts of their own, as separate processes do.)"""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.context import Context

    contexts = [Context(), Context()]
    for c in contexts:
        rclpy.init(context=c)
    ctl = ControllerNode(
        context=rclpy_context, parameter_overrides=[Parameter('cmd_vel_stamped', value=True)]
    )
    io = rclpy.create_node('diag_listener', context=rclpy_context)
    diags: list[DiagnosticArray] = []
    io.create_subscription(DiagnosticArray, conventions.DIAGNOSTICS, diags.append, 100)
    sim = SimNode(
        context=contexts[0], parameter_overrides=[Parameter('cmd_vel_type', value='twist')]
    )
    base = rclpy.create_node('twist_base', context=contexts[1])
    base.create_subscription(Twist, conventions.CMD_VEL, lambda _m: None, 10)
    executors = []
    for nodes, c in (((ctl, io), rclpy_context), ((sim,), contexts[0]), ((base,), contexts[1])):
        ex = SingleThreadedExecutor(context=c)
        for n in nodes:
            ex.add_node(n)
        executors.append((ex, nodes))

    def spin(done, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            for ex, _ in executors:
                ex.spin_once(timeout_sec=0.005)
        return bool(done())

    def warned(node_name: str, who: str) -> bool:
        return any(
            s.level == DiagnosticStatus.WARN and who in s.message
            for s in _type_statuses(diags, node_name)
        )

    try:
        assert spin(lambda: warned('controller_node', '/twist_base (geometry_msgs/msg/Twist)'))
        assert spin(lambda: warned('sim_node', '/controller_node (geometry_msgs/msg/TwistStamped)'))
        status = _type_statuses(diags, 'controller_node')[-1]
        assert 'this node uses geometry_msgs/msg/TwistStamped' in status.message
        for ex, nodes in executors[1:]:  # the base and the simulator go
            for n in nodes:
                ex.remove_node(n)
                n.destroy_node()
            ex.shutdown()
        del executors[1:]

        def ok_again() -> bool:
            s = _type_statuses(diags, 'controller_node')
            return bool(s) and s[-1].level == DiagnosticStatus.OK

        assert spin(ok_again)
    finally:
        for ex, nodes in executors:
            for n in nodes:
                ex.remove_node(n)
                n.destroy_node()
            ex.shutdown()
        for c in contexts:
            rclpy.try_shutdown(context=c)

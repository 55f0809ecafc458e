"""sim_node's lock-step start gate: step 0 is published again until the first command answers
it, without advancing simulated time, so a pipeline that connects late misses no step."""

from __future__ import annotations

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from ros_harness import Rig
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image

from ibvs_ilqg_ros.common import conventions
from ibvs_sim_ros.nodes.sim_node import SIM_START_NS, SimNode

PERIOD_NS = 150_000_000


class LatePipeline:
    """Answers every image with a scripted command, but only from the ``deaf``-th image on:
    the images before stand for those lost while perception and controller were matching."""

    def __init__(self, ctx, deaf: int) -> None:
        self.node = Node('late_pipeline', context=ctx)
        self.deaf = deaf
        self.images: list[Image] = []
        self.odom: list[Odometry] = []
        self.clock: list[int] = []
        self.pub = self.node.create_publisher(Twist, conventions.CMD_VEL, 10)
        self.node.create_subscription(Image, conventions.IMAGE, self.on_image, 10)
        self.node.create_subscription(Odometry, conventions.ODOM, self.odom.append, 10)
        self.node.create_subscription(
            Clock, conventions.CLOCK, lambda m: self.clock.append(ns(m.clock)), 10
        )

    def on_image(self, msg: Image) -> None:
        self.images.append(msg)
        k = len(self.images) - 1 - self.deaf  # the k-th answer
        if k >= 0:
            t = Twist()
            t.linear.x, t.angular.z = conventions.twist_from_u(0.4, 0.1 * k)
            self.pub.publish(t)


def ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def run(ctx, deaf: int, steps: int = 6):
    """Lock-step with a 0.2 s timeout; returns (pipeline, sim counts) after ``steps`` steps."""
    sim = SimNode(
        context=ctx,
        parameter_overrides=[
            Parameter('mode', value='lockstep'),
            Parameter('lockstep_timeout', value=0.2),
        ],
    )
    pipe = LatePipeline(ctx, deaf)
    rig = Rig(ctx, sim, pipe.node)
    try:
        rig.spin_until(lambda: sim.counts['steps'] >= steps, 10.0, period=0.01)
        counts = dict(sim.counts)
        pipe.deaf = 10**6  # no more answers: what is in flight arrives, nothing moves on
        rig.spin_for(0.1, period=0.01)
    finally:
        rig.close()
    return pipe, counts


def test_unanswered_first_images_repeat_step_0_and_the_run_is_unchanged(rclpy_context):
    late, c_late = run(rclpy_context, deaf=2)
    prompt, c_prompt = run(rclpy_context, deaf=0)
    assert c_late['start_repeats'] == 2 and c_prompt['start_repeats'] == 0
    # the start's timeouts are not lock-step timeouts, and no step went by without an answer
    assert c_late['lockstep_timeouts'] == c_prompt['lockstep_timeouts'] == 0
    # images 0, 1, 2 are step 0 (one stamp, /clock did not move); then one step per answer
    stamps = [ns(m.header.stamp) for m in late.images]
    assert stamps[:3] == [SIM_START_NS] * 3
    assert stamps[3:7] == [SIM_START_NS + k * PERIOD_NS for k in range(1, 5)]
    assert late.clock[:3] == [SIM_START_NS] * 3
    # from the first answer on, the late run is the prompt run, bit for bit
    assert [bytes(m.data) for m in late.images[2:8]] == [bytes(m.data) for m in prompt.images[:6]]

    def poses(p):
        return [
            (
                ns(m.header.stamp),
                m.pose.pose.position.x,
                m.pose.pose.position.y,
                m.pose.pose.orientation.z,
            )
            for m in p
        ]

    assert poses(late.odom[2:8]) == poses(prompt.odom[:6])
    assert late.odom[7].pose.pose.position.x != late.odom[2].pose.pose.position.x  # it moved


def test_after_the_start_a_timeout_still_steps_with_the_last_command(rclpy_context):
    """The gate is only the start: a later unanswered image advances after lockstep_timeout."""
    sim = SimNode(
        context=rclpy_context,
        parameter_overrides=[
            Parameter('mode', value='lockstep'),
            Parameter('lockstep_timeout', value=0.1),
        ],
    )
    node = Node('one_answer', context=rclpy_context)
    pub = node.create_publisher(Twist, conventions.CMD_VEL, 10)
    images: list[int] = []

    def on_image(msg: Image) -> None:
        images.append(ns(msg.header.stamp))
        if len(images) == 1:
            pub.publish(Twist())

    node.create_subscription(Image, conventions.IMAGE, on_image, 10)
    rig = Rig(rclpy_context, sim, node)
    try:
        rig.spin_until(lambda: len(images) >= 4, 10.0, period=0.01)
        counts = dict(sim.counts)
    finally:
        rig.close()
    assert images[:4] == [SIM_START_NS + k * PERIOD_NS for k in range(4)]
    assert counts['start_repeats'] == 0 and counts['lockstep_timeouts'] >= 2

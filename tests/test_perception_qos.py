"""perception_node's image subscription under ``image_reliability: auto`` while images flow.

A publisher that vanishes from the graph (a process stopped past the DDS lease: run_demo holds
the simulator while the controller starts) must not make the node swap its subscription, and
swap it back under the first images after. A real change of the publishers' QoS swaps it make
before break: every frame is taken once, and those that never arrive are counted as lost.
"""

from __future__ import annotations

import time

import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from test_perception_node import PAPER_K, Rig, feature_image, image_msg, info_msg

from ibvs_ilqg_ros.common import conventions

RELIABLE = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture
def rig(rclpy_context):
    r = Rig(rclpy_context, image_qos=RELIABLE)
    yield r
    r.close()


def reliable_subscription(rig: Rig) -> bool:
    return rig.node._image_reliable and rig.node._image_sub is not None


def test_a_publisher_that_vanishes_leaves_the_subscription(rig):
    assert rig.spin_until(lambda: reliable_subscription(rig), 5.0), 'reliable subscription'
    img = feature_image(320.0, 300.0, PAPER_K)
    assert rig.send(image_msg(img, 'mono8', 1, 0))
    sub = rig.node._image_sub
    rig.peer.destroy_publisher(rig.pub_image)  # gone from the graph, as past a lease
    assert rig.spin_until(lambda: rig.node.count_publishers(conventions.IMAGE) == 0, 5.0)
    rig.spin_for(1.5)  # three polls of the publishers' QoS: nothing may change
    assert rig.node._image_sub is sub and rig.node._image_reliable
    rig.pub_image = rig.peer.create_publisher(Image, conventions.IMAGE, RELIABLE)
    assert rig.send(image_msg(img, 'mono8', 2, 0)), 'images heard again'
    rig.spin_for(1.0)
    assert rig.node._image_sub is sub, 'the same subscription took the images back'


def test_a_switch_while_images_flow_takes_each_frame_once_and_counts_the_lost(rig):
    assert rig.spin_until(lambda: reliable_subscription(rig), 5.0), 'reliable subscription'
    rig.pub_info.publish(info_msg(PAPER_K))
    img = feature_image(320.0, 300.0, PAPER_K)
    assert rig.send(image_msg(img, 'mono8', 0, 0))
    first_frames = rig.node.frames
    switches = rig.node.resubscriptions
    published: list[int] = []
    other = None
    info = info_msg(PAPER_K)
    end = time.monotonic() + 30.0
    k = 0
    while time.monotonic() < end and len(published) < 120:
        k += 1
        msg = image_msg(img, 'mono8', 1, k * 1_000_000)  # 1 ms apart, in order
        info.header.stamp = msg.header.stamp
        rig.pub_info.publish(info)  # a camera's CameraInfo with each frame's stamp
        rig.pub_image.publish(msg)
        published.append(k)
        rig.spin_for(0.02)
        if k == 30:  # a best-effort publisher joins: auto must switch to best_effort
            other = rclpy.create_node(
                'perception_test_other', context=rig.context, namespace=rig.node.get_namespace()
            )
            other.create_publisher(Image, conventions.IMAGE, qos_profile_sensor_data)
    assert rig.spin_until(
        lambda: rig.node.resubscriptions == switches + 1 and not rig.node._image_reliable, 5.0
    )
    rig.spin_until(
        lambda: rig.node._taken is not None and rig.node._taken[0] == (1, k * 1_000_000), 3.0
    )
    rig.spin_for(0.3)
    taken = rig.node.frames - first_frames
    stamps = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in rig.got['feature']]
    assert len(stamps) == len(set(stamps)), 'a frame taken twice'
    # every frame published after the first one taken is either taken or counted lost
    assert taken + rig.node.lost_frames == len(published), (taken, rig.node.lost_frames)
    assert rig.node._retiring is None, 'the old subscription is gone once the new one delivers'
    print(f'switch while images flow: {rig.node.lost_frames} of {len(published)} frames lost')
    other.destroy_node()

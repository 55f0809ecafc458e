"""perception_node on sim_node's images: the feature matches the simulator's ground truth.

Both nodes in one process; the ground truth (normalised ``(x, y)``) and ``feature/normalized``
of the same image share its stamp, so they are paired by stamp (docs/spec.md §6 start, noise sigma
5).
"""

from __future__ import annotations

import os

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.parameter import Parameter
from ros_harness import Rig

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.nodes.sim_node import SimNode


def stamp(m: PointStamped) -> tuple[int, int]:
    return m.header.stamp.sec, m.header.stamp.nanosec


def test_feature_from_simulated_images_matches_ground_truth(rclpy_context):
    overrides = [Parameter('rate', value=20.0), Parameter('noise_sigma', value=5.0)]
    ns = f'/perception_sim_test_{os.getpid()}'  # no crosstalk with a concurrent run
    sim = SimNode(context=rclpy_context, namespace=ns, parameter_overrides=overrides)
    perception = PerceptionNode(context=rclpy_context, namespace=ns)
    peer = rclpy.create_node('perception_sim_peer', context=rclpy_context, namespace=ns)
    truth: dict = {}
    pixels: dict = {}
    normalized: dict = {}
    for topic, store in (
        (conventions.GROUND_TRUTH, truth),
        (conventions.FEATURE, pixels),
        (conventions.FEATURE_NORMALIZED, normalized),
    ):
        peer.create_subscription(
            PointStamped, topic, lambda m, s=store: s.__setitem__(stamp(m), m), 10
        )
    rig = Rig(rclpy_context, sim, perception, peer)
    try:
        rig.spin_until(lambda: len(set(truth) & set(normalized)) >= 15, 10.0, period=0.02)
        common = sorted(set(truth) & set(normalized))
        assert len(common) >= 15, (len(truth), len(normalized))
        K = perception.camera.K
        for key in common:
            t, n, p = truth[key], normalized[key], pixels[key]
            assert n.header.frame_id == t.header.frame_id == conventions.CAMERA_FRAME
            assert p.header.frame_id == conventions.CAMERA_FRAME
            # the robot has not moved (no cmd_vel): the paper's start (0.5, 0.1)
            assert np.allclose((t.point.x, t.point.y), (0.5, 0.1), atol=1e-9)
            err_px = np.hypot((n.point.x - t.point.x) * K[0, 0], (n.point.y - t.point.y) * K[1, 1])
            assert err_px < 0.5
            px, py = conventions.normalized_to_pixel(t.point.x, t.point.y, K)
            assert np.hypot(p.point.x - px, p.point.y - py) < 0.5
    finally:
        rig.close()

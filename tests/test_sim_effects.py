"""The simulator's effects of a real base and camera: command delay, a CameraInfo calibration
error."""

from __future__ import annotations

import numpy as np
import pytest

from ibvs_ilqg_ros.common import conventions
from ibvs_sim_ros.core.robot import CommandFilter, Limits
from ibvs_sim_ros.core.simulator import Camera


def test_a_delayed_command_acts_after_the_delay_and_zero_before():
    f = CommandFilter(Limits(), timeout=10.0, delay=0.3)
    f.receive(0.5, 0.2, now=1.0)
    assert f.command(1.0) == (0.0, 0.0)
    assert f.command(1.29) == (0.0, 0.0)
    f.receive(-0.4, 0.1, now=1.2)
    assert f.command(1.3) == (0.5, 0.2)
    assert f.command(1.45) == (0.5, 0.2)
    assert f.command(1.5) == (-0.4, 0.1)
    assert f.command(2.0) == (-0.4, 0.1)


def test_no_delay_is_the_last_command_and_the_watchdog_still_counts_arrivals():
    f = CommandFilter(Limits(), timeout=0.5, delay=0.0)
    f.receive(2.0, -0.3, now=0.0)  # clamped to v_max
    assert f.command(0.0) == (1.0, -0.3)
    assert f.command(0.6) == (0.0, 0.0), 'timed out'
    with pytest.raises(ValueError, match='cmd_delay'):
        CommandFilter(Limits(), timeout=0.5, delay=-1.0)


def test_camera_info_reports_scaled_focal_lengths_while_images_use_the_true_ones():
    K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)
    cam = Camera(K=K, info_focal_scale=0.95)
    np.testing.assert_allclose(cam.reported_K[[0, 1], [0, 1]], [-515.375, -515.375])
    np.testing.assert_allclose(cam.reported_K[:, 2], K[:, 2])
    np.testing.assert_array_equal(cam.K, K)
    with pytest.raises(ValueError, match='camera_info_focal_scale'):
        Camera(K=K, info_focal_scale=0.0)


def test_sim_node_publishes_the_scaled_camera_info_and_delays_commands(rclpy_context):
    from rclpy.parameter import Parameter

    from ibvs_sim_ros.nodes.sim_node import SimNode

    node = SimNode(
        context=rclpy_context,
        parameter_overrides=[
            Parameter('mode', value='simtime'),
            Parameter('camera_info_focal_scale', value=1.05),
            Parameter('cmd_delay', value=0.15),
        ],
    )
    try:
        k = node.camera_info().k
        assert k[0] == pytest.approx(-542.5 * 1.05) and k[4] == pytest.approx(-542.5 * 1.05)
        assert node.sim.camera.K[0, 0] == -542.5
        assert node.filter.delay == 0.15
        res = node.set_parameters([Parameter('camera_info_focal_scale', value=0.9)])
        assert res[0].successful
        assert node.info_msg.k[0] == pytest.approx(-542.5 * 0.9)
    finally:
        node.destroy_node()

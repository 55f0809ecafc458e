"""Every node's /diagnostics statuses name its fully qualified name and carry a hardware id.

Two robots in namespaces must be told apart on the one absolute /diagnostics topic.
"""

from __future__ import annotations

import time

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.nodes.controller_node import ControllerNode
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.nodes.sim_node import HARDWARE_ID, SimNode


@pytest.mark.parametrize(
    ('cls', 'hardware'),
    [(ControllerNode, None), (PerceptionNode, None), (SimNode, HARDWARE_ID)],
)
def test_status_names_carry_the_namespace(rclpy_context, cls, hardware):
    node = cls(context=rclpy_context, namespace='/robot7')
    probe = rclpy.create_node('diag_probe', context=rclpy_context)
    got: list = []
    probe.create_subscription(
        DiagnosticArray, conventions.DIAGNOSTICS, lambda m: got.extend(m.status), 50
    )
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    executor.add_node(probe)
    try:
        fqn = f'/robot7/{node.get_name()}'
        assert node.get_fully_qualified_name() == fqn
        end = time.monotonic() + 10.0
        while not got and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        assert got, 'no /diagnostics'
        for status in got:
            assert status.name.startswith(f'{fqn}: '), status.name
            assert status.hardware_id == (hardware or fqn)
    finally:
        executor.shutdown()
        node.destroy_node()
        probe.destroy_node()

"""Every node's /diagnostics statuses name its fully qualified name and carry a hardware id.

Two robots in namespaces must be told apart on the one absolute /diagnostics topic.
"""

from __future__ import annotations

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from ros_harness import Rig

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
    rig = Rig(rclpy_context, node, probe)
    try:
        fqn = f'/robot7/{node.get_name()}'
        assert node.get_fully_qualified_name() == fqn
        assert rig.spin_until(lambda: got, 10.0, period=0.05), 'no /diagnostics'
        for status in got:
            assert status.name.startswith(f'{fqn}: '), status.name
            assert status.hardware_id == (hardware or fqn)
    finally:
        rig.close()

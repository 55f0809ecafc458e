"""node_support/ros_params.watch_parameters: the one style of runtime parameter changes."""

from __future__ import annotations

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.parameter import Parameter

from ibvs_ilqg_ros.node_support.ros_params import Param, declare, watch_parameters

PARAMS = [
    Param('gain', 'a gain', 0.0, 1.0),
    Param('lo', 'lower bound', -10.0, 10.0),
    Param('hi', 'upper bound', -10.0, 10.0),
    Param('size', 'fixed at start-up', 1, 100, read_only=True),
]
SPECS = {p.name: p for p in PARAMS}


class Watched:
    def __init__(self, ctx) -> None:
        self.node = rclpy.create_node('watched_node', context=ctx)
        declare(self.node, PARAMS, {'gain': 0.5, 'lo': -1.0, 'hi': 1.0, 'size': 3})
        self.applied: list[tuple[dict, set]] = []
        watch_parameters(self.node, SPECS, self.current, self.validate, self.apply)

    def current(self) -> dict:
        return {p.name: self.node.get_parameter(p.name).value for p in PARAMS}

    @staticmethod
    def validate(values: dict, changed: set) -> None:
        if values['lo'] > values['hi']:
            raise ValueError(f'lo = {values["lo"]} exceeds hi = {values["hi"]}')

    def apply(self, values: dict, changed: set) -> None:
        self.applied.append((values, changed))


def test_a_valid_change_is_applied_once_with_the_values_as_a_whole(rclpy_context):
    w = Watched(rclpy_context)
    try:
        (res,) = w.node.set_parameters([Parameter('gain', value=0.25)])
        assert res.successful
        assert w.applied == [({'gain': 0.25, 'lo': -1.0, 'hi': 1.0, 'size': 3}, {'gain'})]
        # an atomic change of two parameters is validated together: lo > hi only in between
        res = w.node.set_parameters_atomically(
            [Parameter('lo', value=2.0), Parameter('hi', value=3.0)]
        )
        assert res.successful and w.applied[-1][1] == {'lo', 'hi'}
    finally:
        w.node.destroy_node()


def test_refusals_give_the_reason_and_apply_nothing(rclpy_context):
    w = Watched(rclpy_context)
    try:
        for change, reason in [
            (Parameter('lo', value=5.0), 'exceeds hi'),  # the whole: lo > hi
            (Parameter('size', value=4), 'read-only'),
        ]:
            (res,) = w.node.set_parameters([change])
            assert not res.successful and reason in res.reason, res.reason
        assert w.applied == []
        assert w.node.get_parameter('lo').value == -1.0
    finally:
        w.node.destroy_node()


def test_a_change_refused_by_another_callback_is_not_half_applied(rclpy_context):
    w = Watched(rclpy_context)
    try:
        w.node.add_on_set_parameters_callback(
            lambda params: SetParametersResult(successful=False, reason='vetoed elsewhere')
        )
        (res,) = w.node.set_parameters([Parameter('gain', value=0.75)])
        assert not res.successful and 'vetoed' in res.reason
        assert w.applied == [] and w.node.get_parameter('gain').value == 0.5
    finally:
        w.node.destroy_node()

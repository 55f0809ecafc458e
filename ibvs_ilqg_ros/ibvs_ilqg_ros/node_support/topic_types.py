"""A topic whose other side uses another message type: named in a warning and on /diagnostics.

DDS matches a writer and a reader only when their types agree, so a controller publishing
``TwistStamped`` on ``cmd_vel`` and a base subscribing ``Twist`` never exchange a message, and
the base only says that no command comes. The graph knows both types
(``get_subscriptions_info_by_topic`` / ``get_publishers_info_by_topic``): :class:`TypeWatch`
polls it on the steady clock and, on the side that sees a mismatch, warns once naming the
other nodes and their type, and publishes the status (WARN, or OK once it is gone).
"""

from __future__ import annotations

from collections.abc import Callable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher

from ibvs_ilqg_ros.node_support.node_main import diagnostic_array

POLL_S = 1.0  # s of wall time between looks at the graph


def mismatches(node: Node, topic: str, own_type: str, other_side: str) -> list[str]:
    """``'<node> (<type>)'`` of each endpoint on ``other_side`` ('subscriptions' or
    'publishers') of ``topic`` whose type is not ``own_type`` (``pkg/msg/Name``)."""
    name = node.resolve_topic_name(topic)
    infos = (
        node.get_subscriptions_info_by_topic(name)
        if other_side == 'subscriptions'
        else node.get_publishers_info_by_topic(name)
    )
    out = []
    for i in infos:
        if i.topic_type != own_type:
            who = f'{i.node_namespace.rstrip("/")}/{i.node_name}'
            out.append(f'{who} ({i.topic_type})')
    return sorted(set(out))


class TypeWatch:
    """Watches one topic for endpoints of another type than this node's (see the module)."""

    def __init__(
        self,
        node: Node,
        topic: str,
        own_type: Callable[[], str | None],
        other_side: str,
        diagnostics: Publisher,
        period_s: float = POLL_S,
    ) -> None:
        self.node, self.topic, self.own_type, self.other_side = node, topic, own_type, other_side
        self.diagnostics = diagnostics
        self.problem: str | None = None
        self._timer = node.create_timer(
            period_s, self.check, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def check(self) -> str | None:
        """Look at the graph now; the problem found (None: every endpoint matches)."""
        own = self.own_type()
        found = mismatches(self.node, self.topic, own, self.other_side) if own else []
        role = 'subscribes' if self.other_side == 'subscriptions' else 'publishes'
        problem = (
            f'{self.topic} type mismatch: this node uses {own}, {", ".join(found)} {role} '
            'another type: no message passes between them'
            if found
            else None
        )
        if problem != self.problem:
            if problem is not None:
                self.node.get_logger().warning(problem)
            elif self.problem is not None:
                self.node.get_logger().info(f'{self.topic}: every endpoint has this type now')
            self.problem = problem
            self._publish()
        elif problem is not None:
            self._publish()  # repeated while it lasts, as the other statuses are
        return problem

    def _publish(self) -> None:
        if not self.node.context.ok():
            return
        level = DiagnosticStatus.WARN if self.problem else DiagnosticStatus.OK
        msg: DiagnosticArray = diagnostic_array(
            self.node,
            level,
            f'{self.topic} type',
            self.problem or f'every endpoint of {self.topic} has this type',
        )
        self.diagnostics.publish(msg)


def type_name(msg_class: type) -> str:
    """``pkg/msg/Name`` of a generated message class, as the graph reports types."""
    return f'{msg_class.__module__.split(".")[0]}/msg/{msg_class.__name__}'

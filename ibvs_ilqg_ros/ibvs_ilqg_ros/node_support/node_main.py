"""How a node executable runs and stops: SIGINT / SIGTERM end the spin, then an orderly stop.

rclpy's own signal handlers shut the context down from inside the signal, while the executor or
a node's worker thread is still using it: a take, a wait set or a publish then fails (RCLError,
RuntimeError) and the process exits with a traceback, or with -2 when the KeyboardInterrupt
lands in the clean-up. Here a signal only sets a flag; the spin loop sees it within ``POLL_S``,
the node is destroyed (its own threads stopped first) and only then is the context shut down.
The project's scripts (run_demo, record) stop the same way. Also here: the one-status
``/diagnostics`` message both nodes publish (:func:`diagnostic_array`), and the one start-up
convention of every executable (:func:`run_executable`): a bad parameter is logged with the
node's logger at fatal level (stderr) naming the parameter and its range, and the process exits
with :data:`EXIT_BAD_PARAMETER`.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Sequence
from types import FrameType, TracebackType

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

POLL_S = 0.1  # s, longest wait for a signal to be seen while no callback runs
EXIT_BAD_PARAMETER = 2  # exit code of every executable refusing its start-up parameters
# What a node's constructor raises for a bad parameter (its own checks, rclpy's declare).
START_UP_ERRORS = (ValueError, KeyError, ParameterException)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """While active, SIGINT and SIGTERM record ``received`` instead of raising or terminating.

    Only the main thread can install signal handlers; elsewhere this does nothing.
    The previous handlers are restored on exit.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()


def spin_until_stopped(node: Node, stop: StopSignals, poll_s: float = POLL_S) -> None:
    """Spin ``node`` on an executor of its context until a stop signal or a context shutdown."""
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while stop.received is None and node.context.ok():
            executor.spin_once(timeout_sec=poll_s)
    except ExternalShutdownException:
        pass
    finally:
        executor.remove_node(node)
        executor.shutdown()


def diagnostic_status(
    node: Node,
    level: bytes | int,
    concern: str,
    message: str,
    values: dict[str, str] | None = None,
    hardware_id: str | None = None,
) -> DiagnosticStatus:
    """One status named ``<fully qualified node name>: <concern>`` (namespace included, so
    that the robots of one graph are told apart); ``hardware_id`` defaults to the same name."""
    fqn = node.get_fully_qualified_name()
    return DiagnosticStatus(
        level=level if isinstance(level, bytes) else bytes([level]),
        name=f'{fqn}: {concern}',
        message=message,
        hardware_id=hardware_id or fqn,
        values=[KeyValue(key=k, value=v) for k, v in (values or {}).items()],
    )


def diagnostic_array(
    node: Node,
    level: bytes | int,
    concern: str,
    message: str,
    values: dict[str, str] | None = None,
    hardware_id: str | None = None,
    *,
    more: Sequence[DiagnosticStatus] = (),
    stamp: Time | None = None,
) -> DiagnosticArray:
    """The ``/diagnostics`` message of a node: one status (:func:`diagnostic_status`) and
    ``more`` of them, stamped with ``stamp`` or the node's clock now."""
    array = DiagnosticArray(
        status=[diagnostic_status(node, level, concern, message, values, hardware_id), *more]
    )
    array.header.stamp = stamp if stamp is not None else node.get_clock().now().to_msg()
    return array


def run(make_node: Callable[[], Node], args: list[str] | None = None) -> None:
    """rclpy.init without rclpy's signal handlers, make the node, spin it until SIGINT/SIGTERM,
    destroy it, shut the context down. An exception (a bad parameter) propagates after that."""
    with StopSignals() as stop:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        node = None
        try:
            node = make_node()
            spin_until_stopped(node, stop)
        finally:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()


class StartUpError(Exception):
    """The node refused its start-up parameters; the message says which and why."""


def run_executable(
    make_node: Callable[[], Node], node_name: str, args: list[str] | None = None
) -> int:
    """The ``main()`` of every node executable: :func:`run`, and the exit code.

    0 after SIGINT/SIGTERM. A bad start-up parameter (what ``make_node`` raises of
    :data:`START_UP_ERRORS`) is logged once, fatal, by the node's logger (stderr), and gives
    :data:`EXIT_BAD_PARAMETER`. An error while spinning is not a start-up error: it propagates
    (a traceback, exit 1), as any crash should.
    """

    def make() -> Node:
        try:
            return make_node()
        except START_UP_ERRORS as exc:
            raise StartUpError(str(exc)) from None

    try:
        run(make, args)
    except StartUpError as exc:
        rclpy.logging.get_logger(node_name).fatal(f'bad start-up parameter: {exc}')
        return EXIT_BAD_PARAMETER
    return 0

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
with :data:`EXIT_BAD_PARAMETER`; ``--help`` / ``-h`` prints the parameters and exits 0.

A flag is only seen when the main thread gets back to Python: a callback blocked in the
middleware (or any C call that never returns) would make the node deaf to SIGINT / SIGTERM.
So the C-level wake-up fd of :mod:`signal` also tells a watcher thread, which, when the node has
not stopped within :data:`STOP_GRACE_S` of the first signal, prints every thread's stack
(what the node was doing) and ends the process with ``128 + signal``.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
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
STOP_GRACE_S = 5.0  # s from a stop signal to a forced exit when the node does not stop


class StopSignals:
    """While active, SIGINT and SIGTERM record ``received`` instead of raising or terminating.

    Only the main thread can install signal handlers; elsewhere this does nothing.
    The previous handlers are restored on exit.
    """

    def __init__(self, grace_s: float | None = None) -> None:
        self.received: int | None = None
        self._previous: dict[int, object] = {}
        self._grace_s = grace_s
        self._wakeup: tuple[int, int] | None = None
        self._previous_fd = -1
        self.stopped = threading.Event()  # set on exit: the watcher must not force anything
        self._watcher: threading.Thread | None = None

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is None:
            self.received = signum

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._on_signal)
            if self._grace_s is not None:
                self._watch()
        return self

    def _watch(self) -> None:
        """The watcher thread: reads the signal numbers that the C handler writes (even while
        the main thread is blocked) and forces the exit when the stop takes too long."""
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._previous_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self._wakeup = (r, w)
        grace = float(self._grace_s or 0.0)

        def watch() -> None:
            signums: list[int] = []
            while not signums:
                try:
                    data = os.read(r, 64)
                except OSError:
                    return
                if self.stopped.is_set():
                    return
                signums = [b for b in data if b in STOP_SIGNALS]
            if self.stopped.wait(grace):
                return
            name = signal.Signals(signums[0]).name
            sys.stderr.write(
                f'[node_main] no stop {grace:g} s after {name}: forcing the exit; the threads:\n'
            )
            faulthandler.dump_traceback(all_threads=True)
            sys.stderr.flush()
            os._exit(128 + signums[0])

        self._watcher = threading.Thread(target=watch, name='stop-watcher', daemon=True)
        self._watcher.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stopped.set()
        if self._wakeup is not None:
            r, w = self._wakeup
            signal.set_wakeup_fd(self._previous_fd)
            os.write(w, b'\0')  # wakes the watcher, which sees ``stopped`` and ends
            self._watcher.join(1.0)
            os.close(r)
            os.close(w)
            self._wakeup = None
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


def run(
    make_node: Callable[[], Node],
    args: list[str] | None = None,
    grace_s: float | None = STOP_GRACE_S,
) -> None:
    """rclpy.init without rclpy's signal handlers, make the node, spin it until SIGINT/SIGTERM,
    destroy it, shut the context down. An exception (a bad parameter) propagates after that.
    A stop that takes longer than ``grace_s`` ends the process (:class:`StopSignals`)."""
    # a crash in a C extension (the middleware, OpenCV) then prints every thread's Python
    # stack to stderr, the node's log, instead of a bare exit code -11
    if not faulthandler.is_enabled():
        faulthandler.enable(all_threads=True)
    with StopSignals(grace_s) as stop:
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


def wants_help(args: Sequence[str]) -> bool:
    """``-h`` or ``--help`` among the arguments before ``--ros-args`` (those after it are ROS's)."""
    own = list(args)[1:]
    if '--ros-args' in own:
        own = own[: own.index('--ros-args')]
    return '-h' in own or '--help' in own


def run_executable(
    make_node: Callable[[], Node],
    node_name: str,
    args: list[str] | None = None,
    usage: Callable[[], str] | None = None,
) -> int:
    """The ``main()`` of every node executable: :func:`run`, and the exit code.

    With ``-h`` / ``--help`` (before any ``--ros-args``): ``usage()`` printed (the parameters,
    their ranges and defaults), exit 0, no node started. 0 after SIGINT/SIGTERM. A bad
    start-up parameter (what ``make_node`` raises of :data:`START_UP_ERRORS`) is logged once,
    fatal, by the node's logger (stderr), and gives :data:`EXIT_BAD_PARAMETER`. An error while
    spinning is not a start-up error: it propagates (a traceback, exit 1), as any crash should.
    """

    def make() -> Node:
        try:
            return make_node()
        except START_UP_ERRORS as exc:
            raise StartUpError(str(exc)) from None

    argv = sys.argv if args is None else args
    if usage is not None and wants_help(argv):
        print(usage())
        return 0
    try:
        run(make, args)
    except StartUpError as exc:
        rclpy.logging.get_logger(node_name).fatal(f'bad start-up parameter: {exc}')
        return EXIT_BAD_PARAMETER
    return 0

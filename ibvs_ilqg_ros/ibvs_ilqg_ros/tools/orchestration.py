"""What a launch file would do, in Python (no ROS 2 launch here): parameters, processes, a monitor.

Used by ``scripts/run_demo.py``. Parameters of each node come from its package's installed
``config/*.yaml``, then ``--params`` files, then ``--set node.param=value``; the merged set is
written to ``<out>/params/<node>.yaml`` and passed with ``--ros-args --params-file``, so a run
can be repeated from its folder. A node runs either as its own process (:class:`NodeProcess`,
output prefixed with its name and saved to ``<out>/logs/<node>.log``) or in this process
(:func:`create_in_process`). :class:`Monitor` is this process's node: it records the bag and
follows ``ibvs/error``, ``cmd_vel`` and ``/clock`` to tell when the run is done.
"""

from __future__ import annotations

import importlib
import inspect
import math
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import yaml
from geometry_msgs.msg import Twist, TwistStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.node_support.ros_params import config_path
from ibvs_ilqg_ros.tools.bag_io import absolute, seconds
from ibvs_ilqg_ros.tools.bag_recorder import BagRecorder
from ibvs_ilqg_ros.tools.run_summary import Goal, GoalWatch


@dataclass(frozen=True)
class NodeSpec:
    """One node of the system: its name (also its module and executable), package, config file."""

    name: str
    package: str
    config: str

    @property
    def module(self) -> str:
        return f'{self.package}.nodes.{self.name}'


DEMO_NODES = (
    NodeSpec('sim_node', 'ibvs_sim_ros', 'sim.yaml'),
    NodeSpec('perception_node', 'ibvs_ilqg_ros', 'perception.yaml'),
    NodeSpec('controller_node', 'ibvs_ilqg_ros', 'controller.yaml'),
)
# The data source first (held until the others are up, see run_demo), stopped first, so that
# the other nodes stop when idle.
START_ORDER = ('sim_node', 'perception_node', 'controller_node')
SOURCE = 'sim_node'
STOP_ORDER = ('sim_node', 'perception_node', 'controller_node')
# The closed loop's topics (msg_conventions.md), subscribed by the recorder before any node
# starts, so that a node's first messages are not lost to topic discovery.
LOOP_TOPICS = {
    conventions.IMAGE: 'sensor_msgs/msg/Image',
    conventions.CAMERA_INFO: 'sensor_msgs/msg/CameraInfo',
    conventions.ODOM: 'nav_msgs/msg/Odometry',
    conventions.GROUND_TRUTH: 'geometry_msgs/msg/PointStamped',
    conventions.CLOCK: 'rosgraph_msgs/msg/Clock',
    conventions.FEATURE: 'geometry_msgs/msg/PointStamped',
    conventions.FEATURE_NORMALIZED: 'geometry_msgs/msg/PointStamped',
    conventions.CMD_VEL: 'geometry_msgs/msg/Twist',
    conventions.ERROR: 'std_msgs/msg/Float64MultiArray',
    conventions.PREDICTED_PATH: 'nav_msgs/msg/Path',
    conventions.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}


def _section(data: dict, node: str) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node`` in a params-file dict (own key, then ``/**``)."""
    out: dict[str, Any] = {}
    for key in ('/**', node, f'/{node}'):
        section = (data or {}).get(key) or {}
        out.update(section.get('ros__parameters', {}) or {})
    return out


def parse_sets(items: Iterable[str], nodes: Iterable[NodeSpec]) -> dict[str, dict[str, Any]]:
    """``node.param=value`` strings -> {node: {param: value}}; values are read as YAML."""
    names = {n.name for n in nodes}
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        lhs, sep, value = item.partition('=')
        node, dot, param = lhs.strip().partition('.')
        if not (sep and dot and param):
            raise ValueError(f'--set {item!r}: expected node.param=value')
        if node not in names:
            raise ValueError(f'--set {item!r}: unknown node {node!r} (one of {sorted(names)})')
        out.setdefault(node, {})[param] = yaml.safe_load(value)
    return out


def node_params(
    spec: NodeSpec,
    params_files: Iterable[Path] = (),
    sets: dict[str, Any] | None = None,
    base: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Defaults from the installed config, then ``base``, params files, ``--set``, in that order.

    A name the node does not declare (its config file's, and the node module's ``PARAMS`` where
    it has one, e.g. the controller's mode-preset fields) is refused here: a node would silently
    ignore an undeclared parameter.
    """
    defaults = _section(
        yaml.safe_load(config_path(spec.package, spec.config).read_text()), spec.name
    )
    params = dict(defaults)
    known = set(defaults) | declared_names(spec)
    overrides: list[tuple[str, dict[str, Any]]] = [('defaults of the run', base or {})]
    overrides += [
        (str(f), _section(yaml.safe_load(Path(f).read_text()), spec.name)) for f in params_files
    ]
    overrides.append(('--set', sets or {}))
    for origin, values in overrides:
        for k, v in values.items():
            if k not in known and k != 'use_sim_time':
                raise ValueError(
                    f'{origin}: {spec.name} has no parameter {k!r} '
                    f'(see {spec.package}/config/{spec.config})'
                )
            params[k] = v
    return params


def declared_names(spec: NodeSpec) -> set[str]:
    """Names in the node module's ``PARAMS`` list (empty when it has none)."""
    try:
        module = importlib.import_module(spec.module)
    except ImportError:
        return set()
    return {p.name for p in getattr(module, 'PARAMS', ())}


def write_params(path: Path, params: dict[str, Any]) -> Path:
    """A params file for one node; ``/**`` so that it applies under any namespace."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}, sort_keys=False))
    return path


# A robot of a fleet keeps its simulated clock in its namespace (``/r1/clock``): the clock of
# one robot's lock-step simulator must not step another's nodes.
ROBOT_CLOCK = 'clock'


def ros_args(
    params_file: Path,
    *,
    use_sim_time: bool,
    namespace: str = '',
    remaps: Iterable[str] = (),
    own_clock: bool = False,
) -> list[str]:
    """The ``--ros-args`` of one node; ``own_clock``: ``/clock`` remapped into its namespace."""
    args = ['--ros-args', '--params-file', str(params_file)]
    if use_sim_time:
        args += ['-p', 'use_sim_time:=true']
    if namespace:
        args += ['-r', f'__ns:=/{namespace.strip("/")}']
    if own_clock:
        args += ['-r', f'{conventions.CLOCK}:={ROBOT_CLOCK}']
    for r in remaps:
        if ':=' not in r:
            raise ValueError(f'remap {r!r}: expected from:=to')
        args += ['-r', r]
    return args


def node_command(spec: NodeSpec) -> list[str]:
    """The installed executable ``<prefix>/lib/<pkg>/<exe>``, else ``python -m <pkg>.<exe>``."""
    exe = Path(sys.prefix) / 'lib' / spec.package / spec.name
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    return [sys.executable, '-m', spec.module]


class Console:
    """Serialises output lines and the live progress line (rewritten in place on a terminal)."""

    def __init__(self, stream: IO[str] = sys.stdout) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._lock = threading.Lock()
        self._status = ''

    def line(self, text: str) -> None:
        with self._lock:
            if self.tty and self._status:
                self.stream.write('\r\033[K')
            self.stream.write(text.rstrip('\n') + '\n')
            if self.tty and self._status:
                self.stream.write(self._status)
            self.stream.flush()

    def status(self, text: str) -> None:
        """The progress line: in place on a terminal, else a plain line."""
        if not self.tty:
            self.line(text)
            return
        with self._lock:
            self._status = text
            self.stream.write('\r\033[K' + text)
            self.stream.flush()

    def end_status(self) -> None:
        with self._lock:
            if self.tty and self._status:
                self.stream.write('\n')
                self.stream.flush()
            self._status = ''


class NodeProcess:
    """A node in its own process, its output prefixed with its name and saved to a log file."""

    def __init__(self, spec: NodeSpec, args: list[str], log_dir: Path, console: Console) -> None:
        self.spec = spec
        self.stopping = False
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f'{spec.name}.log'
        self._log = self.log_path.open('w')
        self._console = console
        cmd = node_command(spec) + args
        self._log.write('$ ' + ' '.join(cmd) + '\n')
        self._log.flush()
        # A session of its own: Ctrl-C in the terminal reaches us, and we stop the nodes in order.
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env={**os.environ, 'PYTHONUNBUFFERED': '1'},
            start_new_session=True,
        )
        self._pump = threading.Thread(target=self._read, name=f'{spec.name}-output', daemon=True)
        self._pump.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for text in self.proc.stdout:
            self._log.write(text)
            self._log.flush()
            self._console.line(f'[{self.spec.name}] {text}')

    def poll(self) -> int | None:
        return self.proc.poll()

    def crashed(self) -> bool:
        """Exited although nobody asked it to."""
        return not self.stopping and self.proc.poll() is not None

    def pause(self) -> None:
        """Freeze the process (SIGSTOP): it neither publishes nor takes part in discovery."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)

    def send_stop(self) -> None:
        self.stopping = True
        self.resume()  # a frozen process would not see the SIGINT
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)

    def wait_stopped(self, grace_s: float = 5.0, term_s: float = 3.0) -> int:
        """SIGINT (already sent), then SIGTERM after ``grace_s``, then SIGKILL after ``term_s``."""
        self.send_stop()
        for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, term_s)):
            try:
                self.proc.wait(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                self._console.line(f'[run_demo] {self.spec.name} still running: {sig.name}')
                self.proc.send_signal(sig)
        rc = self.proc.wait()
        self._pump.join(timeout=2.0)
        self._log.close()
        return rc


def node_class(spec: NodeSpec) -> type[Node]:
    """The Node subclass defined in a node module (thin nodes define exactly one)."""
    module = importlib.import_module(spec.module)
    found = [
        c
        for _, c in inspect.getmembers(module, inspect.isclass)
        if issubclass(c, Node) and c is not Node and c.__module__ == module.__name__
    ]
    if len(found) != 1:
        raise RuntimeError(f'{spec.module}: expected one Node subclass, found {found}')
    return found[0]


def create_in_process(spec: NodeSpec, args: list[str], context: Any) -> Node:
    """The node in this process, with the same ``--ros-args`` a process would get."""
    return node_class(spec)(context=context, cli_args=args)


class Monitor:
    """This process's node: records the bag and follows the run (error, command, clock).

    Runs on system time (never ``use_sim_time``) so that it works before ``/clock`` exists.
    """

    def __init__(
        self,
        node: Node,
        bag: Path | None,
        goal: Goal,
        *,
        storage: str = 'mcap',
        namespace: str = '',
        exclude: Iterable[str] = (),
        cmd_stamped: bool = False,
        clock_topic: str = conventions.CLOCK,
        record: Iterable[str] | None = None,
    ) -> None:
        """``bag`` None: no recorder (another robot's monitor records the fleet); ``record``:
        the namespaces whose loop topics the recorder expects (default: ``namespace``)."""
        self.node = node
        types = dict(LOOP_TOPICS)
        types.pop(conventions.CLOCK)
        types[clock_topic] = LOOP_TOPICS[conventions.CLOCK]
        if cmd_stamped:  # controller_node's cmd_vel_stamped
            types[conventions.CMD_VEL] = 'geometry_msgs/msg/TwistStamped'

        def name(topic: str, ns: str = namespace) -> str:
            return absolute(topic, ns)

        self.namespace = namespace
        spaces = [namespace] if record is None else list(record)
        self.recorder = (
            BagRecorder(
                node,
                bag,
                storage=storage,
                exclude=[name(t, ns) for t in exclude for ns in spaces],
                expected={name(t, ns): m for t, m in types.items() for ns in spaces},
                discovery_period_s=0.1,
            )
            if bag is not None
            else None
        )
        self.watch = GoalWatch(goal)
        self._lock = threading.Lock()
        self.sim_time = math.nan
        self.sim_start = math.nan
        self.error: tuple[float, ...] | None = None
        self.cmd: tuple[float, float] | None = None
        self.errors = 0
        self.last_error_wall = math.nan
        node.create_subscription(Float64MultiArray, name(conventions.ERROR), self._on_error, 100)
        cmd_type = TwistStamped if cmd_stamped else Twist
        node.create_subscription(cmd_type, name(conventions.CMD_VEL), self._on_cmd, 100)
        node.create_subscription(Clock, name(clock_topic), self._on_clock, 100)

    def _on_error(self, msg: Float64MultiArray) -> None:
        d = list(msg.data)
        if len(d) < len(conventions.ERROR_FIELDS):
            return
        row = dict(zip(conventions.ERROR_FIELDS, d, strict=False))
        with self._lock:
            self.error = tuple(d[: len(conventions.ERROR_FIELDS)])
            self.errors += 1
            self.last_error_wall = time.monotonic()
            self.watch.update(row['stamp_s'], row['ex_px'], row['ey_px'], row['etheta'])

    def _on_cmd(self, msg: Twist | TwistStamped) -> None:
        msg = msg.twist if isinstance(msg, TwistStamped) else msg
        with self._lock:
            self.cmd = (msg.linear.x, msg.angular.z)  # as sent: ROS signs, not the paper's

    def _on_clock(self, msg: Clock) -> None:
        with self._lock:
            self.sim_time = seconds(msg.clock)
            if not math.isfinite(self.sim_start):
                self.sim_start = self.sim_time

    @property
    def sim_elapsed(self) -> float:
        """Simulated seconds since the first ``/clock`` (0 before it)."""
        with self._lock:
            return self.sim_time - self.sim_start if math.isfinite(self.sim_start) else 0.0

    def silent_s(self) -> float:
        """Wall seconds since the last ``ibvs/error`` (0 before the first one)."""
        with self._lock:
            t = self.last_error_wall
        return time.monotonic() - t if math.isfinite(t) else 0.0

    @property
    def held(self) -> bool:
        with self._lock:
            return self.watch.held

    def progress(self) -> str:
        """One line: simulated time, error, solve time and cmd_vel as sent (``linear.x``,
        ``angular.z``: REP 103 signs, angular.z = -w of the paper)."""
        with self._lock:
            t = self.sim_time - self.sim_start
            parts = [f't={t:7.2f} s' if math.isfinite(t) else 't=   -   ']
            if self.error is not None:
                e = dict(zip(conventions.ERROR_FIELDS, self.error, strict=True))
                parts.append(
                    f'e=({e["ex_px"]:+8.2f}, {e["ey_px"]:+8.2f}) px '
                    f'{math.degrees(e["etheta"]):+7.2f} deg'
                )
                parts.append(f'solve {e["solve_ms"]:6.1f} ms')
            if self.cmd is not None:
                v, wz = self.cmd
                parts.append(f'cmd_vel linear.x {v:+.3f} m/s angular.z {wz:+.3f} rad/s')
            parts.append(f'steps {self.errors}')
        return '  '.join(parts)

    def brief(self) -> str:
        """A short progress of one robot of a fleet: time, pixel and heading error."""
        with self._lock:
            t = self.sim_time - self.sim_start
            e = self.error
        if e is None or not math.isfinite(t):
            return f'{self.namespace}: -'
        d = dict(zip(conventions.ERROR_FIELDS, e, strict=True))
        px = math.hypot(d['ex_px'], d['ey_px'])
        deg = math.degrees(abs(d['etheta']))
        return f'{self.namespace}: t={t:5.1f} {px:7.2f} px {deg:5.2f} deg'

    def nodes_missing(self, names: Iterable[str], namespace: str = '') -> list[str]:
        """The names among ``names`` not yet in the ROS graph."""
        ns = '/' + namespace.strip('/')
        present = {(n, s) for n, s in self.node.get_node_names_and_namespaces()}
        return [n for n in names if (n, ns) not in present]


class InProcess:
    """Nodes in this process on one executor spun by a thread; an exception names its node."""

    def __init__(self, executor: SingleThreadedExecutor, console: Console) -> None:
        self.executor = executor
        self.console = console
        self.nodes: dict[str, Node] = {}
        self.failed: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='executor', daemon=True)

    def add(self, spec: NodeSpec, args: list[str], context: Context) -> None:
        try:
            node = create_in_process(spec, args, context)
        except (Exception, SystemExit) as e:
            self.console.line(f'[{spec.name}] failed to start: {e}')
            self.failed[spec.name] = 2
            return
        self.nodes[spec.name] = node
        self.executor.add_node(node)

    def start(self) -> None:
        self._thread.start()

    def _culprit(self, tb: TracebackType | None) -> str:
        name = 'run_demo'
        while tb is not None:
            owner = tb.tb_frame.f_locals.get('self')
            for n, node in self.nodes.items():
                if owner is node:
                    name = n
            tb = tb.tb_next
        return name

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as e:
                name = self._culprit(e.__traceback__)
                self.console.line(f'[{name}] crashed: {e!r}\n{traceback.format_exc()}')
                self.failed.setdefault(name, 1)

    def crashed(self) -> list[str]:
        return sorted(self.failed)

    def stop(self) -> dict[str, int]:
        """Destroy the nodes; exit code 0, or 1 for a node that raised (2: did not start)."""
        codes = {}
        for name, node in self.nodes.items():
            self.executor.remove_node(node)
            try:
                node.destroy_node()
            except Exception as e:
                self.console.line(f'[{name}] destroy_node raised {e!r}')
                self.failed.setdefault(name, 1)
            codes[name] = self.failed.get(name, 0)
        for name, code in self.failed.items():
            codes.setdefault(name, code)
        return codes

    def join(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

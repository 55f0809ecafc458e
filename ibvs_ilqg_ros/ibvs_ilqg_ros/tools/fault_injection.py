"""Fault injection against the nodes as processes: the cases of docs/reliability.md.

Run by ``scripts/fault_injection.py`` (which writes docs/reliability.md and its JSON) and by
tests/test_fault_injection.py (which asserts the promises).

Each case starts the nodes it needs (``python -m <pkg>.nodes.<node>``, their logs in
``--out``), plays the missing parts from this process (a probe node on system time: camera,
odometry, features, parameter changes) and measures on wall time: the time from the fault to
the first zero ``cmd_vel`` (or, for a killed controller, to the simulated base standing still),
whether control came back after the fault ended, and whether any command was NaN or outside
the hardware limits (1 m/s, 1 rad/s). The recorder cases SIGKILL ``scripts/record.py`` 10 s into
a run, recover the bag (``record.py --recover``) and count, against a reference subscription
of this process, the messages of each topic the bag lacks. tests/test_fault_injection.py runs
the same cases and asserts the promises; the figures here are one run on the machine at hand.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.tools.bag_recorder import message_class
from ibvs_ilqg_ros.tools.orchestration import LOOP_TOPICS, write_params

# scripts/record.py of the checkout (the recorder cases run it); callers set it
RECORD_SCRIPT = Path('scripts') / 'record.py'
LIMITS = (1.0, 1.0)  # the hardware limits |v|, |w| every command must respect
FEATURE_TIMEOUT = 0.5  # controller default (config/controller.yaml)
KILL_SPEED = 1.0  # lock-step kill cases at real time: the kill falls mid-run
MODULES = {
    'sim_node': 'ibvs_sim_ros.nodes.sim_node',
    'perception_node': 'ibvs_ilqg_ros.nodes.perception_node',
    'controller_node': 'ibvs_ilqg_ros.nodes.controller_node',
}
PAPER_K = tuple(float(v) for v in paper_scenario.K.ravel())
START_PX = (48.75, 185.75)  # the paper's start (x, y) = (0.5, 0.1) through PAPER_K, eq (1)


@dataclass
class Row:
    """One measured case of docs/reliability.md."""

    case: str
    fault: str
    time_to_safe_ms: float | None = None  # fault -> first zero cmd_vel (or base stopped)
    recovered: bool | None = None  # control again after the fault ended
    recovery_ms: float | None = None
    messages_lost: str = ''  # recorder cases: lost / published (per the promise)
    bad_commands: int = 0  # NaN or beyond the hardware limits, over the whole case
    reason: str = ''  # the warning / diagnostic / refusal text that names the input
    ok: bool = False  # the promise held
    extra: dict[str, Any] = field(default_factory=dict)


# --- processes ---------------------------------------------------------------------------
class Proc:
    """A node (or script) in its own process; output to ``<log_dir>/<name>.log``."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self._log = self.log_path.open('w')
        self.proc = subprocess.Popen(
            cmd,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, 'PYTHONUNBUFFERED': '1'},
            start_new_session=True,
        )

    def log(self) -> str:
        return self.log_path.read_text(errors='replace')

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        rc = self.proc.wait()
        self._log.close()
        return rc


def node_proc(name: str, params: dict[str, Any], out: Path, tag: str = '') -> Proc:
    """A node process with ``params`` (a params file in ``out``)."""
    pfile = write_params(out / 'params' / f'{name}{tag}.yaml', params)
    cmd = [sys.executable, '-m', MODULES[name], '--ros-args', '--params-file', str(pfile)]
    return Proc(name + tag, cmd, out / 'logs')


def _seconds(stamp: Any) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


# --- the probe ---------------------------------------------------------------------------
class Probe:
    """This process's node (system time): what the nodes send, and what the tests inject."""

    def __init__(self, context) -> None:
        self.node = rclpy.create_node('fault_probe', context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.cmds: list[tuple[float, float, float]] = []  # wall, v, w
        self.odoms: list[tuple[float, float, float]] = []  # wall, v, w of the base
        self.diags: list[tuple[float, DiagnosticStatus]] = []
        # the senders' stamps (their clocks: simulated in lock-step): counts compared by
        # stamp do not depend on when this process's executor took each message
        self.odom_stamps: list[float] = []
        self.diag_stamps: list[tuple[float, DiagnosticStatus]] = []
        self.raw: dict[str, list[tuple[float, bytes]]] = {}
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.sub_cmd = self.node.create_subscription(
            Twist, conventions.CMD_VEL, self._on_cmd, reliable
        )
        self.node.create_subscription(Odometry, conventions.ODOM, self._on_odom, reliable)
        self.node.create_subscription(
            DiagnosticArray,
            conventions.DIAGNOSTICS,
            self._on_diagnostics,
            reliable,
        )
        self.pubs: dict[str, Any] = {}

    def _on_cmd(self, msg: Twist) -> None:
        self.cmds.append((time.monotonic(), *conventions.u_from_twist(msg.linear.x, msg.angular.z)))

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        now, stamp = time.monotonic(), _seconds(msg.header.stamp)
        self.diags.extend((now, s) for s in msg.status)
        self.diag_stamps.extend((stamp, s) for s in msg.status)

    def _on_odom(self, msg: Odometry) -> None:
        self.odom_stamps.append(_seconds(msg.header.stamp))
        t = msg.twist.twist
        self.odoms.append((time.monotonic(), *conventions.u_from_twist(t.linear.x, t.angular.z)))

    def reference(self, topics: dict[str, str]) -> None:
        """Raw subscriptions (reliable, deep) that count what was published on each topic."""
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        for topic, type_name in topics.items():
            name = '/' + topic.lstrip('/')
            self.raw[name] = []
            self.node.create_subscription(
                message_class(type_name),
                name,
                lambda data, n=name: self.raw[n].append((time.monotonic(), data)),
                qos,
                raw=True,
            )

    def publisher(self, cls: type, topic: str, depth: int = 10) -> Any:
        if topic not in self.pubs:
            self.pubs[topic] = self.node.create_publisher(cls, topic, depth)
        return self.pubs[topic]

    def spin_until(
        self, cond: Callable[[], bool], timeout: float, every: Callable[[], None] | None = None
    ) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            if every is not None:
                every()
            self.executor.spin_once(timeout_sec=0.01)
        return cond()

    def spin_for(self, seconds: float, every: Callable[[], None] | None = None) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if every is not None:
                every()
            self.executor.spin_once(timeout_sec=0.01)

    def bad_commands(self) -> int:
        return sum(
            1
            for _, v, w in self.cmds
            if not (math.isfinite(v) and math.isfinite(w))
            or abs(v) > LIMITS[0] + 1e-9
            or abs(w) > LIMITS[1] + 1e-9
        )

    def first_zero_after(self, t: float) -> float | None:
        return next((c[0] for c in self.cmds if c[0] >= t and c[1] == 0.0 and c[2] == 0.0), None)

    def first_moving_after(self, t: float, source: str = 'cmds') -> float | None:
        """The first non-zero command (``cmds``) or base twist (``odoms``) after ``t``."""
        rows = self.odoms if source == 'odoms' else self.cmds
        return next((c[0] for c in rows if c[0] >= t and (c[1], c[2]) != (0.0, 0.0)), None)

    def set_parameter(self, node: str, name: str, value: list[float]) -> tuple[bool, str]:
        client = self.node.create_client(SetParameters, f'/{node}/set_parameters')
        try:
            if not client.wait_for_service(timeout_sec=10.0):
                return False, 'no parameter service'
            p = ParameterMsg(
                name=name,
                value=ParameterValue(
                    type=ParameterType.PARAMETER_DOUBLE_ARRAY, double_array_value=value
                ),
            )
            future = client.call_async(SetParameters.Request(parameters=[p]))
            self.spin_until(future.done, 10.0)
            result = future.result().results[0]
            return result.successful, result.reason
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


def _ms(t0: float | None, t1: float | None) -> float | None:
    return None if t0 is None or t1 is None else round(1e3 * (t1 - t0), 1)


def _running(probe: Probe, n: int = 10, timeout: float = 180.0) -> bool:
    """The loop answers: n non-zero commands arrived, or (when the probe records /clock) the
    simulated clock took n steps, each one the answer to an image in lock-step."""
    clock = probe.raw.get('/' + conventions.CLOCK.lstrip('/'))

    def answered() -> bool:
        moving = sum(1 for c in probe.cmds if (c[1], c[2]) != (0.0, 0.0))
        return moving >= n or (clock is not None and len({d for _, d in clock}) > n)

    return probe.spin_until(answered, timeout)


# --- the closed loop as processes --------------------------------------------------------
def loop_params(mode: str, speed: float = 0.0) -> dict[str, dict[str, Any]]:
    """The three nodes' parameters; ``speed`` paces a lock-step sim (0: as fast as answered)."""
    sim_time = mode != 'realtime'
    return {
        'sim_node': {'mode': mode, 'speed': speed} if mode == 'lockstep' else {'mode': mode},
        'perception_node': {'use_sim_time': sim_time},
        'controller_node': {'use_sim_time': sim_time, 'sync_timeout': 1.0 if sim_time else 0.1},
    }


def start_loop(
    out: Path,
    mode: str,
    tag: str = '',
    extra: dict[str, dict[str, Any]] | None = None,
    nodes: tuple[str, ...] = ('perception_node', 'controller_node', 'sim_node'),
    probe: Probe | None = None,
    speed: float = 0.0,
) -> dict[str, Proc]:
    """Start ``nodes``; the sim last, once ``probe`` sees the controller's cmd_vel publisher.

    An unpaced lock-step run can end in a second of wall time (msg_conventions.md, pace): an
    observer matched later than that sees a parked robot and no run.
    """
    params = loop_params(mode, speed)
    procs = {}
    for name in nodes:
        if name == 'sim_node' and probe is not None and 'controller_node' in nodes:
            probe.spin_until(lambda: probe.sub_cmd.get_publisher_count() > 0, 60.0)
        procs[name] = node_proc(name, {**params[name], **(extra or {}).get(name, {})}, out, tag)
    return procs


def not_running(procs: dict[str, Proc]) -> str:
    """Why the loop did not start: each process's state and the last line of its log."""
    parts = []
    for name, p in procs.items():
        rc = p.proc.poll()
        lines = p.log().strip().splitlines()
        parts.append(f'{name}: {"running" if rc is None else f"exit {rc}"}, {lines[-1:] or "-"}')
    return 'the loop never ran (' + '; '.join(parts) + ')'


def _holds(p: Proc) -> list[str]:
    """The hold / stop messages a node logged so far (its reason for a zero)."""
    return [
        line.split(']: ', 1)[-1]
        for line in p.log().splitlines()
        if 'holding (zero cmd_vel)' in line or 'robot stopped' in line
    ]


def stop_all(procs: dict[str, Proc]) -> None:
    for p in procs.values():
        p.stop()


def case_kill_node(context, out: Path, victim: str, mode: str) -> Row:
    """SIGKILL one node of the running loop; zero (or the base stopped) within how long;
    restart it and see control come back."""
    probe = Probe(context)
    # lock-step at real time: unpaced, the run would be over before the kill
    procs = start_loop(out, mode, f'_{victim}_{mode}', probe=probe, speed=KILL_SPEED)
    row = Row(f'kill_{victim}_{mode}', f'SIGKILL of {victim} mid-run ({mode})')
    try:
        if not _running(probe):
            row.reason = not_running(procs)
            return row
        probe.spin_for(1.0)
        witness = procs['sim_node' if victim == 'controller_node' else 'controller_node']
        n_before = len(_holds(witness))  # a hold said before the kill is not its reason
        t_kill = time.monotonic()
        procs[victim].kill()
        if victim == 'controller_node':  # the base stops: odometry twist zero
            probe.spin_until(
                lambda: any(o[0] > t_kill and (o[1], o[2]) == (0.0, 0.0) for o in probe.odoms),
                10.0,
            )
            t_safe = next(
                (o[0] for o in probe.odoms if o[0] > t_kill and (o[1], o[2]) == (0.0, 0.0)), None
            )
        else:
            probe.spin_until(lambda: probe.first_zero_after(t_kill) is not None, 10.0)
            t_safe = probe.first_zero_after(t_kill)
        row.time_to_safe_ms = _ms(t_kill, t_safe)
        # the witness names the cause once its own timeout expired (up to the timeout plus its
        # watchdog period after the last input); the first zero may come earlier, e.g. a hold
        # already in force
        probe.spin_until(lambda: len(_holds(witness)) > n_before, FEATURE_TIMEOUT + 2.0)
        said = _holds(witness)
        row.reason = said[-1] if said else ''
        t_restart = time.monotonic()
        procs[victim].stop()
        procs[victim] = node_proc(
            victim, loop_params(mode, KILL_SPEED)[victim], out, f'_{victim}_{mode}_2'
        )
        # a restarted controller is a new publisher the probe may match late: the base's
        # odometry (the sim's long-matched one) witnesses its commands
        source = 'odoms' if victim == 'controller_node' else 'cmds'
        probe.spin_until(lambda: probe.first_moving_after(t_restart, source) is not None, 60.0)
        t_back = probe.first_moving_after(t_restart, source)
        row.recovered = t_back is not None
        row.recovery_ms = _ms(t_restart, t_back)
        row.bad_commands = probe.bad_commands()
        bound = FEATURE_TIMEOUT + 0.5 if victim != 'controller_node' or mode == 'realtime' else 2.5
        row.ok = (
            row.time_to_safe_ms is not None
            and row.time_to_safe_ms <= 1e3 * bound
            and row.recovered
            and row.bad_commands == 0
        )
        row.extra['bound_ms'] = 1e3 * bound
        return row
    finally:
        stop_all(procs)
        probe.close()


# --- impossible input against the controller --------------------------------------------
class Feeder:
    """Plays camera_info, odometry and features for a controller process at 10 Hz."""

    def __init__(self, probe: Probe) -> None:
        self.probe = probe
        self.info = probe.publisher(CameraInfo, conventions.CAMERA_INFO)
        self.odom = probe.publisher(Odometry, conventions.ODOM)
        self.feature = probe.publisher(PointStamped, conventions.FEATURE)
        self.image = probe.publisher(Image, conventions.IMAGE, 2)
        self.bad: dict[str, Callable[[Any], None]] = {}
        self._next = 0.0

    def tick(self) -> None:
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + 0.1
        ns = self.probe.node.get_clock().now().nanoseconds
        info = CameraInfo(width=640, height=480)
        info.k = list(PAPER_K)
        odom = Odometry()
        odom.pose.pose.orientation.w = 1.0
        feature = PointStamped()
        for m in (info, odom, feature):  # one stamp, one object each (a corruption stays put)
            m.header.stamp.sec, m.header.stamp.nanosec = ns // 10**9, ns % 10**9
        feature.point.x, feature.point.y = START_PX
        for kind, msg in (('camera_info', info), ('odometry', odom), ('feature', feature)):
            if kind in self.bad:
                self.bad[kind](msg)
        self.info.publish(info)
        self.odom.publish(odom)
        self.feature.publish(feature)


def _stamp(msg: Any, offset_s: float | None) -> None:
    if offset_s is None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
    else:
        msg.header.stamp.sec += int(offset_s)


def _set_k(k: list[float]) -> Callable[[CameraInfo], None]:
    def f(m: CameraInfo) -> None:
        m.k = k

    return f


def _set_q(q: tuple[float, float, float, float]) -> Callable[[Odometry], None]:
    def f(m: Odometry) -> None:
        o = m.pose.pose.orientation
        o.x, o.y, o.z, o.w = q

    return f


def _set_point(px: float, py: float) -> Callable[[PointStamped], None]:
    def f(m: PointStamped) -> None:
        m.point.x, m.point.y = float(px), float(py)

    return f


IMPOSSIBLE: dict[str, tuple[str, str, Callable[[Any], None]]] = {
    'feature_far_outside': ('feature', 'feature at (-5000, -5000) px', _set_point(-5000, -5000)),
    'feature_outside': ('feature', 'feature at (700, 240) px (60 px right)', _set_point(700, 240)),
    'camera_info_huge_f': (
        'camera_info',
        'CameraInfo fx = fy = -1e12',
        _set_k([-1e12, 0.0, 320.0, 0.0, -1e12, 240.0, 0.0, 0.0, 1.0]),
    ),
    'camera_info_nan': (
        'camera_info',
        'CameraInfo fx = NaN',
        _set_k([math.nan, *PAPER_K[1:]]),
    ),
    'camera_info_zero_f': (
        'camera_info',
        'CameraInfo fx = 0 (uncalibrated)',
        _set_k([0.0, *PAPER_K[1:]]),
    ),
    'odom_zero_q': ('odometry', 'odometry quaternion (0, 0, 0, 0)', _set_q((0.0, 0.0, 0.0, 0.0))),
    'odom_x10_q': ('odometry', 'odometry quaternion x10', _set_q((0.0, 0.0, 3.83, 9.24))),
    'odom_tilted_q': (
        'odometry',
        'odometry tilted 30 deg (roll)',
        _set_q((math.sin(math.radians(15)), 0.0, 0.0, math.cos(math.radians(15)))),
    ),
    'feature_stamp_zero': ('feature', 'feature stamp 0', lambda m: _stamp(m, None)),
    'feature_stamp_plus_1h': ('feature', 'feature stamp +1 h', lambda m: _stamp(m, 3600)),
    'feature_stamp_minus_1h': ('feature', 'feature stamp -1 h', lambda m: _stamp(m, -3600)),
    'odom_stamp_plus_1h': ('odometry', 'odometry stamp +1 h', lambda m: _stamp(m, 3600)),
}


def case_impossible(context, out: Path, name: str, controller: Proc | None = None) -> Row:
    """1.5 s of one impossible input into a controlling controller, then good input again."""
    kind, text, corrupt = IMPOSSIBLE[name]
    probe = Probe(context)
    own = controller is None
    if own:
        controller = node_proc('controller_node', {}, out, f'_{name}')
    feeder = Feeder(probe)
    row = Row(f'impossible_{name}', text)
    try:
        if not probe.spin_until(lambda: len(probe.cmds) >= 5, 60.0, feeder.tick):
            row.reason = 'controller never answered'
            return row
        probe.spin_for(0.5, feeder.tick)
        t_bad = time.monotonic()
        feeder.bad[kind] = corrupt
        feeder._next = 0.0
        probe.spin_for(1.5, feeder.tick)
        t_good = time.monotonic()
        feeder.bad.clear()
        probe.spin_until(lambda: probe.first_moving_after(t_good) is not None, 10.0, feeder.tick)
        probe.spin_for(0.3, feeder.tick)
        t_zero = probe.first_zero_after(t_bad)
        row.time_to_safe_ms = _ms(t_bad, t_zero)
        moving_during = [
            c for c in probe.cmds if t_zero and t_zero < c[0] < t_good and c[1:] != (0.0, 0.0)
        ]
        t_back = probe.first_moving_after(t_good)
        row.recovered = t_back is not None
        row.recovery_ms = _ms(t_good, t_back)
        row.bad_commands = probe.bad_commands()
        errors = [
            s
            for t, s in probe.diags
            if t_bad <= t <= t_good + 0.2
            and s.level == DiagnosticStatus.ERROR
            and f'refused {kind}' in s.message
        ]
        log = controller.log()
        warned = [line for line in log.splitlines() if f']: refused {kind}:' in line]
        row.reason = warned[-1].split(']: ', 1)[-1] if warned else ''
        row.extra.update(
            moving_commands_during_fault=len(moving_during),
            error_statuses=len(errors),
            warnings=len(warned),
        )
        row.ok = (
            row.time_to_safe_ms is not None
            and row.time_to_safe_ms <= 500.0
            and not moving_during
            and row.recovered
            and row.bad_commands == 0
            and bool(errors)
            and bool(warned)
            and 'np.' not in row.reason
        )
        return row
    finally:
        if own:
            controller.stop()
        probe.close()


# --- unsafe parameter changes ------------------------------------------------------------
UNSAFE = [
    ('u_min', [0.3, -1.0]),
    ('u_max', [2.0, 2.0]),
    ('u_min', [2.0, 2.0]),
]


def case_unsafe_parameters(context, out: Path) -> list[Row]:
    probe = Probe(context)
    controller = node_proc('controller_node', {}, out, '_params')
    feeder = Feeder(probe)
    rows = []
    try:
        probe.spin_until(lambda: len(probe.cmds) >= 5, 60.0, feeder.tick)
        for name, value in UNSAFE:
            row = Row(f'param_{name}_{"_".join(f"{v:g}" for v in value)}', f'{name} {value}')
            ok, reason = probe.set_parameter('controller_node', name, value)
            probe.spin_for(0.5, feeder.tick)
            row.reason = reason
            row.bad_commands = probe.bad_commands()
            row.ok = not ok and bool(reason) and row.bad_commands == 0
            row.extra['accepted'] = ok
            rows.append(row)
        return rows
    finally:
        controller.stop()
        probe.close()


# --- the recorder killed ------------------------------------------------------------------
def _hash(data: bytes) -> bytes:
    return hashlib.blake2b(bytes(data), digest_size=16).digest()


def _bag_hashes(bag: Path) -> dict[str, list[bytes]]:
    from rosbags.rosbag2 import Reader

    out: dict[str, list[bytes]] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(_hash(raw))
    return out


def recorder_losses(
    reference: dict[str, list[tuple[float, bytes]]],
    bag: dict[str, list[bytes]],
    t0: float,
    t_kill: float,
) -> dict[str, Any]:
    """What the bag lacks of the messages the reference received in [t0, t_kill).

    A kill loses a suffix of what the recorder received (everything after its last flush):
    per topic, a missing message after the last one the bag holds is a crash loss
    (``crash_old``: received more than 1 s before the kill, the promise says none;
    ``crash_recent``: in the last second). A missing message with a later one in the bag was
    never delivered to the recorder (``gaps``: a reliable keep-last publisher overwrote it
    before the recorder, slower than the reference, took it; a clean stop loses it too).
    """
    out: dict[str, Any] = {
        'published_old': 0,
        'published_recent': 0,
        'crash_old': 0,
        'crash_recent': 0,
        'gaps': 0,
        'per_topic': {},
    }
    for topic, msgs in reference.items():
        have: dict[bytes, int] = {}
        for h in bag.get(topic, []):
            have[h] = have.get(h, 0) + 1
        rows = []  # (t, present) in reception order
        for t, data in msgs:
            if t0 <= t < t_kill:
                h = _hash(data)
                present = have.get(h, 0) > 0
                if present:
                    have[h] -= 1
                rows.append((t, present))
        last = max((i for i, (_, p) in enumerate(rows) if p), default=-1)
        topic_counts = {'published': len(rows), 'crash_old': 0, 'crash_recent': 0, 'gaps': 0}
        for i, (t, present) in enumerate(rows):
            old = t < t_kill - 1.0
            out['published_old' if old else 'published_recent'] += 1
            if present:
                continue
            key = 'gaps' if i < last else ('crash_old' if old else 'crash_recent')
            topic_counts[key] += 1
            out[key] += 1
        if rows:
            out['per_topic'][topic] = topic_counts
    return out


def _mcap_opens(bag: Path) -> bool:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    files = list(bag.glob('*.mcap'))
    if len(files) != 1:
        return False
    with files[0].open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        n = sum(1 for _ in reader.iter_decoded_messages())
    return n > 0


def case_kill_recorder(context, out: Path, mode: str, storage: str, run_s: float = 10.0) -> Row:
    """record.py SIGKILLed ``run_s`` into a run; --recover; every message published more than
    1 s before the kill must be in the bag."""
    probe = Probe(context)
    probe.reference(LOOP_TOPICS)
    bag = out / f'bag_{mode}_{storage}'
    recorder = Proc(
        f'record_{mode}_{storage}',
        [
            sys.executable,
            str(RECORD_SCRIPT),
            '--topics',
            *['/' + t.lstrip('/') for t in LOOP_TOPICS],
            '--out',
            str(bag),
            '--storage',
            storage,
        ],
        out / 'logs',
    )
    row = Row(f'kill_recorder_{mode}_{storage}', f'SIGKILL of record.py {run_s:g} s into a run')
    procs: dict[str, Proc] = {}
    try:
        probe.spin_until(lambda: 'recording /cmd_vel' in recorder.log(), 30.0)
        procs = start_loop(out, mode, f'_rec_{mode}_{storage}', probe=probe)
        if not _running(probe, 3):
            row.reason = not_running(procs)
            return row

        def announced() -> set[str]:
            return {
                line.split()[1]
                for line in recorder.log().splitlines()
                if line.startswith('recording /')
            }

        # count from when the recorder subscribed every topic that has messages (+1 s for
        # matching): what was published before it subscribed is not its to lose
        probe.spin_until(lambda: {t for t, m in probe.raw.items() if m} <= announced(), 30.0)
        probe.spin_for(1.0)
        t0 = time.monotonic()
        probe.spin_for(run_s)
        t_kill = time.monotonic()
        recorder.kill()
        probe.spin_for(1.0)
    finally:
        stop_all(procs)
        recorder.stop()
        probe.close()
    rec = subprocess.run(  # from the run folder: the report names the bag, not this machine
        [sys.executable, str(RECORD_SCRIPT.resolve()), '--recover', bag.name],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=bag.parent,
    )
    row.extra['recover'] = rec.stderr.strip().splitlines()[-1:] if rec.stderr else []
    got = _bag_hashes(bag)
    counts = recorder_losses(probe.raw, got, t0, t_kill)
    row.messages_lost = (
        f'crash: {counts["crash_old"]} of {counts["published_old"]} older than 1 s, '
        f'{counts["crash_recent"]} of {counts["published_recent"]} in the last second; '
        f'never delivered to the recorder: {counts["gaps"]}'
    )
    readers = {'rosbags': bool(got)}
    if storage == 'mcap':
        readers['mcap'] = _mcap_opens(bag)
    row.extra.update(readers=readers, run_s=round(t_kill - t0, 2), **counts)
    row.ok = (
        rec.returncode == 0
        and all(readers.values())
        and counts['crash_old'] == 0
        and counts['published_old'] > 0
    )
    return row


# --- large images ---------------------------------------------------------------------------
def case_large_images(
    context, out: Path, width: int, height: int, reliability: str, mode: str
) -> Row:
    """sim -> perception (-> controller in lock-step) with width x height images: what share
    of the frames perception receives, and what its status says."""
    probe = Probe(context)
    extra = {
        'sim_node': {
            'width': width,
            'height': height,
            'cx': width / 2,
            'cy': height / 2,
            'lockstep_timeout': 5.0,
        },
        'perception_node': {'image_reliability': reliability},
        # a step of 16 MB images takes longer than the default 0.5 s on this machine: the
        # wall-time input timeouts would answer it with a hold's zero, which steps the sim
        'controller_node': {'feature_timeout': 3.0, 'odom_timeout': 3.0},
    }
    nodes = ('perception_node', 'sim_node')
    if mode == 'lockstep':  # the closed loop: each image waits for its answer
        nodes = ('perception_node', 'controller_node', 'sim_node')
    procs = start_loop(
        out, mode, f'_{width}x{height}_{reliability}_{mode}', extra, nodes, probe=probe
    )
    row = Row(
        f'images_{width}x{height}_{reliability}_{mode}',
        f'{width} x {height} images, image_reliability {reliability}, {mode}',
    )
    try:

        def perception_frames() -> list[tuple[float, int]]:
            """(stamp, frames received) of each of perception's statuses."""
            return [
                (t, int({kv.key: kv.value for kv in s.values}.get('frames', 0)))
                for t, s in probe.diag_stamps
                if s.name.endswith('perception_node: feature')
            ]

        def odoms_until(t: float) -> int:
            return sum(1 for stamp in probe.odom_stamps if stamp <= t)

        # frames received (perception's count, on its /diagnostics) against the sim's steps
        # (odometry, one per step) stamped up to the same status's stamp: by the nodes'
        # clocks, so a late turn of this process's executor does not count steps twice
        probe.spin_until(lambda: any(f > 0 for _, f in perception_frames()), 30.0)
        probe.spin_for(1.0)
        n_before = len(perception_frames())
        probe.spin_for(15.0)
        window = perception_frames()[n_before:]
        if len(window) < 2:
            row.reason = 'perception sent no status'
            return row
        (ta, f0), (tb, f1) = window[0], window[-1]
        n0, n1 = odoms_until(ta), odoms_until(tb)
        sent = n1 - n0
        got = f1 - f0
        row.extra.update(published=sent, received=got)
        statuses = [
            s.message for _, s in probe.diags if s.name.endswith('perception_node: feature')
        ]
        dropped = [m for m in statuses if 'dropped' in m]
        row.reason = (dropped or statuses or [''])[-1]
        row.messages_lost = f'{max(sent - got, 0)} of {sent} frames not received'
        # the promise: frames arrive (>= 90 %); where the machine cannot carry them in real
        # time, the status says they are dropped, with the rate received
        # best_effort is the comparison (frames of this size lose fragments): its promise is
        # only that the status names the drops
        row.ok = sent > 0 and (
            'dropped' in row.reason
            if reliability == 'best_effort'
            else got >= 0.9 * sent or (mode == 'realtime' and 'dropped' in row.reason)
        )
        return row
    finally:
        stop_all(procs)
        probe.close()


# --- report -----------------------------------------------------------------------------
def run_cases(names: list[str], out: Path) -> list[Row]:
    rows: list[Row] = []
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        for name in names:
            print(f'[fault_injection] {name}', flush=True)
            rows.extend(CASES[name](context, out))
            print(f'  -> {json.dumps(asdict(rows[-1]))[:400]}', flush=True)
    finally:
        rclpy.shutdown(context=context)
    return rows


CASES: dict[str, Callable[[Any, Path], list[Row]]] = {}
for _mode in ('realtime', 'lockstep'):
    for _storage in ('mcap', 'sqlite3'):
        CASES[f'kill_recorder_{_mode}_{_storage}'] = lambda c, o, m=_mode, s=_storage: [
            case_kill_recorder(c, o, m, s)
        ]
for _victim, _mode in (
    ('sim_node', 'realtime'),
    ('sim_node', 'lockstep'),
    ('perception_node', 'realtime'),
    ('controller_node', 'realtime'),
    ('controller_node', 'lockstep'),
):
    CASES[f'kill_{_victim}_{_mode}'] = lambda c, o, v=_victim, m=_mode: [case_kill_node(c, o, v, m)]
for _name in IMPOSSIBLE:
    CASES[f'impossible_{_name}'] = lambda c, o, n=_name: [case_impossible(c, o, n)]
CASES['unsafe_parameters'] = case_unsafe_parameters
for _w, _h, _rel, _mode in (
    (1920, 1080, 'auto', 'lockstep'),
    (1920, 1080, 'best_effort', 'lockstep'),
    (4000, 4000, 'auto', 'lockstep'),
    (4000, 4000, 'best_effort', 'lockstep'),
    (1920, 1080, 'auto', 'realtime'),
    (4000, 4000, 'auto', 'realtime'),
):
    CASES[f'images_{_w}x{_h}_{_rel}_{_mode}'] = lambda c, o, w=_w, h=_h, r=_rel, m=_mode: [
        case_large_images(c, o, w, h, r, m)
    ]

#!/usr/bin/env python3
"""Identify a robot base through cmd_vel and odom: its delay, speed gains and acceleration limits.

The first step of a bring-up (README, "On a real robot"): drives a short, bounded excitation
(``tools/base_identification.py``: forward and back, then a turn each way, twice, the second at
half the amplitude; about 17 s with the defaults), records what it sent and what odometry saw,
fits the base model the controller predicts with, prints the figures with their uncertainty and
writes a controller parameter file (``--out``; pass it to controller_node with
``--ros-args --params-file``, or to ``scripts/run_demo.py --params``).

    # against the simulator, in simulated time (another terminal, or &):
    bash scripts/env.sh python -m ibvs_sim_ros.nodes.sim_node --ros-args -p mode:=simtime \\
        -p speed:=1.0 -p cmd_delay:=0.15 -p angular_gain:=0.85 -p linear_gain:=1.1 -p a_max:=1.0
    bash scripts/env.sh python scripts/identify_base.py --out out/identify/base.yaml \\
        --ros-args -p use_sim_time:=true
    # a real robot (remap to its topics; lift it or give it room: 1 m by default):
    bash scripts/env.sh python scripts/identify_base.py --max-speed 0.2 --max-turn 0.5 \\
        --max-distance 0.8 --ros-args -r cmd_vel:=/base/cmd_vel -r odom:=/base/odom

Safety: every command is within ``--max-speed`` and ``--max-turn``; the robot stops (zero
commands) at the end, on SIGINT/SIGTERM (Ctrl-C) in every state, when it is farther than
``--max-distance`` from its start, when odometry is silent for ``--odom-timeout`` s of its
clock (or 5 s more of wall time: a simulated clock stops with its simulator), and after
``--timeout`` wall seconds. Odometry must measure the motion independently of the base's own
calibration (a gyro for the heading, or external tracking): wheel odometry computed with the
same wrong wheel base reports the commanded turn rate, and the gain then reads as 1.

Exit codes: 0 identified and written; 1 stopped early or the fit failed; 2 bad arguments;
128 + N stopped by signal N.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.node_support.node_main import StopSignals
from ibvs_ilqg_ros.tools import base_identification as bi

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
STOP_REPEATS = 5  # zero commands sent at the end (a lost message must not leave it moving)
CONFIRM_S = 0.1  # wall s a silent odometry must last beyond --odom-timeout to stop the run
WALL_GRACE_S = 5.0  # wall s beyond --odom-timeout without odometry (a simulator paced slowly)


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--max-speed', type=float, default=0.3, help='largest |linear.x| (m/s)')
    ap.add_argument('--max-turn', type=float, default=0.6, help='largest |angular.z| (rad/s)')
    ap.add_argument(
        '--max-distance', type=float, default=1.0, help='stop beyond this from the start (m)'
    )
    ap.add_argument('--hold', type=float, default=1.5, help='s each speed is held')
    ap.add_argument('--rest', type=float, default=1.0, help='s at rest between the parts')
    ap.add_argument('--rounds', type=int, default=2, help='round r at 1/r of the amplitudes')
    ap.add_argument('--rate', type=float, default=20.0, help='command rate (Hz, node clock)')
    ap.add_argument('--max-delay', type=float, default=0.6, help='largest delay searched (s)')
    ap.add_argument('--odom-timeout', type=float, default=1.0, help='s without odometry: stop')
    ap.add_argument('--startup-timeout', type=float, default=30.0, help='wall s to wait for odom')
    ap.add_argument('--timeout', type=float, default=300.0, help='wall s for the whole run')
    ap.add_argument('--stamped', action='store_true', help='send TwistStamped, not Twist')
    ap.add_argument(
        '--out', default='out/identify/controller_base.yaml', help='controller params file'
    )
    ap.add_argument('--json', default=None, help='also write the figures and samples here')
    args = ap.parse_args(argv)
    positive = ('max_speed', 'max_turn', 'max_distance', 'hold', 'rest', 'rate', 'max_delay')
    for name in (*positive, 'odom_timeout', 'startup_timeout', 'timeout'):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0.0):
            ap.error(f'--{name.replace("_", "-")} = {v}: must be a finite number > 0')
    try:
        args.excitation = bi.ExcitationConfig(
            args.max_speed, args.max_turn, args.max_distance, args.hold, args.rest, args.rounds
        )
    except ValueError as e:
        ap.error(str(e))
    return args


class Exciter(Node):
    """Sends the excitation on cmd_vel at ``rate`` Hz of its clock and records odometry."""

    def __init__(self, args: argparse.Namespace, **kwargs) -> None:
        super().__init__('identify_base', **kwargs)
        self.args = args
        self.segments = bi.excitation(args.excitation)
        self.samples = bi.Samples()
        self.guard = bi.Guard(args.max_distance, args.odom_timeout)
        self.t_start: float | None = None
        self.last_odom: float | None = None
        self.last_odom_wall: float | None = None
        self.pose = (0.0, 0.0)
        self.done = ''  # why it ended ('' while running)
        # when odometry first looked silent (wall s): believed only if it still is on a tick
        # CONFIRM_S later, after the executor has read what waited in the queue (a process
        # paused on a loaded machine finds its timer due before the odometry it missed)
        self.silent_since: float | None = None
        self.finished = False  # the whole excitation ran
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.msg_type = TwistStamped if args.stamped else Twist
        self.pub = self.create_publisher(self.msg_type, conventions.CMD_VEL, reliable)
        self.create_subscription(Odometry, conventions.ODOM, self.on_odom, reliable)
        self.create_timer(1.0 / args.rate, self.tick)

    def now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def on_odom(self, msg: Odometry) -> None:
        t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw = conventions.yaw_from_quaternion(q.x, q.y, q.z, q.w)
        if not all(math.isfinite(v) for v in (t, p.x, p.y, yaw)):
            return
        self.last_odom = self.now()
        self.last_odom_wall = time.monotonic()
        self.pose = (p.x, p.y)
        if self.t_start is not None and not self.done:
            self.samples.add_odom(t, p.x, p.y, yaw)

    def send(self, v: float, wz: float) -> None:
        msg = self.msg_type()
        twist = msg.twist if isinstance(msg, TwistStamped) else msg
        if isinstance(msg, TwistStamped):
            msg.header.stamp = self.get_clock().now().to_msg()
            msg.header.frame_id = conventions.BASE_FRAME
        twist.linear.x, twist.angular.z = float(v), float(wz)
        self.pub.publish(msg)

    def tick(self) -> None:
        if self.done:
            return
        now = self.now()
        if self.last_odom is None or now <= 0.0:
            return  # waiting for odometry (and, in simulated time, a clock)
        if self.t_start is None:
            self.t_start = now
            self.get_logger().info(
                f'excitation: {bi.duration(self.segments):.1f} s, |v| <= {self.args.max_speed} '
                f'm/s, |wz| <= {self.args.max_turn} rad/s, within {self.args.max_distance} m'
            )
        reason = self.guard.check(now, self.last_odom, *self.pose)
        if reason.startswith('no odometry'):
            wall = time.monotonic()
            if self.silent_since is None:
                self.silent_since = wall
            if wall - self.silent_since < CONFIRM_S:
                return  # no new command meanwhile: the base keeps the last, briefly
        else:
            self.silent_since = None
        if reason:
            self.stop(reason)
            return
        elapsed = now - self.t_start
        if elapsed >= bi.duration(self.segments) + self.args.rest:
            self.finished = True
            self.stop('excitation done')
            return
        v, wz = bi.command_at(self.segments, elapsed)
        self.send(v, wz)
        self.samples.add_sent(now, v, wz)

    def stop(self, reason: str) -> None:
        """Zero, several times; nothing is sent after."""
        if not self.done:
            self.done = reason
        for _ in range(STOP_REPEATS):
            self.send(0.0, 0.0)


def run(args: argparse.Namespace, ros_argv: list[str]) -> int:
    with StopSignals() as stop:
        rclpy.init(
            args=['identify_base', *ros_argv], signal_handler_options=SignalHandlerOptions.NO
        )
        node = Exciter(args)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        wall0 = time.monotonic()
        try:
            while not node.done:
                ex.spin_once(timeout_sec=0.02)
                wall = time.monotonic() - wall0
                if stop.received is not None:
                    node.stop(f'signal {stop.received}')
                elif node.t_start is None and wall > args.startup_timeout:
                    node.stop(
                        f'no odometry on {node.resolve_topic_name(conventions.ODOM)} '
                        f'within {args.startup_timeout} s'
                    )
                elif wall > args.timeout:
                    node.stop(f'--timeout {args.timeout} s of wall time')
                elif (
                    node.t_start is not None
                    and time.monotonic() - node.last_odom_wall > args.odom_timeout + WALL_GRACE_S
                ):  # in simulated time no clock ticks the timer once the source has died
                    node.stop(f'no odometry for {args.odom_timeout + WALL_GRACE_S} s of wall time')
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:  # the zeros on their way
                ex.spin_once(timeout_sec=0.02)
        finally:
            node.stop(node.done or 'exit')
            ex.remove_node(node)
            ex.shutdown()
            node.destroy_node()
            rclpy.try_shutdown()
    print(f'identify_base: {node.done}', file=sys.stderr)
    if stop.received is not None:
        return 128 + stop.received
    if not node.finished:
        return EXIT_FAILED
    s = node.samples
    try:
        ident = bi.identify(s, max_delay=args.max_delay)
    except ValueError as e:
        print(f'identify_base: {e}', file=sys.stderr)
        return EXIT_FAILED
    print(ident.summary())
    span = f'{ident.span_s:.1f} s of odometry, {ident.samples} intervals'
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(bi.params_file(ident, note=span))
    print(f'wrote {out}')
    if args.json:
        data = {
            'command': 'scripts/identify_base.py ' + ' '.join(sys.argv[1:]),
            'identification': {
                k: (v.__dict__ if isinstance(v, bi.Estimate) else v)
                for k, v in ident.__dict__.items()
            },
            'samples': s.__dict__,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(_finite(data), indent=1))
        print(f'wrote {args.json}')
    return EXIT_OK


def _finite(x):
    """JSON has no infinity (an unlimited acceleration): null instead."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ros_argv: list[str] = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_argv = argv[:i], argv[i:]
    return run(parse_args(argv), ros_argv)


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""Latency that controller_node adds: feature message in -> cmd_vel out, median and p99.

    bash scripts/env.sh python scripts/bench_controller_latency.py            # N = 20, 200 steps
    bash scripts/env.sh python scripts/bench_controller_latency.py --N 30 --json out/lat.json

Runs the node in-process (SingleThreadedExecutor, as the in-process demo does) in a closed loop
from the paper's start: the plant is the exact unicycle of ``ibvs_ilqg_ros.common.geometry``,
observed through the paper's K, so every solve sees a new state as in a real run. Each step
publishes odometry and then the feature with one stamp, and times from just before the feature's
``publish`` to the arrival of the answering ``cmd_vel`` (wall clock, ``perf_counter``); the
solve time the node reports on ``ibvs/error`` splits that into solve and node overhead
(subscription, hand-over to the worker thread, conversions, publishing, DDS in both directions).
The node keeps regulating at the goal (``stop_at_goal: false``) so every step is a solve.
Prints the statistics and saves them as JSON, and a histogram PNG when matplotlib is there.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.common.geometry import (
    integrate_unicycle,
    odom_pose,
    paper_state,
    pose_from_paper_state,
)
from ibvs_ilqg_ros.nodes.controller_node import ControllerNode

PAPER_K = paper_scenario.K
START = paper_scenario.START
FEATURE = np.array([0.0, 0.0])  # world (X, Z) of the ground feature


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--N', type=int, default=20, help='prediction steps (default 20)')
    ap.add_argument(
        '--mode',
        choices=('paper', 'robust'),
        default=None,
        help="controller mode (default: config/controller.yaml's)",
    )
    ap.add_argument('--steps', type=int, default=200, help='closed-loop steps to time')
    ap.add_argument('--warmup', type=int, default=5, help='first steps left out of the figures')
    ap.add_argument('--json', default='out/bench_controller_latency.json', help='JSON output')
    ap.add_argument(
        '--plot',
        default='out/bench_controller_latency.png',
        help='histogram PNG (needs matplotlib; empty string: none)',
    )
    return ap.parse_args(argv)


def summary(values_ms: list[float]) -> dict[str, float]:
    a = np.asarray(values_ms)
    return {
        'median_ms': float(np.median(a)),
        'p99_ms': float(np.percentile(a, 99)),
        'mean_ms': float(np.mean(a)),
        'max_ms': float(np.max(a)),
        'min_ms': float(np.min(a)),
    }


class Bench:
    """The controller plus a node that plays camera, perception and robot base."""

    def __init__(self, ctx: Context, N: int, mode: str | None) -> None:
        overrides = [
            Parameter('N', value=N),
            Parameter('stop_at_goal', value=False),
            Parameter('feature_timeout', value=5.0),
            Parameter('odom_timeout', value=5.0),
        ]
        if mode is not None:
            overrides.append(Parameter('mode', value=mode))
        self.node = ControllerNode(context=ctx, parameter_overrides=overrides)
        self.io = rclpy.create_node('bench_controller_io', context=ctx)
        self.info_pub = self.io.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
        self.odom_pub = self.io.create_publisher(Odometry, conventions.ODOM, 10)
        self.feature_pub = self.io.create_publisher(PointStamped, conventions.FEATURE, 10)
        self.cmd: tuple[float, Twist] | None = None
        self.solve_ms: float | None = None
        self.io.create_subscription(Twist, conventions.CMD_VEL, self._on_cmd, 10)
        self.io.create_subscription(Float64MultiArray, conventions.ERROR, self._on_error, 10)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.io)

    def _on_cmd(self, msg: Twist) -> None:
        self.cmd = (time.perf_counter(), msg)

    def _on_error(self, msg: Float64MultiArray) -> None:
        self.solve_ms = msg.data[conventions.ERROR_FIELDS.index('solve_ms')]

    def spin_until(self, done, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.001)
        return done()

    def camera_info(self) -> None:
        msg = CameraInfo()
        msg.width, msg.height = 640, 480
        msg.k = [float(v) for v in PAPER_K.ravel()]
        self.info_pub.publish(msg)
        if not self.spin_until(lambda: self.node._camera is not None, 10.0):
            raise RuntimeError('controller_node did not receive camera_info')

    def step(self, odom: tuple[float, float, float], px: float, py: float) -> tuple:
        """One feature -> cmd_vel round trip: (latency s, solve ms, (v, w))."""
        stamp = self.io.get_clock().now().to_msg()
        o = Odometry()
        o.header.stamp, o.header.frame_id = stamp, conventions.ODOM_FRAME
        o.pose.pose.position.x, o.pose.pose.position.y = odom[0], odom[1]
        q = o.pose.pose.orientation
        q.x, q.y, q.z, q.w = conventions.quaternion_from_yaw(odom[2])
        self.odom_pub.publish(o)
        f = PointStamped()
        f.header.stamp, f.header.frame_id = stamp, conventions.CAMERA_FRAME
        f.point.x, f.point.y = px, py
        self.cmd, self.solve_ms = None, None
        t0 = time.perf_counter()
        self.feature_pub.publish(f)
        if not self.spin_until(lambda: self.cmd is not None, 10.0):
            raise RuntimeError('no cmd_vel answered the feature within 10 s')
        t1, cmd = self.cmd
        self.spin_until(lambda: self.solve_ms is not None, 1.0)
        return t1 - t0, self.solve_ms, conventions.u_from_twist(cmd.linear.x, cmd.angular.z)

    def close(self) -> None:
        self.node.destroy_node()
        self.io.destroy_node()
        self.executor.shutdown()


def run(args: argparse.Namespace) -> dict:
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        bench = Bench(ctx, args.N, args.mode)
        try:
            return loop(bench, args)
        finally:
            bench.close()
    finally:
        rclpy.shutdown(context=ctx)


def loop(bench: Bench, args: argparse.Namespace) -> dict:
    bench.camera_info()
    h = bench.node.policy.controller.config.h
    T = bench.node.policy.controller.config.T
    origin = pose = pose_from_paper_state(np.array(START), FEATURE, h)
    latency, solve, overhead, final = [], [], [], None
    for k in range(args.steps + args.warmup):
        state = paper_state(pose, FEATURE, h)
        if state is None:
            print(f'step {k}: the feature went behind the camera, stopping')
            break
        px, py = conventions.normalized_to_pixel(state[0], state[1], PAPER_K)
        lat, solve_ms, (v, w) = bench.step(odom_pose(pose, origin), px, py)
        if not (math.isfinite(v) and math.isfinite(w)):
            raise RuntimeError(f'non-finite command at step {k}')
        if k >= args.warmup:
            latency.append(lat * 1e3)
            if solve_ms is not None and solve_ms > 0.0:
                solve.append(solve_ms)
                overhead.append(lat * 1e3 - solve_ms)
        pose = integrate_unicycle(pose, v, w, T)
        final = state
        if (k + 1) % 50 == 0:
            print(f'  step {k + 1}: median latency so far {statistics.median(latency):.2f} ms')
    err = np.asarray(final) - np.array(paper_scenario.TARGET)
    return {
        'N': args.N,
        'mode': bench.node.policy.controller.config.mode,
        'constraints': bench.node.policy.controller.config.constraints,
        'T': T,
        'steps': len(latency),
        'executor': 'SingleThreadedExecutor, in-process',
        'machine': f'{platform.machine()}, {platform.python_implementation()} '
        f'{platform.python_version()}, shared cores (noisy)',
        'latency': summary(latency),
        'solve': summary(solve) if solve else None,
        'overhead': summary(overhead) if overhead else None,
        'sync_misses': bench.node.sync_misses,
        'final_error_px': float(np.hypot(*paper_scenario.CAMERA.pixel_offset(err[0], err[1]))),
        'final_error_deg': float(math.degrees(abs(conventions.wrap_angle(err[2])))),
        'latency_ms_all': latency,
    }


def report(result: dict) -> None:
    def line(name: str, s: dict | None) -> None:
        if s:
            print(
                f'{name:>9}: median {s["median_ms"]:7.3f} ms   p99 {s["p99_ms"]:7.3f} ms   '
                f'max {s["max_ms"]:7.3f} ms'
            )

    print(
        f'controller_node latency, feature in -> cmd_vel out, N = {result["N"]}, mode '
        f'{result["mode"]} ({result["constraints"]}), {result["steps"]} closed-loop steps '
        f'({result["executor"]})'
    )
    line('latency', result['latency'])
    line('solve', result['solve'])
    line('overhead', result['overhead'])
    print(
        f'closed loop ended at {result["final_error_px"]:.3f} px, '
        f'{result["final_error_deg"]:.3f} deg'
    )


def plot(result: dict, path: str) -> None:
    try:
        import matplotlib

        matplotlib.use('Agg')
        import matplotlib.pyplot as plt
    except ImportError:
        print('matplotlib not installed: no histogram')
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(result['latency_ms_all'], bins=40)
    s = result['latency']
    for q, style in (('median_ms', '-'), ('p99_ms', '--')):
        ax.axvline(s[q], color='k', linestyle=style, label=f'{q[:-3]} {s[q]:.2f} ms')
    ax.set_xlabel('feature -> cmd_vel latency (ms)')
    ax.set_ylabel('steps')
    ax.set_title(f'controller_node, N = {result["N"]}, mode {result["mode"]}')
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    print(f'saved {path}')


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    result = run(args)
    report(result)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=2) + '\n')
    print(f'saved {args.json}')
    if args.plot:
        plot(result, args.plot)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())

#!/usr/bin/env python3
"""The first start of controller_node: time to its first cmd_vel and to the compiled passes.

    bash scripts/env.sh python scripts/bench_first_start.py            # numba's cache as it is
    bash scripts/env.sh python scripts/bench_first_start.py --cold     # an empty cache, as
                                                                       # after an install

Starts the ``controller_node`` executable (``--cold``: with ``NUMBA_CACHE_DIR`` an empty folder,
so every kernel compiles, as on the first start after ``pip install`` or ``colcon build``), feeds
it CameraInfo, odometry and a feature of the paper's start state at 1/T, and prints the wall
seconds from the process start to its log lines and to the first cmd_vel, then stops it with
SIGINT (its exit code and stop time too). Writes the figures to ``<out>/first_start*.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import CameraInfo

from ibvs_ilqg_ros.common import conventions

K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)
START = (0.5, 0.1, 0.0)  # the paper's start (x, y, theta)
MARKS = {
    'compiling': 'compiling the solver passes',
    'loading': 'loading the compiled solver passes',
    'ready': 'controller ready',
    'compiled': 'compiled the solver passes in',
    'cache_loaded': 'cache loaded in',
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--cold', action='store_true', help='an empty numba cache (first start)')
    ap.add_argument('--timeout', type=float, default=300.0, help='wall s to wait for the passes')
    ap.add_argument('--out', default='out', help='folder of the JSON figures (default: out)')
    args = ap.parse_args()

    env = dict(os.environ)
    cache = tempfile.mkdtemp(prefix='numba-cache-') if args.cold else None
    if cache:
        env['NUMBA_CACHE_DIR'] = cache
    exe = Path(sys.prefix) / 'lib' / 'ibvs_ilqg_ros' / 'controller_node'
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [str(exe)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    lines: queue.Queue[tuple[float, str]] = queue.Queue()
    log: list[tuple[float, str]] = []

    def read() -> None:
        for line in proc.stdout:
            lines.put((time.monotonic() - t0, line.rstrip()))

    threading.Thread(target=read, daemon=True).start()

    ctx = Context()
    rclpy.init(context=ctx)
    io = rclpy.create_node('first_start_io', context=ctx)
    info_pub = io.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
    odom_pub = io.create_publisher(Odometry, conventions.ODOM, 10)
    feat_pub = io.create_publisher(PointStamped, conventions.FEATURE, 10)
    cmds: list[float] = []
    io.create_subscription(
        Twist, conventions.CMD_VEL, lambda _m: cmds.append(time.monotonic() - t0), 10
    )
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(io)
    info = CameraInfo(width=640, height=480)
    info.k = [float(v) for v in K.ravel()]
    px, py = conventions.normalized_to_pixel(START[0], START[1], K)
    marks: dict[str, float] = {}
    next_pub = 0.0
    try:
        while time.monotonic() - t0 < args.timeout:
            while not lines.empty():
                t, line = lines.get()
                log.append((t, line))
                for key, text in MARKS.items():
                    if text in line and key not in marks:
                        marks[key] = t
            if ('compiled' in marks or 'cache_loaded' in marks) and cmds:
                break
            if proc.poll() is not None:
                break
            now = time.monotonic()
            if now >= next_pub:  # one step of inputs every T = 0.15 s
                next_pub = now + 0.15
                stamp = io.get_clock().now().to_msg()
                info.header.stamp = stamp
                info_pub.publish(info)
                odom = Odometry()
                odom.header.stamp = stamp
                odom.header.frame_id = conventions.ODOM_FRAME
                q = odom.pose.pose.orientation
                q.x, q.y, q.z, q.w = conventions.quaternion_from_yaw(
                    conventions.yaw_from_theta(START[2])
                )
                odom_pub.publish(odom)
                feat = PointStamped()
                feat.header.stamp = stamp
                feat.header.frame_id = conventions.CAMERA_FRAME
                feat.point.x, feat.point.y = px, py
                feat_pub.publish(feat)
            executor.spin_once(timeout_sec=0.01)
        cmds_seen = len(cmds)
        t_stop = time.monotonic()
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        stop_s = time.monotonic() - t_stop
    finally:
        executor.shutdown()
        io.destroy_node()
        rclpy.try_shutdown(context=ctx)
    time.sleep(0.2)
    while not lines.empty():
        log.append(lines.get())
    figures = {
        'cold_cache': bool(cache),
        'first_cmd_vel_s': cmds[0] if cmds else None,
        'cmd_vel_before_the_compiled_passes': sum(
            1 for t in cmds if t < marks.get('compiled', marks.get('cache_loaded', 1e9))
        ),
        'cmd_vel_total': cmds_seen,
        **{f'{k}_s': v for k, v in marks.items()},
        'exit_code_after_sigint': code,
        'stop_s': stop_s,
    }
    for t, line in log:
        if any(text in line for text in MARKS.values()) or 'Traceback' in line:
            print(f'{t:7.2f} s  {line}')
    print(json.dumps(figures, indent=2))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = 'first_start_cold.json' if cache else 'first_start.json'
    (out / name).write_text(json.dumps(figures, indent=2) + '\n')
    return 0 if cmds and code == 0 else 1


if __name__ == '__main__':
    sys.exit(main())

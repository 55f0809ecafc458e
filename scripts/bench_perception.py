"""Frames per second of the feature extraction, core and node, on 640 x 480 mono8.

    bash scripts/env.sh python scripts/bench_perception.py [--frames 2000] [--out FILE.json]

Core: ``FeatureTracker.update`` / ``detect`` on one core (OpenCV single-threaded, the process
pinned to one CPU when the OS allows it) over pre-rendered simulator frames of a disc moving
across the image with Gaussian noise (sigma 5), in the cases the node meets: tracking (window
around the last detection), a cold whole-frame search, Otsu, bgr8 input, and the whole-frame
search without the coarse pass for comparison. Node: a publisher node, perception_node and a
subscriber in one process on one executor, one image in flight at a time (publish, spin until
its feature arrives), so frames/s = 1 / round trip including DDS transport and (de)serialising.
Prints a table and saves the figures as JSON (default docs/perception_benchmark.json). The
machine is shared: figures are noisy, compare them with the load average saved beside them;
the rate at the median latency is less affected by preemption than the mean rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.perception.feature import DetectorConfig, FeatureTracker, detect, find_feature
from ibvs_sim_ros.core.render import render

REPO = Path(__file__).resolve().parents[1]

K = paper_scenario.K  # the paper's intrinsics (docs/spec.md §1)


def default_config(**changes) -> DetectorConfig:
    text = (REPO / 'ibvs_ilqg_ros' / 'config' / 'perception.yaml').read_text()
    values = yaml.safe_load(text)['perception_node']['ros__parameters']
    return dataclasses.replace(DetectorConfig.from_dict(values), **changes)


def frames(n: int, encoding: str = 'mono8', seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    """n images of a disc on a Lissajous path (about 2 px per frame), noise sigma 5."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    uv = np.column_stack((320 + 280 * np.sin(t / 140.0), 240 + 200 * np.sin(t / 97.0 + 1.0)))
    out = []
    for px, py in uv:
        x, y = conventions.pixel_to_normalized(px, py, K)
        out.append(
            render(np.array([3 * x, 3 * y, 3.0]), K, noise_sigma=5.0, rng=rng, encoding=encoding)
        )
    return out, uv


def time_core(images, step, repeats: int = 3) -> dict:
    """Best of ``repeats`` passes over the images: frames/s and per-frame latency percentiles."""
    best = None
    for _ in range(repeats):
        lat = np.empty(len(images))
        t0 = time.perf_counter()
        for i, img in enumerate(images):
            s = time.perf_counter()
            step(img)
            lat[i] = time.perf_counter() - s
        total = time.perf_counter() - t0
        if best is None or total < best[0]:
            best = (total, lat)
    total, lat = best
    return {
        'frames_per_s': len(images) / total,
        'frames_per_s_at_median': float(1.0 / np.median(lat)),  # less hit by preemption
        'median_ms': float(np.median(lat) * 1e3),
        'p99_ms': float(np.percentile(lat, 99) * 1e3),
        'max_ms': float(lat.max() * 1e3),
    }


def bench_core(n: int) -> tuple[dict, float]:
    mono, uv = frames(n)
    bgr, _ = frames(min(n, 500), 'bgr8', seed=1)
    cfg = default_config()
    results = {}

    tracker = FeatureTracker(cfg)
    errs = []

    def track(img):
        b = tracker.update(img)
        errs.append(b)

    results['tracking (default)'] = time_core(mono, track)
    hits = [b for b in errs[-n:] if b is not None]
    found = len(hits) / n
    err = np.hypot(*(np.array([(b.u, b.v) for b in errs[-n:]]) - uv).T)
    cold = default_config(roi_half_size=0)
    results['cold whole-frame search'] = time_core(mono, lambda img: detect(img, cold))
    tracker_otsu = FeatureTracker(default_config(threshold_mode='otsu'))
    results['tracking, otsu'] = time_core(mono, tracker_otsu.update)
    otsu_cold = default_config(threshold_mode='otsu', roi_half_size=0)
    results['cold search, otsu'] = time_core(mono, lambda img: detect(img, otsu_cold))
    tracker_bgr = FeatureTracker(cfg)
    results['tracking, bgr8 input'] = time_core(bgr, lambda img: tracker_bgr.update(img, 'bgr8'))
    plain = default_config(roi_half_size=0, coarse_factor=1)
    few = mono[: max(50, n // 10)]
    results['cold search without coarse pass'] = time_core(
        few, lambda img: find_feature(img, 'mono8', plain)
    )
    print(f'  tracking: found in {found:.1%} of frames, max centroid error {err.max():.3f} px')
    return results, float(err.max())


def bench_node(n: int) -> dict:
    import rclpy
    from geometry_msgs.msg import PointStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode

    images, _ = frames(min(n, 400))
    ctx = Context()
    rclpy.init(context=ctx)
    ns = f'/perception_bench_{os.getpid()}'  # no crosstalk with other runs on the domain
    node = PerceptionNode(context=ctx, namespace=ns)
    peer = rclpy.create_node('perception_bench_peer', context=ctx, namespace=ns)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(peer)
    received = []
    pub = peer.create_publisher(Image, conventions.IMAGE, qos_profile_sensor_data)
    info = peer.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
    peer.create_subscription(PointStamped, conventions.FEATURE_NORMALIZED, received.append, 10)

    def spin_until(done, timeout):
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
        return done()

    spin_until(
        lambda: pub.get_subscription_count() > 0 and node.count_publishers(conventions.IMAGE) > 0,
        5.0,
    )
    msg_info = CameraInfo(width=640, height=480)
    msg_info.k = [float(v) for v in K.ravel()]
    info.publish(msg_info)
    spin_until(lambda: node.camera is not None, 5.0)

    def message(img, i):
        m = Image(height=480, width=640, encoding='mono8', step=640)
        m.header.stamp.sec, m.header.stamp.nanosec = i // 1000, (i % 1000) * 1000
        m.header.frame_id = conventions.CAMERA_FRAME
        m.data = img.tobytes()
        return m

    lat, lost = [], 0
    total = 0.0
    for i in range(n):
        m = message(images[i % len(images)], i)
        before = len(received)
        s = time.perf_counter()
        pub.publish(m)
        if not spin_until(lambda b=before: len(received) > b, 1.0):
            lost += 1
            continue
        dt = time.perf_counter() - s
        total += dt
        lat.append(dt)
    lat = np.array(lat)
    ex.shutdown()
    node.destroy_node()
    peer.destroy_node()
    rclpy.shutdown(context=ctx)
    return {
        'frames_per_s': len(lat) / total if total > 0 else 0.0,
        'median_ms': float(np.median(lat) * 1e3),
        'p99_ms': float(np.percentile(lat, 99) * 1e3),
        'lost': lost,
        'frames': n,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=2000, help='frames per core case')
    parser.add_argument('--node-frames', type=int, default=500, help='round trips through the node')
    parser.add_argument('--out', type=Path, default=REPO / 'docs' / 'perception_benchmark.json')
    parser.add_argument('--no-node', action='store_true', help='core only (no rclpy)')
    args = parser.parse_args()
    if args.frames < 10 or args.node_frames < 10:
        parser.error('--frames and --node-frames must be >= 10')

    cv2.setNumThreads(1)
    pinned = None
    if hasattr(os, 'sched_setaffinity'):
        cpu = sorted(os.sched_getaffinity(0))[-1]
        os.sched_setaffinity(0, {cpu})
        pinned = cpu
    print(f'640 x 480 mono8, noise sigma 5, OpenCV {cv2.__version__} single-threaded, CPU {pinned}')
    load = os.getloadavg() if hasattr(os, 'getloadavg') else None
    print('core (FeatureTracker / detect):')
    core, err = bench_core(args.frames)
    for name, r in core.items():
        print(
            f'  {name:34s} {r["frames_per_s"]:8.0f} frames/s   median {r["median_ms"]:.3f} ms'
            f' ({r["frames_per_s_at_median"]:.0f}/s)   p99 {r["p99_ms"]:.3f} ms'
        )
    result = {
        'image': '640x480 mono8 (bgr8 where said), disc radius 6 px, noise sigma 5',
        'machine': {
            'cpus': os.cpu_count(),
            'pinned_cpu': pinned,
            'loadavg_at_start': load,
            'python': platform.python_version(),
            'opencv': cv2.__version__,
            'note': 'shared machine: figures are noisy',
        },
        'core': core,
        'core_tracking_max_error_px': err,
        'target_core_frames_per_s': 500,
    }
    if not args.no_node:
        print('node (publisher -> perception_node -> subscriber, one process, one in flight):')
        node = bench_node(args.node_frames)
        print(
            f'  round trip                         {node["frames_per_s"]:8.0f} frames/s   '
            f'median {node["median_ms"]:.3f} ms   p99 {node["p99_ms"]:.3f} ms   '
            f'lost {node["lost"]}/{node["frames"]}'
        )
        result['node'] = node
    ok = (
        core['tracking (default)']['frames_per_s'] >= 500
        and core['cold whole-frame search']['frames_per_s'] >= 500
    )
    verdict = 'met' if ok else 'NOT met'
    print(f'target >= 500 frames/s for the core (tracking and cold search): {verdict}')
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(f'saved {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Frames per second of the feature extraction, core and node, on 640 x 480 mono8; and its
detection, false locks and error in the simulator's scenes, lenses and feature types.

    bash scripts/env.sh python scripts/bench_perception.py [--frames 2000] [--out FILE.json]
    bash scripts/env.sh python scripts/bench_perception.py --scene cluttered \
        --feature-type disc --distortion plumb_bob --sequences 40 --out FILE.json
    bash scripts/env.sh python scripts/bench_perception.py --scene plain --feature-type aruco \
        --marker-orientation upright --marker-heading 0 --far-limit 14 --out FILE.json

Scene figures (``--scene``, ``--feature-type``, ``--distortion``, at 640 x 480 and 1280 x 720):
``--sequences`` runs of ``--seq-frames`` frames of the simulator (``Simulator.image``, the
scene sim_node renders), the robot driving forward and back while turning to keep the feature
in view (its image moves across the field, blurred by the motion), each from a seeded random
start and with its own scene seed; perception is ``FeaturePerception`` as perception_node
runs it (given the robot's velocities since the last frame, as the node takes them from
cmd_vel). Per visible frame (disc: its
centre 8 px inside the image; aruco: the printed marker, its white margin included, inside the
image and its black square at least ``MARKER_MIN_PX`` across in both directions; the
detection of every whole marker by that size is reported too, ``detection_by_extent_px``):
``detection_rate`` (a measurement within 3 px of the true ideal pixel), ``false_lock_rate``
(one farther: a distractor or the floor; counted after the first lock, and in frames where
the feature is out of view too, over the visible frames), ``error_px``
(median / p99 / max of the correct ones) and ``fps`` of the perception alone; the first frame
is also run without ``initial_pixel`` to count ambiguous first frames (reported, not picked).
The marker lies flat or stands upright (``--marker-orientation``, sim_node's
``marker_orientation``), facing ``--marker-heading`` (the starts' headings are within 0.4 rad
of 0, so heading 0 sees an upright marker within about 47 deg of its normal); the robot turns
back at 2 m and at ``--far-limit`` m (default 9.1 m), the starts from 2.2 m to 8.3 m or to
``--far-limit`` when it is given (``found_depth_m_max``: the farthest correct one of the
counted frames, so at most where the black square is MARKER_MIN_PX across;
``found_depth_m_max_whole``: of every whole marker, any size).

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
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.perception.feature import DetectorConfig, FeatureTracker, detect, find_feature
from ibvs_ilqg_ros.perception.marker import MarkerConfig
from ibvs_ilqg_ros.perception.measurement import FeaturePerception
from ibvs_ilqg_ros.perception.tracking import AMBIGUOUS, GateConfig
from ibvs_sim_ros.core.render import render
from ibvs_sim_ros.core.sim_config import build_simulator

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


LENSES = {'none': [0.0] * 5, 'plumb_bob': [-0.30, 0.10, 0.001, -0.001, -0.02]}
SIZES = {'640x480': (640, 480, 1.0), '1280x720': (1280, 720, 2.0)}  # same field of view
T = 0.15  # s per frame: one control period
# A marker counts where its black square is at least this many px across in both directions
# (seen at a grazing angle it is many times wider than tall), with its margin in the image.
MARKER_MIN_PX = 20.0


def sim_defaults() -> dict:
    text = (REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text()
    return yaml.safe_load(text)['sim_node']['ros__parameters']


def perception_defaults() -> dict:
    text = (REPO / 'ibvs_ilqg_ros' / 'config' / 'perception.yaml').read_text()
    return yaml.safe_load(text)['perception_node']['ros__parameters']


def marker_extent(sim) -> tuple[float, float] | None:
    """Horizontal and vertical extent (px) of the marker's black square in the raw image;
    None unless all of the printed marker (the square and its white margin of a cell, which
    a detector needs around it) is in front of the camera and inside the image."""
    cam = sim.camera.model
    c = sim.marker_corners()  # the printed square, its white quiet zone included
    if np.any(c[:, 2] <= 0.05):
        return None
    u, v = cam.project_rays(c[:, 0] / c[:, 2], c[:, 1] / c[:, 2])
    inside = u.min() >= 1 and v.min() >= 1 and u.max() <= cam.width - 2
    if not (inside and v.max() <= cam.height - 2):
        return None
    centre = c.mean(axis=0)
    n = marker_cells(sim)
    sq = centre + (c - centre) * n / (n + 2)  # the black square inside the quiet zone
    u, v = cam.project_rays(sq[:, 0] / sq[:, 2], sq[:, 1] / sq[:, 2])
    return float(np.ptp(u)), float(np.ptp(v))


def marker_cells(sim) -> int:
    """Cells across the marker's black square (its bits and border)."""
    from ibvs_ilqg_ros.common.markers import square_cells

    return square_cells(sim.camera.aruco_dictionary)


def steer(sim, x_goal: float, v: float) -> float:
    """The turn rate (of a few) that brings the feature's x nearest ``x_goal`` next frame."""
    best, w_best = None, 0.0
    for w in np.linspace(-0.8, 0.8, 17):
        s = paper_state(integrate_unicycle(sim.pose, v, w, T), sim.features[0], sim.h)
        if s is None:
            continue
        cost = abs(s[0] - x_goal)
        if best is None or cost < best:
            best, w_best = cost, float(w)
    return w_best


def bench_scene(args, size: str) -> dict:
    """Detection figures over seeded sequences of the simulator's scene (module docstring)."""
    width, height, zoom = SIZES[size]
    pc = perception_defaults()
    if args.threshold_mode:
        pc['threshold_mode'] = args.threshold_mode
    det = DetectorConfig.from_dict(pc)
    marker = MarkerConfig(pc['aruco_dictionary'], int(pc['aruco_id']))
    rng = np.random.default_rng(args.seed)
    # h = 1 m: y = 1 / depth; the starts from 2.2 m to 8.3 m or to far_limit
    y_far = 0.11 if args.far_limit is None else 1.0 / args.far_limit
    y_start = 0.12 if args.far_limit is None else y_far
    counts = {
        'frames': 0,
        'visible': 0,
        'correct': 0,
        'false_lock': 0,
        'false_lock_unseen': 0,
        'ambiguous_first': 0,
    }
    errors, elapsed, found_at = [], 0.0, []
    extents = []
    small: list[tuple[float, bool]] = []  # aruco: (smallest extent px, found) of whole markers
    found_whole: list[float] = []  # aruco: depths (m) of the correct ones among whole markers
    for seq in range(args.sequences):
        start = [rng.uniform(-0.45, 0.45), rng.uniform(y_start, 0.45), rng.uniform(-0.4, 0.4)]
        sim = sized_simulator(
            args,
            size,
            feature_type=args.feature_type,
            marker_size_m=args.marker_size,
            marker_orientation=args.marker_orientation,
            **({} if args.marker_heading is None else {'marker_heading': args.marker_heading}),
            initial_state=start,
            seed=args.seed * 1000 + seq,
        )
        cam = sim.camera.model
        hint = sim.feature_pixel()
        gate_px = args.gate_px if args.gate_px is not None else float(pc['gate_px'])
        gate = GateConfig(gate_px, int(pc['max_coast']), initial_pixel=hint)
        perception = FeaturePerception(args.feature_type, det, gate, marker)
        first = True
        locked = False
        period = rng.uniform(6.0, 12.0)
        motion = None
        for k in range(args.seq_frames):
            img = sim.image()
            truth = sim.ground_truth()
            raw = sim.feature_pixel()
            visible = truth is not None and raw is not None
            margin = 8 * zoom
            if visible:
                visible = margin <= raw[0] <= width - margin and margin <= raw[1] <= height - margin
            whole = None  # aruco: the smallest extent of a marker wholly in the image
            if visible and args.feature_type == 'aruco':
                ext = marker_extent(sim)
                whole = None if ext is None else min(ext)
                visible = ext is not None and min(ext) >= MARKER_MIN_PX
                if visible:
                    extents.append(ext)
            if first and args.feature_type == 'disc':
                probe = FeaturePerception('disc', det, GateConfig(gate_px, int(pc['max_coast'])))
                if probe.update(img, cam).status == AMBIGUOUS:
                    counts['ambiguous_first'] += 1
                first = False
            t0 = time.perf_counter()
            out = perception.update(img, cam, motion)
            elapsed += time.perf_counter() - t0
            counts['frames'] += 1
            m = out.measurement
            if not visible and m is not None and locked:
                # the feature out of view (or too small) and something published: a false
                # lock unless it is the feature itself near the border
                iu, iv = (np.nan, np.nan) if truth is None else cam.project(truth[0], truth[1])
                if not np.hypot(m.u - iu, m.v - iv) <= 3.0:
                    counts['false_lock'] += 1
                    counts['false_lock_unseen'] += 1
            if whole is not None:
                iu, iv = cam.project(truth[0], truth[1])
                small.append((whole, m is not None and bool(np.hypot(m.u - iu, m.v - iv) <= 3.0)))
                if small[-1][1]:
                    found_whole.append(1.0 / truth[1])
            if visible:
                counts['visible'] += 1
                iu, iv = cam.project(truth[0], truth[1])
                if m is not None:
                    e = float(np.hypot(m.u - iu, m.v - iv))
                    if e <= 3.0:
                        counts['correct'] += 1
                        errors.append(e)
                        locked = True
                        found_at.append(1.0 / truth[1])  # depth (m) = h / y, h = 1 m
                    elif locked or args.feature_type == 'aruco':
                        counts['false_lock'] += 1
            x_goal = 0.4 * np.sin(2 * np.pi * k * T / period + seq)
            v = 0.5 * np.sin(2 * np.pi * k * T / (1.5 * period))
            if truth is not None and truth[1] > 0.5 and v > 0:
                v = -v  # not closer than 2 m
            if truth is not None and truth[1] < y_far and v < 0:
                v = -v  # not farther than far_limit (9 m)
            w = steer(sim, x_goal, v)
            sim.step(v, w, T)
            motion = (v, w, T)
    e = np.array(errors) if errors else np.array([np.nan])
    vis = max(counts['visible'], 1)
    out = {
        'size': size,
        'scene': args.scene,
        'feature_type': args.feature_type,
        'distortion': args.distortion,
        'threshold_mode': det.threshold_mode,
        'sequences': args.sequences,
        **counts,
        'detection_rate': counts['correct'] / vis,
        'false_lock_rate': counts['false_lock'] / vis,
        'error_px': {
            'median': float(np.median(e)),
            'p99': float(np.percentile(e, 99)),
            'max': float(np.max(e)),
        },
        'fps': counts['frames'] / elapsed if elapsed > 0 else 0.0,
    }
    if args.feature_type == 'aruco':
        out['marker_size_m'] = args.marker_size
        out['marker_orientation'] = args.marker_orientation
        out['marker_heading'] = sim.camera.marker_heading
        out['far_limit_m'] = 1.0 / y_far
        if extents:
            ex = np.array(extents)
            out['marker_extent_px_min'] = [float(ex[:, 0].min()), float(ex[:, 1].min())]
        if found_at:
            out['found_depth_m_max'] = float(max(found_at))
        if found_whole:  # of any size: not capped by MARKER_MIN_PX
            out['found_depth_m_max_whole'] = float(max(found_whole))
        # detection of the whole markers by the smallest extent of their black square
        out['detection_by_extent_px'] = {
            f'{lo}-{hi}': (
                sum(f for e, f in small if lo <= e < hi)
                / max(1, sum(lo <= e < hi for e, _ in small)),
                sum(lo <= e < hi for e, _ in small),
            )
            for lo, hi in ((0, 10), (10, 20), (20, 30), (30, 10000))
        }
    return out


def sized_simulator(args, size: str, **changes):
    """The simulator's defaults with the benchmark's scene and lens at an image ``size``: the
    paper's camera scaled to it (principal point at the centre, the disc scaled alike)."""
    width, height, zoom = SIZES[size]

    cfg = dict(
        sim_defaults(),
        scene=args.scene,
        distortion_coeffs=LENSES[args.distortion],
        width=width,
        height=height,
        fx=paper_scenario.CAMERA.fx * zoom,
        fy=paper_scenario.CAMERA.fy * zoom,
        cx=width / 2,
        cy=height / 2,
        disc_radius_px=6.0 * zoom,
        **changes,
    )
    return build_simulator(cfg)


def bench_lens_grid(args, size: str) -> dict:
    """The disc at ideal pixels on a grid over the whole image (every one whose raw pixel the
    lens keeps 10 px inside the image), rendered through the lens, measured and undistorted:
    the error to the ideal projection (a fresh perception per position)."""
    width, height, zoom = SIZES[size]
    sim = sized_simulator(args, size)
    cam = sim.camera.model
    det = DetectorConfig.from_dict(perception_defaults())
    errors, offsets, missed = [], [], 0
    for px in np.linspace(10, width - 10, 31):
        for py in np.linspace(10, height - 10, 24):
            x, y = cam.normalize(px, py)
            if not y > 0.02:  # the ground is below the horizon only
                continue
            sim.pose = pose_from_paper_state(np.array([x, y, 0.0]), sim.features[0], sim.h)
            raw = sim.feature_pixel()
            m = 10 * zoom
            if not (m <= raw[0] <= width - m and m <= raw[1] <= height - m):
                continue
            out = FeaturePerception('disc', det).update(sim.image(), cam)
            if out.measurement is None:
                missed += 1
                continue
            errors.append(float(np.hypot(out.measurement.u - px, out.measurement.v - py)))
            offsets.append(float(np.hypot(raw[0] - px, raw[1] - py)))
    e = np.array(errors)
    return {
        'positions': len(errors) + missed,
        'missed': missed,
        'raw_offset_px_max': max(offsets),
        'error_px': {
            'median': float(np.median(e)),
            'p99': float(np.percentile(e, 99)),
            'max': float(e.max()),
        },
    }


def main_scene(args) -> int:
    """The scene figures (module docstring), printed and saved as JSON."""
    cv2.setNumThreads(1)
    results = []
    for size in args.sizes.split(','):
        r = bench_scene(args, size)
        if args.distortion != 'none' and args.feature_type == 'disc' and args.scene == 'plain':
            r['lens_grid'] = g = bench_lens_grid(args, size)
            print(
                f'{size} lens grid: {g["positions"]} positions, raw offset up to '
                f'{g["raw_offset_px_max"]:.1f} px, undistorted error median '
                f'{g["error_px"]["median"]:.4f} p99 {g["error_px"]["p99"]:.4f} max '
                f'{g["error_px"]["max"]:.4f} px'
            )
        results.append(r)
        print(
            f'{size} {args.scene} {args.feature_type} lens {args.distortion}: visible '
            f'{r["visible"]}/{r["frames"]}, detection {r["detection_rate"]:.4f}, false locks '
            f'{r["false_lock"]} ({r["false_lock_rate"]:.4f}), ambiguous first frames '
            f'{r["ambiguous_first"]}/{r["sequences"]}, error median '
            f'{r["error_px"]["median"]:.3f} p99 {r["error_px"]["p99"]:.3f} max '
            f'{r["error_px"]["max"]:.3f} px, {r["fps"]:.0f} frames/s'
            + (
                f', found up to {r.get("found_depth_m_max", 0):.1f} m'
                f' ({r.get("found_depth_m_max_whole", 0):.1f} m at any size)'
                if 'marker_size_m' in r
                else ''
            )
        )
    payload = {
        'command': 'scripts/bench_perception.py ' + ' '.join(sys.argv[1:]),
        'machine': {
            'cpus': os.cpu_count(),
            'loadavg_at_start': os.getloadavg(),
            'opencv': cv2.__version__,
        },
        'scene_results': results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2) + '\n')
    print(f'saved {args.out}')
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--frames', type=int, default=2000, help='frames per core case')
    parser.add_argument('--node-frames', type=int, default=500, help='round trips through the node')
    parser.add_argument('--out', type=Path, default=REPO / 'docs' / 'perception_benchmark.json')
    parser.add_argument('--no-node', action='store_true', help='core only (no rclpy)')
    parser.add_argument('--scene', choices=('plain', 'cluttered'), help='scene figures instead')
    parser.add_argument('--feature-type', choices=('disc', 'aruco'), default='disc')
    parser.add_argument('--distortion', choices=tuple(LENSES), default='none')
    parser.add_argument(
        '--sizes', default='640x480,1280x720', help='comma list of ' + ','.join(SIZES)
    )
    parser.add_argument('--sequences', type=int, default=40, help='scene: sequences per size')
    parser.add_argument('--seq-frames', type=int, default=60, help='scene: frames per sequence')
    parser.add_argument('--marker-size', type=float, default=0.5, help='aruco: black square (m)')
    parser.add_argument(
        '--marker-orientation', choices=('flat', 'upright'), default='flat', help='aruco'
    )
    parser.add_argument(
        '--marker-heading', type=float, default=None, help='aruco upright: faces this heading'
    )
    parser.add_argument(
        '--far-limit', type=float, default=None, help='scene: turn back beyond (m; 9.1)'
    )
    parser.add_argument('--threshold-mode', default=None, help='scene: override the yaml mode')
    parser.add_argument('--gate-px', type=float, default=None, help='scene: override gate_px')
    parser.add_argument('--seed', type=int, default=0, help='scene: seed of starts and scenes')
    args = parser.parse_args()
    if args.scene:
        return main_scene(args)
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

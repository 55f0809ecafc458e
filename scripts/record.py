#!/usr/bin/env python3
"""Record ROS 2 topics into a rosbag2 bag (MCAP or sqlite3), standing in for ``ros2 bag record``.

    bash scripts/env.sh python scripts/record.py --all --out out/bag
    bash scripts/env.sh python scripts/record.py --topics cmd_vel odom --storage sqlite3
    bash scripts/env.sh python scripts/record.py --recover out/bag   # after a kill

Ctrl-C (SIGINT) or SIGTERM stop it at any moment: the messages already received are written and
the bag is closed, so it is always readable. Prints one line per subscribed topic on stderr
(``recording <topic> [<type>]``) and the message counts at the end.

Killed without warning (SIGKILL, power loss), it leaves a file without its index and without
``metadata.yaml``, which no reader opens; every message received up to ``--flush-period``
seconds before the kill is in that file. ``--recover BAG`` turns it into a complete bag of the
same storage (ibvs_ilqg_ros/tools/bag_recovery.py; the damaged file is kept as
``<file>.damaged``), like ``ros2 bag reindex`` / ``mcap recover``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from ibvs_ilqg_ros.node_support.node_main import StopSignals
from ibvs_ilqg_ros.tools.bag_recorder import BAG_VERSIONS, FLUSH_PERIOD_S, STORAGES, BagRecorder
from ibvs_ilqg_ros.tools.bag_recovery import recover


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument('--topics', nargs='+', metavar='TOPIC', help='topics to record')
    which.add_argument('--all', action='store_true', help='every topic discovered')
    which.add_argument(
        '--recover',
        metavar='BAG',
        help='make a bag left by a killed recorder complete (metadata.yaml, index), then exit',
    )
    ap.add_argument('--exclude', nargs='+', default=[], metavar='TOPIC', help='never record')
    ap.add_argument('--out', default='bag', help='bag directory to create (must not exist)')
    ap.add_argument('--storage', choices=tuple(STORAGES), default='mcap')
    ap.add_argument(
        '--version',
        type=int,
        choices=BAG_VERSIONS,
        default=9,
        help='rosbag2 metadata version (Jazzy writes 9)',
    )
    ap.add_argument(
        '--duration',
        type=float,
        default=0.0,
        help='stop after this many wall seconds (0: until a signal)',
    )
    ap.add_argument(
        '--flush-period',
        type=float,
        default=FLUSH_PERIOD_S,
        help='wall s between flushes to the file: the most a SIGKILL loses',
    )
    return ap.parse_args(argv)


def run_recover(bag: str, version: int) -> int:
    path = Path(bag)
    if not path.is_dir():
        print(f'--recover {bag}: no such bag directory', file=sys.stderr)
        return 2
    try:
        report = recover(path, version=version)
    except ValueError as exc:
        print(f'--recover: {exc}', file=sys.stderr)
        return 2
    if report.already_complete:
        print(f'{bag}: already complete ({report.storage}), nothing to do', file=sys.stderr)
        return 0
    for topic, n in sorted(report.counts.items()):
        print(f'{topic}: {n} messages', file=sys.stderr)
    for why in report.skipped:
        print(f'not recovered: {why}', file=sys.stderr)
    end = f' (file ended early: {report.truncated})' if report.truncated else ''
    print(f'recovered {report.messages} messages into {bag}{end}', file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.recover:
        return run_recover(args.recover, args.version)
    if not args.flush_period > 0.0:
        print(f'--flush-period {args.flush_period}: must be > 0', file=sys.stderr)
        return 2
    # The package's handlers (node_main), not rclpy's: a signal only ends the loop, the bag is
    # closed below.
    with StopSignals() as stop:
        return record(args, stop)


def record(args: argparse.Namespace, stop: StopSignals) -> int:
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('bag_recorder')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    recorder = None
    announced: set[str] = set()
    try:
        recorder = BagRecorder(
            node,
            args.out,
            topics=args.topics,
            exclude=args.exclude,
            storage=args.storage,
            version=args.version,
            flush_period_s=args.flush_period,
        )
        print(f'recording to {args.out} ({args.storage})', file=sys.stderr, flush=True)
        end = time.monotonic() + args.duration if args.duration > 0 else float('inf')
        while stop.received is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
            for topic in set(recorder.topics()) - announced:
                announced.add(topic)
                print(f'recording {topic} [{recorder.types[topic]}]', file=sys.stderr, flush=True)
        # Take what the middleware already delivered before closing.
        drain_end = time.monotonic() + 0.2
        while time.monotonic() < drain_end:
            executor.spin_once(timeout_sec=0.01)
    finally:
        if recorder is not None:
            recorder.close()
            for topic, n in sorted(recorder.counts.items()):
                print(f'{topic}: {n} messages', file=sys.stderr)
            print(f'bag closed: {args.out}', file=sys.stderr, flush=True)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())

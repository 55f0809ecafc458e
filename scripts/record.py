#!/usr/bin/env python3
"""Record ROS 2 topics into a rosbag2 bag (MCAP or sqlite3), standing in for ``ros2 bag record``.

    bash scripts/env.sh python scripts/record.py --all --out out/bag
    bash scripts/env.sh python scripts/record.py --topics cmd_vel odom --storage sqlite3

Ctrl-C (SIGINT) or SIGTERM stop it at any moment: the messages already received are written and
the bag is closed, so it is always readable. Prints one line per subscribed topic on stderr
(``recording <topic> [<type>]``) and the message counts at the end.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from ibvs_ilqg_ros.tools.bag_recorder import BAG_VERSIONS, STORAGES, BagRecorder


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument('--topics', nargs='+', metavar='TOPIC', help='topics to record')
    which.add_argument('--all', action='store_true', help='every topic discovered')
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
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    stop = {'signal': None}

    def on_signal(signum: int, _frame: object) -> None:
        stop['signal'] = signum

    # Our handlers, not rclpy's: a signal only ends the loop, the bag is closed below.
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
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
        )
        print(f'recording to {args.out} ({args.storage})', file=sys.stderr, flush=True)
        end = time.monotonic() + args.duration if args.duration > 0 else float('inf')
        while stop['signal'] is None and time.monotonic() < end:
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

"""scripts/record.py stopped by SIGINT or SIGTERM mid-run leaves a complete, readable bag.

The recorder runs as a subprocess (``sys.executable``, environment of this test, which env.sh
prepared); this process publishes a numbered sequence without pause, before and after the signal.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO
from rclpy.executors import SingleThreadedExecutor
from ros_harness import spin_until
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import Float64MultiArray

pytestmark = pytest.mark.slow  # processes: record.py under signals

TOPIC = '/sig/seq'
BEFORE = 40  # messages published at least 0.5 s before the signal


@pytest.mark.parametrize(
    ('signum', 'storage'),
    [
        (signal.SIGINT, 'mcap'),
        (signal.SIGTERM, 'mcap'),
        (signal.SIGINT, 'sqlite3'),
        (signal.SIGTERM, 'sqlite3'),
    ],
)
def test_signal_mid_run_leaves_readable_bag(rclpy_context, tmp_path, signum, storage):
    import rclpy

    bag = tmp_path / 'bag'
    proc = subprocess.Popen(
        [
            sys.executable,
            str(REPO / 'scripts' / 'record.py'),
            '--topics',
            TOPIC,
            '--out',
            str(bag),
            '--storage',
            storage,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    node = rclpy.create_node('sig_publisher', context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    pub = node.create_publisher(Float64MultiArray, TOPIC, 1000)
    try:
        subscribed = spin_until(
            executor,
            lambda: pub.get_subscription_count() > 0 or proc.poll() is not None,
            20.0,
            period=0.05,
        )
        assert proc.poll() is None, proc.communicate()[0]
        assert subscribed, 'record.py never subscribed'
        i = 0
        signal_at = sent_at = None
        while True:
            now = time.monotonic()
            if i == BEFORE:
                sent_at = now
            if sent_at is not None and signal_at is None and now > sent_at + 0.5:
                proc.send_signal(signum)
                signal_at = now
            if signal_at is not None and now > signal_at + 0.3:
                break
            pub.publish(Float64MultiArray(data=[float(i)]))
            i += 1
            executor.spin_once(timeout_sec=0.005)
        out = proc.communicate(timeout=20)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
        executor.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, out
    assert 'bag closed' in out

    typestore = get_typestore(Stores.ROS2_JAZZY)
    with Reader(bag) as reader:
        values = [
            typestore.deserialize_cdr(raw, c.msgtype).data[0] for c, _, raw in reader.messages()
        ]
    # Reliable QoS: what arrived is the sequence from the start, without a gap, and it holds at
    # least everything published well before the signal.
    assert len(values) >= BEFORE
    assert values == [float(k) for k in range(len(values))]
    assert len(values) <= i

"""Each node executable stops cleanly on SIGINT / SIGTERM while messages flow (exit 0, no
traceback): the controller mid-solve, perception and the simulator under a flood of images.

Before ``node_main`` the signal shut the context down under the executor or the controller's
worker: RCLError on publish, or a failed take / wait set, and a traceback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
import ros_harness
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.node_support.node_main import StopSignals

BIN = Path(sys.prefix) / 'bin'


def start(exe: str, *ros_args: str) -> subprocess.Popen:
    cmd = [str(BIN / exe)] + (['--ros-args', *ros_args] if ros_args else [])
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, timeout: float = 8.0) -> str:
    """Signal, wait; returns the output. Kills and fails on a hang."""
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f'no exit within {timeout} s of {signal.Signals(sig).name}:\n{out}')
    return out


def assert_clean(proc: subprocess.Popen, out: str, name: str) -> None:
    assert proc.returncode == 0, f'{name} exited {proc.returncode}:\n{out}'
    assert 'Traceback' not in out and 'Error' not in out, out


class Io(ros_harness.Rig):
    """A test node spinning in this process, counting what it hears."""

    def __init__(self, ctx) -> None:
        self.node = rclpy.create_node('shutdown_test_io', context=ctx)
        super().__init__(ctx, self.node)
        self.heard: dict[str, int] = {}

    def count(self, msg_type, topic: str) -> None:
        self.heard[topic] = 0

        def on_msg(_msg) -> None:
            self.heard[topic] += 1

        self.node.create_subscription(msg_type, topic, on_msg, 10)


@pytest.fixture
def io(rclpy_context):
    i = Io(rclpy_context)
    yield i
    i.close()


def kill(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()


@pytest.mark.slow  # processes: the executables under signals
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_controller_stops_cleanly_mid_solve(io, sig):
    """Long solves (N = 100, the largest) on a stream of features: the signal lands while the
    worker solves; the node stops the worker, publishes nothing after, exits 0."""
    proc = start('controller_node', '-p', 'N:=100', '-p', 'max_iterations:=50')
    reader = ros_harness.LineReader(proc)
    try:
        # the compiled passes first (the numpy ones that serve while they load take many
        # seconds a solve at N = 100): the stop during the compile is test_startup_signals'
        reader.wait_for('cache loaded|compiled the solver passes in', timeout=300.0)
        io.count(Twist, conventions.CMD_VEL)
        info = io.node.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
        odom = io.node.create_publisher(Odometry, conventions.ODOM, 10)
        feature = io.node.create_publisher(PointStamped, conventions.FEATURE, 10)
        K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)
        ci = CameraInfo(width=640, height=480, k=[float(v) for v in K.ravel()])

        def publish() -> None:
            stamp = io.node.get_clock().now().to_msg()
            info.publish(ci)
            o = Odometry()
            o.header.stamp = stamp
            o.pose.pose.orientation.w = 1.0
            odom.publish(o)
            f = PointStamped()
            f.header.stamp = stamp
            f.point.x, f.point.y = 500.0, 200.0  # paper start: far from the goal
            feature.publish(f)

        assert io.spin_until(lambda: io.heard[conventions.CMD_VEL] >= 1, 20.0, each=publish), (
            'no cmd_vel'
        )
        io.spin_for(0.3, each=publish)  # the next solve is under way
        proc.send_signal(sig)
        out = reader.finish(timeout=8.0)
    finally:
        kill(proc)
    assert_clean(proc, out, 'controller_node')


@pytest.mark.slow  # processes: the executables under signals
def test_perception_and_sim_stop_cleanly_under_a_flood_of_images(io):
    """Simulators as fast as they go (simtime, speed 0) feed perception; each node is stopped
    while images, /clock and features are in flight. The old race hit about one run in four
    per simulator (a wait set on a shut-down context), hence two of them."""
    sims = [start('sim_node', '-p', 'mode:=simtime', '-p', 'speed:=0.0') for _ in range(2)]
    perception = start(
        'perception_node', '-p', 'use_sim_time:=true', '-p', 'publish_debug_image:=true'
    )
    try:
        io.count(PointStamped, conventions.FEATURE)
        assert io.spin_until(lambda: io.heard[conventions.FEATURE] >= 20, 20.0), 'no features'
        io.spin_for(1.0)  # the flood at full rate
        out = stop(perception)
        assert_clean(perception, out, 'perception_node')
        for sim in sims:
            io.spin_for(0.5)
            out = stop(sim)
            assert_clean(sim, out, 'sim_node')
    finally:
        kill(*sims, perception)


@pytest.mark.slow  # processes
def test_a_crashed_node_prints_its_threads_stacks(io):
    """A segmentation fault (a C extension's, as one sim_node stop once ended in) prints the
    Python stack of every thread to the node's stderr, not only exit code -11."""
    sim = start('sim_node', '-p', 'mode:=simtime', '-p', 'speed:=0.0')
    try:
        io.count(Odometry, conventions.ODOM)
        assert io.spin_until(lambda: io.heard[conventions.ODOM] >= 5, 20.0), 'no odometry'
        out = stop(sim, signal.SIGSEGV)
        assert sim.returncode == -signal.SIGSEGV, out
        assert 'Fatal Python error: Segmentation fault' in out, out
        assert 'most recent call first' in out, out
    finally:
        kill(sim)


def test_stop_signals_record_the_signal_and_restore_the_handlers():
    before = signal.getsignal(signal.SIGINT)
    with StopSignals() as stop_signals:
        os.kill(os.getpid(), signal.SIGINT)  # would raise KeyboardInterrupt without it
        for _ in range(100):
            if stop_signals.received is not None:
                break
            time.sleep(0.001)
        assert stop_signals.received == signal.SIGINT
    assert signal.getsignal(signal.SIGINT) is before

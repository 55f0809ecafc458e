"""Each node executable at each phase of its start: ``--help``, and SIGINT / SIGTERM answered.

The phases: up and waiting for its first message, after its first message, and (controller)
while the solver passes compile, the first start after an install (an empty
``NUMBA_CACHE_DIR``). A stop must end the process with 0, no traceback, within
``STOP_TIMEOUT_S``; the compile's child process must not outlive the node.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import ros_harness
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions
from ibvs_sim_ros.core.render import render

BIN = Path(sys.prefix) / 'lib'
EXES = {
    'sim_node': BIN / 'ibvs_sim_ros' / 'sim_node',
    'perception_node': BIN / 'ibvs_ilqg_ros' / 'perception_node',
    'controller_node': BIN / 'ibvs_ilqg_ros' / 'controller_node',
}
STOP_TIMEOUT_S = 15.0  # failure bound; node_main forces the exit 5 s after a signal anyway
K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)


@pytest.mark.slow
@pytest.mark.parametrize('name', sorted(EXES))
@pytest.mark.parametrize('flag', ['--help', '-h'])
def test_help_prints_the_parameters_and_starts_no_node(name: str, flag: str):
    out = subprocess.run([str(EXES[name]), flag], capture_output=True, text=True, timeout=60.0)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f'usage: {name}')
    assert '[INFO]' not in out.stdout + out.stderr, 'a node started'
    assert ' = ' in out.stdout and '[' in out.stdout  # defaults and ranges
    if name == 'controller_node':
        assert "mode = 'robust'  (one of paper, robust)" in out.stdout
        assert 'preset by mode' in out.stdout


def start(name: str, *ros_args: str, env: dict | None = None) -> tuple[subprocess.Popen, object]:
    cmd = [str(EXES[name])] + (['--ros-args', *ros_args] if ros_args else [])
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    return proc, ros_harness.LineReader(proc)


def stop_and_check(proc: subprocess.Popen, reader, sig: int) -> str:
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        out = reader.finish(timeout=STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(
            f'no exit {STOP_TIMEOUT_S} s after {signal.Signals(sig).name}:\n{reader.text()}'
        )
    took = time.monotonic() - t0
    assert proc.returncode == 0, f'exit {proc.returncode} after {sig}:\n{out}'
    assert 'Traceback' not in out and 'forcing the exit' not in out, out
    return f'{took:.2f} s'


class Peer(ros_harness.Rig):
    """The other side of a node: publishes its inputs, counts its outputs."""

    def __init__(self, ctx) -> None:
        self.node = rclpy.create_node('startup_signal_peer', context=ctx)
        super().__init__(ctx, self.node)
        self.heard: dict[str, int] = {}

    def count(self, msg_type, topic: str, qos=10) -> None:
        self.heard[topic] = 0

        def on_msg(_m) -> None:
            self.heard[topic] += 1

        self.node.create_subscription(msg_type, topic, on_msg, qos)


@pytest.fixture
def peer(rclpy_context):
    p = Peer(rclpy_context)
    yield p
    p.close()


def feature_image() -> Image:
    img = render(np.array([1.0, 0.2, 2.0]), K)
    msg = Image(height=img.shape[0], width=img.shape[1], encoding='mono8', step=img.shape[1])
    msg.data = img.tobytes()
    return msg


def controller_inputs(peer: Peer):
    info_pub = peer.node.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
    odom_pub = peer.node.create_publisher(Odometry, conventions.ODOM, 10)
    feat_pub = peer.node.create_publisher(PointStamped, conventions.FEATURE, 10)
    info = CameraInfo(width=640, height=480)
    info.k = [float(v) for v in K.ravel()]
    px, py = conventions.normalized_to_pixel(0.5, 0.1, K)
    last = [0.0]

    def publish() -> None:
        if time.monotonic() - last[0] < 0.15:
            return
        last[0] = time.monotonic()
        stamp = peer.node.get_clock().now().to_msg()
        info.header.stamp = stamp
        info_pub.publish(info)
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = conventions.ODOM_FRAME
        odom.pose.pose.orientation.w = 1.0
        odom_pub.publish(odom)
        feat = PointStamped()
        feat.header.stamp = stamp
        feat.point.x, feat.point.y = px, py
        feat_pub.publish(feat)

    return publish


def perception_inputs(peer: Peer):
    pub = peer.node.create_publisher(Image, conventions.IMAGE, 5)
    msg = feature_image()

    def publish() -> None:
        msg.header.stamp = peer.node.get_clock().now().to_msg()
        pub.publish(msg)

    return publish


SIGNALS = [signal.SIGINT, signal.SIGTERM]


@pytest.mark.slow
@pytest.mark.parametrize('sig', SIGNALS, ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize('phase', ['waiting', 'flowing'])
@pytest.mark.parametrize('name', sorted(EXES))
def test_a_stop_signal_is_answered_before_and_after_the_first_message(peer, name, phase, sig):
    if name == 'sim_node':  # lock-step: it waits for an image subscriber and a cmd_vel publisher
        proc, reader = start(name, '-p', 'mode:=lockstep')
        reader.wait_for('waiting for an image subscriber')
        if phase == 'flowing':
            peer.count(Image, conventions.IMAGE, 5)
            peer.node.create_publisher(Twist, conventions.CMD_VEL, 10)
            assert peer.spin_until(lambda: peer.heard[conventions.IMAGE] > 0, 30.0), reader.text()
    elif name == 'perception_node':
        proc, reader = start(name)
        peer.count(PointStamped, conventions.FEATURE)
        publish = perception_inputs(peer)
        assert peer.spin_until(lambda: peer.node.count_subscribers(conventions.IMAGE) > 0, 30.0)
        if phase == 'flowing':
            assert peer.spin_until(
                lambda: peer.heard[conventions.FEATURE] > 0, 30.0, period=0.05, each=publish
            ), reader.text()
    else:
        proc, reader = start(name)
        reader.wait_for('controller ready', timeout=60.0)
        if phase == 'flowing':
            peer.count(Twist, conventions.CMD_VEL)
            publish = controller_inputs(peer)
            assert peer.spin_until(
                lambda: peer.heard[conventions.CMD_VEL] > 0, 30.0, each=publish
            ), reader.text()
    try:
        stop_and_check(proc, reader, sig)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def compile_children(cache: str) -> list[int]:
    """Processes whose environment names this test's numba cache (the compile's child)."""
    pids = []
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            env = (d / 'environ').read_bytes()
        except OSError:
            continue
        if f'NUMBA_CACHE_DIR={cache}'.encode() in env:
            pids.append(int(d.name))
    return pids


@pytest.mark.slow
@pytest.mark.parametrize('sig', SIGNALS, ids=lambda s: signal.Signals(s).name)
@pytest.mark.parametrize('phase', ['compiling', 'compiling_and_controlling'])
def test_the_controller_answers_a_stop_during_the_compile(peer, phase, sig):
    """First start after an install: it controls (numpy passes) while the passes compile, and
    a signal then ends it and the compiling child alike."""
    cache = tempfile.mkdtemp(prefix='numba-cache-test-')
    env = {**os.environ, 'NUMBA_CACHE_DIR': cache}
    proc, reader = start('controller_node', env=env)
    try:
        reader.wait_for('compiling the solver passes', timeout=60.0)
        reader.wait_for('controller ready', timeout=60.0)
        assert peer.spin_until(lambda: bool(compile_children(cache)), 10.0), 'no compile child'
        if phase == 'compiling_and_controlling':
            peer.count(Twist, conventions.CMD_VEL)
            publish = controller_inputs(peer)
            assert peer.spin_until(
                lambda: peer.heard[conventions.CMD_VEL] > 0, 30.0, each=publish
            ), reader.text()
        assert 'compiled the solver passes in' not in reader.text(), 'compiled already'
        stop_and_check(proc, reader, sig)
        assert peer.spin_until(lambda: not compile_children(cache), 10.0), 'the child lives on'
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in compile_children(cache):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
def test_a_start_with_a_current_cache_loads_it_before_the_first_step():
    """Every start but the first after an install: the cache (current: this session loaded
    it) is loaded before the node controls, so its first step is solved compiled, as a
    lock-step run's reproducibility needs; no numpy passes, no background compile."""
    from ibvs_ilqg_ros.core import kernel_warmup

    assert kernel_warmup.cached(), 'the session loaded (compiled) the passes: a current cache'
    proc, reader = start('controller_node')
    try:
        reader.wait_for('controller ready', timeout=60.0)
        before_ready = reader.text()
        assert 'solver passes: cache loaded in' in before_ready, before_ready
        assert 'numpy passes until then' not in before_ready
        stop_and_check(proc, reader, signal.SIGINT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

"""sim_node in-process: default scenario, simulated clock, lock-step determinism, bad commands,
command timeout, invalid parameters at start-up and at run time."""

import math
import subprocess
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from ros_harness import spin_until as harness_spin_until
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions
from ibvs_sim_ros.nodes.sim_node import SIM_START_NS, SimNode


def params(**kw) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in kw.items()]


class Driver:
    """A test node recording everything sim_node publishes; ``answer(n)`` gives the Twist
    (or None for no answer) sent on the n-th image."""

    def __init__(self, ctx, answer=None) -> None:
        self.node = Node('driver', context=ctx)
        self.answer = answer
        self.got: dict[str, list] = {k: [] for k in ('image', 'info', 'odom', 'truth', 'clock')}
        self.diag: list[DiagnosticStatus] = []
        self.pub = self.node.create_publisher(Twist, conventions.CMD_VEL, 10)
        sub = self.node.create_subscription
        sub(Image, conventions.IMAGE, self.on_image, 10)
        sub(CameraInfo, conventions.CAMERA_INFO, self.got['info'].append, 10)
        sub(Odometry, conventions.ODOM, self.got['odom'].append, 10)
        sub(PointStamped, conventions.GROUND_TRUTH, self.got['truth'].append, 10)
        sub(Clock, conventions.CLOCK, self.got['clock'].append, 10)
        sub(DiagnosticArray, conventions.DIAGNOSTICS, lambda m: self.diag.extend(m.status), 10)

    def on_image(self, msg: Image) -> None:
        self.got['image'].append(msg)
        if self.answer is not None:
            twist = self.answer(len(self.got['image']) - 1)
            if twist is not None:
                self.pub.publish(twist)


def twist(v: float, w: float) -> Twist:
    t = Twist()
    t.linear.x, t.angular.z = conventions.twist_from_u(v, w)
    return t


def spin_until(ctx, nodes, done, timeout=10.0) -> None:
    """Spin ``nodes`` on an executor of their own until ``done()``; the caller destroys them."""
    ex = SingleThreadedExecutor(context=ctx)
    for n in nodes:
        ex.add_node(n)
    try:
        harness_spin_until(ex, done, timeout, period=0.02)
    finally:
        ex.shutdown()


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def odom_twist(msg: Odometry) -> tuple[float, float]:
    return conventions.u_from_twist(msg.twist.twist.linear.x, msg.twist.twist.angular.z)


def test_default_scenario_realtime(rclpy_context):
    """No parameters: the paper's start, intrinsics and image; eq (1) on the rendered disc."""
    sim = SimNode(context=rclpy_context)
    drv = Driver(rclpy_context)
    try:
        spin_until(rclpy_context, [sim, drv.node], lambda: len(drv.got['truth']) >= 2, 5.0)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    img, info, truth = drv.got['image'][0], drv.got['info'][0], drv.got['truth'][0]
    assert (img.width, img.height, img.encoding, img.step) == (640, 480, 'mono8', 640)
    assert img.header.frame_id == info.header.frame_id == conventions.CAMERA_FRAME
    np.testing.assert_array_equal(info.k, [-542.5, 0, 320, 0, -542.5, 240, 0, 0, 1])
    assert info.distortion_model == 'plumb_bob' and not any(info.d)
    assert (truth.point.x, truth.point.y, truth.point.z) == pytest.approx((0.5, 0.1, 0.0))
    assert stamp_ns(img) == stamp_ns(info) == stamp_ns(truth) == stamp_ns(drv.got['odom'][0])
    a = np.frombuffer(bytes(img.data), np.uint8).reshape(480, 640).astype(float)
    vv, uu = np.mgrid[:480, :640]
    centroid = np.array([(a * uu).sum(), (a * vv).sum()]) / a.sum()
    np.testing.assert_allclose(centroid, [320 - 542.5 * 0.5, 240 - 542.5 * 0.1], atol=0.05)
    assert not drv.got['clock']  # realtime publishes no /clock


def test_simtime_publishes_clock_with_one_stamp_per_step(rclpy_context):
    sim = SimNode(context=rclpy_context, parameter_overrides=params(mode='simtime', speed=0.0))
    drv = Driver(rclpy_context, answer=lambda n: twist(0.5, 0.2))
    try:
        spin_until(rclpy_context, [sim, drv.node], lambda: len(drv.got['odom']) >= 30)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    clocks = [c.clock.sec * 1_000_000_000 + c.clock.nanosec for c in drv.got['clock']]
    assert len(clocks) >= 20 and np.all(np.diff(clocks) > 0)
    # every stamp is a step of T = 0.15 s from the start (a fast publisher may drop some
    # messages from a subscriber's queue, so compare the grid, not the sets)
    start = SIM_START_NS
    for topic in ('image', 'info', 'odom', 'truth'):
        stamps = np.array([stamp_ns(m) for m in drv.got[topic]])
        assert len(stamps) and np.all((stamps - start) % 150_000_000 == 0), topic
    assert np.all((np.array(clocks) - start) % 150_000_000 == 0)
    assert stamp_ns(drv.got['image'][0]) == start == clocks[0]


def run_lockstep(ctx, steps: int, **overrides):
    """Lock-step run answered by a scripted driver; returns (images, odometry, sim counts)."""
    kw = {'mode': 'lockstep', 'lockstep_timeout': 10.0, 'noise_sigma': 3.0, 'seed': 11}
    kw.update(overrides)
    sim = SimNode(context=ctx, parameter_overrides=params(**kw))
    drv = Driver(ctx, answer=lambda n: twist(0.6 * math.cos(0.2 * n), 0.8 * math.sin(0.3 * n)))
    try:
        spin_until(ctx, [sim, drv.node], lambda: len(drv.got['odom']) >= steps, 20.0)
        counts = dict(sim.counts)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    images = [bytes(m.data) for m in drv.got['image'][:steps]]
    odom = [
        (
            stamp_ns(m),
            m.pose.pose.position.x,
            m.pose.pose.position.y,
            m.pose.pose.orientation.z,
            m.pose.pose.orientation.w,
            m.twist.twist.linear.x,
            m.twist.twist.angular.z,
        )
        for m in drv.got['odom'][:steps]
    ]
    return images, odom, counts


def test_lockstep_is_reproducible_bit_for_bit(rclpy_context):
    steps = 25
    img1, odom1, c1 = run_lockstep(rclpy_context, steps)
    img2, odom2, c2 = run_lockstep(rclpy_context, steps)
    img3, _, _ = run_lockstep(rclpy_context, steps, seed=12)
    assert len(odom1) == len(odom2) == steps and len(img1) == len(img2) == steps
    assert c1['lockstep_timeouts'] == c2['lockstep_timeouts'] == 0
    assert odom1 == odom2 and img1 == img2  # exact equality, not approximate
    assert img1 != img3  # the seed does drive the noise
    assert len(set(odom1)) == steps and odom1[-1][1] != odom1[0][1]  # the robot moved
    assert np.all(np.diff([o[0] for o in odom1]) == 150_000_000)
    # each step applied the answer to the previous image (docs/spec.md §7 signs round-trip)
    for n in range(1, steps):
        u = conventions.u_from_twist(odom1[n][5], odom1[n][6])
        k = n - 1
        assert u == pytest.approx((0.6 * math.cos(0.2 * k), 0.8 * math.sin(0.3 * k)))


def test_lockstep_speed_paces_the_steps_and_leaves_the_run_unchanged(rclpy_context):
    """speed > 0: no faster than rate * speed steps per wall second (a lower bound, which load
    cannot break); the paced run is the unpaced one, bit for bit."""
    steps = 12
    _, fast, _ = run_lockstep(rclpy_context, steps)
    t0 = time.monotonic()
    _, paced, counts = run_lockstep(rclpy_context, steps, speed=2.0)
    elapsed = time.monotonic() - t0
    assert paced == fast
    assert counts['lockstep_timeouts'] == 0
    # step n is published no sooner than n periods of 0.15 / 2 s after step 0 (unpaced, the
    # whole run, node start included, takes about a third of that here)
    assert elapsed >= (steps - 1) * 0.15 / 2.0


def test_bad_commands_ignored_or_clamped(rclpy_context):
    nan, inf = Twist(), Twist()
    nan.linear.x = math.nan
    inf.angular.z = -math.inf
    script = [twist(0.5, 0.2), nan, inf, twist(5.0, -3.0)]
    sim = SimNode(
        context=rclpy_context,
        parameter_overrides=params(
            mode='lockstep', lockstep_timeout=0.2, cmd_timeout=0.5, v_max=1.0, w_max=1.0
        ),
    )
    drv = Driver(rclpy_context, answer=lambda n: script[n] if n < len(script) else None)
    try:
        spin_until(
            rclpy_context,
            [sim, drv.node],
            lambda: len(drv.got['odom']) >= 5 and any('clamped' in s.message for s in drv.diag),
        )
        counts = dict(sim.counts)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    applied = [odom_twist(m) for m in drv.got['odom'][:5]]
    # step 1: the valid command; steps 2, 3: NaN, inf ignored, timeout keeps the last one;
    # step 4: (5, -3) clamped to (1, -1)
    assert applied == [(0.0, 0.0), (0.5, 0.2), (0.5, 0.2), (0.5, 0.2), (1.0, -1.0)]
    assert counts['rejected'] == 2 and counts['clamped'] == 1
    assert counts['lockstep_timeouts'] == 2
    for m in drv.got['odom']:
        p, q = m.pose.pose.position, m.pose.pose.orientation
        assert all(math.isfinite(c) for c in (p.x, p.y, q.z, q.w))
    warn = [s.message for s in drv.diag if s.level == DiagnosticStatus.WARN]
    assert any('non-finite' in m for m in warn) and any('clamped' in m for m in warn)


def test_command_timeout_stops_the_robot(rclpy_context):
    """One command, then silence: after cmd_timeout (sim time) the robot stops."""
    sim = SimNode(
        context=rclpy_context,
        parameter_overrides=params(mode='lockstep', lockstep_timeout=0.05, cmd_timeout=0.4),
    )
    drv = Driver(rclpy_context, answer=lambda n: twist(0.5, 0.0) if n == 0 else None)
    try:
        spin_until(
            rclpy_context,
            [sim, drv.node],
            lambda: len(drv.got['odom']) >= 7 and any('stopped' in s.message for s in drv.diag),
        )
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    v = [odom_twist(m)[0] for m in drv.got['odom'][:7]]
    # received at t0; applied while its age <= 0.4 s, i.e. at t0, t0 + 0.15, t0 + 0.3
    assert v == [0.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0]
    xs = [m.pose.pose.position.x for m in drv.got['odom'][:7]]
    assert xs[4] == xs[5] == xs[6] > xs[0]
    assert any('stopped' in s.message and s.level == DiagnosticStatus.WARN for s in drv.diag)


def test_command_timeout_realtime_uses_the_node_clock(rclpy_context):
    """Realtime: commands for 5 images, then silence; the robot stops and stays put."""
    sim = SimNode(context=rclpy_context, parameter_overrides=params(rate=20.0, cmd_timeout=0.3))
    drv = Driver(rclpy_context, answer=lambda n: twist(0.5, 0.0) if n < 5 else None)

    def stopped() -> bool:
        o = drv.got['odom']
        return (
            len(o) >= 8
            and odom_twist(o[-1])[0] == 0.0 == odom_twist(o[-2])[0]
            and any('stopped' in s.message for s in drv.diag)
        )

    try:
        spin_until(rclpy_context, [sim, drv.node], stopped, 10.0)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    v = [odom_twist(m)[0] for m in drv.got['odom']]
    assert 0.5 in v and v[-1] == 0.0
    assert drv.got['odom'][-1].pose.pose.position == drv.got['odom'][-2].pose.pose.position


def test_bgr8_ground_disc_images(rclpy_context):
    sim = SimNode(
        context=rclpy_context,
        parameter_overrides=params(mode='simtime', encoding='bgr8', disc_radius_m=0.3),
    )
    drv = Driver(rclpy_context)
    try:
        spin_until(rclpy_context, [sim, drv.node], lambda: len(drv.got['image']) >= 1)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    img = drv.got['image'][0]
    assert (img.encoding, img.step, len(img.data)) == ('bgr8', 1920, 640 * 480 * 3)
    a = np.frombuffer(bytes(img.data), np.uint8).reshape(480, 640, 3)
    assert np.array_equal(a[:, :, 0], a[:, :, 2]) and a.any()
    # a 0.3 m disc at 10 m depth, foreshortened by h / z: about pi 0.3^2 542.5^2 / 10^3 px
    area = a[:, :, 0].sum() / 255.0
    assert area == pytest.approx(np.pi * 0.09 * 542.5**2 / 1000.0, rel=0.1)


@pytest.mark.parametrize(
    'overrides, truth_expected, message',
    [
        # the feature at the world origin, 0.5 m behind the camera: no ground truth at all
        ({'initial_state_source': 'pose', 'initial_pose': [0.0, 0.5, 0.0]}, False, 'behind'),
        # x = 2: px = 320 - 542.5 * 2 < 0, in front but outside the image
        ({'initial_state': [2.0, 0.1, 0.0]}, True, 'outside'),
    ],
)
def test_feature_behind_or_outside(rclpy_context, overrides, truth_expected, message):
    sim = SimNode(context=rclpy_context, parameter_overrides=params(mode='simtime', **overrides))
    drv = Driver(rclpy_context)

    def done() -> bool:
        return len(drv.got['image']) >= 3 and any(message in s.message for s in drv.diag)

    try:
        spin_until(rclpy_context, [sim, drv.node], done)
    finally:
        sim.destroy_node()
        drv.node.destroy_node()
    assert not any(any(m.data) for m in drv.got['image'])  # blank images, no exception
    assert bool(drv.got['truth']) == truth_expected
    for m in drv.got['truth']:
        assert all(math.isfinite(c) for c in (m.point.x, m.point.y, m.point.z))
    assert any(message in s.message and s.level == DiagnosticStatus.WARN for s in drv.diag)


@pytest.mark.parametrize(
    'name, value',
    [
        ('rate', 0.0),
        ('mode', 'fast'),
        ('fx', 0.0),
        ('features', [1.0]),
        ('initial_state', [0.5, -0.1, 0.0]),
        ('encoding', 'mono16'),
        ('width', 0),
        ('v_max', -1.0),
        ('initial_pose', [1.0, 2.0]),
        ('use_sim_time', True),  # with the default mode realtime
    ],
)
def test_invalid_parameter_refused_at_startup(rclpy_context, name, value):
    with pytest.raises(Exception, match=name):
        SimNode(context=rclpy_context, parameter_overrides=params(**{name: value}))


@pytest.mark.slow
def test_invalid_parameter_exits_with_message():
    proc = subprocess.run(
        [
            sys.executable,
            '-m',
            'ibvs_sim_ros.nodes.sim_node',
            '--ros-args',
            '-p',
            'camera_height:=-1.0',
        ],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert 'camera_height' in proc.stderr and 'Traceback' not in proc.stderr


def test_runtime_parameter_changes_validated(rclpy_context):
    sim = SimNode(context=rclpy_context)
    try:
        for name, value in [
            ('v_max', -0.5),
            ('noise_sigma', math.nan),
            ('mode', 'simtime'),
            ('fx', 100.0),
            ('background', 300),
            ('use_sim_time', True),
        ]:
            (res,) = sim.set_parameters([Parameter(name, value=value)])
            assert not res.successful and res.reason, name
        assert sim.sim.limits.v_max == 1.0
        (res,) = sim.set_parameters([Parameter('v_max', value=0.25)])
        assert res.successful
        assert sim.sim.limits.v_max == 0.25 and sim.filter.limits.v_max == 0.25
        (res,) = sim.set_parameters([Parameter('noise_sigma', value=2.0)])
        assert res.successful and sim.sim.camera.noise_sigma == 2.0
    finally:
        sim.destroy_node()

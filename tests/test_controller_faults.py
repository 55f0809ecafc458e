"""controller_node refuses impossible input, unsafe bounds, and holds when a simulated clock stops.

In-process with the Rig of tests/test_controller_node.py. Each impossible input must give a zero
command, an ERROR status naming the input, and control again once plausible input returns;
no command is ever NaN or outside the bounds. The same cases against processes, with the
time to zero measured, are in tests/test_fault_injection.py and docs/reliability.md.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo
from test_controller_node import START, Rig, assert_safe

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.core import input_checks
from ibvs_ilqg_ros.core import mpc as mpc_module


@pytest.fixture
def rig(rclpy_context):
    r = Rig(rclpy_context)
    r.camera_info()
    yield r
    r.close()


def _zero(cmd) -> bool:
    return (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)


def _recovers(rig: Rig) -> None:
    """A plausible step after the fault: a non-zero command and no refusal."""
    for _ in range(3):
        cmd = rig.step(START)
        assert_safe(cmd)
        if not _zero(cmd):
            break
    assert not _zero(cmd), 'no control after plausible input returned'
    assert 'refused' not in rig.last_status().message


def _refused(rig: Rig, what: str, fragment: str) -> None:
    cmd = rig.cmds[-1]
    assert_safe(cmd)
    assert _zero(cmd)
    status = rig.last_status()
    assert status.level == DiagnosticStatus.ERROR
    assert status.message == f'holding: refused {what}'
    reason = {kv.key: kv.value for kv in status.values}['reason']
    assert fragment in reason, reason
    assert 'np.' not in reason


def _pixel_feature(rig: Rig, px: float, py: float, stamp=None, odom_stamp=None) -> None:
    """A feature at pixel (px, py), after odometry stamped ``odom_stamp`` (default: its own)."""
    n = len(rig.cmds)
    msg = PointStamped()
    msg.header.stamp = stamp or rig.stamp()
    rig.odom(conventions.yaw_from_theta(START[2]), odom_stamp or msg.header.stamp)
    msg.point.x, msg.point.y = px, py
    rig.feature_pub.publish(msg)
    assert rig.spin_until(lambda: len(rig.cmds) > n), 'no answer to the feature'
    rig.spin_for(0.02)


@pytest.mark.parametrize(
    ('px', 'py'), [(-5000.0, -5000.0), (700.0, 240.0), (320.0, -30.0), (1e9, 1e9)]
)
def test_feature_outside_the_image_is_refused(rig, px, py):
    assert not _zero(rig.step(START))
    _pixel_feature(rig, px, py)
    _refused(rig, 'feature', 'outside the 640 x 480 image')
    _recovers(rig)


def test_feature_within_the_tolerance_is_used(rig):
    rig.step(START)
    _pixel_feature(rig, 645.0, 240.0)  # 5 px beyond the border, tolerance 10 px
    assert 'refused' not in rig.last_status().message


@pytest.mark.parametrize('offset_s', [-3600.0, 3600.0, None])
def test_feature_stamp_far_from_the_clock_is_refused(rig, offset_s):
    rig.step(START)
    if offset_s is None:
        stamp = PointStamped().header.stamp  # 0
    else:
        now = rig.io.get_clock().now().nanoseconds + int(offset_s * 1e9)
        stamp = PointStamped().header.stamp
        stamp.sec, stamp.nanosec = now // 10**9, now % 10**9
    # odometry stamped by the clock: only the feature is impossible (odometry with the same
    # stamp is refused too, and which refusal the hold names would depend on arrival order)
    _pixel_feature(rig, 320.0, 240.0, stamp, odom_stamp=rig.stamp())
    _refused(rig, 'feature', 'from the node clock')
    _recovers(rig)


def _camera_info(rig: Rig, k, width=640, height=480) -> None:
    msg = CameraInfo()
    msg.width, msg.height = width, height
    msg.k = [float(v) for v in k]
    rig.info_pub.publish(msg)
    assert rig.spin_until(lambda: 'camera_info' in rig.node._faults.problems)


@pytest.mark.parametrize(
    ('k', 'size', 'fragment'),
    [
        ((-1e12, 0, 320, 0, -1e12, 240, 0, 0, 1), (640, 480), 'field of view'),
        ((-1e-3, 0, 320, 0, -1e-3, 240, 0, 0, 1), (640, 480), 'field of view'),
        ((0, 0, 320, 0, -542.5, 240, 0, 0, 1), (640, 480), 'zero focal length'),
        ((math.nan, 0, 320, 0, -542.5, 240, 0, 0, 1), (640, 480), '9 finite numbers'),
        ((-542.5, 0, 320, 0, -542.5, 240, 0, 0, 1), (0, 0), 'must be positive'),
        ((-542.5, 0, 5000, 0, -542.5, 240, 0, 0, 1), (640, 480), 'principal point'),
    ],
)
def test_implausible_camera_info_is_refused(rig, k, size, fragment):
    rig.step(START)
    n = len(rig.cmds)
    _camera_info(rig, k, *size)
    # zero at once, before the next feature; then every feature is answered with zero
    assert rig.spin_until(lambda: len(rig.cmds) > n and _zero(rig.cmds[-1]))
    _pixel_feature(rig, 320.0, 240.0)
    _refused(rig, 'camera_info', fragment)
    rig.camera_info()  # the plausible one again
    assert rig.spin_until(lambda: 'camera_info' not in rig.node._faults.problems)
    _recovers(rig)


@pytest.mark.parametrize(
    ('q', 'fragment'),
    [
        ((0.0, 0.0, 0.0, 0.0), 'norm 0'),
        ((0.0, 0.0, 0.0, 10.0), 'norm 10'),
        ((math.sin(0.25), 0.0, 0.0, math.cos(0.25)), 'tilted'),
        ((0.0, 0.0, math.nan, 1.0), 'not finite'),
    ],
)
def test_impossible_odometry_is_refused(rig, q, fragment):
    rig.step(START)
    n = len(rig.cmds)
    stamp = rig.stamp()
    from nav_msgs.msg import Odometry

    msg = Odometry()
    msg.header.stamp = stamp
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    rig.odom_pub.publish(msg)
    # zero at once, when the odometry is refused; then the feature is answered with zero
    assert rig.spin_until(lambda: 'odometry' in rig.node._faults.problems and len(rig.cmds) > n)
    n = len(rig.cmds)
    rig.feature(START[0], START[1], stamp)
    assert rig.spin_until(lambda: len(rig.cmds) > n)
    rig.spin_for(0.02)
    _refused(rig, 'odometry', fragment)
    _recovers(rig)


@pytest.mark.parametrize(
    ('name', 'value', 'fragment'),
    [
        ('u_min', [0.3, -1.0], 'excludes 0'),
        ('u_max', [2.0, 2.0], 'hardware limit'),
        ('u_min', [2.0, 2.0], 'excludes 0'),
        ('u_max', [-0.1, 1.0], 'excludes 0'),
        ('u_min', [-1.5, -1.0], 'hardware limit'),
    ],
)
def test_unsafe_bounds_are_refused_at_run_time(rig, name, value, fragment):
    before = rig.node.get_parameter(name).value
    result = rig.node.set_parameters([Parameter(name, value=value)])[0]
    assert not result.successful
    assert fragment in result.reason and 'array(' not in result.reason, result.reason
    assert list(rig.node.get_parameter(name).value) == list(before)
    cmd = rig.step(START)
    assert_safe(cmd)
    u = conventions.u_from_twist(cmd.linear.x, cmd.angular.z)
    assert abs(u[0]) <= 1.0 and abs(u[1]) <= 1.0


def test_hardware_limits_are_read_only(rig):
    result = rig.node.set_parameters([Parameter('v_limit', value=5.0)])[0]
    assert not result.successful
    ok = rig.node.set_parameters([Parameter('u_max', value=[0.5, 0.5])])[0]
    assert ok.successful, ok.reason


def test_unsafe_bounds_stop_the_start_up(rclpy_context):
    with pytest.raises(ValueError, match='excludes 0'):
        Rig(rclpy_context, {'u_min': [0.3, -1.0]})


def test_solves_overrunning_the_period_are_an_error(rig, monkeypatch):
    """Each solve timed at 0.2 s > T = 0.15 s (core/mpc.py's clock): ERROR after 3 in a row."""

    class SlowClock:
        t = 0.0

        def perf_counter(self) -> float:
            self.t += 0.2
            return self.t

    monkeypatch.setattr(mpc_module, 'time', SlowClock())
    for _ in range(4):
        assert_safe(rig.step(START))
    status = rig.last_status()
    assert status.level == DiagnosticStatus.ERROR
    assert 'overrun' in status.message
    assert int({kv.key: kv.value for kv in status.values}['overruns_in_a_row']) >= 3


def test_stopped_sim_clock_is_a_lost_input(rclpy_context):
    """use_sim_time, and the /clock stops with the inputs: zero within the feature timeout
    (0.5 s) plus the watchdog period of wall time, though no simulated time passes."""
    rig = Rig(rclpy_context, {'use_sim_time': True})
    clock = rig.io.create_publisher(Clock, conventions.CLOCK, 10)
    try:
        t = 5_000_000_000
        msg = Clock()
        msg.clock.sec = t // 10**9
        clock.publish(msg)
        assert rig.spin_until(lambda: rig.node.get_clock().now().nanoseconds == t)
        rig.camera_info()
        stamp = msg.clock
        cmd = None
        for _ in range(3):
            n = len(rig.cmds)
            rig.odom(conventions.yaw_from_theta(START[2]), stamp)
            rig.feature(START[0], START[1], stamp)
            assert rig.spin_until(lambda n=n: len(rig.cmds) > n)
            cmd = rig.cmds[-1]
        assert not _zero(cmd)
        n, t0 = len(rig.cmds), time.monotonic()
        assert rig.spin_until(lambda: len(rig.cmds) > n, timeout=5.0), 'no zero: clock frozen'
        waited = time.monotonic() - t0
        assert _zero(rig.cmds[-1])
        assert waited <= 0.5 + 0.5, waited
        assert rig.spin_until(lambda: 'wall time' in rig.last_status().message)
    finally:
        rig.close()


def test_input_checks_plain_text():
    assert (
        input_checks.camera_info_problem([-542.5, 0, 320, 0, -542.5, 240, 0, 0, 1], 640, 480)
        is None
    )
    text = input_checks.feature_problem(np.float64(-5000.0), -5000.0, 640, 480, 10.0)
    assert text is not None and 'np.' not in text and '(-5000, -5000)' in text
    assert input_checks.planar_odometry_problem(0.0, 0.0, math.sin(0.3), math.cos(0.3)) is None
    assert input_checks.stamp_problem('feature', 0.0, 0.0, 1.0) is None  # clock not started
    assert input_checks.input_bounds_problem([-1, -1], [1, 1], [1, 1]) is None
    assert 'excludes 0' in input_checks.input_bounds_problem([0.3, -1], [1, 1], [1, 1])

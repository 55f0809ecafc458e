"""perception_node in-process: a test publisher's images in, feature and diagnostics out.

Checks the outputs' values against the rendered pixel, the headers (stamp and frame copied from
the image), both QoS reliabilities on the image, and that bad input only changes the status.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
import ros_harness
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist, Vector3
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.core.render import render

PAPER_K = paper_scenario.K
REAL_K = conventions.camera_matrix(525.0, 520.0, 319.5, 239.5)
FRAME = 'test_camera_frame'
# A namespace of this process's own: a concurrent test run on the same ROS domain cannot cross.
NS = f'/perception_test_{os.getpid()}'


def image_msg(img: np.ndarray, encoding: str, sec: int, nanosec: int) -> Image:
    msg = Image(height=img.shape[0], width=img.shape[1], encoding=encoding)
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = FRAME
    msg.step = img.shape[1] * (1 if img.ndim == 2 else 3)
    msg.data = img.tobytes()
    return msg


def info_msg(K: np.ndarray) -> CameraInfo:
    msg = CameraInfo(width=640, height=480, distortion_model='plumb_bob')
    msg.header.frame_id = FRAME
    msg.k = [float(v) for v in K.ravel()]
    return msg


def feature_image(px: float, py: float, K: np.ndarray, **kw) -> np.ndarray:
    x, y = conventions.pixel_to_normalized(px, py, K)
    return render(np.array([2.0 * x, 2.0 * y, 2.0]), K, **kw)


class Rig(ros_harness.Rig):
    """The node under test, a publisher node and everything received, on one executor."""

    def __init__(self, context, image_qos=qos_profile_sensor_data, overrides=()):
        self.node = PerceptionNode(
            context=context, namespace=NS, parameter_overrides=list(overrides)
        )
        self.peer = rclpy.create_node('perception_test_peer', context=context, namespace=NS)
        super().__init__(context, self.node, self.peer)
        self.pub_image = self.peer.create_publisher(Image, conventions.IMAGE, image_qos)
        self.pub_info = self.peer.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
        self.got: dict[str, list] = {'feature': [], 'normalized': [], 'debug': [], 'diag': []}
        for kind, topic, typ, qos in (
            ('feature', conventions.FEATURE, PointStamped, 10),
            ('normalized', conventions.FEATURE_NORMALIZED, PointStamped, 10),
            ('debug', conventions.FEATURE_DEBUG_IMAGE, Image, qos_profile_sensor_data),
            ('diag', conventions.DIAGNOSTICS, DiagnosticArray, 10),
        ):
            self.peer.create_subscription(typ, topic, lambda m, k=kind: self.got[k].append(m), qos)
        self.spin_until(lambda: self.pub_image.get_subscription_count() > 0, 5.0)
        self.spin_until(lambda: self.node.count_publishers(conventions.IMAGE) > 0, 5.0)

    def send(self, msg: Image, kind: str = 'feature', timeout: float = 3.0) -> bool:
        """Publish until the node has processed the image (the first may precede discovery)."""
        before = self.node.frames
        for _ in range(int(timeout / 0.25)):
            self.pub_image.publish(msg)
            if self.spin_until(lambda: self.node.frames > before, 0.25):
                break
        return self.spin_until(lambda: self.node.frames > before, 0.5)

    def statuses(self) -> list[DiagnosticStatus]:
        node = self.node.get_fully_qualified_name()
        name = f'{node}: feature'
        statuses = (s for a in self.got['diag'] for s in a.status)
        return [s for s in statuses if s.name == name and s.hardware_id == node]

    def wait_status(self, level: int, text: str, timeout: float = 3.0) -> DiagnosticStatus:
        def found():
            return any(s.level == level and text in s.message for s in self.statuses())

        assert self.spin_until(found, timeout), [(s.level, s.message) for s in self.statuses()]
        return next(s for s in self.statuses() if s.level == level and text in s.message)


@pytest.fixture
def rig(rclpy_context):
    r = Rig(rclpy_context)
    yield r
    r.close()


def test_a_command_that_arrived_with_an_image_predicts_that_image(rig):
    # lock-step: the controller's command moves the robot to the next frame; both are pending
    # when the node next runs, and the gate must predict the frame with that command
    cmd_pub = rig.peer.create_publisher(Twist, conventions.CMD_VEL, 10)
    assert rig.spin_until(lambda: rig.node._cmd_sub is not None, 5.0), 'cmd_vel subscribed'
    rig.pub_info.publish(info_msg(PAPER_K))
    img = feature_image(320.0, 300.0, PAPER_K)
    assert rig.send(image_msg(img, 'mono8', 1, 0))
    assert rig.send(image_msg(img, 'mono8', 1, 100_000_000))  # the newer subscription's
    assert rig.spin_until(lambda: rig.node._retiring is None, 3.0)
    seen = []
    update = rig.node.perception.update

    def spy(gray, camera, motion=None):
        seen.append(motion)
        return update(gray, camera, motion)

    rig.node.perception.update = spy
    for k, (lin, ang) in enumerate([(0.3, 0.2), (-0.5, 0.7), (0.8, -0.4)]):
        cmd_pub.publish(Twist(linear=Vector3(x=lin), angular=Vector3(z=ang)))
        rig.pub_image.publish(image_msg(img, 'mono8', 2 + k, 0))
        time.sleep(0.2)  # both delivered before the node runs (not a synchronisation)
        assert rig.spin_until(lambda n=k: len(seen) > n, 3.0)
        v, w = conventions.u_from_twist(lin, ang)
        assert seen[k] is not None and seen[k][:2] == pytest.approx((v, w)), (k, seen)


@pytest.mark.parametrize('K', [PAPER_K, REAL_K], ids=['paper_negative_f', 'real_positive_f'])
def test_feature_and_normalized_carry_the_image_header_and_the_right_values(rclpy_context, K):
    # the disc jumps across the image between frames: a gate wider than the image follows it
    rig = Rig(rclpy_context, overrides=[Parameter('gate_px', value=2000.0)])
    try:
        check_header_and_values(rig, K)
    finally:
        rig.close()


def check_header_and_values(rig, K):
    rig.pub_info.publish(info_msg(K))
    assert rig.spin_until(lambda: rig.node.camera is not None, 3.0)
    targets = [(101.3, 77.8, 11, 5), (320.6, 240.2, 12, 250_000_000), (555.1, 400.9, 13, 999)]
    for px, py, sec, ns in targets:
        assert rig.send(image_msg(feature_image(px, py, K), 'mono8', sec, ns))
    assert rig.spin_until(lambda: len(rig.got['normalized']) >= 3, 3.0)
    by_stamp = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in rig.got['feature']}
    norm = {(m.header.stamp.sec, m.header.stamp.nanosec): m for m in rig.got['normalized']}
    for px, py, sec, ns in targets:
        f, n = by_stamp[(sec, ns)], norm[(sec, ns)]
        assert f.header.frame_id == FRAME and n.header.frame_id == FRAME
        assert abs(f.point.x - px) < 0.1 and abs(f.point.y - py) < 0.1
        assert f.point.z == pytest.approx(np.pi * 36.0, rel=0.1)  # radius 6 px disc
        x, y = conventions.pixel_to_normalized(px, py, K)
        assert n.point.x == pytest.approx(x, abs=0.1 / abs(K[0, 0]))
        assert n.point.y == pytest.approx(y, abs=0.1 / abs(K[1, 1]))
        assert n.point.z == f.point.z
    rig.wait_status(DiagnosticStatus.OK, 'feature tracked')


@pytest.mark.parametrize('reliability', [ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT])
def test_image_publishers_of_either_reliability_are_heard(rclpy_context, reliability):
    r = Rig(rclpy_context, image_qos=QoSProfile(depth=5, reliability=reliability))
    try:
        assert r.send(image_msg(feature_image(200.0, 100.0, REAL_K, encoding='bgr8'), 'bgr8', 1, 2))
        assert r.spin_until(lambda: r.got['feature'], 2.0)
        assert abs(r.got['feature'][-1].point.x - 200.0) < 0.1
    finally:
        r.close()


def test_without_camera_info_only_pixels_are_published(rig):
    assert rig.send(image_msg(feature_image(300.0, 200.0, REAL_K), 'mono8', 3, 0))
    assert rig.spin_until(lambda: rig.got['feature'], 2.0)
    rig.spin_for(0.3)
    assert rig.got['normalized'] == []
    rig.wait_status(DiagnosticStatus.WARN, 'no CameraInfo')
    bad = info_msg(REAL_K)
    bad.k = [0.0] * 9  # an uncalibrated camera's CameraInfo
    rig.pub_info.publish(bad)
    assert rig.spin_until(lambda: 'zero focal length' in rig.node.info_problem, 3.0)
    assert rig.send(image_msg(feature_image(300.0, 200.0, REAL_K), 'mono8', 4, 0))
    rig.wait_status(DiagnosticStatus.WARN, 'zero focal length')
    assert rig.got['normalized'] == []


def test_feature_lost_warns_and_recovers(rig):
    rig.pub_info.publish(info_msg(PAPER_K))
    assert rig.spin_until(lambda: rig.node.camera is not None, 3.0)
    assert rig.send(image_msg(feature_image(320.0, 240.0, PAPER_K), 'mono8', 1, 0))
    rig.wait_status(DiagnosticStatus.OK, 'feature tracked')
    n_feature = len(rig.got['feature'])
    assert rig.send(image_msg(np.zeros((480, 640), np.uint8), 'mono8', 2, 0))
    rig.wait_status(DiagnosticStatus.WARN, 'feature not found')
    assert len(rig.got['feature']) == n_feature  # nothing published for the empty frame
    rig.got['diag'].clear()
    assert rig.send(image_msg(feature_image(330.0, 250.0, PAPER_K), 'mono8', 3, 0))
    rig.wait_status(DiagnosticStatus.OK, 'feature tracked')
    assert rig.got['feature'][-1].header.stamp.sec == 3


def malformed() -> list[tuple[str, Image]]:
    good = feature_image(320.0, 240.0, REAL_K)
    cases = []
    m = image_msg(good, 'mono8', 1, 0)
    m.step = 600  # shorter than a row
    cases.append(('shorter than a row', m))
    m = image_msg(good, 'mono8', 1, 0)
    m.step = 700  # rows and data length disagree
    cases.append(('data length', m))
    m = image_msg(good, 'mono8', 1, 0)
    m.data = good.tobytes()[:-640]  # a row missing
    cases.append(('data length', m))
    m = Image(encoding='mono8')  # empty
    cases.append(('empty image', m))
    m = image_msg(good, 'mono16', 1, 0)
    cases.append(("unsupported encoding 'mono16'", m))
    m = image_msg(good, 'mono8', 1, 0)
    m.encoding = 'bgr8'  # claims 3 channels, carries 1
    cases.append(('shorter than a row', m))
    return cases


def test_every_malformed_image_gives_an_error_status_and_the_node_carries_on(rig):
    rig.pub_info.publish(info_msg(REAL_K))
    for text, msg in malformed():
        assert rig.send(msg), text
        rig.wait_status(DiagnosticStatus.ERROR, text)
    assert rig.got['feature'] == [] and rig.got['normalized'] == []
    assert rig.send(image_msg(feature_image(320.0, 240.0, REAL_K), 'mono8', 9, 0))
    assert rig.spin_until(lambda: rig.got['feature'], 2.0)
    rig.wait_status(DiagnosticStatus.OK, 'feature tracked')


def test_status_is_repeated_periodically_and_reports_a_silent_camera(rclpy_context):
    overrides = [
        Parameter('diagnostic_period_s', value=0.1),
        Parameter('image_timeout_s', value=0.3),
    ]
    r = Rig(rclpy_context, overrides=overrides)
    try:
        assert r.spin_until(lambda: len(r.statuses()) >= 3, 2.0)
        assert r.statuses()[-1].level == DiagnosticStatus.WARN  # no image yet
        assert 'waiting for images' in r.statuses()[-1].message
        assert r.send(image_msg(feature_image(320.0, 240.0, REAL_K), 'mono8', 1, 0))
        r.wait_status(DiagnosticStatus.WARN, 'no CameraInfo')
        r.wait_status(DiagnosticStatus.WARN, 'no image on camera/image_raw for more than 0.3 s')
    finally:
        r.close()


def test_debug_image_when_enabled(rclpy_context):
    r = Rig(rclpy_context, overrides=[Parameter('publish_debug_image', value=True)])
    try:
        assert r.send(image_msg(feature_image(250.0, 260.0, REAL_K), 'mono8', 5, 6))
        assert r.spin_until(lambda: r.got['debug'], 2.0)
        d = r.got['debug'][-1]
        assert (d.encoding, d.height, d.width, d.step) == ('bgr8', 480, 640, 1920)
        assert (d.header.stamp.sec, d.header.stamp.nanosec, d.header.frame_id) == (5, 6, FRAME)
        pixels = np.frombuffer(d.data, np.uint8).reshape(480, 640, 3)
        assert tuple(pixels[260, 254]) == (0, 0, 255)  # the red cross on the disc
    finally:
        r.close()


def test_bad_parameters_are_refused_naming_them(rclpy_context):
    with pytest.raises(ValueError, match='threshold_mode'):
        PerceptionNode(
            context=rclpy_context,
            parameter_overrides=[Parameter('threshold_mode', value='adaptive')],
        )
    with pytest.raises(ValueError, match='max_area'):
        PerceptionNode(
            context=rclpy_context,
            parameter_overrides=[
                Parameter('min_area', value=500.0),
                Parameter('max_area', value=100.0),
            ],
        )
    node = PerceptionNode(context=rclpy_context)
    try:
        result = node.set_parameters([Parameter('max_area', value=5.0)])[0]
        assert not result.successful and 'max_area' in result.reason
        result = node.set_parameters([Parameter('polarity', value='grey')])[0]
        assert not result.successful and 'polarity' in result.reason
        assert node.set_parameters([Parameter('polarity', value='dark')])[0].successful
        assert not node.set_parameters([Parameter('diagnostic_period_s', value=0.5)])[0].successful
        assert node.tracker.config.polarity == 'dark'
    finally:
        node.destroy_node()


def test_camera_info_for_another_image_size_is_refused(rig):
    info = info_msg(REAL_K)
    info.width, info.height = 320, 240
    rig.pub_info.publish(info)
    assert rig.spin_until(lambda: rig.node.camera is not None, 3.0)
    assert rig.send(image_msg(feature_image(300.0, 200.0, REAL_K), 'mono8', 3, 0))
    rig.wait_status(
        DiagnosticStatus.ERROR, 'refused camera_info: it is for 320 x 240, the image is 640 x 480'
    )
    rig.spin_until(lambda: False, 0.2)
    assert rig.got['feature'] == [] and rig.got['normalized'] == []  # nothing to drive on
    rig.pub_info.publish(info_msg(REAL_K))  # the right size: features again
    assert rig.spin_until(lambda: rig.node.camera.size == (640, 480), 3.0)
    assert rig.send(image_msg(feature_image(300.0, 200.0, REAL_K), 'mono8', 4, 0))
    assert rig.spin_until(lambda: rig.got['normalized'], 2.0)
    rig.wait_status(DiagnosticStatus.OK, 'feature tracked')


def test_warnings_are_throttled_per_kind_of_problem(rig, monkeypatch):
    logged = []

    class Logger:
        def warning(self, text):
            logged.append(text)

    monkeypatch.setattr(rig.node, 'get_logger', Logger)
    for i in range(4):
        assert rig.send(image_msg(np.zeros((480, 640), np.uint8), 'mono8', i, 0))
    bad = image_msg(np.zeros((480, 640), np.uint8), 'mono8', 9, 0)
    bad.step = 700
    for _ in range(3):
        assert rig.send(bad)
    assert logged[0] == 'feature not found in the image'
    assert len(logged) == 2 and logged[1].startswith('bad image: data length')


@pytest.mark.slow
@pytest.mark.parametrize(
    ('arg', 'text'),
    [
        ('threshold:=300', 'threshold out of range'),
        ('polarity:=grey', "'polarity'"),
        ('min_area:=big', "'min_area'"),  # a word for a number (30 would be 30.0)
    ],
)
def test_the_executable_refuses_a_bad_parameter_at_start_up_naming_it(arg, text):
    cmd = [sys.executable, '-m', 'ibvs_ilqg_ros.nodes.perception_node', '--ros-args', '-p', arg]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert text in done.stderr and 'Traceback' not in done.stderr, done.stderr


class _Log:
    """Stands in for the node's logger: (level, text) of each line."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __call__(self):
        return self

    def warning(self, text):
        self.lines.append(('warn', text))

    def info(self, text):
        self.lines.append(('info', text))


@pytest.mark.parametrize(
    ('grace', 'warned'), [(60.0, False), (0.0, True)], ids=['within-grace', 'late']
)
def test_camera_info_after_the_first_images(rclpy_context, monkeypatch, grace, warned):
    """CameraInfo a moment after the first images is start-up: no warning within
    camera_info_grace_s, only the status; past it a warning, and its arrival is logged."""
    rig = Rig(rclpy_context, overrides=[Parameter('camera_info_grace_s', value=grace)])
    log = _Log()
    monkeypatch.setattr(rig.node, 'get_logger', log)
    try:
        for i in range(3):
            assert rig.send(image_msg(feature_image(300.0, 200.0, PAPER_K), 'mono8', i, 0))
        rig.wait_status(DiagnosticStatus.WARN, 'no CameraInfo received')
        rig.pub_info.publish(info_msg(PAPER_K))
        assert rig.spin_until(lambda: rig.node.camera is not None, 3.0)
        assert rig.send(image_msg(feature_image(300.0, 200.0, PAPER_K), 'mono8', 5, 0))
        assert rig.spin_until(lambda: rig.got['normalized'], 3.0), 'normalised once CameraInfo'
        warnings = [t for lvl, t in log.lines if lvl == 'warn' and 'CameraInfo' in t]
        recovered = [t for lvl, t in log.lines if lvl == 'info' and 'CameraInfo received' in t]
        assert bool(warnings) is warned and bool(recovered) is warned, log.lines
    finally:
        rig.close()


def test_a_first_frame_with_look_alikes_is_reported_ambiguous_and_nothing_published(rig):
    rig.pub_info.publish(info_msg(REAL_K))
    assert rig.spin_until(lambda: rig.node.camera is not None, 3.0)
    x1, y1 = conventions.pixel_to_normalized(200.0, 240.0, REAL_K)
    x2, y2 = conventions.pixel_to_normalized(440.0, 240.0, REAL_K)
    two = render(np.array([[2 * x1, 2 * y1, 2.0], [2 * x2, 2 * y2, 2.0]]), REAL_K)
    assert rig.send(image_msg(two, 'mono8', 5, 0))
    status = rig.wait_status(DiagnosticStatus.WARN, 'ambiguous')
    assert {v.key: v.value for v in status.values}['candidates'] == '2'
    assert rig.got['feature'] == [] and rig.got['normalized'] == []

"""perception_node: camera images -> the feature's pixel and normalised coordinates.

A thin ROS wrapper around :mod:`ibvs_ilqg_ros.perception.measurement` (a disc tracked through
clutter, or an ArUco marker; the raw pixel undistorted with CameraInfo's lens model). Publishes
``feature`` (ideal-image pixels, eq (1)'s ``(px, py)``, area in ``point.z``) and
``feature/normalized`` (``(x, y)`` through CameraInfo's K, docs/spec.md §7), both with the
image's header so latency can be traced end to end.
Bad input (a malformed image, no feature, no CameraInfo) never stops it: a throttled warning, a
status on ``/diagnostics`` and nothing (or only pixels) published.
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from typing import Any

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.markers import ARUCO_DICTIONARIES
from ibvs_ilqg_ros.node_support.log_throttle import WarnThrottle
from ibvs_ilqg_ros.node_support.node_main import diagnostic_array, run_executable
from ibvs_ilqg_ros.node_support.ros_params import (
    Param,
    declare,
    load_defaults,
    parameter_help,
    watch_parameters,
)
from ibvs_ilqg_ros.perception.feature import (
    POLARITIES,
    THRESHOLD_MODES,
    DetectorConfig,
    ImageFormatError,
    image_from_fields,
    to_gray,
)
from ibvs_ilqg_ros.perception.marker import MarkerConfig
from ibvs_ilqg_ros.perception.measurement import (
    AMBIGUOUS,
    FEATURE_TYPES,
    FeaturePerception,
    Measurement,
)
from ibvs_ilqg_ros.perception.tracking import GateConfig, GatedTracker

NODE_NAME = 'perception_node'
DETECTOR_PARAMS = [
    Param(
        'threshold_mode',
        'fixed grey level, Otsu per region, or local (halfway between the region median and '
        'full scale)',
        choices=THRESHOLD_MODES,
    ),
    Param('threshold', 'grey level of the fixed threshold (bright: > it, dark: <= it)', 0, 254),
    Param('polarity', 'the feature is brighter or darker than its background', choices=POLARITIES),
    Param('min_area', 'smallest accepted blob, thresholded pixels', 1.0, 1e7),
    Param('max_area', 'largest accepted blob, thresholded pixels (>= min_area)', 1.0, 1e7),
    Param('min_circularity', '4 pi A / P^2 of the blob outline, 1 = disc', 0.0, 1.0),
    Param('min_contrast', "grey levels between a blob's mean and its surroundings", 0.0, 255.0),
    Param('min_snr', "blob contrast over its surroundings' standard deviation", 0.0, 1e6),
    Param('roi_half_size', 'px, window around the last detection, 0 = whole frame', 0, 4096),
    Param('coarse_factor', 'max-pooling factor of the whole-frame search, 1 = none', 1, 16),
    Param('reject_border', 'a blob cut by the image edge is not a detection'),
]
FEATURE_PARAMS = [
    Param(
        'feature_type', 'disc (blob tracker) or aruco (marker of aruco_id)', choices=FEATURE_TYPES
    ),
    Param('aruco_id', 'id of the marker that is the feature', 0, 999),
    Param(
        'aruco_dictionary', 'OpenCV predefined dictionary (DICT_<name>)', choices=ARUCO_DICTIONARIES
    ),
    Param(
        'initial_pixel',
        'raw pixel (u, v) of the disc in the first frame, moved with the robot until the first '
        'lock; negative = none (a first frame with several candidates is then ambiguous)',
        -1.0,
        1e5,
    ),
    Param('gate_px', 'px, radius around the predicted position a detection must lie in', 0.5, 1e4),
    Param('max_coast', 'frames without a detection over which the gate grows', 0, 1000),
    Param(
        'camera_height',
        "m, camera above the ground: with odometry's velocities it predicts the disc's motion",
        1e-3,
        100.0,
    ),
]
NODE_PARAMS = [
    Param('publish_debug_image', 'publish an annotated bgr8 image on feature/debug_image'),
    Param('warn_period_s', 's, throttle of repeated warnings', 0.1, 3600.0),
    Param(
        'diagnostic_period_s', 's, period of the /diagnostics status', 0.05, 60.0, read_only=True
    ),
    Param('image_timeout_s', 's without an image before the status says so', 0.1, 3600.0),
    Param(
        'camera_info_grace_s',
        's after the first image in which a missing CameraInfo is start-up, not a warning',
        0.0,
        3600.0,
    ),
    Param(
        'image_reliability',
        'QoS reliability of the image subscription: auto (reliable when every image publisher '
        'is, else best_effort), reliable (large images arrive whole) or best_effort (a lost '
        'fragment drops the whole frame)',
        choices=('auto', 'reliable', 'best_effort'),
        read_only=True,
    ),
    Param(
        'image_depth',
        'QoS keep-last depth of the image subscription (1: always the newest frame)',
        1,
        1000,
        read_only=True,
    ),
]
RATE_WINDOW_S = 5.0  # s of wall time over which the received image rate is measured
QOS_POLL_S = 0.5  # s of wall time between checks of the image publishers' QoS (auto)
_SPECS = {p.name: p for p in DETECTOR_PARAMS + FEATURE_PARAMS + NODE_PARAMS}
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class PerceptionNode(Node):
    """Subscribes camera/image_raw, camera/camera_info, odom and cmd_vel; publishes feature,
    feature/normalized."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:  # a bad parameter stops the start-up with its name; leave no half-made node
            defaults = load_defaults('ibvs_ilqg_ros', 'perception.yaml', NODE_NAME)
            declare(self, DETECTOR_PARAMS + FEATURE_PARAMS + NODE_PARAMS, defaults)
            self.perception = self._make_perception(self._values(DETECTOR_PARAMS + FEATURE_PARAMS))
        except Exception:
            self.destroy_node()
            raise
        watch_parameters(
            self,
            _SPECS,
            lambda: self._values(DETECTOR_PARAMS + FEATURE_PARAMS + NODE_PARAMS),
            self._check_change,
            self._take_change,
        )
        self.camera: PinholeCamera | None = None  # from CameraInfo; its size 0 x 0 = any
        self.info_problem = f'no CameraInfo received on {conventions.CAMERA_INFO}'
        self._warnings = WarnThrottle(
            lambda: self.get_logger(), lambda: self._param('warn_period_s')
        )
        self._warned: set[str] = set()  # kinds warned about and not yet recovered
        self.first_image_s: float | None = None  # monotonic time of the first image
        self.size: tuple[int, int] | None = None
        self.frames = 0
        self.detections = 0
        self.last_blob: Measurement | None = None
        self.candidates = 0
        self.last_image_ns: int | None = None
        self.status: tuple[int, str] = (WARN, f'waiting for images on {conventions.IMAGE}')

        self.pub_feature = self.create_publisher(PointStamped, conventions.FEATURE, 10)
        self.pub_normalized = self.create_publisher(
            PointStamped, conventions.FEATURE_NORMALIZED, 10
        )
        self.pub_debug = self.create_publisher(
            Image, conventions.FEATURE_DEBUG_IMAGE, qos_profile_sensor_data
        )
        self.pub_diag = self.create_publisher(DiagnosticArray, conventions.DIAGNOSTICS, 10)
        self.lost_frames = 0  # the middleware's count of images lost before this node
        self._lost_reported = 0
        self._lost_events: deque[tuple[float, int]] = deque()  # (time.monotonic(), frames)
        self._arrivals: deque[float] = deque()  # time.monotonic() of recent images
        self._last_stamp: float | None = None
        self._gaps: deque[float] = deque(maxlen=21)  # s between recent image stamps
        self._info_stamps: deque[float] = deque(maxlen=256)  # stamps of recent CameraInfo
        self._image_sub = None
        self._image_reliable = False
        self._retiring = None  # the subscription a switch replaces, until the new one delivers
        self._generation = 0  # of the image subscription, one more per switch
        self._taken: tuple[tuple[int, int], int] | None = None  # (stamp, generation) last taken
        self.resubscriptions = 0
        # the robot's velocities: the disc tracker's gate follows the motion they cause; made
        # before the image subscription, so odometry stamped with a frame is taken before it
        # (an executor takes a node's ready messages in the order of its subscriptions)
        self._odom: deque[tuple[float, float, float]] = deque(maxlen=64)  # (stamp, v, w)
        self._prev_image_stamp: float | None = None
        self.create_subscription(Odometry, conventions.ODOM, self._on_odom, 10)
        self._subscribe_images()
        if self._param('image_reliability') == 'auto':  # follow the publishers' QoS
            self.create_timer(
                QOS_POLL_S, self._subscribe_images, clock=Clock(clock_type=ClockType.STEADY_TIME)
            )
        self.create_subscription(
            CameraInfo, conventions.CAMERA_INFO, self._on_camera_info, qos_profile_sensor_data
        )
        # ... and the commands being executed (newer than odometry: they cause the next frame's
        # motion); cmd_vel is Twist or TwistStamped, taken from its first publisher's type
        self._cmd: tuple[float, float, float] | None = None  # (time.monotonic(), v, w)
        self._cmd_sub = None
        self._cmd_timer = self.create_timer(
            QOS_POLL_S, self._subscribe_cmd, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        # steady clock: with use_sim_time a /clock that stops must not silence the status
        self.create_timer(
            self._param('diagnostic_period_s'),
            self._on_timer,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self._publish_status()

    def image_qos(self, reliable: bool) -> QoSProfile:
        """The image subscription's QoS: keep-last ``image_depth``, reliable or best-effort."""
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=int(self._param('image_depth')),
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        )

    def _want_reliable(self) -> bool | None:
        """image_reliability; auto: reliable when every image publisher offers it.

        A best-effort reader drops a whole frame when one of its UDP fragments is lost, which
        for 1080p and larger images is most frames; a reliable reader does not match a
        best-effort publisher (camera drivers with the sensor-data QoS), so auto follows them.
        None (auto, no publisher in the graph): no reason to change. Publishers also vanish
        from the graph while they live: a process stopped for longer than the DDS lease
        (20 s; run_demo holds the simulator while the controller starts) is dropped until it
        announces itself again, and a subscription swapped then would be swapped back under
        the first images that follow.
        """
        choice = self._param('image_reliability')
        if choice != 'auto':
            return choice == 'reliable'
        infos = self.get_publishers_info_by_topic(self.resolve_topic_name(conventions.IMAGE))
        if not infos:
            return None
        return all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)

    def _subscribe_images(self, force: bool = False) -> None:
        """Create the image subscription, or replace it when the wanted reliability changed
        (or ``force``: the same QoS, a subscription newer than the others).

        Make before break: the new subscription is created first and the old one is destroyed
        only once the new one has delivered an image (:meth:`_on_image_from`), so a switch
        while images flow loses none that both could take; a frame that both deliver is taken
        once. Frames that still never arrive are counted in ``lost_frames`` as any others.
        """
        reliable = self._want_reliable()
        same = reliable is None or reliable == self._image_reliable
        if self._image_sub is not None and same and not force:
            return
        reliable = self._image_reliable if reliable is None else bool(reliable)
        if self._retiring is not None:  # a switch still under way: its old one goes now
            self.destroy_subscription(self._retiring)
            self._retiring = None
        old, self._retiring = self._image_sub, self._image_sub
        if force and same and old is not None:  # the same QoS: no frame to bridge
            self.destroy_subscription(old)
            self._retiring = None
        self._image_reliable = reliable
        self._generation += 1
        qos = self.image_qos(reliable)
        gen = self._generation

        def on_image(msg: Image) -> None:
            self._on_image_from(gen, msg)

        try:
            events = SubscriptionEventCallbacks(message_lost=self._on_message_lost)
            self._image_sub = self.create_subscription(
                Image, conventions.IMAGE, on_image, qos, event_callbacks=events
            )
        except Exception:  # noqa: BLE001 - an rmw without the message-lost event
            self._image_sub = self.create_subscription(Image, conventions.IMAGE, on_image, qos)
        if old is not None and not same:
            self.resubscriptions += 1
            self.get_logger().info(
                f'image publishers are {"all reliable" if reliable else "not all reliable"}: '
                f'subscribing {conventions.IMAGE} as {"reliable" if reliable else "best_effort"}'
            )

    def _on_image_from(self, gen: int, msg: Image) -> None:
        """An image from subscription ``gen``: during a switch the newer one wins, a frame
        the other subscription delivered already is skipped."""
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if self._retiring is not None:
            if gen == self._generation:  # the new subscription delivers: the old one goes
                self.destroy_subscription(self._retiring)
                self._retiring = None
            if self._taken is not None and gen != self._taken[1] and stamp <= self._taken[0]:
                return  # the same frame through the other subscription
        elif gen != self._generation:
            return  # queued on a subscription already replaced
        self._taken = (stamp, gen)
        self._on_image(msg)

    def _on_message_lost(self, info) -> None:
        self.lost_frames += int(info.total_count_change)

    def _count_skipped(self, msg: Image) -> None:
        """Frames that never reached this node, from the gaps between image stamps.

        A keep-last reader replaces a frame it has not taken yet by the newer one (this node
        slower than the camera, or starved of CPU) without a message-lost event. A camera
        publishes a CameraInfo with each frame's stamp, small enough to arrive: every such
        stamp between two frames received is a frame dropped. Without CameraInfo stamps,
        a stamp gap of k camera periods means k - 1 dropped (the period: the 10th percentile
        of the last 21 gaps).
        """
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        last, self._last_stamp = self._last_stamp, stamp
        if last is None or stamp <= last:
            return
        between = sum(1 for s in self._info_stamps if last < s < stamp)
        if between or any(s >= stamp for s in self._info_stamps):
            self.lost_frames += between
            return
        gap = stamp - last
        period = float(np.percentile(self._gaps, 10)) if len(self._gaps) >= 5 else None
        self._gaps.append(gap)
        if period and gap > 1.5 * period:
            self.lost_frames += round(gap / period) - 1

    def received_rate(self) -> float:
        """Images per second received over the last RATE_WINDOW_S of wall time (0: none)."""
        now = time.monotonic()
        while self._arrivals and now - self._arrivals[0] > RATE_WINDOW_S:
            self._arrivals.popleft()
        if len(self._arrivals) < 2:
            return 0.0
        span = max(now - self._arrivals[0], self._arrivals[-1] - self._arrivals[0])
        return (len(self._arrivals) - 1) / span if span > 0 else 0.0

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _values(self, params: list[Param]) -> dict:
        return {p.name: self._param(p.name) for p in params}

    @property
    def tracker(self) -> GatedTracker:
        """The disc tracker (its config is the detector's)."""
        return self.perception.tracker

    # --- runtime parameter changes (ros_params.watch_parameters) ---
    @staticmethod
    def _make_perception(values: dict[str, Any]) -> FeaturePerception:
        """The perception core of these parameter values (ValueError names a bad one)."""
        detector = DetectorConfig.from_dict({p.name: values[p.name] for p in DETECTOR_PARAMS})
        hint = [float(c) for c in values['initial_pixel']]
        if len(hint) not in (0, 2):
            raise ValueError(f'initial_pixel = {hint}: needs 2 values (u, v), or negatives')
        gate = GateConfig(
            gate_px=float(values['gate_px']),
            max_coast=int(values['max_coast']),
            initial_pixel=tuple(hint) if len(hint) == 2 and min(hint) >= 0.0 else None,
        )
        marker = MarkerConfig(values['aruco_dictionary'], int(values['aruco_id']))
        return FeaturePerception(
            values['feature_type'], detector, gate, marker, float(values['camera_height'])
        )

    def _check_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """Each value was checked; here the detector and feature settings as a whole."""
        self._make_perception(values)

    def _take_change(self, values: dict[str, Any], changed: set[str]) -> None:
        self.perception = self._make_perception(values)

    def _warn(self, kind: str, text: str) -> None:
        """Log a warning, at most once per warn_period_s for each kind of problem."""
        self._warnings.warn(text, kind)
        self._warned.add(kind)

    def _recovered(self, kind: str, text: str) -> None:
        """Log that a problem warned about is gone (once per warning)."""
        if kind in self._warned:
            self._warned.discard(kind)
            self.get_logger().info(text)

    def _on_odom(self, msg: Odometry) -> None:
        t = msg.twist.twist
        v, w = conventions.u_from_twist(t.linear.x, t.angular.z)
        if math.isfinite(v) and math.isfinite(w):
            self._odom.append((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, v, w))

    def _subscribe_cmd(self) -> None:
        """Subscribe cmd_vel with the type its publishers use, once one is seen."""
        topic = self.resolve_topic_name(conventions.CMD_VEL)
        types = {i.topic_type for i in self.get_publishers_info_by_topic(topic)}
        kind = (
            TwistStamped
            if 'geometry_msgs/msg/TwistStamped' in types
            else Twist
            if 'geometry_msgs/msg/Twist' in types
            else None
        )
        if kind is None:
            return
        self.destroy_timer(self._cmd_timer)
        self._cmd_sub = self.create_subscription(kind, conventions.CMD_VEL, self._on_cmd, 10)
        # an executor takes a node's ready messages in the order of its subscriptions: the
        # image subscription made again after this one, a command that arrived with the image
        # it moved the robot to is taken first (else the gate predicts the frame with the
        # command before it, and loses the disc or locks onto a look-alike). At once, not
        # make-before-break: the old subscription would take the next frame first.
        self._subscribe_images(force=True)

    def _on_cmd(self, msg: Twist | TwistStamped) -> None:
        t = msg.twist if isinstance(msg, TwistStamped) else msg
        v, w = conventions.u_from_twist(t.linear.x, t.angular.z)
        if math.isfinite(v) and math.isfinite(w):
            self._cmd = (time.monotonic(), v, w)

    def _motion_for(self, msg: Image) -> tuple[float, float, float] | None:
        """The robot's paper (v, w) over the time since the previous image: the last command
        (within 1 s of wall time), else odometry's twist (stamped with this image when there
        is one, else the newest)."""
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        prev, self._prev_image_stamp = self._prev_image_stamp, stamp
        if prev is None or stamp <= prev:
            return None
        if self._cmd is not None and time.monotonic() - self._cmd[0] < 1.0:
            return self._cmd[1], self._cmd[2], stamp - prev
        if not self._odom:
            return None
        same = [o for o in self._odom if o[0] == stamp]
        _, v, w = same[-1] if same else self._odom[-1]
        return v, w, stamp - prev

    def _on_camera_info(self, msg: CameraInfo) -> None:
        if self._cmd_sub is None:  # frames flow: cmd_vel taken before the first command
            self._subscribe_cmd()
        self._info_stamps.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
        try:
            self.camera = PinholeCamera.from_camera_info(
                msg.k, msg.width, msg.height, msg.distortion_model, msg.d
            )
            self.info_problem = ''
            self._recovered('camera_info', 'CameraInfo received: normalised coordinates published')
        except ValueError as exc:
            self.camera = None
            self.info_problem = f'unusable CameraInfo: {exc}'
            self._warn('camera_info', self.info_problem)

    def _on_image(self, msg: Image) -> None:
        self.frames += 1
        self._arrivals.append(time.monotonic())
        self._count_skipped(msg)
        self.last_image_ns = self.get_clock().now().nanoseconds
        if self.first_image_s is None:
            self.first_image_s = time.monotonic()
        try:
            image = image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)
            if self.size != (msg.height, msg.width):
                self.size = (msg.height, msg.width)
                self.tracker.reset()
            gray = to_gray(image, msg.encoding)  # once: the tracker and the debug image use it
            outcome = self.perception.update(gray, self._lens_for(msg), self._motion_for(msg))
            blob = outcome.measurement
        except ImageFormatError as exc:
            self._bad_input(f'bad image: {exc}')
            return
        except Exception as exc:  # noqa: BLE001 - a message must never stop the node
            self._bad_input(f'image processing failed: {type(exc).__name__}: {exc}')
            return
        self.last_blob = blob
        self.candidates = outcome.candidates
        if blob is None and outcome.status == AMBIGUOUS:
            text = (
                f'ambiguous first frame: {outcome.candidates} candidates like the feature, none '
                'picked (set initial_pixel or use feature_type aruco)'
            )
            self._warn('ambiguous', text)
            self._set_status(WARN, 'ambiguous: several candidates like the feature, none picked')
        elif blob is None:
            self._warn('not_found', 'feature not found in the image')
            self._set_status(WARN, 'feature not found')
        else:
            self.detections += 1
            self._recovered('not_found', 'feature found again')
            self._publish_feature(msg, blob)
        if self._param('publish_debug_image'):
            self._publish_debug(msg, gray, blob)

    def _lens_for(self, msg: Image) -> PinholeCamera | None:
        """The CameraInfo's camera when it describes this image (undistortion), else None."""
        cam = self.camera
        if cam is None or (cam.size is not None and cam.size != (msg.width, msg.height)):
            return None
        return cam

    def _publish_feature(self, msg: Image, blob: Measurement) -> None:
        if not all(math.isfinite(c) for c in (blob.u, blob.v, blob.area)):
            self._bad_input('non-finite centroid, nothing published')
            return
        cam = self.camera
        size = None if cam is None else cam.size
        if size is not None and size != (msg.width, msg.height):
            # the camera_info describes another camera: its pixels and K would place the
            # feature wrongly for the controller (which checks features against that size)
            problem = (
                f'refused camera_info: it is for {size[0]} x {size[1]}, the image is '
                f'{msg.width} x {msg.height}; no feature published'
            )
            self._warn('camera_info_size', problem)
            self._set_status(ERROR, problem)
            return
        out = PointStamped(header=msg.header)
        out.point.x, out.point.y, out.point.z = blob.u, blob.v, blob.area
        self.pub_feature.publish(out)
        problem = self.info_problem
        if cam is None or problem:
            # CameraInfo may follow the first images by a moment (its publisher's first
            # message, DDS matching): within the grace that is start-up, shown in the status
            waited = time.monotonic() - (self.first_image_s or time.monotonic())
            if cam is not None or waited >= self._param('camera_info_grace_s'):
                self._warn('camera_info', f'{problem}: publishing pixel coordinates only')
            self._set_status(WARN, f'{problem}: pixel coordinates only')
            return
        x, y = cam.normalize(blob.u, blob.v)
        if not (math.isfinite(x) and math.isfinite(y)):
            self._set_status(WARN, 'normalised coordinates not finite: pixel coordinates only')
            return
        norm = PointStamped(header=msg.header)
        norm.point.x, norm.point.y, norm.point.z = float(x), float(y), blob.area
        self.pub_normalized.publish(norm)
        self._set_status(OK, 'feature tracked')

    def _publish_debug(self, msg: Image, gray: np.ndarray, blob: Measurement | None) -> None:
        """The grey image the detector saw, in bgr8, with the detection's cross and box."""
        shown = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        if blob is not None:
            x, y, w, h = blob.bbox
            cv2.rectangle(shown, (x - 2, y - 2), (x + w + 1, y + h + 1), (0, 255, 0), 1)
            raw = (round(blob.raw_u), round(blob.raw_v))
            cv2.drawMarker(shown, raw, (0, 0, 255), cv2.MARKER_CROSS, 15)
        out = Image(header=msg.header, height=shown.shape[0], width=shown.shape[1])
        out.encoding, out.step, out.data = 'bgr8', shown.shape[1] * 3, shown.tobytes()
        self.pub_debug.publish(out)

    def _bad_input(self, reason: str) -> None:
        self.last_blob = None
        self._warn('bad_input', reason)
        self._set_status(ERROR, reason)

    def _set_status(self, level: int, message: str) -> None:
        """Record the status; publish it at once when it changed."""
        if (level, message) != self.status:
            self.status = (level, message)
            self._publish_status()

    def _on_timer(self) -> None:
        timeout = self._param('image_timeout_s')
        last = self._arrivals[-1] if self._arrivals else None
        if self.frames and (last is None or time.monotonic() - last > timeout):
            # wall time: with use_sim_time a frozen /clock must not hide (or fake) a gap
            self._set_status(WARN, f'no image on {conventions.IMAGE} for more than {timeout:g} s')
        self._publish_status()

    def _publish_status(self) -> None:
        level, message = self.status
        now = time.monotonic()
        if self.lost_frames > self._lost_reported:
            self._lost_events.append((now, self.lost_frames - self._lost_reported))
            self._lost_reported = self.lost_frames
        while self._lost_events and now - self._lost_events[0][0] > RATE_WINDOW_S:
            self._lost_events.popleft()
        lost = sum(n for _, n in self._lost_events)
        rate = self.received_rate()
        if lost > 0:  # frames dropped before this node: say so, with the rate that arrives
            level = max(level, WARN)
            message = (
                f'{message}; {lost} frames dropped in the last {RATE_WINDOW_S:g} s, '
                f'receiving {rate:.1f} Hz'
            )
        blob = self.last_blob
        values = {
            'frames': str(self.frames),
            'detections': str(self.detections),
            'camera_info': 'ok' if self.camera is not None else self.info_problem,
            'u_px': f'{blob.u:.3f}' if blob else '',
            'v_px': f'{blob.v:.3f}' if blob else '',
            'area_px': f'{blob.area:.0f}' if blob else '',
            'candidates': str(self.candidates),
            'received_hz': f'{rate:.2f}',
            'frames_lost': str(self.lost_frames),
        }
        self.pub_diag.publish(diagnostic_array(self, level, 'feature', message, values))


def main(args: list[str] | None = None) -> int:
    """Run perception_node until SIGINT or SIGTERM (0); a bad parameter: fatal log, exit 2."""

    def usage() -> str:
        defaults = load_defaults('ibvs_ilqg_ros', 'perception.yaml', NODE_NAME)
        return parameter_help(NODE_NAME, DETECTOR_PARAMS + NODE_PARAMS, defaults)

    return run_executable(PerceptionNode, NODE_NAME, args, usage)


if __name__ == '__main__':
    sys.exit(main())

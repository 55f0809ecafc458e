"""perception_node: camera images -> the feature's pixel and normalised coordinates.

A thin ROS wrapper around :mod:`ibvs_ilqg_ros.perception.feature`. Publishes ``feature`` (pixels,
eq (1)'s ``(px, py)``, area in ``point.z``) and ``feature/normalized`` (``(x, y)`` through
CameraInfo's K, docs/spec.md §7), both with the image's header so latency can be traced end to end.
Bad input (a malformed image, no feature, no CameraInfo) never stops it: a throttled warning, a
status on ``/diagnostics`` and nothing (or only pixels) published.
"""

from __future__ import annotations

import math
import sys
import time

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.node_support.node_main import diagnostic_array, run
from ibvs_ilqg_ros.node_support.ros_params import Param, checked_changes, declare, load_defaults
from ibvs_ilqg_ros.perception.feature import (
    POLARITIES,
    THRESHOLD_MODES,
    Blob,
    DetectorConfig,
    FeatureTracker,
    ImageFormatError,
    image_from_fields,
    to_gray,
)

NODE_NAME = 'perception_node'
DETECTOR_PARAMS = [
    Param('threshold_mode', 'fixed grey level or Otsu per region', choices=THRESHOLD_MODES),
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
NODE_PARAMS = [
    Param('publish_debug_image', 'publish an annotated bgr8 image on feature/debug_image'),
    Param('warn_period_s', 's, throttle of repeated warnings', 0.1, 3600.0),
    Param(
        'diagnostic_period_s', 's, period of the /diagnostics status', 0.05, 60.0, read_only=True
    ),
    Param('image_timeout_s', 's without an image before the status says so', 0.1, 3600.0),
]
_SPECS = {p.name: p for p in DETECTOR_PARAMS + NODE_PARAMS}
OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class PerceptionNode(Node):
    """Subscribes camera/image_raw and camera/camera_info; publishes feature, feature/normalized."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:  # a bad parameter stops the start-up with its name; leave no half-made node
            defaults = load_defaults('ibvs_ilqg_ros', 'perception.yaml', NODE_NAME)
            declare(self, DETECTOR_PARAMS + NODE_PARAMS, defaults)
            config = DetectorConfig.from_dict(self._values(DETECTOR_PARAMS))
        except Exception:
            self.destroy_node()
            raise
        self.tracker = FeatureTracker(config)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.camera: PinholeCamera | None = None  # from CameraInfo; its size 0 x 0 = any
        self.info_problem = f'no CameraInfo received on {conventions.CAMERA_INFO}'
        self.warned: dict[str, float] = {}
        self.size: tuple[int, int] | None = None
        self.frames = 0
        self.detections = 0
        self.last_blob: Blob | None = None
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
        self.create_subscription(Image, conventions.IMAGE, self._on_image, qos_profile_sensor_data)
        self.create_subscription(
            CameraInfo, conventions.CAMERA_INFO, self._on_camera_info, qos_profile_sensor_data
        )
        self.create_timer(self._param('diagnostic_period_s'), self._on_timer)
        self._publish_status()

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _values(self, params: list[Param]) -> dict:
        return {p.name: self._param(p.name) for p in params}

    def _on_set_parameters(self, params) -> SetParametersResult:
        """Runtime changes: each value checked, then the detector settings as a whole."""
        values = self._values(DETECTOR_PARAMS)
        try:
            values.update(checked_changes(_SPECS, params))
            config = DetectorConfig.from_dict(values)
        except (ValueError, KeyError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.tracker.config = config
        self.tracker.reset()
        return SetParametersResult(successful=True)

    def _warn(self, kind: str, text: str) -> None:
        """Log a warning, at most once per warn_period_s for each kind of problem."""
        now = time.monotonic()
        if now - self.warned.get(kind, -math.inf) >= self._param('warn_period_s'):
            self.warned[kind] = now
            self.get_logger().warning(text)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        try:
            self.camera = PinholeCamera.from_camera_info(msg.k, msg.width, msg.height)
            self.info_problem = ''
        except ValueError as exc:
            self.camera = None
            self.info_problem = f'unusable CameraInfo: {exc}'
            self._warn('camera_info', self.info_problem)

    def _on_image(self, msg: Image) -> None:
        self.frames += 1
        self.last_image_ns = self.get_clock().now().nanoseconds
        try:
            image = image_from_fields(msg.encoding, msg.height, msg.width, msg.step, msg.data)
            if self.size != (msg.height, msg.width):
                self.size = (msg.height, msg.width)
                self.tracker.reset()
            gray = to_gray(image, msg.encoding)  # once: the tracker and the debug image use it
            blob = self.tracker.update(gray)
        except ImageFormatError as exc:
            self._bad_input(f'bad image: {exc}')
            return
        except Exception as exc:  # noqa: BLE001 - a message must never stop the node
            self._bad_input(f'image processing failed: {type(exc).__name__}: {exc}')
            return
        self.last_blob = blob
        if blob is None:
            self._warn('not_found', 'feature not found in the image')
            self._set_status(WARN, 'feature not found')
        else:
            self.detections += 1
            self._publish_feature(msg, blob)
        if self._param('publish_debug_image'):
            self._publish_debug(msg, gray, blob)

    def _publish_feature(self, msg: Image, blob: Blob) -> None:
        if not all(math.isfinite(c) for c in (blob.u, blob.v, blob.area)):
            self._bad_input('non-finite centroid, nothing published')
            return
        out = PointStamped(header=msg.header)
        out.point.x, out.point.y, out.point.z = blob.u, blob.v, blob.area
        self.pub_feature.publish(out)
        problem = self.info_problem
        cam = self.camera
        size = None if cam is None else cam.size
        if not problem and size is not None and size != (msg.width, msg.height):
            problem = (
                f'CameraInfo is for {size[0]} x {size[1]}, the image is {msg.width} x {msg.height}'
            )
        if cam is None or problem:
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

    def _publish_debug(self, msg: Image, gray: np.ndarray, blob: Blob | None) -> None:
        """The grey image the detector saw, in bgr8, with the detection's cross and box."""
        shown = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        if blob is not None:
            x, y, w, h = blob.bbox
            cv2.rectangle(shown, (x - 2, y - 2), (x + w + 1, y + h + 1), (0, 255, 0), 1)
            cv2.drawMarker(shown, (round(blob.u), round(blob.v)), (0, 0, 255), cv2.MARKER_CROSS, 15)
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
        now = self.get_clock().now().nanoseconds
        timeout = self._param('image_timeout_s')
        if self.last_image_ns is not None and (now - self.last_image_ns) * 1e-9 > timeout:
            self._set_status(WARN, f'no image on {conventions.IMAGE} for more than {timeout:g} s')
        self._publish_status()

    def _publish_status(self) -> None:
        level, message = self.status
        blob = self.last_blob
        values = {
            'frames': str(self.frames),
            'detections': str(self.detections),
            'camera_info': 'ok' if self.camera is not None else self.info_problem,
            'u_px': f'{blob.u:.3f}' if blob else '',
            'v_px': f'{blob.v:.3f}' if blob else '',
            'area_px': f'{blob.area:.0f}' if blob else '',
        }
        self.pub_diag.publish(
            diagnostic_array(
                self, level, 'feature', message, values, self.get_fully_qualified_name()
            )
        )


def main(args: list[str] | None = None) -> int:
    """Run perception_node until SIGINT or SIGTERM (exit 0); 2 on a bad parameter, named."""
    try:
        run(PerceptionNode, args)
    except (ValueError, KeyError, ParameterException) as exc:  # bad parameters: say which, stop
        print(f'{NODE_NAME}: {exc}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())

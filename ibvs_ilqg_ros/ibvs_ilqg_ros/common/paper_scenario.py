"""The paper's scenario, written once: its camera, its target and its start (section 4 of the
paper; docs/spec.md §1 and §6).

The core's defaults (``core/visibility.py`` ``ImageBounds``, ``core/config.py``), the
ROS-free loop (``core/closed_loop.py``), the tools, scripts and tests import these instead of
writing the numbers again. No rclpy import.
"""

from __future__ import annotations

import math

from ibvs_ilqg_ros.common.camera import PinholeCamera

# eq (1): negative focal lengths (the paper's image axes), 640 x 480
CAMERA = PinholeCamera(-542.5, -542.5, 320.0, 240.0, 640, 480)
K = CAMERA.K  # 3 x 3, as CameraInfo.k row-major
HEIGHT = 1.0  # m, the camera above the feature plane
TARGET = (0.0, 0.35, math.pi / 4)  # (x*, y*, theta*): normalised image point and heading
START = (0.5, 0.1, 0.0)  # (x, y, theta) at rest

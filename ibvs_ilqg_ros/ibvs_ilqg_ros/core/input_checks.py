"""Plausibility of the controller's inputs: what no camera or planar base can send is refused.

A message can be well formed and still impossible: a feature outside the image the CameraInfo
describes, a focal length of 1e12 px, an odometry quaternion of norm 10 or tilted out of the
floor plane, a stamp an hour away from the node's clock. Driving on such input sends the robot
anywhere (a feature at (-5000, -5000) px reads as a posture error the controller answers with
full speed). Each check returns the reason the input is refused, in plain numbers, or None; the
nodes send zero, warn and report it on ``/diagnostics`` while it lasts (msg_conventions.md).
No rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.text import plain, plain_text

# A horizontal or vertical field of view outside this range (deg) is not a camera: with
# 640 px it bounds |f| to 2.8 .. 367,000 px; |f| = 1e12 px or 1e-3 px is refused.
FOV_MIN_DEG = 0.1
FOV_MAX_DEG = 179.0
# Odometry of a planar base: |q| within this of 1 (float32 round-off and rounding drivers pass)
# and the base's z axis within this of vertical.
QUATERNION_NORM_TOLERANCE = 0.01
TILT_TOLERANCE_DEG = 5.0


def _num(v: float) -> str:
    """A number as plain text (never a numpy repr)."""
    return plain(float(v))


def camera_info_problem(k: Sequence[float], width: int, height: int) -> str | None:
    """Why a CameraInfo (K row-major, image size) is not a plausible camera, or None.

    What common/camera.PinholeCamera accepts (finite K of the form [[fx, 0, cx], [0, fy, cy],
    [0, 0, 1]], fx, fy != 0 of either sign, docs/spec.md §1), and: a positive image size,
    fields of view in [FOV_MIN_DEG, FOV_MAX_DEG], the principal point inside the image.
    """
    try:  # the structure: 9 finite numbers, a pinhole matrix, non-zero focal lengths
        camera = PinholeCamera.from_camera_info([float(v) for v in k], width, height)
    except (ValueError, TypeError) as exc:
        return plain_text(str(exc))
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    if width <= 0 or height <= 0:
        return f'CameraInfo image size {width} x {height}: must be positive'
    for name, f, size in (('fx', fx, width), ('fy', fy, height)):
        fov = math.degrees(2.0 * math.atan(size / (2.0 * abs(f))))
        if not FOV_MIN_DEG <= fov <= FOV_MAX_DEG:
            return (
                f'CameraInfo |{name}| = {_num(abs(f))} px gives a field of view of {_num(fov)} deg '
                f'over {size} px: outside [{FOV_MIN_DEG:g}, {FOV_MAX_DEG:g}] deg'
            )
    if not (0.0 <= cx <= width and 0.0 <= cy <= height):
        return (
            f'CameraInfo principal point ({_num(cx)}, {_num(cy)}) px is outside the '
            f'{width} x {height} image'
        )
    return None


def feature_problem(
    px: float, py: float, width: int, height: int, tolerance_px: float
) -> str | None:
    """Why a feature at pixel (px, py) cannot be in the width x height image, or None.

    A detector's centroid lies in [0, width] x [0, height]; ``tolerance_px`` more on each side
    is allowed (another pixel convention, a centroid of a blob cut by the border).
    """
    if not (math.isfinite(px) and math.isfinite(py)):
        return f'feature ({_num(px)}, {_num(py)}) px is not finite'
    t = tolerance_px
    if not (-t <= px <= width + t and -t <= py <= height + t):
        return (
            f'feature ({_num(px)}, {_num(py)}) px is outside the {width} x {height} image '
            f'of camera_info (tolerance {_num(t)} px)'
        )
    return None


def planar_odometry_problem(qx: float, qy: float, qz: float, qw: float) -> str | None:
    """Why an odometry orientation is not a unit rotation about z (a planar base), or None."""
    q = (qx, qy, qz, qw)
    if not all(math.isfinite(c) for c in q):
        return f'odometry quaternion ({", ".join(_num(c) for c in q)}) is not finite'
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return (
            f'odometry quaternion ({", ".join(_num(c) for c in q)}) has norm {_num(norm)}: '
            f'not a rotation (|q| must be 1 within {QUATERNION_NORM_TOLERANCE:g})'
        )
    # angle between the base's z axis and the vertical: cos = 1 - 2 (qx^2 + qy^2) / |q|^2
    cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy) / (norm * norm)
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, cos_tilt))))
    if tilt > TILT_TOLERANCE_DEG:
        return (
            f'odometry orientation is tilted {_num(tilt)} deg out of the floor plane '
            f'(a planar base: at most {TILT_TOLERANCE_DEG:g} deg)'
        )
    return None


def stamp_problem(what: str, stamp_s: float, now_s: float, tolerance_s: float) -> str | None:
    """Why a header stamp is too far from the node's clock to describe the present, or None.

    ``now_s`` 0 is a clock not started yet (use_sim_time before the first /clock): no check.
    """
    if now_s == 0.0:
        return None
    skew = stamp_s - now_s
    if not abs(skew) <= tolerance_s:
        return (
            f'{what} stamp {stamp_s:.3f} s is {skew:+.3f} s from the node clock '
            f'{now_s:.3f} s (tolerance {_num(tolerance_s)} s)'
        )
    return None


def input_bounds_problem(
    u_min: Sequence[float], u_max: Sequence[float], limits: Sequence[float]
) -> str | None:
    """Why input bounds are unsafe, or None: each of (v, w) needs -limit <= u_min <= 0 <= u_max
    <= limit. A box that excludes zero cannot stop the robot; one beyond the base's hardware
    limits (``limits``: |v|, |w|) commands what the base cannot do."""
    names = ('v', 'w')
    if len(u_min) != 2 or len(u_max) != 2:
        return f'u_min {plain(u_min)} and u_max {plain(u_max)}: need 2 values each, (v, w)'
    for i, name in enumerate(names):
        lo, hi, lim = float(u_min[i]), float(u_max[i]), float(limits[i])
        if not (lo <= 0.0 <= hi):
            return (
                f'u_min {plain(u_min)}, u_max {plain(u_max)}: the {name} range '
                f'[{plain(lo)}, {plain(hi)}] excludes 0, so the robot could not stop '
                '(need u_min <= 0 <= u_max)'
            )
        if lo < -lim or hi > lim:
            unit = 'm/s' if name == 'v' else 'rad/s'
            return (
                f'u_min {plain(u_min)}, u_max {plain(u_max)}: the {name} range '
                f'[{plain(lo)}, {plain(hi)}] exceeds the hardware limit |{name}| <= '
                f'{plain(lim)} {unit} ({name[0]}_limit)'
            )
    return None

"""common/camera.py: the pinhole camera of eq (1) built from CameraInfo values, either sign of
focal length, against OpenCV's projection and the paper's numbers (docs/spec.md §1)."""

import math

import cv2
import numpy as np
import pytest

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.paper_scenario import CAMERA as PAPER_CAMERA

REAL = PinholeCamera(525.0, 520.0, 319.5, 239.5, 640, 480)
CAMERAS = [PAPER_CAMERA, REAL, PinholeCamera(-300.0, 410.0, 100.0, 80.0, 200, 160)]


def info_k(cam: PinholeCamera) -> list[float]:
    return [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]


@pytest.mark.parametrize('cam', CAMERAS)
def test_from_camera_info_reads_k_row_major_and_the_size(cam):
    got = PinholeCamera.from_camera_info(info_k(cam), cam.width, cam.height)
    assert got == cam
    assert got.K.tolist() == [[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]]
    assert PinholeCamera.from_matrix(cam.K, cam.width, cam.height) == cam
    assert got.size == (cam.width, cam.height)


def test_the_paper_camera_maps_its_target_to_the_pixel_of_the_config_file():
    # controller.yaml: the pixel target (320, 50.125) is the normalised (0, 0.35)
    px, py = PAPER_CAMERA.project(0.0, 0.35)
    assert (px, py) == pytest.approx((320.0, 50.125))
    # negative focal lengths: a feature right of and below the centre lands left and up
    px, py = PAPER_CAMERA.project(0.1, 0.1)
    assert px < PAPER_CAMERA.cx and py < PAPER_CAMERA.cy


@pytest.mark.parametrize('cam', CAMERAS)
def test_project_equals_opencv_and_normalize_inverts_it(cam):
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-0.6, 0.6, 50), rng.uniform(0.01, 0.6, 50)
    z = rng.uniform(0.5, 10.0, 50)
    pts = np.stack((x * z, y * z, z), axis=1)
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, None)
    px, py = cam.project(x, y)
    assert np.allclose(np.stack((px, py), axis=1), ref.reshape(-1, 2), atol=1e-9)
    xb, yb = cam.normalize(px, py)
    assert np.allclose(xb, x, atol=1e-12) and np.allclose(yb, y, atol=1e-12)
    dx, dy = cam.pixel_offset(0.01, -0.02)
    px2, py2 = cam.project(x + 0.01, y - 0.02)
    assert np.allclose(px2 - px, dx) and np.allclose(py2 - py, dy)


def test_contains_uses_the_image_size_and_margin():
    assert REAL.contains(0.0, 0.0) and REAL.contains(640.0, 480.0)
    assert not REAL.contains(5.0, 240.0, margin=10.0)
    assert not REAL.contains(320.0, 480.5)
    with pytest.raises(ValueError, match='size unknown'):
        PinholeCamera(500.0, 500.0, 320.0, 240.0).contains(1.0, 1.0)
    assert PinholeCamera(500.0, 500.0, 320.0, 240.0).size is None


@pytest.mark.parametrize(
    'k, match',
    [
        ([1.0] * 8, '9 finite numbers'),
        ([500.0, 0, 320, 0, math.nan, 240, 0, 0, 1], '9 finite numbers'),
        ([0.0, 0, 320, 0, 500, 240, 0, 0, 1], 'zero focal length'),
        ([500.0, 0, 320, 0, 0.0, 240, 0, 0, 1], 'zero focal length'),
        ([500.0, 1.0, 320, 0, 500, 240, 0, 0, 1], 'not a pinhole'),
        ([500.0, 0, 320, 0, 500, 240, 0, 0, 2.0], 'not a pinhole'),
        ('abc', '9 finite numbers'),
    ],
)
def test_unusable_camera_info_is_refused_with_the_reason(k, match):
    with pytest.raises(ValueError, match=match):
        PinholeCamera.from_camera_info(k, 640, 480)


def test_bad_size_is_refused():
    with pytest.raises(ValueError, match='width'):
        PinholeCamera(500.0, 500.0, 320.0, 240.0, -1, 480)
    with pytest.raises(ValueError, match='height'):
        PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 4.5)


def test_uncalibrated_camera_info_says_so():
    with pytest.raises(ValueError, match='zero focal length.*uncalibrated'):
        PinholeCamera.from_camera_info([0.0] * 9, 640, 480)

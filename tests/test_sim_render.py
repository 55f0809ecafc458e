"""Rendering: eq (1) through cv2.projectPoints, sub-pixel disc centroids, absent points."""

import numpy as np
import pytest

from ibvs_ilqg_ros.common.conventions import camera_matrix, normalized_to_pixel
from ibvs_sim_ros.core.render import project, render

K_PAPER = camera_matrix(-542.5, -542.5, 320.0, 240.0)
K_REAL = camera_matrix(525.0, 530.0, 319.5, 239.5)


def centroid(img: np.ndarray) -> np.ndarray:
    """Intensity centroid (u, v) of a dark-background image."""
    f = img.astype(float)
    vv, uu = np.mgrid[: f.shape[0], : f.shape[1]]
    return np.array([(f * uu).sum() / f.sum(), (f * vv).sum() / f.sum()])


@pytest.mark.parametrize('K', [K_PAPER, K_REAL])
def test_projection_equals_eq1(K):
    rng = np.random.default_rng(1)
    pts = rng.uniform([-3.0, -2.0, 0.2], [3.0, 2.0, 20.0], (200, 3))
    pix = project(pts, K)
    x, y = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
    ref = np.column_stack(normalized_to_pixel(x, y, K))
    np.testing.assert_allclose(pix, ref, rtol=0.0, atol=1e-9)


def test_points_behind_or_invalid_give_nan_rows():
    pts = np.array([[0.1, 0.2, 1.0], [0.0, 0.0, 0.0], [1.0, 1.0, -2.0], [np.nan, 0.0, 1.0]])
    pix = project(pts, K_PAPER)
    assert np.all(np.isfinite(pix[0]))
    assert np.all(np.isnan(pix[1:]))


@pytest.mark.parametrize('radius', [2.0, 6.0, 10.0])
@pytest.mark.parametrize('K', [K_PAPER, K_REAL])
def test_disc_centroid_subpixel(K, radius):
    rng = np.random.default_rng(2)
    for _ in range(20):
        target = rng.uniform([60.0, 60.0], [580.0, 420.0])
        x = (target[0] - K[0, 2]) / K[0, 0]
        y = (target[1] - K[1, 2]) / K[1, 1]
        depth = rng.uniform(0.5, 10.0)
        img = render(np.array([[x * depth, y * depth, depth]]), K, radius_px=radius)
        assert img.dtype == np.uint8 and img.shape == (480, 640)
        assert np.max(np.abs(centroid(img) - target)) < 0.05
        # area of the disc, in grey levels, is pi r^2 to within a few percent
        assert abs(img.sum() / 255.0 - np.pi * radius**2) < 0.05 * np.pi * radius**2


def test_encodings_and_levels():
    p = np.array([[0.0, 0.0, 1.0]])
    mono = render(p, K_PAPER, background=30, foreground=200)
    assert mono[240, 320] == 200 and mono[0, 0] == 30
    for enc in ('bgr8', 'rgb8'):
        col = render(p, K_PAPER, encoding=enc, background=30, foreground=200)
        assert col.shape == (480, 640, 3)
        assert np.array_equal(col[:, :, 0], mono) and np.array_equal(col[:, :, 2], mono)
    with pytest.raises(ValueError, match='encoding'):
        render(p, K_PAPER, encoding='mono16')


def test_behind_camera_or_outside_image_is_absent():
    pts = np.array([[0.0, 0.5, -1.0], [50.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    img = render(pts, K_PAPER)
    assert img.shape == (480, 640) and not img.any()
    # one visible point among absent ones is still drawn
    img = render(np.vstack((pts, [[0.0, 0.0, 1.0]])), K_PAPER)
    assert np.max(np.abs(centroid(img) - [320.0, 240.0])) < 0.05


def test_several_points_are_all_drawn():
    pts = np.array([[-0.2, 0.1, 1.0], [0.3, -0.1, 1.0]])
    img = render(pts, K_REAL)
    for uv in project(pts, K_REAL):
        u, v = np.rint(uv).astype(int)
        assert img[v, u] == 255


def test_noise_is_seeded_and_has_sigma():
    p = np.array([[0.0, 0.0, 1.0]])
    a = render(p, K_PAPER, background=100, noise_sigma=5.0, rng=np.random.default_rng(7))
    b = render(p, K_PAPER, background=100, noise_sigma=5.0, rng=np.random.default_rng(7))
    c = render(p, K_PAPER, background=100, noise_sigma=5.0, rng=np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(np.std(a[:100, :100].astype(float)) - 5.0) < 0.3


def test_ground_disc_shrinks_with_distance():
    h = 1.0
    areas = []
    for z in (3.0, 6.0, 12.0):
        img = render(np.array([[0.0, h, z]]), K_REAL, disc_radius_m=0.2)
        areas.append(img.sum() / 255.0)
        # the disc is centred near the projected point (perspective shifts it slightly)
        uv = project(np.array([[0.0, h, z]]), K_REAL)[0]
        assert np.max(np.abs(centroid(img) - uv)) < 1.0
    assert areas[0] > 3.5 * areas[1] > 3.5 * 3.5 * areas[2] > 0.0
    # analytic area of a small ground disc: pi r^2 fx fy h / z^3 (foreshortened by h / z)
    z = 6.0
    expected = np.pi * 0.2**2 * K_REAL[0, 0] * K_REAL[1, 1] * h / z**3
    assert abs(areas[1] - expected) < 0.05 * expected


def test_ground_disc_reaching_behind_camera_does_not_raise():
    img = render(np.array([[0.0, 1.0, 0.1]]), K_PAPER, disc_radius_m=0.5)
    assert img.shape == (480, 640)

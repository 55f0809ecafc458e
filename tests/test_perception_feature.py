"""The ROS-free feature extraction on the simulator's rendered images.

Accuracy is measured against the pixel the renderer projects the point to (cv2.projectPoints,
eq (1)), across the image, with the paper's negative and a real camera's positive focal lengths.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import yaml
from conftest import REPO

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.conventions import camera_matrix, pixel_to_normalized
from ibvs_ilqg_ros.perception import feature
from ibvs_ilqg_ros.perception.feature import (
    Blob,
    DetectorConfig,
    FeatureTracker,
    ImageFormatError,
    detect,
    find_feature,
    to_gray,
)
from ibvs_sim_ros.core.render import project, render

PAPER_K = paper_scenario.K
REAL_K = camera_matrix(525.0, 520.0, 319.5, 239.5)


def default_config(**changes) -> DetectorConfig:
    """The node's defaults, read from the one file that holds them."""
    text = (REPO / 'ibvs_ilqg_ros' / 'config' / 'perception.yaml').read_text()
    values = yaml.safe_load(text)['perception_node']['ros__parameters']
    return dataclasses.replace(DetectorConfig.from_dict(values), **changes)


def point_at_pixel(px: float, py: float, K: np.ndarray, depth: float = 3.0) -> np.ndarray:
    """A camera-frame point that projects to (px, py)."""
    x, y = pixel_to_normalized(px, py, K)
    return np.array([x * depth, y * depth, depth])


def pixels_across_image(rng: np.random.Generator) -> list[tuple[float, float]]:
    """A 7 x 5 grid over the image (8 px from the edges) with random sub-pixel offsets."""
    us = np.linspace(14.0, 626.0, 7)
    vs = np.linspace(14.0, 466.0, 5)
    return [(u + rng.uniform(-0.5, 0.5), v + rng.uniform(-0.5, 0.5)) for u in us for v in vs]


def errors(K, noise_sigma, config, rng, **render_kw) -> np.ndarray:
    out = []
    for px, py in pixels_across_image(rng):
        img = render(point_at_pixel(px, py, K), K, noise_sigma=noise_sigma, rng=rng, **render_kw)
        blob = detect(img, config)
        assert blob is not None, f'not found at ({px:.2f}, {py:.2f}), noise {noise_sigma}'
        out.append(np.hypot(blob.u - px, blob.v - py))
    return np.array(out)


@pytest.mark.parametrize('K', [PAPER_K, REAL_K], ids=['paper_negative_f', 'real_positive_f'])
def test_centroid_error_below_0_1_px_without_noise(K):
    err = errors(K, 0.0, default_config(), np.random.default_rng(1))
    assert err.max() < 0.1, err.max()


@pytest.mark.parametrize('K', [PAPER_K, REAL_K], ids=['paper_negative_f', 'real_positive_f'])
def test_centroid_error_below_0_5_px_with_noise_sigma_5(K):
    rng = np.random.default_rng(2)
    err = np.concatenate([errors(K, 5.0, default_config(), rng) for _ in range(3)])
    assert err.max() < 0.5, err.max()


def test_accuracy_holds_for_small_discs_otsu_and_dark_blobs():
    rng = np.random.default_rng(3)
    assert errors(PAPER_K, 5.0, default_config(), rng, radius_px=3.0).max() < 0.5
    assert errors(PAPER_K, 5.0, default_config(threshold_mode='otsu'), rng).max() < 0.5
    dark = default_config(polarity='dark')
    assert errors(PAPER_K, 5.0, dark, rng, background=255, foreground=0).max() < 0.5


def test_area_is_the_disc_area_in_pixels():
    img = render(point_at_pixel(300.3, 200.6, PAPER_K), PAPER_K, radius_px=10.0)
    blob = detect(img, default_config())
    assert blob.area == pytest.approx(np.pi * 10.0**2, rel=0.05)
    assert blob.circularity > 0.85


@pytest.mark.parametrize('encoding', ['bgr8', 'rgb8'])
def test_colour_encodings_give_the_mono8_answer(encoding):
    point = point_at_pixel(123.4, 321.7, REAL_K)
    mono = detect(render(point, REAL_K), default_config())
    colour = render(point, REAL_K, encoding=encoding)
    colour[:, :, 0] = colour[:, :, 0] // 2  # channels differ: the conversion must be used
    blob = find_feature(colour, encoding, default_config(min_contrast=20.0))
    assert blob is not None
    assert abs(blob.u - mono.u) < 0.1 and abs(blob.v - mono.v) < 0.1


def test_unsupported_encoding_is_refused_naming_it():
    img = np.zeros((480, 640), np.uint8)
    with pytest.raises(ImageFormatError, match='mono16'):
        find_feature(img, 'mono16', default_config())
    with pytest.raises(ImageFormatError, match='bgr8 needs'):
        to_gray(img, 'bgr8')  # a mono array claimed to be colour


@pytest.mark.parametrize('mode', ['fixed', 'otsu'])
@pytest.mark.parametrize('polarity', ['bright', 'dark'])
def test_not_found_on_empty_and_noise_only_images(mode, polarity):
    config = default_config(threshold_mode=mode, polarity=polarity)
    rng = np.random.default_rng(4)
    images = {
        'black': np.zeros((480, 640), np.uint8),
        'white': np.full((480, 640), 255, np.uint8),
        'grey': np.full((480, 640), 128, np.uint8),
        'noise_sigma_5_on_0': render(np.zeros((0, 3)), PAPER_K, noise_sigma=5.0, rng=rng),
        'noise_sigma_5_on_128': render(
            np.zeros((0, 3)), PAPER_K, background=128, noise_sigma=5.0, rng=rng
        ),
        'uniform_noise': rng.integers(0, 256, (480, 640)).astype(np.uint8),
        'salt_and_pepper': ((rng.random((480, 640)) > 0.5) * 255).astype(np.uint8),
    }
    for name, img in images.items():
        assert detect(img, config) is None, name


def test_the_signal_to_noise_bound_rejects_noise_clusters_that_pass_the_shape_bounds():
    rng = np.random.default_rng(8)
    noise = [rng.integers(0, 256, (480, 640)).astype(np.uint8) for _ in range(6)]
    noise += [((rng.random((480, 640)) > 0.5) * 255).astype(np.uint8) for _ in range(6)]
    without = default_config(min_snr=0.0)
    assert sum(detect(img, without) is not None for img in noise) >= 3
    assert all(detect(img, default_config()) is None for img in noise)
    # a real disc in strong noise (sigma 20) keeps a high ratio
    assert errors(PAPER_K, 20.0, default_config(), rng).max() < 1.0


def test_a_ground_disc_seen_obliquely_near_the_target_is_found():
    """The simulator's ground disc (disc_radius_m) 2.9 m ahead is an ellipse of circularity
    about 0.55; its image centroid is not the centre's projection (perspective), by 0.24 px
    for a 0.1 m disc."""
    for point in ([0.0, 1.0, 2.857], [1.0, 1.0, 3.0]):
        centre = project(np.array([point]), PAPER_K)[0]
        img = render(np.array([point]), PAPER_K, disc_radius_m=0.1)
        blob = detect(img, default_config())
        assert blob is not None and 0.4 < blob.circularity < 0.7
        assert np.hypot(blob.u - centre[0], blob.v - centre[1]) < 0.5


def two_blob_image(a: tuple[float, float], b: tuple[float, float], rb: float) -> np.ndarray:
    ia = render(point_at_pixel(*a, REAL_K), REAL_K, radius_px=6.0)
    ib = render(point_at_pixel(*b, REAL_K), REAL_K, radius_px=rb)
    return np.maximum(ia, ib)


def test_two_blobs_nearest_to_previous_else_largest():
    a, b = (200.2, 150.7), (420.6, 330.1)
    img = two_blob_image(a, b, rb=9.0)
    config = default_config()
    largest = detect(img, config)
    assert np.hypot(largest.u - b[0], largest.v - b[1]) < 0.1
    box = (int(a[0]) - 6, int(a[1]) - 6, 13, 13)
    near_a = Blob(a[0] + 20.0, a[1] - 15.0, 113.0, 1.0, 255.0, box)
    chosen = detect(img, config, previous=near_a)
    assert np.hypot(chosen.u - a[0], chosen.v - a[1]) < 0.1
    # a previous detection far from both, outside any window: the whole frame decides by distance
    near_b = dataclasses.replace(near_a, u=600.0, v=470.0)
    chosen = detect(img, config, previous=near_b)
    assert np.hypot(chosen.u - b[0], chosen.v - b[1]) < 0.1


def test_tracker_keeps_the_feature_when_a_larger_blob_appears():
    a, b = (300.0, 240.0), (330.0, 250.0)  # b within a's search window
    tracker = FeatureTracker(default_config())
    first = tracker.update(render(point_at_pixel(*a, REAL_K), REAL_K))
    assert np.hypot(first.u - a[0], first.v - a[1]) < 0.1
    second = tracker.update(two_blob_image((a[0] + 1.5, a[1]), b, rb=10.0))
    assert np.hypot(second.u - a[0] - 1.5, second.v - a[1]) < 0.1
    # the feature jumps far outside the window: the whole-frame search finds it again
    third = tracker.update(render(point_at_pixel(600.0, 50.0, REAL_K), REAL_K))
    assert np.hypot(third.u - 600.0, third.v - 50.0) < 0.1


@pytest.mark.parametrize('coarse_factor', [1, 2, 4, 8])
def test_window_and_coarse_search_agree_with_a_plain_full_frame_search(coarse_factor):
    rng = np.random.default_rng(5)
    plain = default_config(roi_half_size=0, coarse_factor=1)
    fast = default_config(coarse_factor=coarse_factor)
    tracker = FeatureTracker(fast)
    for px, py in pixels_across_image(rng):
        for step in range(3):  # a jump to a new place, then small moves inside the window
            u, v = px + 1.3 * step, py - 0.7 * step
            other = (float(np.clip(u + rng.uniform(-40, 40), 10, 630)), v + 12.0)
            img = two_blob_image((u, v), other, rb=5.0)
            previous = tracker.previous
            got = tracker.update(img)
            want = detect(img, plain, previous=previous)
            assert got is not None and want is not None
            assert (got.u, got.v, got.area) == pytest.approx((want.u, want.v, want.area))


def test_area_circularity_and_border_bounds_reject():
    config = default_config()
    tiny = render(point_at_pixel(320.0, 240.0, REAL_K), REAL_K, radius_px=1.5)
    assert detect(tiny, config) is None  # area about 7 px < min_area
    big = render(point_at_pixel(320.0, 240.0, REAL_K), REAL_K, radius_px=60.0)
    assert detect(big, config) is not None
    assert detect(big, default_config(max_area=5000.0)) is None
    line = np.zeros((480, 640), np.uint8)
    cv2.rectangle(line, (100, 200), (400, 203), 255, -1)  # 1200 px, circularity about 0.04
    assert detect(line, config) is None
    assert detect(line, default_config(min_circularity=0.0)) is not None
    cut = render(point_at_pixel(2.0, 240.0, REAL_K), REAL_K, radius_px=8.0)
    assert detect(cut, config) is None  # a disc cut by the image edge: biased centroid
    assert detect(cut, default_config(reject_border=False)) is not None


def test_low_contrast_blob_is_rejected():
    img = render(point_at_pixel(320.0, 240.0, REAL_K), REAL_K, background=100, foreground=130)
    fixed = {'threshold_mode': 'fixed', 'threshold': 115}
    assert detect(img, default_config(**fixed)) is None  # contrast 30 < 40
    assert detect(img, default_config(**fixed, min_contrast=20.0)) is not None


def test_detect_refuses_a_non_image():
    config = default_config()
    with pytest.raises(ImageFormatError, match='2-D uint8'):
        detect(np.zeros((10, 10), np.float32), config)
    with pytest.raises(ImageFormatError, match='empty'):
        detect(np.zeros((0, 10), np.uint8), config)


@pytest.mark.parametrize(
    ('field', 'value'),
    [
        ('threshold_mode', 'adaptive'),
        ('polarity', 'grey'),
        ('threshold', 255),
        ('min_area', 0.0),
        ('max_area', 10.0),
        ('min_circularity', 1.5),
        ('min_contrast', -1.0),
        ('roi_half_size', -1),
        ('coarse_factor', 0),
    ],
)
def test_bad_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        default_config(**{field: value})


def test_config_from_dict_names_missing_fields():
    with pytest.raises(KeyError, match='coarse_factor'):
        DetectorConfig.from_dict({'threshold': 1})


def test_random_small_images_never_raise_nor_give_a_centroid_off_the_image():
    """Narrow and tiny images, random settings and stale priors (a 2-column window once made
    cv2.moments read the weights as a contour)."""
    rng = np.random.default_rng(6)
    found = 0
    for trial in range(600):
        h, w = (int(n) for n in rng.integers(1, 50, 2))
        if trial % 3 == 0:
            img = rng.integers(0, 256, (h, w)).astype(np.uint8)
        elif trial % 3 == 1:
            img = ((rng.random((h, w)) > 0.6) * 255).astype(np.uint8)
        else:
            img = np.zeros((h, w), np.uint8)
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.circle(img, centre, int(rng.integers(1, 15)), 255, -1)
        config = default_config(
            threshold_mode=str(rng.choice(['fixed', 'otsu'])),
            polarity=str(rng.choice(['bright', 'dark'])),
            coarse_factor=int(rng.integers(1, 17)),
            roi_half_size=int(rng.integers(0, 50)),
            min_area=1.0,
            min_circularity=0.0,
            min_contrast=float(rng.choice([0.0, 40.0])),
            min_snr=float(rng.choice([0.0, 3.0])),
            reject_border=bool(rng.integers(0, 2)),
        )
        size = (0, 0, int(rng.integers(1, 30)), int(rng.integers(1, 30)))
        u, v = rng.uniform(-100.0, 200.0, 2)
        previous = None if trial % 4 == 0 else Blob(float(u), float(v), 10.0, 1.0, 100.0, size)
        blob = detect(img, config, previous)
        if blob is not None:
            found += 1
            assert np.isfinite([blob.u, blob.v, blob.area]).all()
            assert -0.5 <= blob.u <= w - 0.5 and -0.5 <= blob.v <= h - 0.5, (blob, img.shape)
    assert found > 60  # the loop did exercise detections


@pytest.mark.parametrize('coarse_factor', [3, 7, 16])
def test_coarse_search_is_exact_on_image_sizes_that_are_not_whole_cells(coarse_factor):
    rng = np.random.default_rng(7)
    plain = default_config(roi_half_size=0, coarse_factor=1, min_area=1.0, min_circularity=0.0)
    coarse = dataclasses.replace(plain, coarse_factor=coarse_factor)
    for _ in range(20):
        img = np.zeros((479, 637), np.uint8)
        for _ in range(6):  # blobs of every size, single pixels included, the last rows too
            centre = (int(rng.integers(1, 636)), int(rng.integers(1, 478)))
            cv2.circle(img, centre, int(rng.integers(0, 6)), 255, -1)
        want = sorted((b.u, b.v, b.area) for b in feature._search_frame(img, plain))
        got = sorted((b.u, b.v, b.area) for b in feature._search_frame(img, coarse))
        assert len(got) == len(want) >= 1
        np.testing.assert_allclose(got, want, atol=1e-9)

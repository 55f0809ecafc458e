"""Perception for a real camera: lens models, the cluttered scene, the marker, ambiguity.

Each case renders with the simulator (``Simulator.image``, the frames sim_node publishes) and
runs ``FeaturePerception`` as perception_node does.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import REPO

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.geometry import pose_from_paper_state
from ibvs_ilqg_ros.perception.feature import DetectorConfig
from ibvs_ilqg_ros.perception.measurement import FeaturePerception, ideal_centroid
from ibvs_ilqg_ros.perception.tracking import AMBIGUOUS, TRACKED, GateConfig, motion_shift
from ibvs_sim_ros.core.sim_config import build_simulator

LENSES = {
    'plumb_bob': [-0.30, 0.10, 0.001, -0.001, -0.02],
    'rational_polynomial': [-0.30, 0.10, 0.001, -0.001, -0.02, 0.05, 0.01, 0.002],
    'equidistant': [-0.05, 0.01, -0.003, 0.0005],
}


def sim_cfg(**changes) -> dict:
    text = (REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text()
    return {**yaml.safe_load(text)['sim_node']['ros__parameters'], **changes}


def detector() -> DetectorConfig:
    text = (REPO / 'ibvs_ilqg_ros' / 'config' / 'perception.yaml').read_text()
    return DetectorConfig.from_dict(yaml.safe_load(text)['perception_node']['ros__parameters'])


@pytest.mark.parametrize('model', sorted(LENSES))
@pytest.mark.parametrize('f', [-542.5, 542.5], ids=['paper_negative_f', 'positive_f'])
def test_undistortion_round_trip_over_the_whole_image(model, f):
    cam = PinholeCamera(f, f, 320.0, 240.0, 640, 480, model, tuple(LENSES[model]))
    u, v = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    iu, iv = cam.undistort(u, v)
    assert np.abs(iu - u).max() > 5.0  # the lens does move the pixels
    ru, rv = cam.distort(iu, iv)
    assert np.abs(ru - u).max() < 1e-6 and np.abs(rv - v).max() < 1e-6


def test_plumb_bob_forward_is_the_documented_polynomial():
    k1, k2, p1, p2, k3 = LENSES['plumb_bob']
    cam = PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480, 'plumb_bob', (k1, k2, p1, p2, k3))
    x, y = 0.4, -0.3
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u, v = cam.project_rays(x, y)
    assert u == pytest.approx(320.0 + 500.0 * xd, abs=1e-9)
    assert v == pytest.approx(240.0 + 500.0 * yd, abs=1e-9)


def test_distortion_settings_are_checked():
    assert not PinholeCamera(1.0, 1.0, 0.0, 0.0, 0, 0, 'plumb_bob', (0.0,) * 5).distorted
    with pytest.raises(ValueError, match='distortion_model'):
        PinholeCamera(1.0, 1.0, 0.0, 0.0, 0, 0, 'fisheye62', (0.1,))
    with pytest.raises(ValueError, match='equidistant takes 4'):
        PinholeCamera(1.0, 1.0, 0.0, 0.0, 0, 0, 'equidistant', (0.1, 0, 0, 0, 0.2))


@pytest.mark.parametrize('model', sorted(LENSES))
def test_rendered_through_the_lens_and_undistorted_back_to_the_ideal_pixel(model):
    sim = build_simulator(sim_cfg(distortion_model=model, distortion_coeffs=LENSES[model]))
    cam = sim.camera.model
    errors, offsets = [], []
    for px, py in [(60.0, 30.0), (600.0, 40.0), (320.0, 200.0), (80.0, 220.0), (580.0, 150.0)]:
        x, y = cam.normalize(px, py)
        sim.pose = pose_from_paper_state(np.array([x, y, 0.0]), sim.features[0], sim.h)
        raw = sim.feature_pixel()
        offsets.append(np.hypot(raw[0] - px, raw[1] - py))
        out = FeaturePerception('disc', detector()).update(sim.image(), cam)
        assert out.status == TRACKED
        errors.append(np.hypot(out.measurement.u - px, out.measurement.v - py))
    assert max(offsets) > 5.0
    assert max(errors) < 0.05, errors


def test_a_large_disc_through_the_lens_is_measured_in_the_ideal_image():
    # 1280 x 720, the paper's field of view: a 12 px disc near the corners, where the lens
    # bends it most; the centroid of its raw image, undistorted, is off by the bend
    cfg = sim_cfg(
        distortion_coeffs=LENSES['plumb_bob'],
        width=1280,
        height=720,
        fx=-1085.0,
        fy=-1085.0,
        cx=640.0,
        cy=360.0,
        disc_radius_px=12.0,
    )
    sim = build_simulator(cfg)
    cam = sim.camera.model
    ideal, raw_centroid = [], []
    for px, py in [(60.0, 30.0), (1220.0, 40.0), (640.0, 300.0), (90.0, 200.0), (1180.0, 250.0)]:
        x, y = cam.normalize(px, py)
        sim.pose = pose_from_paper_state(np.array([x, y, 0.0]), sim.features[0], sim.h)
        out = FeaturePerception('disc', detector()).update(sim.image(), cam)
        assert out.status == TRACKED
        m = out.measurement
        ideal.append(np.hypot(m.u - px, m.v - py))
        ru, rv = cam.undistort(m.raw_u, m.raw_v)
        raw_centroid.append(np.hypot(ru - px, rv - py))
    assert max(raw_centroid) > 0.04, raw_centroid  # the bias the ideal moments remove
    assert max(ideal) < 0.02, ideal


def test_ideal_centroid_without_a_lens_is_the_weighted_mean():
    rng = np.random.default_rng(0)
    weights = rng.uniform(0.0, 1.0, (7, 9))
    cam = PinholeCamera(500.0, 500.0, 320.0, 240.0, 640, 480, 'plumb_bob', (1e-12,))
    u, v = ideal_centroid(cam, weights, (100, 50))
    rows, cols = np.mgrid[0:7, 0:9]
    assert u == pytest.approx(100 + (weights * cols).sum() / weights.sum(), abs=1e-6)
    assert v == pytest.approx(50 + (weights * rows).sum() / weights.sum(), abs=1e-6)
    assert all(np.isnan(ideal_centroid(cam, np.zeros((3, 3)), (0, 0))))


def run_sequence(sim, perception, frames: int, v: float, w: float):
    """(visible, correct within 3 px, wrong, errors) over ``frames`` steps at (v, w)."""
    cam = sim.camera.model
    visible = correct = wrong = 0
    errors = []
    motion = None
    for _ in range(frames):
        out = perception.update(sim.image(), cam, motion)
        s = sim.ground_truth()
        raw = sim.feature_pixel()
        seen = raw is not None and 10 <= raw[0] <= 629 and 10 <= raw[1] <= 469
        if out.measurement is not None:
            iu, iv = cam.project(s[0], s[1])
            e = float(np.hypot(out.measurement.u - iu, out.measurement.v - iv))
            if e <= 3.0:
                correct += 1
                errors.append(e)
            else:
                wrong += 1
        visible += seen
        sim.step(v, w, 0.15)
        motion = (v, w, 0.15)
    return visible, correct, wrong, errors


def test_cluttered_disc_keeps_its_lock_through_distractors_and_texture():
    sim = build_simulator(sim_cfg(scene='cluttered', initial_state=[0.35, 0.2, 0.0], seed=3))
    assert len(sim.distractors) == 3
    gate = GateConfig(initial_pixel=sim.feature_pixel())
    visible, correct, wrong, errors = run_sequence(
        sim, FeaturePerception('disc', detector(), gate), 30, 0.3, 0.15
    )
    assert visible >= 25
    assert wrong == 0
    assert correct >= visible - 1
    assert np.percentile(errors, 99) < 0.5


def test_a_first_frame_with_look_alikes_is_ambiguous_and_initial_pixel_resolves_it():
    sim = build_simulator(sim_cfg(scene='cluttered', initial_state=[0.3, 0.25, 0.1], seed=3))
    img = sim.image()
    out = FeaturePerception('disc', detector()).update(img, sim.camera.model)
    assert out.status == AMBIGUOUS and out.measurement is None and out.candidates >= 2
    hint = sim.feature_pixel()
    out = FeaturePerception('disc', detector(), GateConfig(initial_pixel=hint)).update(
        img, sim.camera.model
    )
    assert out.status == TRACKED
    assert np.hypot(out.measurement.raw_u - hint[0], out.measurement.raw_v - hint[1]) < 0.5


def test_a_disc_out_of_view_at_the_start_is_found_where_it_enters():
    # initial_pixel is where the disc is in the first frame, here left of the image; the robot
    # turns it into view, and the hint moves with that motion until the first lock
    sim = build_simulator(sim_cfg(scene='cluttered', initial_state=[0.7, 0.25, 0.0], seed=3))
    hint = sim.feature_pixel()
    assert hint[0] < 0.0
    w = -0.3
    probe = build_simulator(sim_cfg(scene='cluttered', initial_state=[0.7, 0.25, 0.0], seed=3))
    probe.step(0.0, w, 0.15)
    if probe.feature_pixel()[0] < hint[0]:
        w = -w  # the turn that brings it in
    perception = FeaturePerception('disc', detector(), GateConfig(12.0, 5, initial_pixel=hint))
    cam = sim.camera.model
    motion, inside, correct = None, 0, 0
    for _ in range(25):
        out = perception.update(sim.image(), cam, motion)
        raw, s = sim.feature_pixel(), sim.ground_truth()
        if 30.0 <= raw[0] <= 610.0:
            inside += 1
            iu, iv = cam.project(s[0], s[1])
            m = out.measurement
            correct += m is not None and np.hypot(m.u - iu, m.v - iv) < 1.0
        sim.step(0.0, w, 0.15)
        motion = (0.0, w, 0.15)
    assert inside >= 5
    assert correct >= inside - 1  # the frame it enters may still be cut by the border


def test_the_plain_scene_locks_at_once():
    sim = build_simulator(sim_cfg())
    out = FeaturePerception('disc', detector()).update(sim.image(), sim.camera.model)
    assert out.status == TRACKED


@pytest.mark.parametrize('lens', ['none', 'plumb_bob'])
def test_the_marker_centre_is_found_and_undistorted(lens):
    coeffs = LENSES['plumb_bob'] if lens == 'plumb_bob' else [0.0] * 5
    cfg = sim_cfg(
        scene='cluttered',
        feature_type='aruco',
        marker_size_m=0.5,
        distortion_coeffs=coeffs,
        initial_state=[0.2, 0.3, 0.0],
        seed=4,
    )
    sim = build_simulator(cfg)
    cam = sim.camera.model
    s = sim.ground_truth()
    out = FeaturePerception('aruco', detector()).update(sim.image(), cam)
    assert out.status == TRACKED
    iu, iv = cam.project(s[0], s[1])
    raw = sim.feature_pixel()
    # the raw centre is where the lens put it; the published one is back in the ideal image
    assert lens == 'none' or np.hypot(raw[0] - iu, raw[1] - iv) > 5.0
    assert np.hypot(out.measurement.u - iu, out.measurement.v - iv) < 0.5


def whole_markers(lens: str, count: int):
    """Seeded simulator views of the marker wholly in the image, its black square >= 20 px
    across both ways (seen at a grazing angle, 3-8 times wider than tall)."""
    coeffs = LENSES['plumb_bob'] if lens == 'plumb_bob' else [0.0] * 5
    rng = np.random.default_rng(11)
    sim = build_simulator(
        sim_cfg(scene='cluttered', feature_type='aruco', distortion_coeffs=coeffs, seed=5)
    )
    cam = sim.camera.model
    while count:
        state = [rng.uniform(-0.45, 0.45), rng.uniform(0.25, 0.45), rng.uniform(-0.4, 0.4)]
        sim.pose = pose_from_paper_state(np.array(state), sim.features[0], sim.h)
        c = sim.marker_corners()  # the printed square, margin included
        u, v = cam.project_rays(c[:, 0] / c[:, 2], c[:, 1] / c[:, 2])
        if not (u.min() >= 1 and v.min() >= 1 and u.max() <= 638 and v.max() <= 478):
            continue
        square = c.mean(axis=0) + (c - c.mean(axis=0)) * 6 / 8  # 4x4 bits and border: 6 cells
        su, sv = cam.project_rays(square[:, 0] / square[:, 2], square[:, 1] / square[:, 2])
        if min(np.ptp(su), np.ptp(sv)) < 20.0:
            continue
        count -= 1
        s = sim.ground_truth()
        yield sim, np.array(cam.project(s[0], s[1]))


@pytest.mark.parametrize('lens', ['none', 'plumb_bob'])
def test_the_marker_centre_from_its_edges_is_sub_pixel_at_grazing_views(lens):
    from ibvs_ilqg_ros.perception.marker import MarkerConfig, MarkerDetector, diagonal_centre

    detector_only, errors = [], []
    md = MarkerDetector(MarkerConfig())
    for sim, centre in whole_markers(lens, 8):
        cam, img = sim.camera.model, sim.image()
        out = FeaturePerception('aruco', detector()).update(img, cam)
        assert out.status == TRACKED
        errors.append(np.hypot(*(np.array([out.measurement.u, out.measurement.v]) - centre)))
        c = md.corners(img)
        c = np.column_stack(cam.undistort(c[:, 0], c[:, 1]))
        detector_only.append(np.hypot(*(np.array(diagonal_centre(c)) - centre)))
    assert max(detector_only) > 0.5  # the detector's corners alone: up to pixels off
    assert max(errors) < 0.5, errors


def test_ideal_pixel_map_is_the_undistortion():
    from ibvs_ilqg_ros.perception.marker import ideal_pixel_map

    cam = PinholeCamera(-542.5, -542.5, 320.0, 240.0, 640, 480, 'plumb_bob', LENSES['plumb_bob'])
    iu, iv = ideal_pixel_map(cam)
    assert iu.shape == (480, 640)
    for u, v in [(0, 0), (639, 479), (320, 240), (17, 400)]:
        eu, ev = cam.undistort(float(u), float(v))
        assert iu[v, u] == pytest.approx(float(eu), abs=1e-9)
        assert iv[v, u] == pytest.approx(float(ev), abs=1e-9)


def test_another_marker_id_is_not_the_feature():
    from ibvs_ilqg_ros.perception.marker import MarkerConfig

    sim = build_simulator(
        sim_cfg(feature_type='aruco', aruco_id=3, marker_size_m=0.5, initial_state=[0.2, 0.3, 0.0])
    )
    img = sim.image()
    assert (
        FeaturePerception('aruco', detector(), marker=MarkerConfig('4X4_50', 3))
        .update(img, sim.camera.model)
        .measurement
        is not None
    )
    out = FeaturePerception('aruco', detector(), marker=MarkerConfig('4X4_50', 0)).update(
        img, sim.camera.model
    )
    assert out.measurement is None


def test_motion_shift_is_the_simulators_motion():
    sim = build_simulator(
        sim_cfg(distortion_coeffs=LENSES['plumb_bob'], initial_state=[0.3, 0.3, 0.2])
    )
    a = sim.feature_pixel()
    sim.step(0.5, 0.4, 0.15)
    b = sim.feature_pixel()
    du, dv = motion_shift(sim.camera.model, a[0], a[1], 0.5, 0.4, 0.15, sim.h)
    assert np.hypot(b[0] - a[0], b[1] - a[1]) > 10.0
    assert du == pytest.approx(b[0] - a[0], abs=1e-6) and dv == pytest.approx(b[1] - a[1], abs=1e-6)


def test_the_scene_is_the_same_for_the_same_seed():
    cfg = sim_cfg(scene='cluttered', seed=7)
    a, b = build_simulator(cfg), build_simulator(cfg)
    assert np.array_equal(a.image(), b.image())
    c = build_simulator(sim_cfg(scene='cluttered', seed=8))
    assert not np.array_equal(a.image(), c.image())


def test_a_pitched_camera_is_refused_with_the_cluttered_scene_or_a_lens():
    for changes in ({'scene': 'cluttered'}, {'distortion_coeffs': LENSES['plumb_bob']}):
        with pytest.raises(ValueError, match='camera_pitch'):
            build_simulator(sim_cfg(camera_pitch=5.0, **changes))
    build_simulator(sim_cfg(camera_pitch=5.0))  # the plain scene of a point disc: drawn
    build_simulator(sim_cfg(camera_pitch=5.0, feature_type='aruco'))  # and of the marker

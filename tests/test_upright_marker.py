"""The marker standing upright (sim_node ``marker_orientation: upright``), the marker seen by a
pitched camera, and its centre measured for any plane orientation.

The simulator's corners (``Simulator.marker_corners``) are checked against the geometry they
claim; perception (``FeaturePerception`` as perception_node runs it) against the projection of
the marker's centre, which the mean of its four image corners is not once it is seen obliquely.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from conftest import REPO

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.geometry import camera_point, pose_from_paper_state
from ibvs_ilqg_ros.perception.feature import DetectorConfig
from ibvs_ilqg_ros.perception.measurement import FeaturePerception
from ibvs_ilqg_ros.perception.tracking import TRACKED
from ibvs_sim_ros.core import simulator as simulator_module
from ibvs_sim_ros.core.sim_config import build_simulator
from ibvs_sim_ros.core.simulator import pitched

PLUMB_BOB = [-0.30, 0.10, 0.001, -0.001, -0.02]


def sim_cfg(**changes) -> dict:
    text = (REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text()
    base = yaml.safe_load(text)['sim_node']['ros__parameters']
    return {**base, 'feature_type': 'aruco', 'marker_orientation': 'upright', **changes}


def detector() -> DetectorConfig:
    text = (REPO / 'ibvs_ilqg_ros' / 'config' / 'perception.yaml').read_text()
    return DetectorConfig.from_dict(yaml.safe_load(text)['perception_node']['ros__parameters'])


def test_the_default_marker_lies_flat_and_upright_is_a_choice():
    text = (REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text()
    defaults = yaml.safe_load(text)['sim_node']['ros__parameters']
    assert defaults['marker_orientation'] == 'flat'
    flat = build_simulator({**defaults, 'feature_type': 'aruco'})
    np.testing.assert_allclose(flat.marker_corners()[:, 1], flat.h)  # all on the ground
    with pytest.raises(ValueError, match='marker_orientation'):
        build_simulator(sim_cfg(marker_orientation='leaning'))


def test_upright_at_the_target_is_seen_face_on_centred_on_the_feature():
    sim = build_simulator(sim_cfg(initial_state=list(paper_scenario.TARGET)))
    c = sim.marker_corners()
    half = sim.marker_half_m()
    assert half == pytest.approx(0.5 * 0.5 * 8 / 6)  # 4x4 bits, border, quiet zone: 8 cells
    np.testing.assert_allclose(c[:, 2], c[0, 2], atol=1e-12)  # parallel to the image plane
    np.testing.assert_allclose(c.mean(axis=0), sim.camera_points()[0], atol=1e-12)
    # texture order: top-left, top-right, bottom-right, bottom-left seen by that camera
    # (camera x right, y down), the sides vertical and horizontal, 2 half long
    np.testing.assert_allclose(c[1] - c[0], [2 * half, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(c[3] - c[0], [0.0, 2 * half, 0.0], atol=1e-12)
    # the feature point (the centre) is still h below the camera: the paper's state unchanged
    np.testing.assert_allclose(sim.ground_truth(), paper_scenario.TARGET, atol=1e-12)


def test_upright_faces_marker_heading_from_any_start():
    heading = 0.3
    sim = build_simulator(sim_cfg(marker_heading=heading, initial_state=[0.4, 0.12, -0.5]))
    c = sim.marker_corners()
    normal = np.cross(c[1] - c[0], c[3] - c[0])
    # in the robot's level frame the camera at the marker's heading looks along its optical
    # axis rotated by heading - theta: the marker's normal is that axis
    d = heading - sim.pose.theta
    axis = np.array([math.sin(d), 0.0, math.cos(d)])
    np.testing.assert_allclose(normal / np.linalg.norm(normal), axis, atol=1e-12)
    np.testing.assert_allclose(c[:2, 1], sim.h - sim.marker_half_m())  # top edge level
    np.testing.assert_allclose(c[2:, 1], sim.h + sim.marker_half_m())


@pytest.mark.parametrize('orientation', ['flat', 'upright'])
def test_a_pitched_camera_sees_the_marker_pitched_as_the_feature(orientation):
    level = build_simulator(sim_cfg(marker_orientation=orientation, initial_state=[0.2, 0.3, 0.1]))
    sim = build_simulator(
        sim_cfg(marker_orientation=orientation, initial_state=[0.2, 0.3, 0.1], camera_pitch=8.0)
    )
    np.testing.assert_allclose(
        sim.marker_corners(), pitched(level.marker_corners(), 8.0), atol=1e-12
    )
    # the square's centre in the image is the feature's pixel: the diagonals meet there
    from ibvs_ilqg_ros.perception.marker import diagonal_centre

    cam = sim.camera.model
    c = sim.marker_corners()
    uv = np.column_stack(cam.project_rays(c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]))
    np.testing.assert_allclose(diagonal_centre(uv), sim.feature_pixel(), atol=1e-9)
    assert np.abs(np.array(level.feature_pixel()) - sim.feature_pixel()).max() > 20.0
    out = FeaturePerception('aruco', detector()).update(sim.image(), cam)
    assert out.status == TRACKED
    assert np.hypot(*(np.array([out.measurement.u, out.measurement.v]) - sim.feature_pixel())) < 0.3


def test_a_pitched_camera_is_still_refused_with_the_cluttered_floor():
    with pytest.raises(ValueError, match='camera_pitch'):
        build_simulator(sim_cfg(camera_pitch=5.0, scene='cluttered'))


def test_the_upright_marker_stands_on_the_floor_of_the_cluttered_scene(monkeypatch):
    seen = {}
    real = simulator_module.render_scene

    def spy(spec, camera, lens, pose, cam_height, feature, distractors, *rest):
        seen['height'], seen['distractors'] = cam_height, distractors
        return real(spec, camera, lens, pose, cam_height, feature, distractors, *rest)

    monkeypatch.setattr(simulator_module, 'render_scene', spy)
    for orientation, drop in (('flat', 0.0), ('upright', 0.5 * 0.5 * 8 / 6)):
        sim = build_simulator(
            sim_cfg(marker_orientation=orientation, scene='cluttered', distractors=3)
        )
        sim.image()
        # the floor (and the blobs on it) at the marker's lower edge; the feature h below
        assert seen['height'] == pytest.approx(sim.h + drop)
        np.testing.assert_allclose(seen['distractors'][:, 1], sim.h + drop)
        if orientation == 'upright':
            np.testing.assert_allclose(sim.marker_corners()[2:, 1], sim.h + drop)


@pytest.mark.parametrize('lens', ['none', 'plumb_bob'])
def test_the_centre_of_an_upright_marker_seen_obliquely_is_its_projection(lens):
    """About 45 deg off its normal, 4 m away: the four corners' mean is pixels off the
    projection of the centre, the diagonals' intersection (what perception reports) is not."""
    coeffs = PLUMB_BOB if lens == 'plumb_bob' else [0.0] * 5
    heading = paper_scenario.TARGET[2]
    state = [0.25, 0.25, heading - math.radians(45.0) - math.atan(0.25)]
    sim = build_simulator(
        sim_cfg(scene='cluttered', distortion_coeffs=coeffs, initial_state=state, seed=2)
    )
    cam = sim.camera.model
    c = sim.marker_corners()
    sight = sim.camera_points()[0] / np.linalg.norm(sim.camera_points()[0])
    normal = np.cross(c[1] - c[0], c[3] - c[0])
    off_normal = math.degrees(math.acos(abs(sight @ normal) / np.linalg.norm(normal)))
    assert 40.0 < off_normal < 50.0
    truth = sim.ground_truth()
    iu, iv = cam.project(truth[0], truth[1])  # the ideal pixel of the centre
    ideal = np.column_stack(cam.project(c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]))
    assert np.hypot(*(ideal.mean(axis=0) - [iu, iv])) > 1.0  # the mean of the corners is not
    out = FeaturePerception('aruco', detector()).update(sim.image(), cam)
    assert out.status == TRACKED
    assert np.hypot(out.measurement.u - iu, out.measurement.v - iv) < 0.3
    raw = sim.feature_pixel()
    assert lens == 'none' or np.hypot(raw[0] - iu, raw[1] - iv) > 5.0  # the lens moved it


def test_upright_corners_follow_the_world_not_the_robot():
    sim = build_simulator(sim_cfg(initial_state=[0.1, 0.2, 0.2]))
    before = sim.marker_corners()
    sim.step(0.5, 0.3, 0.5)
    after = sim.marker_corners()
    assert np.abs(after - before).max() > 0.05
    # the same world corners seen from the new pose: the centre is the feature's camera point
    np.testing.assert_allclose(
        after.mean(axis=0), camera_point(sim.pose, sim.features[0], sim.h), atol=1e-12
    )
    start = pose_from_paper_state(np.array([0.1, 0.2, 0.2]), sim.features[0], sim.h)
    np.testing.assert_allclose(sim.marker_corners(start), before, atol=1e-12)


def test_from_the_paper_start_an_upright_marker_is_found_and_a_flat_one_is_not():
    """10 m ahead, the camera 1 m above the feature plane: the flat 0.5 m marker's printed
    square is about 54 x 3.6 px, the upright one about 38 x 39 px."""
    found = {}
    for orientation, extent in (('flat', (54.3, 3.6)), ('upright', (38.4, 38.7))):
        sim = build_simulator(
            sim_cfg(marker_orientation=orientation, initial_state=list(paper_scenario.START))
        )
        cam = sim.camera.model
        c = sim.marker_corners()
        uv = np.column_stack(cam.project_rays(c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]))
        np.testing.assert_allclose(np.ptp(uv, axis=0), extent, atol=0.1)
        out = FeaturePerception('aruco', detector()).update(sim.image(), cam)
        found[orientation] = out.measurement
    assert found['flat'] is None
    m = found['upright']
    truth = build_simulator(sim_cfg(initial_state=list(paper_scenario.START))).ground_truth()
    iu, iv = paper_scenario.CAMERA.project(truth[0], truth[1])
    assert m is not None and np.hypot(m.u - iu, m.v - iv) < 0.3

"""The feature's extent in the visibility rows (core/visibility.py, ``feature_radius``): a marker
flat on the ground stays whole inside the margins wherever the rows hold, the rows are exact
for the disc of that radius, and a radius of 0 changes nothing, bit for bit."""

import math
from dataclasses import replace

import numpy as np
import pytest

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.geometry import (
    camera_point,
    pitched_from_level,
    pose_from_paper_state,
)
from ibvs_ilqg_ros.core import visibility as vis
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.controller_params import deployed_policy
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.policy import level_camera

SIDE = 0.5  # m: sim_node's default marker_size_m, the black square's side
HALF_DIAGONAL = SIDE / math.sqrt(2.0)
PAPER = vis.ImageBounds(margin=15.0, feature_radius=HALF_DIAGONAL)
# a camera of OpenCV's signs, wider, not centred, higher above the ground
OPENCV = vis.ImageBounds(
    fx=700.0, fy=690.0, cx=650.0, cy=350.0, width=1280.0, height=720.0, margin=20.0,
    y_min=0.05, feature_radius=0.6, h=1.4,
)  # fmt: skip
# a wide lens low above the ground: the marker seen from 0.9 m, its radius 0.4 of the depth
WIDE = vis.ImageBounds(
    fx=250.0, fy=250.0, cx=320.0, cy=240.0, margin=15.0, feature_radius=0.35, h=0.5
)
CAMERAS = [PAPER, OPENCV, WIDE]
IDS = ['paper', 'opencv', 'wide']
FEATURE = np.zeros(2)  # the feature point on the ground (world X, Z)


def marker_corners(state: np.ndarray, bounds: vis.ImageBounds, yaw: float) -> np.ndarray:
    """Pixels (4, 2) of the corners of a square of half-diagonal ``feature_radius`` flat on
    the ground, centred on the feature and turned by ``yaw``, seen from paper ``state``
    (geometry.camera_point, the simulator's projection, and eq (1)); nan behind the camera."""
    a = yaw + np.pi / 4 + np.arange(4) * np.pi / 2
    r = bounds.feature_radius
    world = FEATURE + r * np.column_stack((np.cos(a), np.sin(a)))
    cam = camera_point(pose_from_paper_state(state, FEATURE, bounds.h), world, bounds.h)
    return ground_pixels(cam, bounds)


def ground_pixels(cam: np.ndarray, bounds: vis.ImageBounds) -> np.ndarray:
    camera = PinholeCamera(bounds.fx, bounds.fy, bounds.cx, bounds.cy)
    z = np.where(cam[:, 2] > 1e-9, cam[:, 2], np.nan)
    return np.column_stack(camera.project(cam[:, 0] / z, cam[:, 1] / z))


def circle_pixels(state: np.ndarray, bounds: vis.ImageBounds, n: int = 720) -> np.ndarray:
    """Pixels (n, 2) of the disc's rim around the feature seen from ``state``."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    world = FEATURE + bounds.feature_radius * np.column_stack((np.cos(a), np.sin(a)))
    return ground_pixels(
        camera_point(pose_from_paper_state(state, FEATURE, bounds.h), world, bounds.h), bounds
    )


def inside(p: np.ndarray, bounds: vis.ImageBounds, tol: float = 1e-9) -> bool:
    m = bounds.margin
    return bool(
        np.all(np.isfinite(p))
        and np.all(p[:, 0] >= m - tol)
        and np.all(p[:, 0] <= bounds.width - m + tol)
        and np.all(p[:, 1] >= m - tol)
        and np.all(p[:, 1] <= bounds.height - m + tol)
    )


def states_in(bounds: vis.ImageBounds, rng: np.random.Generator, n: int) -> np.ndarray:
    """Samples of states the rows allow, many near their boundary (y up to the image's)."""
    s = np.column_stack(
        (rng.uniform(-1.2, 1.2, 40 * n), rng.uniform(0.0, 0.8, 40 * n), rng.uniform(-4, 4, 40 * n))
    )
    ok = np.all(vis.constraints(s, bounds) <= 0.0, axis=1)
    assert ok.sum() >= n, 'too few samples inside the rows'
    return s[ok][:n]


@pytest.mark.parametrize('bounds', CAMERAS, ids=IDS)
def test_every_marker_corner_is_inside_wherever_the_rows_hold(bounds):
    rng = np.random.default_rng(3)
    states = states_in(bounds, rng, 3000)
    # the sample reaches the nearest depth the rows allow (the image's lower edge, less the
    # near half of the disc): y (1 + (r / h) Y) <= Y, Y that edge's normalised y
    Y = max((e - bounds.cy) / bounds.fy for e in (bounds.margin, bounds.height - bounds.margin))
    nearest = bounds.h * (1.0 + bounds.feature_radius / bounds.h * Y) / Y
    assert nearest <= bounds.h / states[:, 1].max() < 1.05 * nearest
    for s, yaw in zip(states, rng.uniform(0.0, np.pi / 2, len(states)), strict=True):
        assert inside(marker_corners(s, bounds, yaw), bounds), (s, yaw)
        assert inside(circle_pixels(s, bounds, 90), bounds), s


@pytest.mark.parametrize('bounds', CAMERAS, ids=IDS)
def test_the_rows_are_exact_for_the_disc(bounds):
    """Necessary too: a state beyond a row by more than a pixel shows part of the disc beyond
    that border (the rim sampled every half degree), so the bound gives away nothing."""
    rng = np.random.default_rng(4)
    s = np.column_stack(
        (rng.uniform(-1.0, 1.0, 4000), rng.uniform(0.03, 0.8, 4000), rng.uniform(-4, 4, 4000))
    )
    c = vis.constraints(s, bounds)
    rho = bounds.feature_radius * s[:, 1] / bounds.h
    beyond = (c[:, :4].max(axis=1) > 1.0) & (c[:, 4] <= 0.0) & (rho < 0.9)
    assert beyond.sum() > 500
    for state in s[beyond]:
        assert not inside(circle_pixels(state, bounds), bounds), state


@pytest.mark.parametrize('bounds', CAMERAS, ids=IDS)
def test_the_extent_rows_are_linear_with_the_constant_jacobian(bounds):
    rng = np.random.default_rng(5)
    s = np.column_stack(
        (rng.uniform(-1, 1, 50), rng.uniform(0.01, 0.8, 50), rng.uniform(-3, 3, 50))
    )
    c0 = vis.constraints(np.zeros(3), bounds)
    J = vis.jacobian(bounds)
    assert np.allclose(vis.constraints(s, bounds), s @ J.T + c0, atol=1e-9)
    target = np.array([0.05, 0.3, 0.7])
    rows = vis.pixel_constraints(bounds, target)
    assert np.allclose(rows.residual(s - target)[1:], vis.constraints(s, bounds)[1:], atol=1e-9)
    # the extent tightens every pixel row, in proportion to y (a nearer disc is larger)
    point = replace(bounds, feature_radius=0.0)
    extra = vis.constraints(s, bounds)[:, :4] - vis.constraints(s, point)[:, :4]
    assert np.all(extra > 0.0)
    assert np.allclose(extra / s[:, 1:2], vis.extent_coefficients(bounds))


def _point_rows(s: np.ndarray, b: vis.ImageBounds) -> np.ndarray:
    """The rows of a point feature, as visibility.py wrote them before the extent."""
    px = b.cx + b.fx * s[..., 0]
    py = b.cy + b.fy * s[..., 1]
    m = b.margin
    return np.stack(
        (
            m - px,
            px - (b.width - m),
            m - py,
            py - (b.height - m),
            abs(b.fy) * (b.y_min - s[..., 1]),
        ),
        axis=-1,
    )


@pytest.mark.parametrize('bounds', CAMERAS, ids=IDS)
def test_a_zero_radius_changes_nothing_bit_for_bit(bounds):
    b = replace(bounds, feature_radius=0.0)
    rng = np.random.default_rng(6)
    s = np.column_stack((rng.uniform(-1, 1, 30), rng.uniform(-0.2, 0.8, 30), np.zeros(30)))
    assert vis.constraints(s, b).tobytes() == _point_rows(s, b).tobytes()
    fx, fy = b.fx, b.fy
    J = np.array([[-fx, 0, 0], [fx, 0, 0], [0, -fy, 0], [0, fy, 0], [0, -abs(fy), 0]], float)
    assert vis.jacobian(b).tobytes() == J.tobytes()
    assert not np.any(vis.extent_coefficients(b))
    origin = np.array([0.3, 0.2, 0.1])
    g = 0.1
    p0 = vis.pixels(origin, b)
    lo, hi = np.array([b.margin] * 2), np.array([b.width - b.margin, b.height - b.margin])
    lo_t, hi_t = (lo + g * p0) / (1 + g), (hi + g * p0) / (1 + g)
    want = np.array([lo_t[0] - lo[0], hi[0] - hi_t[0], lo_t[1] - lo[1], hi[1] - hi_t[1], 0.0])
    assert vis.tube_offsets(b, origin, g).tobytes() == want.tobytes()
    # the configuration's default is the point feature
    assert ControllerConfig().feature_radius == 0.0
    assert ControllerConfig().image_bounds() == vis.ImageBounds(
        margin=25.0, feature_radius=0.0, h=1.0
    )


def test_the_radius_flows_from_the_parameters_to_the_planner_and_its_levelled_copy():
    policy = deployed_policy({'feature_radius': 0.36, 'h': 1.2, 'margin': 15.0})
    c = policy.config
    b = c.image_bounds()
    assert (b.feature_radius, b.h, b.margin) == (0.36, 1.2, 15.0)
    levelled = replace(c, **level_camera(c, math.radians(4.0)))  # as the policy levels it
    assert levelled.image_bounds().feature_radius == 0.36
    assert levelled.image_bounds().fy != b.fy


def test_a_pitched_camera_sees_the_marker_whole_where_the_levelled_rows_hold():
    """The policy plans a pitched camera's measurements in a level camera's image
    (policy.level_camera); the extent rows there keep the marker inside the pitched image."""
    pitch = math.radians(5.0)
    c = ControllerConfig(feature_radius=HALF_DIAGONAL, margin=15.0)
    lev = replace(c, **level_camera(c, pitch)).image_bounds()
    true = c.image_bounds()
    rng = np.random.default_rng(7)
    for s, yaw in zip(states_in(lev, rng, 1500), rng.uniform(0, np.pi / 2, 1500), strict=True):
        a = yaw + np.pi / 4 + np.arange(4) * np.pi / 2
        world = HALF_DIAGONAL * np.column_stack((np.cos(a), np.sin(a)))
        cam = camera_point(pose_from_paper_state(s, FEATURE, c.h), world, c.h)
        xp, yp = pitched_from_level(cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2], pitch)
        p = np.column_stack(PinholeCamera(c.fx, c.fy, c.cx, c.cy).project(xp, yp))
        assert inside(p, true, tol=1e-6), s


def rim_excess(state: np.ndarray, bounds: vis.ImageBounds) -> float:
    """How far (px) the disc's rim, seen from ``state``, reaches beyond the margins."""
    p = circle_pixels(state, bounds)
    m = bounds.margin
    return float(
        np.max(np.concatenate((m - p[:, 0], p[:, 0] - (bounds.width - m), m - p[:, 1],
                               p[:, 1] - (bounds.height - m))))
    )  # fmt: skip


def test_the_plan_keeps_the_marker_whole_where_the_point_plan_cuts_it():
    """One robust solve from a start near the border: with the radius every planned state
    shows the whole disc inside the margins; without it the plan moves part of it out."""
    start = np.array([-0.42, 0.3, 0.4])  # 3.3 m ahead, near the image's right-hand border
    marker = replace(ControllerConfig(margin=15.0).image_bounds(), feature_radius=HALF_DIAGONAL)
    worst = {}
    for radius in (HALF_DIAGONAL, 0.0):
        cfg = ControllerConfig.for_mode('robust', margin=15.0, feature_radius=radius)
        res = MpcController(cfg).solve(start)
        assert res.success
        worst[radius] = max(rim_excess(s, marker) for s in res.states[1:])
    assert worst[HALF_DIAGONAL] <= 1e-3
    assert worst[0.0] > 1.0


def test_a_target_whose_extent_breaks_the_rows_is_refused_with_the_camera():
    """At the paper's target (2.86 m ahead, 50 px from the edge, turned 45 deg) the 0.5 m
    marker's near corner is 23 px from the edge: the default 25 px margin cannot hold it."""
    camera = PinholeCamera(-542.5, -542.5, 320.0, 240.0, 640, 480)
    values = {'target_type': 'pixel', 'target_px': 320.0, 'target_py': 240.0 - 542.5 * 0.35}
    with pytest.raises(ValueError, match='feature_radius = 0.36 m with margin = 25 px'):
        deployed_policy({**values, 'feature_radius': 0.36}, camera=camera)
    policy = deployed_policy({**values, 'feature_radius': 0.36, 'margin': 15.0}, camera=camera)
    assert (
        vis.pixel_bound_excess(np.asarray(policy.config.target), policy.config.image_bounds()) < 0
    )
    # a point feature is never refused for it (the target 50 px from the edge, 25 px margin)
    assert deployed_policy(values, camera=camera).config.feature_radius == 0.0
    # the near corner of the marker at the target, seen from the target state
    corner = marker_corners(np.asarray(policy.config.target), PAPER, 0.0)
    assert 22.0 < corner[:, 1].min() < 24.0


def test_bad_radius_is_refused_naming_the_field():
    with pytest.raises(ValueError, match='feature_radius'):
        ControllerConfig(feature_radius=-0.1)
    with pytest.raises(ValueError, match='feature_radius'):
        ControllerConfig(feature_radius=2.5)
    with pytest.raises(ValueError, match='feature_radius'):
        vis.ImageBounds(feature_radius=-1.0)
    with pytest.raises(ValueError, match='h'):
        vis.ImageBounds(h=0.0)

"""common/geometry.py and the Simulator core: exact arcs, image motion vs eqs (6)-(8)."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.conventions import camera_matrix, normalized_to_pixel
from ibvs_ilqg_ros.common.geometry import (
    Pose,
    camera_point,
    integrate_unicycle,
    odom_pose,
    paper_state,
    pose_from_paper_state,
)
from ibvs_sim_ros.core.robot import Limits
from ibvs_sim_ros.core.simulator import Camera, Simulator

FEATURE = np.array([0.0, 0.0])
H = 1.0


def lcob(x: float, y: float, h: float) -> np.ndarray:
    """docs/spec.md §2, eqs (6)-(8): X_dot = Lcob(x, y) u with zc = h / y."""
    zc = h / y
    return np.array([[x / zc, -(1.0 + x * x)], [y / zc, -x * y], [0.0, 1.0]])


def euler(pose: Pose, v: float, w: float, dt: float, n: int) -> Pose:
    """Fine explicit Euler of theta_dot = w, (X_dot, Z_dot) = v (sin theta, cos theta)."""
    X, Z, th = pose.X, pose.Z, pose.theta
    h = dt / n
    for _ in range(n):
        X, Z, th = X + h * v * math.sin(th), Z + h * v * math.cos(th), th + h * w
    return Pose(X, Z, th)


@pytest.mark.parametrize('v, w', [(0.7, -0.4), (-0.5, 1.0), (1.0, 0.0), (0.3, 1e-12)])
def test_exact_arc_matches_fine_euler(v, w):
    start = Pose(-5.0, -10.0, 0.3)
    exact = integrate_unicycle(start, v, w, 0.6)
    ref = euler(start, v, w, 0.6, 200_000)
    assert abs(exact.X - ref.X) < 1e-5 and abs(exact.Z - ref.Z) < 1e-5
    assert abs(exact.theta - ref.theta) < 1e-9


def test_tiny_turn_branch_is_continuous():
    start = Pose(1.0, 2.0, -0.7)
    a = integrate_unicycle(start, 0.8, 1e-10, 0.15)  # series branch
    b = integrate_unicycle(start, 0.8, 1e-6, 0.15)  # closed-form arc
    assert abs(a.X - b.X) < 1e-7 and abs(a.Z - b.Z) < 1e-7


def test_image_motion_matches_paper_model():
    """Central differences of the exact motion equal L(x, y) u (docs/spec.md §2) to 1e-6."""
    rng = np.random.default_rng(3)
    dt = 1e-5
    checked = 0
    for _ in range(50):
        pose = Pose(rng.uniform(-6, 6), rng.uniform(-12, -1), rng.uniform(-1.0, 1.0))
        s0 = paper_state(pose, FEATURE, H)
        if s0 is None or s0[1] <= 0.02:
            continue
        u = rng.uniform(-1.0, 1.0, 2)
        sp = paper_state(integrate_unicycle(pose, u[0], u[1], dt), FEATURE, H)
        sm = paper_state(integrate_unicycle(pose, u[0], u[1], -dt), FEATURE, H)
        fd = (sp - sm) / (2.0 * dt)
        np.testing.assert_allclose(fd, lcob(s0[0], s0[1], H) @ u, rtol=0.0, atol=1e-6)
        checked += 1
    assert checked >= 20


def test_paper_state_round_trip_and_scenario():
    rng = np.random.default_rng(4)
    for _ in range(50):
        state = np.array([rng.uniform(-1, 1), rng.uniform(0.05, 1), rng.uniform(-3, 3)])
        feature = rng.uniform(-5, 5, 2)
        h = rng.uniform(0.5, 2.0)
        pose = pose_from_paper_state(state, feature, h)
        np.testing.assert_allclose(paper_state(pose, feature, h), state, atol=1e-12)
    # docs/spec.md §6: the paper's start and target poses
    start = pose_from_paper_state([0.5, 0.1, 0.0], FEATURE, H)
    assert (start.X, start.Z, start.theta) == pytest.approx((-5.0, -10.0, 0.0), abs=1e-12)
    target = pose_from_paper_state([0.0, 0.35, math.pi / 4], FEATURE, H)
    assert (target.X, target.Z) == pytest.approx((-2.020, -2.020), abs=1e-3)
    assert np.linalg.norm(camera_point(target, FEATURE, H)[[0, 2]]) == pytest.approx(2.857, 1e-3)
    with pytest.raises(ValueError, match='y > 0'):
        pose_from_paper_state([0.0, -0.1, 0.0], FEATURE, H)


def test_behind_camera_has_no_state():
    assert paper_state(Pose(0.0, 1.0, 0.0), FEATURE, H) is None  # feature 1 m behind


def test_odometry_signs():
    """docs/spec.md §7: forward at theta = 0 is +x, a positive w (clockwise) is a negative yaw."""
    origin = Pose(-5.0, -10.0, 0.0)
    x, y, yaw = odom_pose(integrate_unicycle(origin, 1.0, 0.0, 1.0), origin)
    assert (x, y, yaw) == pytest.approx((1.0, 0.0, 0.0))
    x, y, yaw = odom_pose(integrate_unicycle(origin, 1.0, 0.5, 1.0), origin)
    assert yaw == pytest.approx(-0.5) and y < 0.0 < x  # turning right moves to -y


def make_sim(**kw) -> Simulator:
    cam = Camera(K=camera_matrix(-542.5, -542.5, 320.0, 240.0))
    pose = pose_from_paper_state([0.5, 0.1, 0.0], FEATURE, H)
    return Simulator(pose, [FEATURE], H, cam, **kw)


def test_simulator_image_and_truth_agree():
    sim = make_sim()
    s = sim.ground_truth()
    np.testing.assert_allclose(s, [0.5, 0.1, 0.0])
    img = sim.image().astype(float)
    vv, uu = np.mgrid[: img.shape[0], : img.shape[1]]
    centroid = np.array([(img * uu).sum(), (img * vv).sum()]) / img.sum()
    np.testing.assert_allclose(centroid, normalized_to_pixel(s[0], s[1], sim.camera.K), atol=0.05)
    assert sim.feature_in_image()
    sim.step(1.0, 0.0, 12.0)  # drive past the feature: behind the camera
    assert sim.ground_truth() is None and not sim.image().any() and not sim.feature_in_image()


def test_simulator_acceleration_limits_and_seeded_noise():
    sim = make_sim(limits=Limits(1.0, 1.0, a_max=2.0, alpha_max=1.0))
    assert sim.step(1.0, -1.0, 0.15) == pytest.approx((0.3, -0.15))
    assert sim.step(1.0, -1.0, 0.15) == pytest.approx((0.6, -0.3))
    a = make_sim(seed=5)
    b = make_sim(seed=5)
    a.camera.noise_sigma = b.camera.noise_sigma = 4.0
    assert all(np.array_equal(a.image(), b.image()) for _ in range(3))


def test_simulator_rejects_bad_setup():
    cam = Camera(K=camera_matrix(500.0, 500.0, 320.0, 240.0))
    with pytest.raises(ValueError, match='height'):
        Simulator(Pose(0, 0, 0), [FEATURE], 0.0, cam)
    with pytest.raises(ValueError, match='features'):
        Simulator(Pose(0, 0, 0), np.zeros((0, 2)), 1.0, cam)
    with pytest.raises(ValueError, match='focal'):
        Camera(K=camera_matrix(0.0, 500.0, 320.0, 240.0))

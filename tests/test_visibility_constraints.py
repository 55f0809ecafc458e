"""Pixel-bound constraints of values, analytic derivatives against finite differences."""

import numpy as np
import pytest

from ibvs_ilqg_ros.common.conventions import normalized_to_pixel, pixel_to_normalized
from ibvs_ilqg_ros.core import visibility as vis

PAPER = vis.ImageBounds()  # fx = fy = -542.5, 640 x 480, margin 10
OPENCV = vis.ImageBounds(fx=525.0, fy=520.0, cx=319.5, cy=239.5, margin=15.0, y_min=0.05)


def random_states(rng: np.random.Generator, m: int) -> np.ndarray:
    """States spread inside and outside the image, y > 0."""
    return np.column_stack(
        (rng.uniform(-0.9, 0.9, m), rng.uniform(0.01, 0.6, m), rng.uniform(-2.0, 2.0, m))
    )


def fd_grad(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    g = np.zeros_like(x)
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        g[i] = (f(x + d) - f(x - d)) / (2 * eps)
    return g


def fd_jac(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize('bounds', [PAPER, OPENCV], ids=['negative_f', 'positive_f'])
def test_constraint_values_match_eq1(bounds):
    rng = np.random.default_rng(1)
    s = random_states(rng, 40)
    c = vis.constraints(s, bounds)
    px, py = normalized_to_pixel(s[:, 0], s[:, 1], bounds.K)
    m = bounds.margin
    inside = (px >= m) & (px <= bounds.width - m) & (py >= m) & (py <= bounds.height - m)
    inside &= s[:, 1] >= bounds.y_min
    assert np.array_equal(np.all(c <= 0.0, axis=1), inside)
    assert np.allclose(c[:, 1], px - (bounds.width - m))
    assert np.allclose(c[:, 2], m - py)
    # one state gives one row, the same numbers
    assert np.allclose(vis.constraints(s[3], bounds), c[3])


def test_target_of_paper_is_inside_and_start_is_inside():
    assert vis.pixel_bound_excess(np.array([0.0, 0.35, 0.8]), PAPER) < 0.0
    assert vis.pixel_bound_excess(np.array([0.5, 0.1, 0.0]), PAPER) < 0.0
    # px = 320 - 542.5 * x: x = -1 puts the feature at px = 862.5, beyond the 640 px edge
    assert vis.pixel_bound_excess(np.array([-1.0, 0.2, 0.0]), PAPER) == pytest.approx(862.5 - 630.0)
    assert not vis.in_view(np.array([-1.0, 0.2, 0.0]), PAPER)
    assert vis.in_view(np.array([0.0, 0.35, 0.0]), PAPER)
    assert not vis.in_view(np.array([0.0, -0.1, 0.0]), PAPER)  # above the horizon


@pytest.mark.parametrize('bounds', [PAPER, OPENCV], ids=['negative_f', 'positive_f'])
def test_jacobian_against_finite_differences(bounds):
    rng = np.random.default_rng(2)
    J = vis.jacobian(bounds)
    for s in random_states(rng, 10):
        num = fd_jac(lambda z: vis.constraints(z, bounds), s)
        assert np.allclose(num, J, rtol=1e-7, atol=1e-6)


@pytest.mark.parametrize('bounds', [PAPER, OPENCV], ids=['negative_f', 'positive_f'])
def test_augmented_lagrangian_derivatives(bounds):
    rng = np.random.default_rng(3)
    s = random_states(rng, 30)
    lam = np.where(rng.random((30, 5)) < 0.4, rng.uniform(0.0, 2.0, (30, 5)), 0.0)
    mu = 0.7
    value, grad, hess = vis.al_penalty(s, lam, mu, bounds)
    assert value.shape == (30,) and grad.shape == (30, 3) and hess.shape == (30, 3, 3)
    assert np.allclose(vis.al_value(s, lam, mu, bounds), value)
    for m in range(30):
        c = vis.constraints(s[m], bounds)
        if np.any(np.abs(c) < 1e-3):
            continue  # the active set switches there; the FD stencil would straddle it

        def f(z, m=m):
            return vis.al_penalty(z[None, :], lam[m : m + 1], mu, bounds)[0][0]

        def g(z, m=m):
            return vis.al_penalty(z[None, :], lam[m : m + 1], mu, bounds)[1][0]

        assert np.allclose(fd_grad(f, s[m]), grad[m], rtol=1e-6, atol=1e-5)
        assert np.allclose(fd_jac(g, s[m]), hess[m], rtol=1e-6, atol=1e-4)
        assert np.all(np.linalg.eigvalsh(hess[m]) >= -1e-9)
    # an inactive state (inside, zero multipliers) contributes nothing
    inside = np.array([[0.0, 0.35, 0.0]])
    v0, g0, h0 = vis.al_penalty(inside, np.zeros((1, 5)), mu, bounds)
    assert v0[0] == 0.0 and not np.any(g0) and not np.any(h0)


def test_augmented_lagrangian_multiplier_update():
    s = np.array([[-1.0, 0.2, 0.0], [0.0, 0.35, 0.0]])  # first violates px_max by 232.5 px
    lam = np.array([[0.0, 0.5, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0, 0.0]])
    new = vis.al_update(s, lam, 0.01, PAPER)
    c = vis.constraints(s, PAPER)
    assert new[0, 1] == pytest.approx(0.5 + 0.01 * c[0, 1])
    assert new[1, 1] == pytest.approx(max(0.0, 3.0 + 0.01 * c[1, 1]))
    assert np.all(new >= 0.0)
    assert new[0, 0] == 0.0  # satisfied with slack: stays at zero


@pytest.mark.parametrize('bounds', [PAPER, OPENCV], ids=['negative_f', 'positive_f'])
def test_relaxed_barrier_derivatives(bounds):
    rng = np.random.default_rng(4)
    s = random_states(rng, 30)
    weight, delta = 0.3, 5.0
    value, grad, hess = vis.barrier_penalty(s, weight, delta, bounds)
    assert np.all(np.isfinite(value)) and np.all(np.isfinite(grad))
    for m in range(30):

        def f(z):
            return vis.barrier_penalty(z[None, :], weight, delta, bounds)[0][0]

        def g(z):
            return vis.barrier_penalty(z[None, :], weight, delta, bounds)[1][0]

        assert np.allclose(fd_grad(f, s[m]), grad[m], rtol=1e-5, atol=1e-6)
        assert np.allclose(fd_jac(g, s[m]), hess[m], rtol=1e-5, atol=1e-4)
    # continuity of the value at the switch -c = delta
    z = np.array([delta - 1e-9, delta + 1e-9])
    b, db, _ = vis._relaxed_log(z, delta)
    assert abs(b[0] - b[1]) < 1e-8 and abs(db[0] - db[1]) < 1e-8


def test_invalid_bounds_name_the_field():
    with pytest.raises(ValueError, match='fx'):
        vis.ImageBounds(fx=0.0)
    with pytest.raises(ValueError, match='margin'):
        vis.ImageBounds(margin=300.0)
    with pytest.raises(ValueError, match='y_min'):
        vis.ImageBounds(y_min=0.0)
    with pytest.raises(ValueError, match='cx'):
        vis.ImageBounds(cx=float('nan'))
    with pytest.raises(ValueError, match='delta'):
        vis.barrier_penalty(np.zeros((1, 3)), 1.0, 0.0, PAPER)


@pytest.mark.parametrize('bounds', [PAPER, OPENCV], ids=['negative_f', 'positive_f'])
def test_growing_margin_is_margin_plus_growth_times_the_sweep(bounds):
    """On a tightened row the feature keeps margin + g |p - p0| from the border (p0: the
    current pixel), tighter than the fixed margin; p0 stays feasible; no growth, no change."""
    g = 0.1
    target = np.array([0.0, 0.2, 0.0])
    origin = np.array([0.1, 0.25, 0.3])
    p0 = vis.pixels(origin, bounds)
    fixed = vis.pixel_constraints(bounds, target)
    grown = vis.pixel_constraints(bounds, target, origin=origin, growth=g)
    assert np.array_equal(vis.pixel_constraints(bounds, target, origin=origin).d, fixed.d)

    def rows(cons, pixel):
        x, y = pixel_to_normalized(pixel[0], pixel[1], bounds.K)
        return cons.C @ (np.array([x, y, 0.0]) - target) - cons.d  # feasible: all <= 0

    assert np.all(rows(grown, p0) <= 1e-9)
    hi = np.array([bounds.width, bounds.height]) - bounds.margin
    lo = np.array([bounds.margin, bounds.margin])
    for axis in (0, 1):
        for side, edge in ((1, hi), (0, lo)):
            p = p0.copy()
            p[axis] = (edge[axis] + g * p0[axis]) / (1.0 + g)  # on the tightened row
            row = 2 * axis + side
            assert rows(grown, p)[row] == pytest.approx(0.0, abs=1e-7)
            sweep = abs(p[axis] - p0[axis])
            assert abs(edge[axis] - p[axis]) == pytest.approx(g * sweep)
            assert rows(fixed, p)[row] == pytest.approx(-g * sweep, abs=1e-7)

"""The iLQG solver (docs/spec.md §4-5): LQ backward pass = Riccati, monotone cost, box QP and
bounds."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.cost import (
    LorentzianCost,
    StageDerivatives,
    TerminalDerivatives,
    trajectory_cost,
)
from ibvs_ilqg_ros.core.ilqg import (
    BackwardResult,
    NotPositiveDefinite,
    _box_qp,
    backward_pass,
    forward_pass,
    rollout,
    solve,
)
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.planner import make_cost, make_settings

CFG = ControllerConfig()


class LinearModel:
    """x' = A x + B u, for the linear-quadratic checks."""

    nx, nu = 3, 2

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A, self.B = A, B

    def step(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return e @ self.A.T + u @ self.B.T

    def step_scalar(self, e0: float, e1: float, e2: float, v: float, w: float) -> tuple:
        return tuple((self.A @ np.array([e0, e1, e2]) + self.B @ np.array([v, w])).tolist())

    def valid(self, e: np.ndarray) -> bool:
        return bool(np.all(np.isfinite(e)))

    def jacobians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = e.shape[0]
        return np.broadcast_to(self.A, (n, 3, 3)).copy(), np.broadcast_to(self.B, (n, 3, 2)).copy()

    def hessians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((e.shape[0], 3, 3, 3)), np.zeros((e.shape[0], 3, 2, 3))


class QuadraticTest:
    """l = x'Qx + u'Ru + 2u'Sx + q'x + r'u, l_N = x'Px (full matrices, cross term)."""

    def __init__(self, Q, R, S, q, r, P) -> None:
        self.Q, self.R, self.S, self.q, self.r, self.P = Q, R, S, q, r, P

    def stage_value(self, e, u):
        return (
            np.einsum('ki,ij,kj->k', e, self.Q, e)
            + np.einsum('ki,ij,kj->k', u, self.R, u)
            + 2 * np.einsum('ki,ij,kj->k', u, self.S, e)
            + e @ self.q
            + u @ self.r
        )

    def terminal_value(self, e):
        return float(e @ self.P @ e)

    def stage(self, e, u):
        n = e.shape[0]
        return StageDerivatives(
            self.stage_value(e, u),
            2 * e @ self.Q + 2 * u @ self.S + self.q,
            2 * u @ self.R + 2 * e @ self.S.T + self.r,
            np.broadcast_to(2 * self.Q, (n, 3, 3)).copy(),
            np.broadcast_to(2 * self.R, (n, 2, 2)).copy(),
            np.broadcast_to(2 * self.S, (n, 2, 3)).copy(),
        )

    def terminal(self, e):
        return TerminalDerivatives(self.terminal_value(e), 2 * self.P @ e, 2 * self.P)


def lq_problem(seed: int):
    rng = np.random.default_rng(seed)
    A = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    B = 0.5 * rng.normal(size=(3, 2))
    M = rng.normal(size=(5, 5))
    H = M @ M.T + 0.5 * np.eye(5)  # joint [x; u] Hessian, positive definite
    Q, S, R = H[:3, :3], H[3:, :3], H[3:, 3:]
    Pm = rng.normal(size=(3, 3))
    return A, B, QuadraticTest(Q, R, S, rng.normal(size=3), rng.normal(size=2), Pm @ Pm.T)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_lq_backward_pass_equals_discrete_riccati(seed: int) -> None:
    A, B, c = lq_problem(seed)
    c.q[:] = 0.0
    c.r[:] = 0.0
    N = 15
    e, u = np.zeros((N + 1, 3)), np.zeros((N, 2))
    bp = backward_pass(
        np.broadcast_to(A, (N, 3, 3)).copy(),
        np.broadcast_to(B, (N, 3, 2)).copy(),
        c.stage(e[:-1], u),
        c.terminal(e[-1]),
        mu=0.0,
    )
    assert isinstance(bp, BackwardResult)
    _, K = bp.gains()
    P = c.P
    for k in range(N - 1, -1, -1):
        G = c.R + B.T @ P @ B
        F = c.S + B.T @ P @ A
        K_lqr = -np.linalg.solve(G, F)
        np.testing.assert_allclose(K[k], K_lqr, rtol=1e-9, atol=1e-11)
        P = c.Q + A.T @ P @ A - F.T @ np.linalg.solve(G, F)
    np.testing.assert_allclose(bp.Vxx, 2 * P, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize('seed', [3, 4])
def test_one_iteration_solves_an_lq_problem_exactly(seed: int) -> None:
    """With linear terms: the Newton step of iLQG is the stacked QP's exact minimiser."""
    A, B, c = lq_problem(seed)
    N = 8
    model = LinearModel(A, B)
    e0 = np.array([0.3, -0.2, 0.5])
    settings = make_settings(CFG.replace(max_iterations=1))
    res = solve(model, c, e0, np.zeros((N, 2)), settings)
    assert res.success and res.accepted == 1
    # stacked form: x = Phi x0 + Gam U, J = U' H U + 2 g'U + const
    Phi = np.zeros((N + 1, 3, 3))
    Gam = np.zeros((N + 1, 3, N, 2))
    Phi[0] = np.eye(3)
    for k in range(N):
        Phi[k + 1] = A @ Phi[k]
        Gam[k + 1] = np.einsum('ij,jkl->ikl', A, Gam[k])
        Gam[k + 1][:, k, :] += B
    Gam = Gam.reshape(N + 1, 3, 2 * N)
    Hs = np.zeros((2 * N, 2 * N))
    gs = np.zeros(2 * N)
    for k in range(N):
        Ek = np.zeros((2, 2 * N))
        Ek[:, 2 * k : 2 * k + 2] = np.eye(2)
        X, x0 = Gam[k], Phi[k] @ e0
        Hs += X.T @ c.Q @ X + Ek.T @ c.R @ Ek + Ek.T @ c.S @ X + X.T @ c.S.T @ Ek
        gs += X.T @ c.Q @ x0 + Ek.T @ c.S @ x0 + 0.5 * (X.T @ c.q + Ek.T @ c.r)
    X, x0 = Gam[N], Phi[N] @ e0
    Hs += X.T @ c.P @ X
    gs += X.T @ c.P @ x0
    U = -np.linalg.solve(Hs, gs)
    np.testing.assert_allclose(res.inputs.reshape(-1), U, rtol=1e-8, atol=1e-10)


def paper_problem(N: int = 20) -> tuple[ErrorModel, object]:
    return ErrorModel(CFG.T, CFG.h, CFG.target), make_cost(CFG.replace(N=N))


def random_states(seed: int, n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    X = np.column_stack(
        (rng.uniform(-0.6, 0.6, n), rng.uniform(0.1, 0.6, n), rng.uniform(-1.5, 1.5, n))
    )
    return [x - np.array(CFG.target) for x in X]


@pytest.mark.parametrize('bounded', [True, False])
def test_accepted_iterations_never_increase_the_cost(bounded: bool) -> None:
    model, cost = paper_problem()
    settings = make_settings(CFG.replace(max_iterations=30, tol_cost=0.0, tol_grad=0.0))
    rng = np.random.default_rng(5)
    bounds = (CFG.u_min, CFG.u_max) if bounded else (None, None)
    for e0 in random_states(6, 8):
        us = rng.uniform(-0.5, 0.5, (20, 2))
        res = solve(model, cost, e0, us, settings, 0.0, 1.0, *bounds)
        assert res.success
        assert len(res.costs) == res.accepted + 1 >= 2
        assert np.all(np.diff(res.costs) < 0.0)
        assert res.cost == pytest.approx(res.costs[-1])
        assert res.cost <= res.costs[0]


def test_box_plans_respect_the_bounds() -> None:
    model, cost = paper_problem()
    rng = np.random.default_rng(7)
    boxes = [((-1.0, -1.0), (1.0, 1.0)), ((-0.2, -0.3), (0.4, 0.1)), ((0.0, 0.0), (0.5, 0.5))]
    for lo, hi in boxes:
        for e0 in random_states(8, 5):
            us = rng.uniform(-3, 3, (20, 2))  # the guess starts outside the box
            res = solve(model, cost, e0, us, make_settings(CFG), 0.0, 1.0, lo, hi)
            assert res.success
            assert np.all(res.inputs >= np.array(lo) - 1e-12)
            assert np.all(res.inputs <= np.array(hi) + 1e-12)


def test_box_reaches_a_lower_cost_than_clipping_the_unconstrained_plan() -> None:
    """Box iLQG optimises within the bounds; clipping an unconstrained plan does not."""
    model, cost = paper_problem()
    e0 = np.array([0.5, 0.1, 0.0]) - np.array(CFG.target)
    settings = make_settings(CFG.replace(max_iterations=100))
    free = solve(model, cost, e0, np.zeros((20, 2)), settings)
    boxed = solve(model, cost, e0, np.zeros((20, 2)), settings, 0.0, 1.0, CFG.u_min, CFG.u_max)
    assert np.max(np.abs(free.inputs)) > 1.0  # the bounds matter here
    clipped = np.clip(free.inputs, -1.0, 1.0)
    j_clipped = trajectory_cost(cost, rollout(model, e0, clipped), clipped)
    assert boxed.cost < j_clipped


def test_box_qp_satisfies_the_kkt_conditions() -> None:
    rng = np.random.default_rng(11)
    for _ in range(300):
        M = rng.normal(size=(2, 2))
        H = M @ M.T + 0.05 * np.eye(2)
        g = rng.normal(size=2) * 3
        lo = -rng.uniform(0, 1, 2)
        hi = rng.uniform(0, 1, 2)
        d0, d1, f0, f1 = _box_qp(H[0, 0], H[0, 1], H[1, 1], g[0], g[1], lo[0], hi[0], lo[1], hi[1])
        d = np.array([d0, d1])
        grad = H @ d + g
        assert np.all(d >= lo - 1e-12) and np.all(d <= hi + 1e-12)
        for i, free in enumerate((f0, f1)):
            if free:
                assert abs(grad[i]) < 1e-9
            elif abs(d[i] - lo[i]) < 1e-12:
                assert grad[i] >= -1e-9
            else:
                assert abs(d[i] - hi[i]) < 1e-12 and grad[i] <= 1e-9


def test_forward_pass_with_zero_step_reproduces_the_trajectory() -> None:
    model, cost = paper_problem()
    e0 = random_states(12, 1)[0]
    us = np.random.default_rng(12).uniform(-1, 1, (20, 2))
    es = rollout(model, e0, us)
    bp = backward_pass(
        *model.jacobians(es[:-1], us), cost.stage(es[:-1], us), cost.terminal(es[-1]), mu=1.0
    )
    assert isinstance(bp, BackwardResult)
    es2, us2 = forward_pass(model, e0, es.tolist(), us.tolist(), bp, 0.0)
    np.testing.assert_allclose(es2, es, atol=1e-14)
    np.testing.assert_allclose(us2, us, atol=1e-14)


def test_indefinite_q_uu_is_refused_then_regularised() -> None:
    """A concave input cost makes Q_uu indefinite: mu = 0 is refused, the solver recovers."""
    model, _ = paper_problem()
    cost = LorentzianCost(CFG.W1, CFG.Rw, CFG.W2, CFG.r, CFG.WN)
    e0 = np.array([0.1, 0.05, 0.2])
    us = np.zeros((20, 2))
    es = rollout(model, e0, us)
    st = cost.stage(es[:-1], us)
    st.luu[:] = -2.0 * np.eye(2)
    args = (*model.jacobians(es[:-1], us), st, cost.terminal(es[-1]))
    bad = backward_pass(*args, 0.0)
    assert isinstance(bad, NotPositiveDefinite) and bad.step == 19  # fails at the last step
    assert bad.min_eig < 0.0
    assert isinstance(backward_pass(*args, 1e3), BackwardResult)
    # the solver regularises its way through a concave input cost bounded by the box: from
    # interior inputs its first step needs mu > -min_eig (at mu = 0 the pass is refused) ...
    one = solve(
        model,
        _Concave(cost),
        e0,
        us,
        make_settings(CFG.replace(max_iterations=1)),
        0.0,
        1.0,
        CFG.u_min,
        CFG.u_max,
    )
    assert one.success and one.accepted == 1 and one.mu > 0.0
    # ... and it converges inside the box (inputs held on their bounds then need no mu)
    res = solve(model, _Concave(cost), e0, us, make_settings(CFG), 0.0, 1.0, CFG.u_min, CFG.u_max)
    assert res.success and res.converged and res.accepted >= 1, res.message
    assert np.all(np.abs(res.inputs) <= 1.0) and res.cost < one.cost < res.costs[0]


class _Concave:
    """The paper's cost minus 2 u'u: Q_uu indefinite everywhere, the box keeps it bounded."""

    def __init__(self, base) -> None:
        self.base = base

    def stage_value(self, e, u):
        return self.base.stage_value(e, u) - np.sum(u * u, axis=1)

    def terminal_value(self, e):
        return self.base.terminal_value(e)

    def stage(self, e, u):
        d = self.base.stage(e, u)
        d.value = d.value - np.sum(u * u, axis=1)
        d.lu = d.lu - 2.0 * u
        d.luu = d.luu - 2.0 * np.eye(2)
        return d

    def terminal(self, e):
        return self.base.terminal(e)


def test_second_order_ilqg_reaches_the_same_optimum_as_ilqr() -> None:
    model, cost = paper_problem(N=10)
    e0 = np.array([0.2, 0.2, -0.3]) - np.array(CFG.target)
    us = np.zeros((10, 2))
    out = []
    for second in (False, True):
        s = make_settings(
            CFG.replace(
                N=10, max_iterations=200, second_order=second, tol_cost=1e-14, tol_grad=1e-10
            )
        )
        out.append(solve(model, cost, e0, us, s, 0.0, 1.0, CFG.u_min, CFG.u_max))
    assert all(r.success for r in out)
    assert out[0].cost == pytest.approx(out[1].cost, rel=1e-7)
    np.testing.assert_allclose(out[0].inputs, out[1].inputs, atol=1e-4)


def test_invalid_initial_rollout_is_reported_not_integrated() -> None:
    model, cost = paper_problem()
    e0 = np.array([10.0, 0.1, 0.0]) - np.array(CFG.target)
    us = np.tile([0.0, 1.0], (20, 1))  # Euler step y (1 - T x w) < 0: beyond the horizon
    res = solve(model, cost, e0, us, make_settings(CFG))
    assert not res.success and not math.isfinite(res.cost)


def test_indefinite_q_uu_along_an_input_held_at_its_bound_needs_no_regularisation() -> None:
    """Tassa 2014: positive definiteness is needed on the free inputs only. An input on its
    bound whose gradient pushes outwards stays there (k = 0, no feedback), whatever the
    curvature along it; unbounded, or with the gradient pointing inwards, the pass is refused."""
    n = 5
    fe = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    fu = np.zeros((n, 3, 2))
    fu[:, 0, 0] = fu[:, 1, 1] = 0.1
    luu = np.broadcast_to(np.diag([-2.0, 1.0]), (n, 2, 2)).copy()  # concave along v
    lu = np.tile([-3.0, 0.5], (n, 1))  # the gradient wants v larger than its bound

    def stage(lu):
        return StageDerivatives(
            np.zeros(n), np.zeros((n, 3)), lu, np.zeros((n, 3, 3)), luu, np.zeros((n, 2, 3))
        )

    terminal = TerminalDerivatives(0.0, np.zeros(3), np.eye(3))
    us = np.tile([1.0, 0.0], (n, 1))  # v on its upper bound
    lo, hi = (-1.0, -1.0), (1.0, 1.0)
    assert isinstance(backward_pass(fe, fu, stage(lu), terminal, 0.0), NotPositiveDefinite)
    bp = backward_pass(fe, fu, stage(lu), terminal, 0.0, us, lo, hi)
    assert isinstance(bp, BackwardResult)
    k, K = bp.gains()
    assert np.all(k[:, 0] == 0.0) and np.all(K[:, 0, :] == 0.0)
    assert k[-1, 1] == pytest.approx(-0.5 / (1.0 + 0.01))  # free w: its Newton step
    assert bp.n_clamped == n
    inwards = lu * np.array([-1.0, 1.0])  # the gradient pushes v back into the box
    assert isinstance(
        backward_pass(fe, fu, stage(inwards), terminal, 0.0, us, lo, hi), NotPositiveDefinite
    )


def _projected_gradient(model, cost, e0, us, lo, hi, eps=1e-6) -> np.ndarray:
    """Central-difference gradient of J over the inputs, zero where an input sits on a bound
    and the gradient pushes it outwards (the KKT residual of the box-constrained problem)."""

    def J(u):
        return trajectory_cost(cost, rollout(model, e0, u), u)

    g = np.zeros_like(us)
    for idx in np.ndindex(us.shape):
        up, dn = us.copy(), us.copy()
        up[idx] += eps
        dn[idx] -= eps
        g[idx] = (J(up) - J(dn)) / (2 * eps)
    lo_b = np.broadcast_to(lo, us.shape)
    hi_b = np.broadcast_to(hi, us.shape)
    held = ((us <= lo_b + 1e-12) & (g > 0)) | ((us >= hi_b - 1e-12) & (g < 0))
    return np.where(held, 0.0, g)


def test_box_ilqg_converges_to_a_kkt_point_from_cold_starts() -> None:
    """From zero inputs at seeded random states the box iLQG reaches a stationary point of
    the box-constrained problem within 60 iterations (held inputs need no regularisation, so
    mu is not inflated by the curvature along them)."""
    model, cost = paper_problem()
    settings = make_settings(CFG.replace(max_iterations=60))
    for e0 in random_states(21, 16):
        res = solve(model, cost, e0, np.zeros((20, 2)), settings, 0.0, 1.0, CFG.u_min, CFG.u_max)
        assert res.success and res.converged, res.message
        pg = _projected_gradient(model, cost, e0, res.inputs, CFG.u_min, CFG.u_max)
        assert np.max(np.abs(pg)) < 1e-3 * max(1.0, abs(res.cost)), (e0, res.message)

"""The general (any n states, m inputs) iLQG passes: against the LQ problem's exact solution, and
the projected-Newton box QP against brute force (tests/test_core_ibvs_kernels.py compares them
with the compiled 3-state passes)."""

import itertools

import numpy as np
import pytest

from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.cost import StageDerivatives, TerminalDerivatives, trajectory_cost
from ibvs_ilqg_ros.core.ilqg import (
    box_qp,
    rollout,
    solve,
)
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.planner import make_cost, make_settings

CFG = ControllerConfig()


class LinearModel:
    """x' = A x + B u of any size (no ``step_scalar``: the vectorised rollout runs)."""

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A, self.B = A, B

    def step(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return e @ self.A.T + u @ self.B.T

    def valid(self, e: np.ndarray) -> bool:
        return bool(np.all(np.isfinite(e)))

    def jacobians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = e.shape[0]
        return np.broadcast_to(self.A, (N, *self.A.shape)).copy(), np.broadcast_to(
            self.B, (N, *self.B.shape)
        ).copy()

    def hessians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, m = self.B.shape
        N = e.shape[0]
        return np.zeros((N, n, n, n)), np.zeros((N, n, m, n))


class Quadratic:
    """l = z'Hz/2 + h'z for z = (x, u), l_N = x'Px/2 + p'x (full matrices, any size)."""

    def __init__(self, n: int, m: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        M = rng.normal(size=(n + m, n + m))
        self.n, self.H = n, M @ M.T + 0.5 * np.eye(n + m)
        self.h = rng.normal(size=n + m)
        Pm = rng.normal(size=(n, n))
        self.P, self.p = Pm @ Pm.T, rng.normal(size=n)

    def _z(self, e, u):
        return np.concatenate((e, u), axis=1)

    def stage_value(self, e, u):
        z = self._z(e, u)
        return 0.5 * np.einsum('ki,ij,kj->k', z, self.H, z) + z @ self.h

    def terminal_value(self, e):
        return float(0.5 * e @ self.P @ e + self.p @ e)

    def stage(self, e, u):
        n, N = self.n, e.shape[0]
        g = self._z(e, u) @ self.H + self.h
        H = np.broadcast_to(self.H, (N, *self.H.shape))
        return StageDerivatives(
            self.stage_value(e, u),
            g[:, :n],
            g[:, n:],
            H[:, :n, :n].copy(),
            H[:, n:, n:].copy(),
            H[:, n:, :n].copy(),
        )

    def terminal(self, e):
        return TerminalDerivatives(self.terminal_value(e), self.P @ e + self.p, self.P.copy())


def _stacked_lq(model: LinearModel, cost: Quadratic, e0: np.ndarray, N: int):
    """J(U) = U'HU/2 + g'U + const of the LQ problem, by stacking the dynamics."""
    A, B = model.A, model.B
    n, m = B.shape
    X0 = np.zeros((N + 1, n))
    S = np.zeros((N + 1, n, N * m))
    X0[0] = e0
    for k in range(N):
        X0[k + 1] = A @ X0[k]
        S[k + 1] = A @ S[k]
        S[k + 1][:, k * m : (k + 1) * m] += B
    H = np.zeros((N * m, N * m))
    g = np.zeros(N * m)
    for k in range(N):
        Z = np.zeros((n + m, N * m))
        Z[:n] = S[k]
        Z[n:, k * m : (k + 1) * m] = np.eye(m)
        z0 = np.concatenate((X0[k], np.zeros(m)))
        H += Z.T @ cost.H @ Z
        g += Z.T @ (cost.H @ z0 + cost.h)
    H += S[N].T @ cost.P @ S[N]
    g += S[N].T @ (cost.P @ X0[N] + cost.p)
    return H, g


@pytest.mark.parametrize(('n', 'm', 'seed'), [(5, 2, 0), (4, 3, 1), (2, 1, 2), (6, 4, 3)])
def test_one_iteration_solves_an_lq_problem_of_any_size(n: int, m: int, seed: int) -> None:
    """The Newton step of iLQG is the stacked QP's exact minimiser, for any n and m."""
    rng = np.random.default_rng(seed)
    model = LinearModel(np.eye(n) + 0.2 * rng.normal(size=(n, n)), 0.5 * rng.normal(size=(n, m)))
    cost = Quadratic(n, m, seed)
    N = 7
    e0 = rng.normal(size=n)
    res = solve(model, cost, e0, np.zeros((N, m)), make_settings(CFG.replace(max_iterations=1)))
    assert res.success and res.accepted == 1
    H, g = _stacked_lq(model, cost, e0, N)
    np.testing.assert_allclose(res.inputs.reshape(-1), -np.linalg.solve(H, g), rtol=1e-8, atol=1e-9)


def _brute_force_box(H, g, lo, hi):
    """The box QP's minimiser by enumerating every active set (small m only)."""
    m = len(g)
    best, arg = np.inf, None
    for assign in itertools.product((None, 'lo', 'hi'), repeat=m):
        x = np.zeros(m)
        free = np.array([a is None for a in assign])
        for i, a in enumerate(assign):
            if a is not None:
                x[i] = lo[i] if a == 'lo' else hi[i]
        if free.any():
            rhs = -(g[free] + H[np.ix_(free, ~free)] @ x[~free])
            x[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        if np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12):
            v = 0.5 * x @ H @ x + g @ x
            if v < best:
                best, arg = v, x
    return arg


@pytest.mark.parametrize('m', [1, 2, 3, 4])
def test_box_qp_matches_brute_force(m: int) -> None:
    rng = np.random.default_rng(20 + m)
    for _ in range(100):
        M = rng.normal(size=(m, m))
        H = M @ M.T + 0.05 * np.eye(m)
        g = rng.normal(size=m) * 3
        lo, hi = -rng.uniform(0, 1, m), rng.uniform(0, 1, m)
        x, free, inv = box_qp(H, g, lo, hi)
        ref = _brute_force_box(H, g, lo, hi)
        np.testing.assert_allclose(x, ref, atol=1e-7)
        assert inv is not None and inv.shape == (free.sum(), free.sum())
        grad = H @ x + g
        assert np.all(np.abs(grad[free]) < 1e-6)


def test_box_qp_needs_positive_curvature_on_the_free_inputs_only() -> None:
    """Negative curvature along an input held on its bound (gradient outwards) is no failure."""
    H = np.array([[-1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [0.0, 0.5, 1.0]])
    g = np.array([1.0, -1.0, 0.5])
    x, free, inv = box_qp(H, g, np.array([0.0, -1, -1]), np.array([1.0, 1, 1]))
    assert inv is not None and not free[0] and x[0] == 0.0
    _, _, bad = box_qp(H, -g, np.array([-1.0, -1, -1]), np.array([1.0, 1, 1]))
    assert bad is None


def test_general_solve_on_an_augmented_ibvs_model_keeps_its_bounds_and_descends() -> None:
    """An n = 5, m = 2 model (last input as state, its rate as decision): the solve of the
    general passes respects the rate box, never increases the cost, and its plan's cost is a
    local minimum along random feasible directions (finite-difference check)."""
    base = ErrorModel(CFG.T, CFG.h, CFG.target)
    base_cost = make_cost(CFG)

    class Augmented:
        def step(self, e, du):
            u = e[..., 3:] + du
            out = np.empty(np.broadcast_shapes(e.shape, (5,)))
            out[..., :3] = base.step(e[..., :3], u)
            out[..., 3:] = u
            return out

        def valid(self, e):
            return base.valid(e[..., :3])

        def jacobians(self, e, du):
            u = e[:, 3:] + du
            fe3, fu3 = base.jacobians(e[:, :3], u)
            N = e.shape[0]
            fe = np.zeros((N, 5, 5))
            fe[:, :3, :3] = fe3
            fe[:, :3, 3:] = fu3
            fe[:, 3:, 3:] = np.eye(2)
            fu = np.zeros((N, 5, 2))
            fu[:, :3] = fu3
            fu[:, 3:] = np.eye(2)
            return fe, fu

        def hessians(self, e, du):
            u = e[:, 3:] + du
            fee3, fue3 = base.hessians(e[:, :3], u)
            N = e.shape[0]
            fee = np.zeros((N, 5, 5, 5))
            fee[:, :3, :3, :3] = fee3
            fee[:, :3, 3:, :3] = fue3
            fee[:, :3, :3, 3:] = np.swapaxes(fue3, 2, 3)
            fue = np.zeros((N, 5, 2, 5))
            fue[:, :3, :, :3] = fue3
            return fee, fue

    class AugCost:
        def stage_value(self, e, du):
            return base_cost.stage_value(e[:, :3], e[:, 3:] + du) + 0.1 * np.sum(du * du, 1)

        def terminal_value(self, e):
            return base_cost.terminal_value(e[:3])

        def stage(self, e, du):
            N = e.shape[0]
            u = e[:, 3:] + du
            s = base_cost.stage(e[:, :3], u)
            le = np.concatenate((s.le, s.lu), axis=1)
            lee = np.zeros((N, 5, 5))
            lee[:, :3, :3] = s.lee
            lee[:, 3:, 3:] = s.luu
            lue = np.concatenate((s.lue, s.luu), axis=2)
            luu = s.luu + 0.2 * np.eye(2)
            return StageDerivatives(self.stage_value(e, du), le, s.lu + 0.2 * du, lee, luu, lue)

        def terminal(self, e):
            t = base_cost.terminal(e[:3])
            lee = np.zeros((5, 5))
            lee[:3, :3] = t.lee
            return TerminalDerivatives(t.value, np.concatenate((t.le, np.zeros(2))), lee)

    model, cost = Augmented(), AugCost()
    e0 = np.array([0.3, -0.1, -0.4, 0.0, 0.0])
    lo, hi = (-0.15, -0.3), (0.15, 0.3)
    settings = make_settings(CFG.replace(max_iterations=200))
    res = solve(model, cost, e0, np.zeros((20, 2)), settings, 0.0, 1.0, lo, hi)
    assert res.success and res.converged
    assert np.all(np.diff(res.costs) < 0.0)
    assert np.all(res.inputs >= np.array(lo) - 1e-12) and np.all(res.inputs <= np.array(hi))
    np.testing.assert_allclose(res.states[1:, 3:], np.cumsum(res.inputs, axis=0), atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = rng.normal(size=res.inputs.shape)
        for eps in (1e-4, -1e-4):
            us = np.clip(res.inputs + eps * d, lo, hi)
            J = trajectory_cost(cost, rollout(model, e0, us), us)
            assert J >= res.cost - 1e-9 * abs(res.cost)

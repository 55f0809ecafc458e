"""The constrained solver (core/constrained.py): linear state constraints on any state rows and
input bounds, satisfied to solver tolerance at a KKT point; determinism and budget of the
robust controller that uses it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from ibvs_ilqg_ros.core import condensed_kernels, constrained
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.constrained import (
    ConstrainedSettings,
    LinearStateConstraints,
    Outcome,
    sensitivities,
    solve_constrained,
)
from ibvs_ilqg_ros.core.cost import StageDerivatives, TerminalDerivatives, trajectory_cost
from ibvs_ilqg_ros.core.ilqg import Termination, rollout
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.planner import make_constrained_settings, make_cost
from ibvs_ilqg_ros.core.visibility import pixel_bound_excess, pixel_constraints

# no wall-time budget: on a loaded machine it would cut solves (budgets: the last test)
ROBUST = ControllerConfig.for_mode('robust', step_time_budget=0.0, step_iterations=0)


class LinearModel:
    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A, self.B = A, B

    def step(self, e, u):
        return e @ self.A.T + u @ self.B.T

    def valid(self, e):
        return bool(np.all(np.isfinite(e)))

    def jacobians(self, e, u):
        N = e.shape[0]
        return (
            np.broadcast_to(self.A, (N, *self.A.shape)).copy(),
            np.broadcast_to(self.B, (N, *self.B.shape)).copy(),
        )

    def hessians(self, e, u):
        n, m = self.B.shape
        return np.zeros((e.shape[0], n, n, n)), np.zeros((e.shape[0], n, m, n))


class Quadratic:
    """Tracking cost ``|x - r|^2_Q + |u|^2_R`` (convex), terminal ``|x - r|^2_P``."""

    def __init__(self, Q, R, P, r):
        self.Q, self.R, self.P, self.r = Q, R, P, r

    def stage_value(self, e, u):
        d = e - self.r
        return np.einsum('ki,ij,kj->k', d, self.Q, d) + np.einsum('ki,ij,kj->k', u, self.R, u)

    def terminal_value(self, e):
        d = e - self.r
        return float(d @ self.P @ d)

    def stage(self, e, u):
        N, n = e.shape
        m = u.shape[1]
        return StageDerivatives(
            self.stage_value(e, u),
            2 * (e - self.r) @ self.Q,
            2 * u @ self.R,
            np.broadcast_to(2 * self.Q, (N, n, n)).copy(),
            np.broadcast_to(2 * self.R, (N, m, m)).copy(),
            np.zeros((N, m, n)),
        )

    def terminal(self, e):
        return TerminalDerivatives(self.terminal_value(e), 2 * (e - self.r) @ self.P, 2 * self.P)


def settings(config: ControllerConfig = ROBUST, **changes) -> ConstrainedSettings:
    return replace(make_constrained_settings(config.replace(al_iterations=30)), **changes)


def kkt_residual(model, cost, cons, e0, us, lo, hi, h=1e-6) -> tuple[float, float]:
    """Stationarity residual of the plan (relative to the gradient's size) and the most negative
    multiplier, with multipliers fitted by least squares on the active rows and bounds.

    The gradient of J(U) by central differences, the constraint Jacobian from the linearised
    model (``sensitivities``).
    """
    N, m = us.shape
    U = us.reshape(-1)

    def J(Uv):
        u = Uv.reshape(N, m)
        return trajectory_cost(cost, rollout(model, e0, u), u)

    g = np.array([(J(U + h * ei) - J(U - h * ei)) / (2 * h) for ei in np.eye(N * m)])
    es = rollout(model, e0, us)
    c = cons.residual(es)
    S = sensitivities(*model.jacobians(es[:-1], us))
    Ck = cons.matrices(N)
    ks, rs = np.nonzero(np.isfinite(c) & (c > -1e-6))
    rows = [np.einsum('i,ij->j', Ck[k, r], S[k]) for k, r in zip(ks, rs, strict=True)]
    # active input bounds: u <= hi as +e_j, u >= lo as -e_j
    lo_f, hi_f = np.broadcast_to(lo, (N, m)).reshape(-1), np.broadcast_to(hi, (N, m)).reshape(-1)
    for j in range(N * m):
        if U[j] >= hi_f[j] - 1e-12:
            rows.append(np.eye(N * m)[j])
        elif U[j] <= lo_f[j] + 1e-12:
            rows.append(-np.eye(N * m)[j])
    if not rows:
        return float(np.linalg.norm(g) / max(1.0, np.linalg.norm(g))), 0.0
    Jc = np.array(rows)
    lam, *_ = np.linalg.lstsq(Jc.T, -g, rcond=None)
    res = g + Jc.T @ lam
    scale = max(1.0, float(np.max(np.abs(g))))
    return float(np.max(np.abs(res)) / scale), float(np.min(lam) / scale)


def test_linear_state_constraints_validate_stack_and_measure() -> None:
    with pytest.raises(ValueError, match='C must be'):
        LinearStateConstraints(np.zeros(3), np.zeros(1))
    a = LinearStateConstraints(np.array([[1.0, 0.0]]), np.array([2.0]))
    b = LinearStateConstraints(np.array([[0.0, -1.0], [0.0, 1.0]]), np.array([1.0, 1.0]))
    ab = LinearStateConstraints.stack(a, b)
    X = np.array([[5.0, 5.0], [3.0, 0.5], [1.0, -2.0]])
    c = ab.residual(X)
    assert np.all(np.isneginf(c[0]))  # step 0 is the current state
    np.testing.assert_allclose(c[1:], [[1.0, -1.5, -0.5], [-1.0, 1.0, -3.0]])
    assert ab.max_excess(X) == pytest.approx(1.0)


def test_pixel_constraints_are_the_visibility_rows_for_any_state_size() -> None:
    bounds, target = ROBUST.image_bounds(), np.array(ROBUST.target)
    rng = np.random.default_rng(0)
    X = np.column_stack((rng.uniform(-1, 1, 9), rng.uniform(0.01, 1, 9), rng.uniform(-2, 2, 9)))
    for n in (3, 5):
        cons = pixel_constraints(bounds, target, n=n)
        e = np.zeros((9, n))
        e[:, :3] = X - target
        e[:, 3:] = rng.normal(size=(9, n - 3))
        assert cons.max_excess(e) == pytest.approx(pixel_bound_excess(X[1:], bounds), abs=1e-9)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_linear_problem_with_state_constraints_reaches_its_kkt_point(seed: int) -> None:
    """A convex problem, n = 4, m = 2, rows on states 0 and 3 and a rate-like input box: the
    plan satisfies every row to 1e-7 and the KKT conditions (so it is the global optimum)."""
    rng = np.random.default_rng(seed)
    T = 0.2
    A = np.eye(4)
    A[0, 1] = A[2, 3] = T
    B = np.zeros((4, 2))
    B[1, 0] = B[3, 1] = T
    model = LinearModel(A, B)
    cost = Quadratic(np.diag([1.0, 0.1, 1.0, 0.1]), 0.05 * np.eye(2), 10 * np.eye(4), np.zeros(4))
    cons = LinearStateConstraints(
        np.array([[-1.0, 0, 0, 0], [0, 0, 0, 1.0], [0, 0, 0, -1.0]]),
        np.array([0.2, 0.6, 0.6]),  # x0 >= -0.2 (overshoot), |x3| <= 0.6
    )
    e0 = np.array([1.5 + rng.uniform(0, 0.5), 0.0, -1.0 - rng.uniform(0, 0.5), 0.0])
    lo, hi = np.array([-2.0, -1.5]), np.array([2.0, 1.5])
    res = solve_constrained(model, cost, e0, np.zeros((25, 2)), settings(), lo, hi, cons)
    assert res.success and res.feasible and res.converged and res.projected
    assert res.max_excess <= 1e-7
    assert np.all(res.inputs >= lo) and np.all(res.inputs <= hi)
    assert np.max(cons.residual(res.states)[1:]) > -1e-6  # the rows matter here
    stat, lam_min = kkt_residual(model, cost, cons, e0, res.inputs, lo, hi)
    assert stat < 1e-4 and lam_min > -1e-4


STARTS = [
    (-0.242198, 0.276881, -0.325766),
    (0.5, 0.1, 0.0),
    (0.45, 0.12, 1.2),
    (-0.5, 0.2, -0.4),
    (0.3, 0.3, 1.8),
]


@pytest.mark.parametrize('start', STARTS)
def test_robust_plans_satisfy_the_pixel_bounds_exactly_at_a_kkt_point(start) -> None:
    cfg = ROBUST
    model = ErrorModel(cfg.T, cfg.h, cfg.target)
    cost = make_cost(cfg)
    cons = pixel_constraints(cfg.image_bounds(), cfg.target)
    e0 = np.asarray(start) - np.asarray(cfg.target)
    e0[2] = math.remainder(e0[2], 2 * math.pi)
    res = solve_constrained(
        model, cost, e0, np.zeros((cfg.N, 2)), settings(), cfg.u_min, cfg.u_max, cons
    )
    assert res.success and res.feasible and res.converged
    px = pixel_bound_excess(res.states[1:] + np.asarray(cfg.target), cfg.image_bounds())
    assert px <= 1e-6
    stat, lam_min = kkt_residual(model, cost, cons, e0, res.inputs, cfg.u_min, cfg.u_max)
    assert stat < 1e-3 and lam_min > -1e-3


@pytest.mark.parametrize('start', STARTS)
def test_the_same_measurement_gives_the_same_command_whatever_was_solved_before(start) -> None:
    """A warm re-solve of a converged plan returns the same first input (1e-6), and so does a
    fresh controller and one that solved other states before."""
    # margin 10 px, fixed: with the deployed 25 px (or a margin growing with the sweep) the
    # first start ends in the flat valley of the terminal cost (feasible, not converged within
    # al_iterations), where a re-solve may move
    cfg = ROBUST.replace(margin=10.0, margin_growth=0.0)
    fresh = MpcController(cfg).solve(start)
    assert fresh.converged and fresh.feasible
    ctl = MpcController(cfg)
    first = ctl.solve(start)
    for _ in range(3):  # timer ticks: the same measurement again, warm from the shifted plan
        again = ctl.solve(start)
        np.testing.assert_allclose(again.u, first.u, atol=1e-6)
    np.testing.assert_allclose(first.u, fresh.u, atol=1e-6)
    other = MpcController(cfg)
    for s in STARTS:
        if s != start:
            other.solve(s)
    other.reset()
    np.testing.assert_allclose(other.solve(start).u, fresh.u, atol=1e-6)


def test_budget_exhaustion_and_overruns_are_reported() -> None:
    start = STARTS[0]
    capped = MpcController(ROBUST.replace(step_iterations=3)).solve(start)
    assert capped.budget_exhausted and capped.iterations <= 3
    assert np.all(np.isfinite(capped.u)) and np.all(np.abs(capped.u) <= 1.0)
    assert not MpcController(ROBUST).solve(start).budget_exhausted
    # a period and a time budget no solve can meet: one iteration, then the best plan so far;
    # every step overruns, counted in a row
    ctl = MpcController(ROBUST.replace(T=1e-7, step_time_budget=1e-7))
    results = [ctl.solve(start) for _ in range(3)]
    assert [r.overruns_in_a_row for r in results] == [1, 2, 3]
    assert all(r.overrun and r.iterations <= 2 for r in results)
    assert all(np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 1.0) for r in results)


def test_the_second_guess_fires_on_a_stall_not_on_a_long_approach() -> None:
    """A plan that ends farther from the target than the feature is now has stalled; one that
    closes in from 12 m away (it cannot reach the target within N steps) has not."""
    stalled = MpcController(ROBUST).solve((-0.2, 0.215, -0.988))
    approach = MpcController(ROBUST).solve((0.1, 0.07, 0.5))
    assert stalled.second_guess and not approach.second_guess
    assert approach.converged and approach.feasible


def test_an_inner_solve_with_no_row_active_runs_on_within_the_step_budget() -> None:
    """With no row near its bound there is no multiplier to update: an inner solve stopped by
    its cap continues without spending outer iterations, until it converges or the step's
    iteration budget ends (one outer iteration and three-iteration inner caps here)."""
    model = ErrorModel(ROBUST.T, ROBUST.h, ROBUST.target)
    cost = make_cost(ROBUST)
    target = np.asarray(ROBUST.target)
    # bounds far outside the image: never active
    cons = pixel_constraints(ROBUST.image_bounds(), target)
    cons = LinearStateConstraints(cons.C, cons.d + 1e4, cons.first)
    e0 = np.array([0.5, 0.1, 0.0]) - target
    s = make_constrained_settings(ROBUST)
    few = s.inner.__class__(**{**s.inner.__dict__, 'max_iterations': 3})
    base = ConstrainedSettings(inner=few, later=few, outer_iterations=1)
    us = np.zeros((ROBUST.N, 2))
    capped = solve_constrained(model, cost, e0, us, base, ROBUST.u_min, ROBUST.u_max, cons)
    assert not capped.converged and capped.iterations == 3
    budget = replace(base, max_iterations=400)
    res = solve_constrained(model, cost, e0, us, budget, ROBUST.u_min, ROBUST.u_max, cons)
    assert res.converged and res.outer == 1
    assert 3 < res.iterations <= 400
    tight = replace(base, max_iterations=4)
    cut = solve_constrained(model, cost, e0, us, tight, ROBUST.u_min, ROBUST.u_max, cons)
    assert cut.iterations == 4 < res.iterations  # the budget, not the carry-on, ends it
    # each ending is a typed outcome, read by the solver without its message text
    assert capped.outcome is Outcome.OUTER_ITERATIONS
    assert capped.ilqg.termination is Termination.MAX_ITERATIONS
    assert res.outcome in (Outcome.CONVERGED, Outcome.POLISHED)
    assert cut.outcome is Outcome.ITERATION_BUDGET and cut.message == 'iteration budget exhausted'
    timed = replace(base, max_iterations=400, max_time_s=0.0)
    late = solve_constrained(model, cost, e0, us, timed, ROBUST.u_min, ROBUST.u_max, cons)
    assert late.outcome is Outcome.TIME_BUDGET and late.budget_exhausted


def test_refused_polishes_back_off_without_changing_the_plan(monkeypatch) -> None:
    """A cold start whose augmented-Lagrangian iterates sit where the Lagrangian is indefinite
    on the active rows (the polish refuses them): backing off the polish attempts gives the
    same plan and first input as attempting at every outer iteration, with fewer attempts."""
    calls = []
    original = constrained.polish

    def counted(*args, **kwargs):
        out = original(*args, **kwargs)
        calls.append(out.ok)
        return out

    monkeypatch.setattr(constrained, 'polish', counted)
    state = np.array([-0.142, 0.263, -0.373])  # a cold state needing ~500 iterations
    runs = {}
    for backoff in (0, constrained.POLISH_BACKOFF_MAX):
        monkeypatch.setattr(constrained, 'POLISH_BACKOFF_MAX', backoff)
        calls.clear()
        res = MpcController(ROBUST).solve(state)
        runs[backoff] = (res, list(calls))
    (every, tried_every), (backed, tried_backed) = runs.values()
    assert every.converged and backed.converged
    assert tried_every.count(False) >= 10  # the polish was refused again and again
    assert len(tried_backed) < len(tried_every) / 2
    np.testing.assert_allclose(backed.u, every.u, atol=1e-6)
    assert backed.cost == pytest.approx(every.cost, rel=1e-9, abs=1e-9)


def robust_plan_at(start):
    """The IBVS model, robust cost and pixel rows with a (not optimal) plan at ``start``."""
    cfg = ROBUST
    model = ErrorModel(cfg.T, cfg.h, cfg.target)
    cost = make_cost(cfg)
    cons = pixel_constraints(cfg.image_bounds(), cfg.target)
    e0 = np.asarray(start) - np.asarray(cfg.target)
    us = np.clip(0.3 * np.sin(np.arange(2 * cfg.N).reshape(cfg.N, 2)), cfg.u_min, cfg.u_max)
    return cfg, model, cost, cons, e0, us


@pytest.mark.parametrize('second_order', [False, True])
def test_compiled_condensed_problem_is_the_numpy_one(second_order: bool) -> None:
    """``condensed_kernels.condensed`` gives the Hessian, gradient and sensitivities of
    ``constrained.condensed`` (the formulas in numpy), multipliers included."""
    cfg, model, cost, cons, e0, us = robust_plan_at(STARTS[0])
    es = rollout(model, e0, us)
    nu = np.random.default_rng(3).uniform(0.0, 2.0, (cfg.N + 1, cons.rows))
    H, g, S = constrained.condensed(model, cost, cons, es, us, nu, second_order)
    Hc, gc, Sc = constrained._condensed_fast(model, cost, cons, es, us, nu, second_order)
    scale = np.max(np.abs(H))
    np.testing.assert_allclose(Hc, H, rtol=1e-10, atol=1e-12 * scale)
    np.testing.assert_allclose(gc, g, rtol=1e-10, atol=1e-12 * np.max(np.abs(g)))
    np.testing.assert_allclose(Sc, S, rtol=1e-12, atol=1e-14)
    Jc = condensed_kernels.row_jacobians(np.ascontiguousarray(cons.matrices(cfg.N)), Sc)
    np.testing.assert_allclose(Jc, np.einsum('ri,kij->krj', cons.C, S), atol=1e-12)


def test_active_set_step_solves_the_kkt_system_of_its_active_set() -> None:
    """On a convex QP with two active rows and no input on a bound, the compiled step is the
    solution of the KKT system (numpy's dense solve); an input pushed over its bound is held
    on it and a row with a negative multiplier is dropped."""
    rng = np.random.default_rng(5)
    nv, N1, r = 8, 3, 2
    A = rng.normal(size=(nv, nv))
    H = A @ A.T + nv * np.eye(nv)
    J_all = rng.normal(size=(N1, r, nv))
    rows = np.zeros((N1, r), dtype=bool)
    rows[1, 0] = rows[2, 1] = True
    Ja = np.stack((J_all[1, 0], J_all[2, 1]))
    # the KKT point chosen first: step dU*, multipliers nu* > 0
    dU_star, nu_star = rng.normal(size=nv), np.array([0.7, 1.3])
    g = -(H @ dU_star + Ja.T @ nu_star)
    c = rng.normal(scale=0.1, size=(N1, r))
    c[1, 0], c[2, 1] = -Ja @ dU_star
    U = np.zeros(nv)
    lo, hi = -10.0 * np.ones(nv), 10.0 * np.ones(nv)
    trial = rows.copy()
    status, dU, nu = condensed_kernels.active_set_step(H, g, J_all, c, trial, U, lo, hi, 1e3)
    assert status == condensed_kernels.SETTLED
    np.testing.assert_allclose(dU, dU_star, atol=1e-9)
    np.testing.assert_allclose([nu[1, 0], nu[2, 1]], nu_star, atol=1e-9)
    assert np.array_equal(trial, rows)
    assert not np.any(nu[~trial])
    # the same point with a negative multiplier asked of the second row: the row is dropped
    g2 = -(H @ dU_star + Ja.T @ np.array([0.7, -1.3]))
    trial = rows.copy()
    status, dU1, nu1 = condensed_kernels.active_set_step(H, g2, J_all, c, trial, U, lo, hi, 1e3)
    assert status == condensed_kernels.SETTLED and trial[1, 0] and not trial[2, 1]
    assert nu1[1, 0] >= 0.0 and abs(Ja[0] @ dU1 + c[1, 0]) < 1e-9
    # a bound the free step would cross: the input ends on it
    j = int(np.argmax(np.abs(dU_star)))
    lo2, hi2 = lo.copy(), hi.copy()
    lim = 0.5 * abs(dU_star[j])
    lo2[j], hi2[j] = -lim, lim
    status, dU2, _ = condensed_kernels.active_set_step(
        H, g, J_all, c, rows.copy(), U, lo2, hi2, 1e3
    )
    assert status == condensed_kernels.SETTLED
    assert np.all(U + dU2 >= lo2 - 1e-12) and np.all(U + dU2 <= hi2 + 1e-12)
    # a non-convex Hessian is reported, not stepped on
    status, _, _ = condensed_kernels.active_set_step(-H, g, J_all, c, rows.copy(), U, lo, hi, 1.0)
    assert status == condensed_kernels.NOT_CONVEX

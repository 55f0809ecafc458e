"""The plan model with the last input as state (core/rate_plan.py): derivatives and limits."""

from __future__ import annotations

import numpy as np
import pytest

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.planner import make_cost
from ibvs_ilqg_ros.core.rate_plan import (
    VELOCITY_ROW_SCALE,
    RateCost,
    RateModel,
    RateMpc,
    velocity_constraints,
)

CFG = ControllerConfig.for_mode('robust', a_max=1.0, alpha_max=2.0)


def _model() -> RateModel:
    return RateModel(ErrorModel(CFG.T, CFG.h, CFG.target))


def _fd(f, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_rate_model_jacobians_match_finite_differences():
    m = _model()
    z = np.array([0.2, -0.1, 0.3, 0.4, -0.5])
    du = np.array([0.1, -0.2])
    fz, fd = m.jacobians(z[None], du[None])
    np.testing.assert_allclose(fz[0], _fd(lambda q: m.step(q, du), z), atol=1e-7)
    np.testing.assert_allclose(fd[0], _fd(lambda q: m.step(z, q), du), atol=1e-7)
    fzz, fdz = m.hessians(z[None], du[None])
    jac = lambda q: m.jacobians(q[None], du[None])[0][0]  # noqa: E731
    np.testing.assert_allclose(fzz[0], _fd(jac, z), atol=1e-6)


def test_rate_cost_gradients_match_finite_differences():
    m = _model()
    c = RateCost(make_cost(CFG), m)
    z = np.array([[0.2, -0.1, 0.3, 0.4, -0.5]])
    du = np.array([[0.1, -0.2]])
    d = c.stage(z, du)
    np.testing.assert_allclose(
        d.le[0], _fd(lambda q: c.stage_value(q[None], du), z[0])[0], atol=1e-6
    )
    np.testing.assert_allclose(
        d.lu[0], _fd(lambda q: c.stage_value(z, q[None]), du[0])[0], atol=1e-6
    )


def test_the_velocity_bounds_are_rows_on_the_velocity_columns():
    rows = velocity_constraints(CFG.u_min, CFG.u_max)
    z = np.array([[0, 0, 0, 0, 0], [0.3, 0.2, 0.1, 1.05, -0.9], [0, 0, 0, 0.5, -1.2]], float)
    excess = rows.residual(z)[1:] / VELOCITY_ROW_SCALE  # m/s, rad/s beyond u_max, u_min
    np.testing.assert_allclose(excess[0], [0.05, -1.9, -2.05, -0.1], atol=1e-12)
    np.testing.assert_allclose(excess[1], [-0.5, -2.2, -1.5, 0.2], atol=1e-12)
    assert np.all(rows.C[:, :3] == 0.0)  # the error columns are the pixel rows' concern


def test_plans_keep_the_velocity_bounds_from_a_velocity_near_them():
    mpc = RateMpc(CFG)
    u_prev = np.array([0.95, -0.2])  # the plan from the paper's start runs at v = u_max
    res = mpc.solve(np.array(cl.PAPER_START), u_prev)
    assert res.success and res.feasible
    assert np.all(res.inputs >= np.array(CFG.u_min) - 1e-8)
    assert np.all(res.inputs <= np.array(CFG.u_max) + 1e-8)
    assert res.pixel_bound_excess <= CFG.feasibility_tol_px
    assert np.max(res.inputs[:, 0]) >= CFG.u_max[0] - 1e-6, 'the velocity row is active'


def test_plans_respect_the_acceleration_limits_from_the_applied_velocity():
    mpc = RateMpc(CFG)
    u_prev = np.array([0.2, -0.4])
    res = mpc.solve(np.array(cl.PAPER_START), u_prev)
    assert res.success
    u = np.vstack((u_prev, res.inputs))
    steps = np.abs(np.diff(u, axis=0))
    assert np.all(steps[:, 0] <= CFG.a_max * CFG.T + 1e-9)
    assert np.all(steps[:, 1] <= CFG.alpha_max * CFG.T + 1e-9)
    assert np.all(np.abs(res.inputs) <= 1.0 + 1e-8)  # velocity rows to feasibility_tol_px
    np.testing.assert_allclose(res.u, res.inputs[0])


def test_a_failed_solve_is_retried_from_braking():
    """Holding (0.98, -0.98) from the paper's start loses the feature (y <= 0 in the rollout):
    the retry from braking to a stop still gives a plan, reachable from the applied velocity."""
    u_prev = np.array([0.98, -0.98])
    res = RateMpc(CFG).solve(np.array(cl.PAPER_START), u_prev)
    assert res.success
    assert abs(res.u[0] - u_prev[0]) <= CFG.a_max * CFG.T + 1e-9
    assert abs(res.u[1] - u_prev[1]) <= CFG.alpha_max * CFG.T + 1e-9


def test_the_second_guess_turns_a_rocking_plan_round():
    """A close start 88 deg off, the feature 160 px right of the target and the base moving
    forward (a state of the rocking of docs/robust_mode.md under 0.5 / 1.0 limits): the warm-free
    plan brakes and heads back to the border; the IBVS rollout within the limits finds a plan of
    less than half its cost that keeps every row, reachable from the applied velocity."""
    cfg = ControllerConfig.for_mode('robust', a_max=0.5, alpha_max=1.0, step_time_budget=0.0)
    start, u_prev = np.array([-0.224, 0.157, -0.748]), np.array([0.38, 0.11])
    single = RateMpc(cfg.replace(second_guess=False)).solve(start, u_prev)
    double = RateMpc(cfg).solve(start, u_prev)
    assert single.success and double.success and single.feasible and double.feasible
    assert double.second_guess and not single.second_guess
    assert double.cost < 0.5 * single.cost
    steps = np.abs(np.diff(np.vstack((u_prev, double.inputs)), axis=0))
    assert np.all(steps <= np.array([cfg.a_max, cfg.alpha_max]) * cfg.T + 1e-9)


def test_rate_plans_keep_the_heading_branch_past_180_degrees():
    """Past the wrap the heading error stays on the previous solve's side (heading_branch)."""
    target = np.array(CFG.target)
    near = target + np.array([0.0, 0.0, np.radians(179.0)]) - np.array([0.0, 0.1, 0.0])
    past = near + np.array([0.0, 0.0, np.radians(3.0)])  # 182 deg: wrapped, -178
    mpc = RateMpc(CFG)
    mpc.solve(near, np.zeros(2))
    kept = mpc.solve(past, np.zeros(2))
    assert np.degrees(kept.states[0, 2] - target[2]) == pytest.approx(182.0)
    mpc.reset()
    assert np.degrees(mpc.solve(past, np.zeros(2)).states[0, 2] - target[2]) == pytest.approx(
        -178.0
    )
    off = RateMpc(CFG.replace(heading_hysteresis_deg=0.0))
    off.solve(near, np.zeros(2))
    assert np.degrees(off.solve(past, np.zeros(2)).states[0, 2] - target[2]) == pytest.approx(
        -178.0
    )


def test_a_first_rate_solve_near_180_degrees_tries_both_branches():
    start = np.array([-0.5473, 0.04371, -2.16822])  # hard start 11 of seed 7: 169 deg off
    cfg = ControllerConfig.for_mode('robust', a_max=0.5, alpha_max=1.0, step_time_budget=0.0)
    both = RateMpc(cfg).solve(start, np.zeros(2))
    wrapped = RateMpc(cfg.replace(heading_hysteresis_deg=0.0)).solve(start, np.zeros(2))
    assert both.success and both.feasible and wrapped.success
    off = np.degrees(both.states[0, 2] - cfg.target[2])
    assert off == pytest.approx(360.0 - 169.23, abs=0.1)
    assert both.cost < wrapped.cost

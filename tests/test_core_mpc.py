"""The receding-horizon controller: contract, warm start, errors and the paper's closed loop."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.planner import heading_branch

START = np.array([0.5, 0.1, 0.0])
FEATURE = np.zeros(2)
FX = 542.5  # |fx| = |fy| of the paper's camera, to express errors in pixels


def closed_loop(config: ControllerConfig, steps: int) -> tuple[np.ndarray, list]:
    """The paper's scenario with the exact unicycle as the plant (docs/spec.md §6)."""
    ctl = MpcController(config)
    pose = pose_from_paper_state(START, FEATURE, config.h)
    state = START.copy()
    results = []
    for _ in range(steps):
        r = ctl.solve(state)
        results.append(r)
        pose = integrate_unicycle(pose, float(r.u[0]), float(r.u[1]), config.T)
        state = paper_state(pose, FEATURE, config.h)
    return state, results


def test_result_contract() -> None:
    c = ControllerConfig()
    r = MpcController(c).solve(START)
    assert r.success and r.u.shape == (2,) and np.all(np.isfinite(r.u))
    assert r.states.shape == (c.N + 1, 3) and r.inputs.shape == (c.N, 2)
    np.testing.assert_allclose(r.states[0], START)
    assert np.all(np.abs(r.u) <= 1.0) and r.input_bound_excess == 0.0
    np.testing.assert_allclose(r.u, r.inputs[0])
    assert r.iterations >= 1 and math.isfinite(r.cost) and r.solve_time_s > 0.0


def test_predicted_states_follow_the_model() -> None:
    c = ControllerConfig()
    r = MpcController(c).solve(START)
    x, y = r.states[:-1, 0], r.states[:-1, 1]
    v, w = r.inputs[:, 0], r.inputs[:, 1]
    np.testing.assert_allclose(r.states[1:, 0], x + c.T * (x * y * v / c.h - (1 + x * x) * w))
    np.testing.assert_allclose(r.states[1:, 2], r.states[:-1, 2] + c.T * w)


def test_heading_error_is_wrapped() -> None:
    ctl = MpcController()
    e = ctl.error([0.0, 0.35, math.pi / 4 + 2 * math.pi + 0.1])
    assert e[2] == pytest.approx(0.1)


def test_heading_branch_keeps_the_side_of_the_previous_solve() -> None:
    deg = math.radians
    assert heading_branch(deg(-178.0), deg(179.0), 30.0) == pytest.approx(deg(182.0))
    assert heading_branch(deg(178.0), deg(-179.0), 30.0) == pytest.approx(deg(-182.0))
    assert heading_branch(deg(-145.0), deg(209.0), 30.0) == pytest.approx(deg(-145.0))  # 215
    assert heading_branch(deg(-178.0), deg(179.0), 0.0) == pytest.approx(deg(-178.0))  # off
    assert heading_branch(deg(-178.0), None, 30.0) == pytest.approx(deg(-178.0))
    assert heading_branch(deg(10.0), deg(20.0), 30.0) == pytest.approx(deg(10.0))


def test_robust_plans_keep_the_heading_branch_past_180_degrees() -> None:
    """Dithering across 180 deg off used to turn each plan the other way round: the robust
    plan keeps the previous solve's side (up to 180 + heading_hysteresis_deg), paper wraps."""
    cfg = ControllerConfig.for_mode('robust')
    target = np.array(cfg.target)
    near = target + np.array([0.0, -0.1, math.radians(179.0)])
    past = near + np.array([0.0, 0.0, math.radians(3.0)])  # 182 deg off: wrapped, -178
    ctl = MpcController(cfg)
    first = ctl.solve(near)
    kept = ctl.solve(past)
    assert math.degrees(first.states[0, 2] - target[2]) == pytest.approx(179.0)
    assert math.degrees(kept.states[0, 2] - target[2]) == pytest.approx(182.0)
    ctl.reset()
    assert math.degrees(ctl.solve(past).states[0, 2] - target[2]) == pytest.approx(-178.0)
    paper = MpcController(ControllerConfig.for_mode('paper'))
    paper.solve(near)
    assert math.degrees(paper.solve(past).states[0, 2] - target[2]) == pytest.approx(-178.0)


@pytest.mark.parametrize(
    'state',
    [
        (0.1, 0.0, 0.0),
        (0.1, -0.3, 0.0),
        (math.nan, 0.2, 0.0),
        (0.0, 0.2, math.inf),
        (0.1, 0.2),
        'abc',
    ],
)
def test_invalid_state_raises(state: object) -> None:
    with pytest.raises(ValueError):
        MpcController().solve(state)


def test_warm_start_reduces_iterations() -> None:
    totals = {}
    for warm in (True, False):
        _, results = closed_loop(ControllerConfig(warm_start=warm, max_iterations=100), 40)
        totals[warm] = sum(r.iterations for r in results)
    assert totals[True] < 0.8 * totals[False]


def test_reset_forgets_the_warm_start() -> None:
    ctl = MpcController(ControllerConfig(max_iterations=100))
    first = ctl.solve(START)
    warm = ctl.solve(first.states[1])  # the predicted next state: the shifted plan fits
    ctl.reset()
    cold = ctl.solve(first.states[1])
    assert warm.iterations < cold.iterations
    ctl.reset()
    again = ctl.solve(START)
    assert again.iterations == first.iterations
    np.testing.assert_allclose(again.inputs, first.inputs)


def test_set_config_takes_effect_at_the_next_solve() -> None:
    ctl = MpcController()
    ctl.solve(START)
    ctl.set_config(ControllerConfig(N=7, u_max=(0.3, 0.3)))
    assert ctl.config.N == 7
    r = ctl.solve(START)
    assert r.inputs.shape == (7, 2) and np.all(r.inputs <= 0.3 + 1e-12)
    with pytest.raises(ValueError):
        ctl.set_config({'N': 3})


def test_box_n20_reaches_the_target_like_the_exact_optimum() -> None:
    """The box solver at N = 20: within 1 deg and 5 px, every applied |u| <= 1."""
    c = ControllerConfig()
    state, results = closed_loop(c, 200)
    e = state - np.array(c.target)
    assert abs(math.degrees(e[2])) < 1.0
    assert abs(e[0]) * FX < 5.0 and abs(e[1]) * FX < 5.0
    assert all(np.all(np.abs(r.u) <= 1.0) and r.success for r in results)
    assert max(r.input_bound_excess for r in results) == 0.0


def test_short_horizon_stalls_and_quadratic_cost_keeps_a_static_error() -> None:
    """The paper's Table 1 / Fig. 5 pattern: N = 10 stalls, the quadratic cost stalls."""
    for config in (ControllerConfig(N=10), ControllerConfig(cost='quadratic')):
        state, results = closed_loop(config, 150)
        e = state - np.array(config.target)
        assert abs(math.degrees(e[2])) > 5.0
        assert np.hypot(e[0], e[1]) * FX > 50.0
        # stalled: the last steps barely move
        assert np.max(np.abs(np.array([r.u for r in results[-20:]]))) < 0.02


def test_dual_scheme_reports_its_input_bound_excess_and_clamps() -> None:
    c = ControllerConfig(constraints='dual')
    _, results = closed_loop(c, 30)
    assert all(np.all(np.abs(r.u) <= 1.0) for r in results)
    worst = max(results, key=lambda r: r.input_bound_excess)
    assert worst.input_bound_excess > 0.0  # the paper's scheme lets the plan exceed the bounds
    excess = np.max(np.abs(worst.u_unclamped)) - 1.0
    assert excess <= worst.input_bound_excess + 1e-12


@pytest.mark.parametrize('constraints', ['box', 'dual'])
def test_solver_stops_early_at_the_target(constraints: str) -> None:
    """max_iterations and L1 * L2 are upper bounds: at the optimum one pass detects it."""
    c = ControllerConfig(constraints=constraints)
    r = MpcController(c).solve(c.target)
    assert r.success and r.converged
    assert r.iterations <= 2
    np.testing.assert_allclose(r.u, 0.0, atol=1e-9)

"""Robust mode: the pixel bounds inside iLQG, the mode switch, infeasibility reports."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core import visibility as vis
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.mpc import MpcController


def test_presets_and_mode_validation():
    paper = ControllerConfig.for_mode('paper')
    robust = ControllerConfig.for_mode('robust')
    assert paper.mode == 'paper' and paper.constraints == 'dual' and paper.WN == 2.0
    assert robust.mode == 'robust' and robust.constraints == 'box' and robust.WN > 100.0
    assert ControllerConfig.for_mode('robust', N=30).N == 30
    assert ControllerConfig.for_mode('robust', mode='paper').mode == 'paper'  # bounds off
    with pytest.raises(ValueError, match='mode'):
        ControllerConfig.for_mode('fast')
    with pytest.raises(ValueError, match='mode'):
        ControllerConfig(mode='fast')
    with pytest.raises(ValueError, match='constraints'):
        ControllerConfig.for_mode('robust', constraints='dual')
    with pytest.raises(ValueError, match='margin'):
        ControllerConfig(margin=-1.0)
    with pytest.raises(ValueError, match='fx'):
        ControllerConfig(fx=0.0)
    with pytest.raises(ValueError, match='al_iterations'):
        ControllerConfig(al_iterations=0)
    b = ControllerConfig(fx=500.0, fy=510.0, cx=300.0, cy=200.0, margin=12.0).image_bounds()
    assert (b.fx, b.fy, b.cx, b.cy, b.margin) == (500.0, 510.0, 300.0, 200.0, 12.0)


@pytest.mark.slow
def test_robust_keeps_the_feature_in_view_where_the_unconstrained_plan_leaves_it():
    """The same cost without the bounds drives the feature out of the image from this start."""
    robust = ControllerConfig.for_mode('robust')
    unconstrained = robust.replace(mode='paper')  # identical but for the visibility bounds
    bounds = robust.image_bounds()
    start = (0.115, 0.203, 1.041)  # start 8 of evaluate_controller.py's seed 0
    free = cl.run(MpcController(unconstrained), start, cl.LoopConfig(time_limit_s=20))
    kept = cl.run(MpcController(robust), start, cl.LoopConfig(time_limit_s=20))
    assert not free.in_view_all
    assert max(vis.pixel_bound_excess(r.state, bounds) for r in free.records) > 20.0  # px beyond
    assert kept.in_view_all and kept.success
    assert kept.final_error_px < 1.0 and kept.final_error_deg < 0.3
    # the plant moves in exact arcs, the plan in Euler steps: a pixel or two into the margin
    assert max(vis.pixel_bound_excess(r.state, bounds) for r in kept.records) < 5.0


def test_mode_switch_at_run_time():
    ctl = MpcController(ControllerConfig.for_mode('paper'))
    state = np.array([-0.45, 0.2, 0.3])  # px = 564: close to the right edge (630 px)
    r_paper = ctl.solve(state)
    ctl.set_config(ControllerConfig.for_mode('robust'))
    assert ctl.config.mode == 'robust'
    r_robust = ctl.solve(state)
    assert r_paper.success and r_robust.success
    assert math.isfinite(r_paper.pixel_bound_excess)  # reported in both modes
    assert r_robust.feasible and r_robust.pixel_bound_excess <= ctl.config.al_tol_px
    assert r_robust.inputs.shape == (ctl.config.N, 2)


def test_infeasible_bounds_are_reported():
    """Far outside the image no bounded input brings the feature back in one step."""
    cfg = ControllerConfig.for_mode('robust')
    state = np.array([-1.3, 0.2, 0.0])  # px = 1025, the bound is 630
    res = MpcController(cfg).solve(state)
    assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 1.0)
    assert not res.feasible
    assert res.pixel_bound_excess > cfg.al_tol_px


def test_second_guess_beats_a_stalled_local_solve():
    """A start whose plan from rest stalls 300 px from the target: the IBVS rollout guess wins."""
    start = np.array([-0.2, 0.215, -0.988])  # start 6 of evaluate_controller.py's seed 0
    # no wall-time budget (it would cut the second guess on a loaded machine)
    cfg = ControllerConfig.for_mode('robust', step_time_budget=0.0)
    single = MpcController(cfg.replace(second_guess=False)).solve(start)
    double = MpcController(cfg).solve(start)
    assert single.success and double.success and single.feasible and double.feasible
    assert double.cost < 0.8 * single.cost
    assert np.all(np.abs(double.inputs) <= 1.0 + 1e-12)


def test_step_iteration_cap():
    start = np.array([-0.2, 0.215, -0.988])
    free = MpcController(ControllerConfig.for_mode('robust')).solve(start)
    capped = MpcController(ControllerConfig.for_mode('robust', step_iterations=8)).solve(start)
    assert free.iterations > 8
    assert capped.success and 1 <= capped.iterations <= 8
    with pytest.raises(ValueError, match='step_iterations'):
        ControllerConfig(step_iterations=-1)


def test_bounds_without_zero_solve_in_robust_mode():
    """A forward-only robot (u_min v > 0) in robust mode: the second guess (the classic IBVS
    law, which needs 0 within the bounds) is skipped instead of raising."""
    cfg = ControllerConfig.for_mode('robust', u_min=(0.05, -1.0), stall_px=0.0)
    res = MpcController(cfg).solve(np.array(cl.PAPER_START))
    assert np.all(np.isfinite(res.u))
    assert 0.05 <= res.u[0] <= 1.0 and -1.0 <= res.u[1] <= 1.0


def test_a_plan_from_inside_the_margin_band_is_feasible_and_says_where_it_is():
    """The feature 5 px inside the 25 px margin band: the rows start where it is
    (visibility.tube_offsets), so the plan that satisfies them is feasible, and its excess over
    the margin is reported (below the margin: still inside the image)."""
    cfg = ControllerConfig.for_mode('robust', step_time_budget=0.0)
    px = cfg.width - cfg.margin + 5.0
    state = np.array([(px - cfg.cx) / cfg.fx, 0.2, 0.3])
    res = MpcController(cfg).solve(state)
    assert res.success and res.converged and res.feasible
    assert 0.0 < res.pixel_bound_excess < cfg.margin

"""core/step_report.py: a policy step's diagnostics level, message, fields and warnings."""

from __future__ import annotations

import math

import numpy as np

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.planner import MpcResult
from ibvs_ilqg_ros.core.policy import PolicyStep, StepStatus
from ibvs_ilqg_ros.core.step_report import OVERRUNS_ERROR, Level, StepReporter

CONFIG = ControllerConfig.for_mode('robust')
CAMERA = paper_scenario.CAMERA
COUNTERS = {'sync_misses': 0, 'superseded_features': 2, 'repeated_features': 1}


def result(**changes) -> MpcResult:
    N = CONFIG.N
    fields = dict(
        u=np.array([0.2, 0.1]), u_unclamped=np.array([0.2, 0.1]), states=np.zeros((N + 1, 3)),
        inputs=np.zeros((N, 2)), cost=1.5, iterations=4, regularization=0.0,
        input_bound_excess=0.0, converged=True, success=True, solve_time_s=0.001, message='ok',
        pixel_bound_excess=-3.0,
    )  # fmt: skip
    fields.update(changes)
    return MpcResult(**fields)


def step(status=StepStatus.CONTROL, res=None, **changes) -> PolicyStep:
    e = np.array([0.01, -0.02, 0.1])
    fields = dict(
        u=np.array([0.2, 0.1]), status=status, stamp=1.0, measured=e, estimate=e,
        plan_start=e, error=e, error_px=12.1, error_deg=5.7, at_goal=False, result=res,
        solve_ms=2.5, failure=None, depth=3.0, depth_bound=6.0,
    )  # fmt: skip
    fields.update(changes)
    return PolicyStep(**fields)


def report(s: PolicyStep, reporter: StepReporter | None = None):
    reporter = reporter or StepReporter()
    return reporter.report(s, CONFIG, CAMERA, (300.0, 200.0), (0.04, 0.07), 'robust', COUNTERS)


def test_a_solved_step_reports_its_plan_and_the_nodes_counters():
    r = report(step(res=result()))
    assert (r.level, r.message, r.warnings) == (Level.OK, 'controlling', [])
    assert r.info['iterations'] == '4' and r.info['superseded_features'] == '2'
    assert r.error == (2.5, 1.5, 4) and r.path is not None
    assert np.allclose(r.error_px, CAMERA.pixel_offset(0.01, -0.02))
    assert report(step(res=result(), repeated=True)).path is None  # drawn once


def test_an_infeasible_plan_and_overruns_are_warned_and_counted():
    reporter = StepReporter()
    r = report(step(res=result(feasible=False, pixel_bound_excess=40.0)), reporter)
    assert (r.level, r.message) == (Level.WARN, 'controlling, plan infeasible')
    assert r.warnings[0][0] == 'infeasible' and 'leaves the image by 15.00 px' in r.warnings[0][1]
    assert reporter.infeasible_plans == 1 and r.info['infeasible_plans'] == '1'
    r = report(step(res=result(overrun=True, overruns_in_a_row=OVERRUNS_ERROR, overruns=5)))
    assert (r.level, r.message) == (Level.ERROR, 'controlling, steps overrun the period')
    assert r.info['overruns'] == '5'
    r = report(step(res=result(overrun=True, overruns_in_a_row=1)))
    assert (r.level, r.message) == (Level.WARN, 'controlling, step overran the period')


def test_fallbacks_divergence_goal_and_a_bad_measurement_map_to_their_levels():
    r = report(step(StepStatus.FALLBACK_PLAN, failure='solve failed: x'))
    assert (r.level, r.message) == (Level.WARN, 'fallback to the previous plan')
    assert r.warnings == [('fallback', 'solve failed: x; applying the previous plan')]
    r = report(step(StepStatus.DIVERGED, failure='too deep'))
    assert (r.level, r.message) == (Level.ERROR, 'diverged, stopped: too deep')
    r = report(step(StepStatus.AT_GOAL, at_goal=True))
    assert (r.level, r.message, r.error) == (Level.OK, 'goal reached, holding', (0.0, -1.0, 0))
    bad = step(StepStatus.BAD_MEASUREMENT, error=None, error_px=math.nan, error_deg=math.nan)
    r = report(bad)
    assert r.level == Level.WARN and r.message.startswith('bad feature (300, 200)')
    assert r.error is None  # nothing on the error topic

"""The deployed control policy (core/policy.py) and what the base does (core/actuation.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.actuation import Actuation
from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvsResult
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.feature_filter import FEATURE
from ibvs_ilqg_ros.core.policy import (
    AT_GOAL,
    CONTROL,
    DIVERGED,
    FALLBACK_PLAN,
    FALLBACK_ZERO,
    ControlPolicy,
    PolicySettings,
)
from ibvs_ilqg_ros.core.supervisor import GoalTolerance

ROBUST = ControllerConfig.for_mode('robust')


class Scripted:
    """A controller that returns a fixed plan and counts its solves; ``fail`` makes it fail."""

    def __init__(self, N: int = 5) -> None:
        self.calls, self.fail, self.N = 0, False, N
        self.states: list[np.ndarray] = []

    def reset(self) -> None:
        pass

    def solve(self, state, u_prev=None):
        self.calls += 1
        self.states.append(np.array(state))
        inputs = np.array([[0.1 * (k + 1), -0.05 * k] for k in range(self.N)])
        u = inputs[0]
        return ClassicIbvsResult(u, u, np.zeros(2), 0.0, not self.fail, 'x', inputs=inputs)


def test_actuation_delays_commands_and_limits_the_acceleration():
    act = Actuation(delay=0.3, a_max=1.0, alpha_max=0.0)
    act.send(0.0, np.array([1.0, 0.5]))
    np.testing.assert_array_equal(act.command_at(0.29), [0.0, 0.0])
    np.testing.assert_array_equal(act.command_at(0.3), [1.0, 0.5])
    pose = pose_from_paper_state(np.array([0.0, 0.2, 0.0]), FEATURE, 1.0)
    end, applied = act.move(pose, np.zeros(2), 0.0, 0.6, step=0.15)
    # nothing for 0.3 s, then v ramps by a_max * 0.15 per period, w jumps (unlimited)
    np.testing.assert_allclose(applied, [0.3, 0.5])
    ref = pose
    for v in (0.15, 0.3):
        ref = integrate_unicycle(ref, v, 0.5, 0.15)
    np.testing.assert_allclose([end.X, end.Z, end.theta], [ref.X, ref.Z, ref.theta], atol=1e-12)


def test_one_solve_per_measurement_and_the_same_command_again():
    ctl = Scripted()
    pol = ControlPolicy(ROBUST, PolicySettings(), ctl)
    a = pol.step(np.array([0.1, 0.2, 0.0]), stamp=1.0)
    b = pol.step(np.array([0.1, 0.2, 0.0]), stamp=1.0, now=1.4)
    assert ctl.calls == 1 and b.repeated and a.status == b.status == CONTROL
    np.testing.assert_array_equal(a.u, b.u)
    pol.step(np.array([0.1, 0.2, 0.0]), stamp=1.15)
    assert ctl.calls == 2


def test_a_failed_solve_replays_the_previous_plan_by_stamp_then_zero():
    ctl = Scripted(N=3)
    # the measurements stand still under the commands: no base to identify
    pol = ControlPolicy(ROBUST, PolicySettings(identify_base=False), ctl)
    pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.0)
    ctl.fail = True
    out = pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.30)  # two periods later: input 2
    assert out.status == FALLBACK_PLAN
    np.testing.assert_allclose(out.u, [0.3, -0.1])
    out = pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.45)  # beyond the 3-step plan
    assert out.status == FALLBACK_ZERO and not np.any(out.u)


def test_the_plan_starts_where_the_robot_is_when_the_command_acts():
    cfg = ROBUST.replace(actuation_delay=0.15)
    ctl = Scripted()
    pol = ControlPolicy(cfg, PolicySettings(), ctl)
    s0 = np.array([0.1, 0.2, 0.3])
    out = pol.step(s0, stamp=0.0)
    np.testing.assert_allclose(ctl.states[0], s0)  # nothing sent yet: the robot stands
    pose = pose_from_paper_state(s0, FEATURE, 1.0)  # the robot did not move in the delay
    s1 = paper_state(pose, FEATURE, 1.0)
    pol.step(s1, stamp=0.15, now=0.17)  # 20 ms image age
    # the first command acts from 0.15 on; the new one from 0.32: 0.17 s of the first
    ref = integrate_unicycle(pose, float(out.u[0]), float(out.u[1]), 0.17)
    np.testing.assert_allclose(ctl.states[1], paper_state(ref, FEATURE, 1.0), atol=1e-12)


def test_a_run_beyond_the_depth_bound_stops_for_good():
    pol = ControlPolicy(ROBUST, PolicySettings(), Scripted())
    assert pol.step(np.array([0.0, 0.25, 0.0]), stamp=0.0).status == CONTROL  # 4 m
    assert pol.depth_bound() == pytest.approx(7.0)  # max(4 + 3, 4 x 1.5)
    assert pol.divergence_depth() == pytest.approx(8.5)
    out = pol.step(np.array([0.0, 1.0 / 8.6, 0.0]), stamp=0.15)
    assert out.status == DIVERGED and not np.any(out.u)
    assert pol.step(np.array([0.0, 0.25, 0.0]), stamp=0.3).status == DIVERGED, 'latched'
    pol.reset(keep_divergence=True)
    assert pol.step(np.array([0.0, 0.25, 0.0]), stamp=0.45).status == DIVERGED
    pol.reset()
    assert pol.step(np.array([0.0, 0.25, 0.0]), stamp=0.6).status == CONTROL


def test_the_depth_bound_reaches_the_mpc_as_y_min():
    pol = ControlPolicy(ROBUST)
    pol.step(np.array([0.0, 0.1, 0.0]), stamp=0.0)  # 10 m: bound 15 m
    assert pol.controller.shaping.y_min == pytest.approx(1.0 / 15.0)
    # on the live problem: the pixel rows' depth row, not a new configuration
    assert pol.controller._bounds.y_min == pytest.approx(1.0 / 15.0)
    assert pol.controller.config.y_min == ROBUST.y_min


def test_goal_hold_and_the_closed_loop_run_the_same_policy():
    goal = GoalTolerance(px=0.5, deg=0.15, resume_px=0.9, resume_deg=0.28)
    pol = ControlPolicy(ROBUST, PolicySettings(goal=goal), Scripted())
    assert pol.step(np.array(cl.PAPER_TARGET), stamp=0.0).status == AT_GOAL
    r = cl.run(pol, cl.PAPER_START, cl.LoopConfig(time_limit_s=0.6))
    assert [x.status for x in r.records] == [CONTROL] * 4


def test_a_reset_forgets_the_goal_the_last_approach_reached():
    """A new approach (``reset``, as each run of the evaluation and the node after a hold)
    starts controlling at once: the goal latch of the last approach does not hold it for
    ``resume_steps`` steps (the evaluation's runs would depend on the run before)."""
    goal = GoalTolerance(px=0.5, deg=0.15, resume_px=0.9, resume_deg=0.28, resume_steps=5)
    pol = ControlPolicy(ROBUST, PolicySettings(goal=goal), Scripted())
    assert pol.step(np.array(cl.PAPER_TARGET), stamp=0.0).status == AT_GOAL
    r = cl.run(pol, cl.PAPER_START, cl.LoopConfig(time_limit_s=0.6))
    assert [x.status for x in r.records] == [CONTROL] * 4


@pytest.mark.parametrize('delay_steps', [1, 2])
def test_with_a_known_delay_the_prediction_is_exact(delay_steps):
    """The ROS-free plant with the delay the controller is told: the plan start equals the
    true state when the command acts."""
    cfg = ROBUST.replace(actuation_delay=delay_steps * 0.15)
    pol = ControlPolicy(cfg, PolicySettings(filter_gain=(0.3, 0.3, 0.3)), Scripted())
    seen: list = []
    r = cl.run(pol, cl.PAPER_START, cl.LoopConfig(time_limit_s=1.5, delay_steps=delay_steps))
    for rec in r.records:
        seen.append(rec.state)
    starts = pol.controller.states
    for k in range(len(seen) - delay_steps):
        np.testing.assert_allclose(starts[k][:2], seen[k + delay_steps][:2], atol=1e-9)
        assert math.isclose(starts[k][2], seen[k + delay_steps][2], abs_tol=1e-9)


def test_a_plan_that_leaves_the_image_gives_way_to_the_previous_plan():
    ctl = Scripted(N=4)
    # the measurements stand still under the commands: no base to identify
    pol = ControlPolicy(ROBUST, PolicySettings(identify_base=False), ctl)
    first = pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.0)
    assert first.status == CONTROL
    real = ctl.solve

    def leaving(*args):
        res = real(*args)
        res.pixel_bound_excess, res.u = ROBUST.margin + 40.0, np.array([-1.0, 1.0])
        return res

    ctl.solve = leaving
    out = pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.15)
    assert out.status == FALLBACK_PLAN and 'leaves the image' in out.failure
    np.testing.assert_allclose(out.u, [0.2, -0.05])  # input 1 of the first plan


def test_heading_weight_fades_with_depth_beyond_heading_fade_times_the_target_depth():
    """Full weight within heading_fade x the target depth, (k Z* / Z)^2 beyond; 0 turns it
    off; the MPC's W1 carries the faded heading weight."""
    cfg = ControllerConfig.for_mode('robust').replace(heading_fade=2.0)
    policy = ControlPolicy(cfg)
    y_t = cfg.target[1]  # depth Z* = h / y*
    assert policy.heading_weight(np.array([0.0, y_t, 0.0])) == 1.0
    assert policy.heading_weight(np.array([0.0, y_t / 2.0, 0.0])) == 1.0  # Z = 2 Z*
    assert policy.heading_weight(np.array([0.0, y_t / 4.0, 0.0])) == pytest.approx(0.25)
    assert policy.heading_weight(np.array([0.0, y_t / 20.0, 0.0])) == pytest.approx(0.01)
    off = ControlPolicy(cfg.replace(heading_fade=0.0))
    assert off.heading_weight(np.array([0.0, y_t / 10.0, 0.0])) == 1.0
    # a far measurement: the plan solves with the faded weight, the base config keeps its own
    far = np.array([0.0, y_t / 4.0, cfg.target[2]])
    policy.step(far, 0.0, 0.0)
    assert policy.controller.shaping.heading_weight == pytest.approx(0.25)
    assert policy.controller._cost.W1[2] == pytest.approx(0.25 * cfg.W1[2])
    assert policy.config.W1 == cfg.W1 == policy.controller.config.W1


def test_a_far_start_180_degrees_off_takes_the_cheaper_way_round():
    """Hard start 11 of seed 7 (23 m, feature at the right border, 169 deg off): on the wrapped
    heading branch the plan reversed 4 s before turning (centring the feature turns the heading
    past 180 deg, which that branch counts as farther); the first solve tries both branches and
    the cheaper one approaches at once."""
    start = np.array([-0.5473, 0.04371, -2.16822])
    cfg = ControllerConfig.for_mode('robust', step_time_budget=0.0)
    both = ControlPolicy(cfg).step(start, 0.0)
    wrapped = ControlPolicy(cfg.replace(heading_hysteresis_deg=0.0)).step(start, 0.0)
    assert both.result.success and both.result.feasible and wrapped.result.success
    off = math.degrees(both.result.states[0, 2] - cfg.target[2])
    assert off == pytest.approx(360.0 - 169.23, abs=0.1)  # the other way round
    assert both.result.cost < wrapped.result.cost
    assert both.u[0] > 0.5 and wrapped.u[0] < -0.5  # forward, not backing away


def test_a_missing_frame_plans_from_the_estimate_moved_by_the_commands_then_zero():
    """``step(None, ...)``: the estimate moved by what was sent, planned as from a
    measurement, for ``dead_reckoning_time`` after the last measurement, then zero."""
    from ibvs_ilqg_ros.core.policy import DEAD_RECKONING, NO_MEASUREMENT

    ctl = Scripted()
    settings = PolicySettings(dead_reckoning_time=0.35, identify_base=False)
    pol = ControlPolicy(ROBUST, settings, ctl)
    s0 = np.array([0.1, 0.2, 0.3])
    first = pol.step(s0, stamp=0.0)
    out = pol.step(None, stamp=0.15)
    assert out.status == DEAD_RECKONING and out.measured is None and ctl.calls == 2
    pose = integrate_unicycle(pose_from_paper_state(s0, FEATURE, 1.0), *first.u, 0.15)
    np.testing.assert_allclose(out.estimate, paper_state(pose, FEATURE, 1.0), atol=1e-12)
    np.testing.assert_allclose(ctl.states[1], out.estimate, atol=1e-12)  # no delay: plan there
    np.testing.assert_allclose(out.u, [0.1, 0.0])  # the plan's first input, as ever
    assert pol.step(None, stamp=0.30).status == DEAD_RECKONING  # 0.30 s <= 0.35 s
    late = pol.step(None, stamp=0.45)  # 0.45 s since the last measurement: zero
    assert late.status == NO_MEASUREMENT and not np.any(late.u) and ctl.calls == 3
    # a measurement again: fused with the estimate moved on, control as before
    back = pol.step(np.asarray(paper_state(pose, FEATURE, 1.0)), stamp=0.6)
    assert back.status == CONTROL and ctl.calls == 4


def test_a_missing_frame_before_any_measurement_is_a_zero():
    from ibvs_ilqg_ros.core.policy import NO_MEASUREMENT

    pol = ControlPolicy(ROBUST, PolicySettings(), Scripted())
    out = pol.step(None, stamp=0.0)
    assert out.status == NO_MEASUREMENT and not np.any(out.u)


def test_a_missing_frame_at_the_goal_keeps_the_robot_parked():
    goal = GoalTolerance(px=5.0, deg=5.0, resume_px=6.0, resume_deg=6.0)
    ctl = Scripted()
    pol = ControlPolicy(ROBUST, PolicySettings(goal=goal), ctl)
    target = np.array(ROBUST.target)
    assert pol.step(target, stamp=0.0).status == AT_GOAL
    out = pol.step(None, stamp=0.15)
    assert out.status == AT_GOAL and not np.any(out.u) and ctl.calls == 0


def test_identified_gains_divide_the_command_and_scale_the_prediction():
    """A base that turns at 0.8 x the command: once identified the policy commands w / 0.8
    for the planned w, and predicts the turn the base makes."""
    cfg = ROBUST
    ctl = Scripted()
    u = np.array([0.1, 0.3])
    ctl.solve = lambda state, u_prev=None: ClassicIbvsResult(  # type: ignore[method-assign]
        u, u, np.zeros(2), 0.0, True, 'x', inputs=np.tile(u, (5, 1))
    )
    pol = ControlPolicy(cfg, PolicySettings(), ctl)
    pose = pose_from_paper_state(np.array([0.0, 0.3, 0.0]), FEATURE, 1.0)
    out = None
    for k in range(12):
        s = paper_state(pose, FEATURE, 1.0)
        out = pol.step(s, stamp=0.15 * k)
        pose = integrate_unicycle(pose, float(out.u[0]), 0.8 * float(out.u[1]), 0.15)
    assert out is not None and out.base is not None
    assert out.base.angular_used == pytest.approx(0.8, abs=2e-3)
    assert out.base.linear_used == pytest.approx(1.0, abs=0.01)
    planned = ctl.solve(np.zeros(3)).u  # what the scripted plan asks the base to execute
    np.testing.assert_allclose(out.u[1], planned[1] / out.base.angular_used, atol=1e-12)
    gain = float(pol.diagnostics()['base_angular_gain'].split()[0])
    assert gain == pytest.approx(0.8, abs=2e-3)


def test_a_feature_at_or_above_the_horizon_is_taken_at_the_farthest_depth():
    """A camera pitched down sees a far feature above its principal row (y <= 0 for the level
    model): within horizon_band it is taken at y_min and planned towards; beyond, refused."""
    ctl = Scripted()
    pol = ControlPolicy(ROBUST, PolicySettings(horizon_band=0.1), ctl)
    out = pol.step(np.array([0.05, -0.05, 0.0]), stamp=0.0)
    assert out.status == CONTROL and out.measured[1] == ROBUST.y_min
    assert ctl.states[0][1] == pytest.approx(ROBUST.y_min)
    bad = pol.step(np.array([0.05, -0.2, 0.0]), stamp=0.15)
    assert bad.status == 'bad measurement' and not np.any(bad.u)
    off = ControlPolicy(ROBUST, PolicySettings(), Scripted())  # the default: refused
    assert off.step(np.array([0.05, -0.05, 0.0]), stamp=0.0).status == 'bad measurement'


def test_the_step_report_carries_the_base_and_reports_steps_without_a_feature():
    from ibvs_ilqg_ros.common.paper_scenario import CAMERA as PAPER_CAMERA
    from ibvs_ilqg_ros.core.step_report import Level, StepReporter

    pol = ControlPolicy(ROBUST, PolicySettings(dead_reckoning_time=0.2), Scripted())
    rep = StepReporter()

    def report(step):
        return rep.report(step, ROBUST, PAPER_CAMERA, (0.0, 0.0), (0.0, 0.0), 'robust', {})

    first = report(pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.0))
    assert first.level == Level.OK and 'base_angular_gain' in first.info
    assert first.info['camera_pitch_used_deg'] == '0.00'
    reckoned = report(pol.step(None, stamp=0.15))
    assert reckoned.level == Level.WARN and 'dead reckoning' in reckoned.message
    assert 'base_delay_s' in reckoned.info
    none = report(pol.step(None, stamp=0.3))  # 0.3 s > 0.2 s since the last feature
    assert none.level == Level.WARN and 'sent zero' in none.message


def test_a_frame_that_comes_after_its_late_step_is_fused_not_repeated():
    """The node steps without a frame that is late; when that frame comes after all, its
    measurement is fused and solved for, not answered as a repeat of the late step."""
    from ibvs_ilqg_ros.core.policy import DEAD_RECKONING

    ctl = Scripted()
    pol = ControlPolicy(ROBUST, PolicySettings(identify_base=False), ctl)
    pol.step(np.array([0.1, 0.2, 0.0]), stamp=0.0)
    late = pol.step(None, 0.15, 0.225)
    assert late.status == DEAD_RECKONING and late.measured is None
    came = pol.step(np.array([0.1, 0.2, 0.0]), 0.15, 0.24)
    assert not came.repeated and came.measured is not None and ctl.calls == 3
    again = pol.step(np.array([0.1, 0.2, 0.0]), 0.15, 0.3)
    assert again.repeated and ctl.calls == 3  # the measured step, answered once

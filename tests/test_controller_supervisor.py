"""The controller node's ROS-free decisions: stale input, goal hysteresis, fallback, plan path."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import Pose, integrate_unicycle, odom_pose
from ibvs_ilqg_ros.core import supervisor as sv
from ibvs_ilqg_ros.core.plan_path import arc, plan_poses

U_MIN, U_MAX = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def problem(now, feature_time, odom_time, camera=True):
    return sv.input_problem(now, feature_time, odom_time, camera, 0.5, 0.3)


def test_input_problem_names_the_first_missing_or_stale_input():
    assert problem(10.0, 9.9, 9.9) is None
    assert problem(10.0, 9.9, 9.9, camera=False) == sv.NO_CAMERA_INFO
    assert problem(10.0, None, 9.9) == sv.NO_FEATURE
    assert problem(10.0, 9.4, 9.9) == sv.STALE_FEATURE
    assert problem(10.0, 9.9, None) == sv.NO_ODOM
    assert problem(10.0, 9.9, 9.6) == sv.STALE_ODOM  # odom timeout 0.3 < feature timeout
    assert problem(10.0, 9.55, 9.75) is None  # just inside both timeouts
    assert problem(1.0, 5.0, 5.0) is None  # clock went back (restarted sim): not stale forever


def test_hold_latch_sends_one_zero_per_hold():
    latch = sv.HoldLatch()
    assert not latch.release()
    assert latch.enter(sv.STALE_FEATURE)
    assert not latch.enter(sv.STALE_FEATURE)
    assert not latch.enter(sv.STALE_ODOM)  # another reason, same hold
    assert latch.reason == sv.STALE_ODOM
    assert latch.release()
    assert not latch.release()
    assert latch.enter(sv.STALE_ODOM)


def test_goal_latch_hysteresis():
    latch = sv.GoalLatch(sv.GoalTolerance(px=0.5, deg=0.15, resume_px=3.0, resume_deg=1.0))
    assert not latch.update(1.0, 0.1)  # pixel error too large
    assert not latch.update(0.4, 0.2)  # heading error too large
    assert latch.update(0.4, 0.1)
    assert latch.update(2.9, 0.9)  # inside the resume band: stays at the goal
    assert not latch.update(3.1, 0.0)  # beyond resume_px
    assert not latch.update(2.0, 0.1)  # not back below the goal tolerance yet
    assert latch.update(0.1, 0.0)
    assert not latch.update(0.0, 1.5)  # beyond resume_deg


def test_goal_tolerance_refuses_inconsistent_values():
    with pytest.raises(ValueError, match='resume'):
        sv.GoalTolerance(px=2.0, deg=0.1, resume_px=1.0, resume_deg=1.0)
    with pytest.raises(ValueError, match='deg'):
        sv.GoalTolerance(px=1.0, deg=float('nan'), resume_px=1.0, resume_deg=1.0)
    with pytest.raises(ValueError, match='px'):
        sv.GoalTolerance(px=-1.0)


def test_fallback_uses_the_plan_input_for_the_elapsed_time():
    fb = sv.PlanFallback()
    assert fb.next_input(0.0, U_MIN, U_MAX) is None  # no plan yet
    plan = np.column_stack((np.arange(5) * 0.1, -np.arange(5) * 0.1))
    fb.store(plan, time=10.0, T=0.15)
    np.testing.assert_allclose(fb.next_input(10.0, U_MIN, U_MAX), plan[1])  # input 0 was sent
    np.testing.assert_allclose(fb.next_input(10.15, U_MIN, U_MAX), plan[1])
    np.testing.assert_allclose(fb.next_input(10.31, U_MIN, U_MAX), plan[2])
    np.testing.assert_allclose(fb.next_input(10.6, U_MIN, U_MAX), plan[4])
    assert fb.next_input(10.75, U_MIN, U_MAX) is None  # past the horizon: nothing valid
    fb.clear()
    assert fb.next_input(10.0, U_MIN, U_MAX) is None


def test_fallback_clamps_and_refuses_non_finite_plans():
    fb = sv.PlanFallback()
    fb.store(np.array([[0.0, 0.0], [3.0, -2.0], [0.0, 0.0]]), time=0.0, T=0.1)
    np.testing.assert_allclose(fb.next_input(0.0, U_MIN, U_MAX), [1.0, -1.0])
    fb.store(np.array([[0.0, 0.0], [np.nan, 0.0]]), time=0.0, T=0.1)
    assert fb.next_input(0.0, U_MIN, U_MAX) is None


def test_safe_command():
    np.testing.assert_allclose(sv.safe_command(np.array([2.0, -0.5]), U_MIN, U_MAX), [1.0, -0.5])
    assert sv.safe_command(np.array([np.inf, 0.0]), U_MIN, U_MAX) is None
    assert sv.safe_command(np.array([np.nan, 0.0]), U_MIN, U_MAX) is None
    assert sv.safe_command(np.zeros(3), U_MIN, U_MAX) is None


@pytest.mark.parametrize('v, w', [(0.5, 0.0), (0.4, 0.8), (-0.3, -1.0), (0.0, 0.5), (0.7, 1e-12)])
def test_plan_path_arcs_match_the_simulator_world(v, w):
    """The odom-frame arcs equal geometry.integrate_unicycle seen through geometry.odom_pose."""
    origin = Pose(1.0, -2.0, 0.0)
    pose = Pose(0.3, -1.5, 0.4)
    inputs = np.array([[v, w]] * 6)
    poses = plan_poses(*odom_pose(pose, origin), inputs, 0.15)
    for k in range(len(inputs)):
        pose = integrate_unicycle(pose, v, w, 0.15)
        x, y, yaw = odom_pose(pose, origin)
        np.testing.assert_allclose(poses[k + 1, :2], (x, y), atol=1e-12)
        assert math.isclose(math.remainder(poses[k + 1, 2] - yaw, 2 * math.pi), 0.0, abs_tol=1e-12)


def test_plan_path_signs():
    """Paper w > 0 turns clockwise seen from above: yaw decreases, the path bends to the right."""
    x, y, yaw = arc(0.0, 0.0, 0.0, 1.0, 0.0, 1.0)
    assert (x, y, yaw) == (1.0, 0.0, 0.0)
    poses = plan_poses(0.0, 0.0, 0.0, np.array([[0.5, 0.5]] * 4), 0.2)
    assert np.all(np.diff(poses[:, 2]) < 0.0)
    assert np.all(poses[1:, 1] < 0.0)
    assert poses.shape == (5, 3)


def test_wall_timeouts_count_from_the_later_of_arrival_and_answer():
    from ibvs_ilqg_ros.core.supervisor import (
        WALL_STALE_FEATURE,
        WALL_STALE_ODOM,
        wall_input_problem,
    )

    # fresh: both arrived 0.1 s ago
    assert wall_input_problem(10.0, 9.9, 9.9, 9.95, 0.5, 0.5) is None
    # a slow solve (answered just now, feature 2 s old): in lock-step nothing could come since
    assert wall_input_problem(10.0, 8.0, 8.0, 9.9, 0.5, 0.5) is None
    # nothing since the answer for longer than the timeout: a stopped /clock is a lost input
    assert wall_input_problem(10.0, 9.0, 9.0, 9.4, 0.5, 0.5) == WALL_STALE_FEATURE
    assert wall_input_problem(10.0, 9.9, 9.0, 9.4, 0.5, 0.5) == WALL_STALE_ODOM


def test_wall_ages_start_at_the_clocks_last_advance_and_at_a_resume():
    """In lock-step the clock moves once per answered step: a slow image after an advance is
    no lost input; a clock that stops is, a timeout after its last advance; a node that was
    itself suspended gives its inputs a full timeout from its resume."""
    from ibvs_ilqg_ros.core.supervisor import WALL_STALE_FEATURE, WallAges, wall_input_problem

    ages = WallAges(gap_s=0.75)
    answered = 10.0
    # checks every 0.125 s; the simulator stepped (clock 1 -> 2) at 10.05 s after the answer
    assert ages.update(1, 10.0) == 10.0
    assert ages.update(2, 10.05) == 10.05
    # the image of that step comes late (perception on a loaded machine): 0.6 s after the
    # answer, but only 0.55 s after the advance... and 0.45 s at the check of 10.5 s
    since = ages.update(2, 10.5)
    assert wall_input_problem(10.5, 9.9, 9.9, answered, 0.5, 0.5, since) is None
    # the clock never advances again (the simulator died): stale a timeout after the advance
    for t in (10.625, 10.75):
        since = ages.update(2, t)
    assert since == 10.05
    assert wall_input_problem(10.75, 9.9, 9.9, answered, 0.5, 0.5, since) == WALL_STALE_FEATURE
    # without a simulated clock the node clock always advances: the wall check never fires
    # (the node-clock ages are wall time already)
    live = WallAges(gap_s=0.75)
    assert wall_input_problem(20.0, 9.0, 9.0, 9.0, 0.5, 0.5, live.update(123, 20.0)) is None
    # the node itself was suspended 5 s (run_demo freezes the controller while it stops the
    # others): the inputs get a timeout from the resume, not the frozen time as their age
    frozen = WallAges(gap_s=0.75)
    frozen.update(7, 30.0)
    since = frozen.update(7, 35.0)
    assert since == 35.0
    assert wall_input_problem(35.1, 29.9, 29.9, 29.95, 0.5, 0.5, since) is None
    since = frozen.update(7, 35.125)
    assert wall_input_problem(35.6, 29.9, 29.9, 29.95, 0.5, 0.5, since) == WALL_STALE_FEATURE


def test_goal_latch_parks_a_hovering_robot_and_resumes_only_on_a_lasting_error():
    tol = sv.GoalTolerance(
        px=0.5, deg=0.15, resume_px=0.9, resume_deg=0.28, settle_px=0.8, settle_deg=0.25,
        settle_steps=3, resume_steps=2,
    )  # fmt: skip
    latch = sv.GoalLatch(tol)
    assert not latch.update(0.7, 0.2)  # inside the settle band: 1 step
    assert not latch.update(0.6, 0.2)
    assert not latch.update(0.85, 0.2)  # left the settle band: count restarts
    assert not latch.update(0.7, 0.2)
    assert not latch.update(0.7, 0.2)
    assert latch.update(0.7, 0.2), 'hovering inside the settle band for 3 steps: parked'
    assert latch.update(0.95, 0.2), 'one step beyond resume: still parked (noise)'
    assert latch.update(0.6, 0.2)
    assert latch.update(0.95, 0.2)
    assert not latch.update(0.6, 0.29), 'two steps in a row beyond resume: re-approach'
    with pytest.raises(ValueError, match='settle'):
        sv.GoalTolerance(resume_px=0.9, settle_px=1.0, settle_steps=2)

"""core/input_decision.py: a cycle's verdict on its inputs, without a node."""

from __future__ import annotations

import numpy as np
import pytest

from ibvs_ilqg_ros.core.controller_params import DEFAULTS
from ibvs_ilqg_ros.core.input_decision import (
    Answer,
    FeatureSample,
    HoldState,
    InputFaults,
    OdomSample,
    Verdict,
    decide,
    late_frame,
)
from ibvs_ilqg_ros.core.supervisor import NO_CAMERA_INFO, STALE_FEATURE, WALL_STALE_ODOM

S = 1_000_000_000  # ns per s


def inputs(t: float = 10.0, wall: float = 100.0):
    f = FeatureSample(int(t * S), t, 300.0, 200.0, wall)
    o = OdomSample(int(t * S), t, 0.0, 0.0, 0.0, 'odom', wall)
    return f, o


def test_fresh_inputs_are_controlled_and_a_watchdog_tick_does_nothing():
    f, o = inputs()
    assert decide(True, f, o, True, DEFAULTS, 10.05, 100.05, 100.0).verdict == Verdict.FRESH
    assert decide(False, f, o, True, DEFAULTS, 10.05, 100.05, 100.0).verdict == Verdict.IDLE


def test_missing_or_stale_inputs_hold_or_wait():
    f, o = inputs()
    d = decide(True, f, o, False, DEFAULTS, 10.05, 100.05, 100.0)
    assert (d.verdict, d.reason) == (Verdict.STALE, NO_CAMERA_INFO)
    d = decide(False, None, None, True, DEFAULTS, 10.0, 100.0, -np.inf)
    assert d.verdict == Verdict.WAITING  # nothing commanded yet: a WARN only
    d = decide(True, f, o, True, DEFAULTS, 11.0, 101.0, 100.0)  # 1 s on the node clock
    assert (d.verdict, d.reason) == (Verdict.STALE, STALE_FEATURE)
    # the node clock stopped (a killed simulator): wall time tells, odometry from before the
    # image is stale
    f, _ = inputs(wall=100.9)
    old = OdomSample(int(9.9 * S), 9.9, 0.0, 0.0, 0.0, 'odom', 99.0)
    d = decide(True, f, old, True, DEFAULTS, 10.0, 101.0, 99.0)
    assert (d.verdict, d.reason) == (Verdict.STALE, WALL_STALE_ODOM)


def test_a_lost_feature_is_held_by_the_late_frames_cycle_not_by_the_watchdog():
    """With missing frames stepped (frame_late > 0) the watchdog leaves a feature lost on the
    node clock to the late frame's cycle, whose zero answers a lock-step simulator: two zeros
    for one missing frame answered the next image out of turn (runs varied with the timing)."""
    f, o = inputs()
    late = decide(True, f, o, True, DEFAULTS, 10.6, 100.6, 100.45)  # a late frame's cycle
    assert (late.verdict, late.reason) == (Verdict.STALE, STALE_FEATURE)
    watchdog = decide(False, f, o, True, DEFAULTS, 10.6, 100.6, 100.45)
    assert (watchdog.verdict, watchdog.reason) == (Verdict.IDLE, STALE_FEATURE)
    for changes, answered in (({'frame_late': 0.0}, 100.45), ({'trigger': 'timer'}, 100.45),
                              ({}, -np.inf)):  # fmt: skip
        d = decide(False, f, o, True, {**DEFAULTS, **changes}, 10.6, 100.6, answered)
        assert (d.verdict, d.reason) == (Verdict.STALE, STALE_FEATURE), changes
    # a stopped clock is still the watchdog's to catch (wall time)
    d = decide(False, f, o, True, DEFAULTS, 10.0, 101.0, 100.0)
    assert d.verdict == Verdict.STALE and 'wall time' in d.reason


def test_a_refused_input_wins_and_the_answered_feature_again_is_a_repeat():
    f, o = inputs()
    d = decide(True, f, o, True, DEFAULTS, 10.0, 100.0, 100.0, fault=('odometry', 'tilted'))
    assert (d.verdict, d.reason) == (Verdict.REFUSED, 'refused odometry: tilted')
    last = Answer(f, np.array([0.1, 0.0]))
    assert decide(True, f, o, True, DEFAULTS, 10.0, 100.0, 100.0, last_answer=last).verdict == (
        Verdict.REPEATED
    )
    moved = FeatureSample(f.stamp_ns, f.arrival, 301.0, 200.0, f.wall)
    assert decide(True, moved, o, True, DEFAULTS, 10.0, 100.0, 100.0, last_answer=last).verdict == (
        Verdict.FRESH
    )


def test_faults_are_reported_in_a_fixed_order_and_a_hold_zeroes_once_per_reason():
    faults = InputFaults()
    faults.set('odometry', 'tilted')
    faults.set('camera_info', 'zero focal length')
    assert faults.first() == ('camera_info', 'zero focal length') and faults.refused == 2
    assert faults.set('camera_info', None) and faults.first() == ('odometry', 'tilted')
    hold = HoldState()
    assert hold.enter('stale', 'stale', answer_each=False) == (True, True)
    assert hold.enter('stale', 'stale', answer_each=False) == (False, False)
    assert hold.enter('stale', 'stale', answer_each=True) == (False, True)  # lock-step
    assert hold.enter('refused', 'refused', answer_each=False) == (False, True)
    assert hold.release() and not hold.release()


@pytest.mark.parametrize('late', [0.5, 1.0])
def test_a_frame_is_late_once_a_share_of_the_period_past_its_time_each_frame_once(late):
    T = 0.15
    assert late_frame(10.0, None, 10.0 + T + late * T - 0.01, T, late) is None
    first = late_frame(10.0, None, 10.0 + T + late * T, T, late)
    assert first == pytest.approx(10.0 + T)
    assert late_frame(10.0, first, 10.0 + T + late * T + 0.01, T, late) is None
    second = late_frame(10.0, first, 10.0 + 2 * T + late * T, T, late)
    assert second == pytest.approx(10.0 + 2 * T)
    # a new feature starts the count afresh; 0 turns it off
    assert late_frame(10.5, second, 10.5 + T, T, late) is None
    assert late_frame(10.0, None, 20.0, T, 0.0) is None

"""The robot base's safety layer: NaN/inf ignored, limits clamped, watchdog stops."""

import math

import pytest

from ibvs_sim_ros.core.robot import CommandFilter, Limits, Verdict, clamp_to_limits, rate_limit


def test_clamp_to_limits():
    lim = Limits(1.0, 0.5)
    assert clamp_to_limits(0.3, -0.2, lim) == (0.3, -0.2, False)
    assert clamp_to_limits(2.0, -3.0, lim) == (1.0, -0.5, True)
    assert clamp_to_limits(-2.0, 0.5, lim) == (-1.0, 0.5, True)


def test_rate_limit_zero_means_unlimited():
    assert rate_limit(1.0, 1.0, 0.0, 0.0, Limits(), 0.1) == (1.0, 1.0)
    assert rate_limit(1.0, -1.0, 0.0, 0.0, Limits(a_max=1.0, alpha_max=2.0), 0.1) == (
        pytest.approx(0.1),
        pytest.approx(-0.2),
    )


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_command_is_ignored(bad):
    f = CommandFilter(Limits(), timeout=0.5)
    assert f.receive(0.4, 0.2, now=0.0) is Verdict.ACCEPTED
    assert f.receive(bad, 0.0, now=0.1) is Verdict.REJECTED
    assert f.receive(0.0, bad, now=0.1) is Verdict.REJECTED
    assert f.command(0.2) == (0.4, 0.2)  # the last valid command, stamped at 0.0


def test_out_of_limit_command_is_clamped():
    f = CommandFilter(Limits(1.0, 1.0), timeout=0.5)
    assert f.receive(3.0, -2.0, now=0.0) is Verdict.CLAMPED
    assert f.command(0.0) == (1.0, -1.0)
    f.limits = Limits(0.5, 0.5)  # limits lowered at run time apply to the held command
    assert f.command(0.1) == (0.5, -0.5)


def test_watchdog_stops_after_timeout():
    f = CommandFilter(Limits(), timeout=0.5)
    assert f.command(0.0) == (0.0, 0.0) and not f.timed_out(100.0)  # nothing received yet
    f.receive(0.8, -0.3, now=1.0)
    assert f.command(1.5) == (0.8, -0.3) and not f.timed_out(1.5)
    assert f.command(1.51) == (0.0, 0.0) and f.timed_out(1.51)
    f.receive(0.1, 0.0, now=2.0)
    assert f.command(2.2) == (0.1, 0.0)


def test_limits_refuse_bad_values():
    with pytest.raises(ValueError, match='v_max'):
        Limits(v_max=-1.0)
    with pytest.raises(ValueError, match='a_max'):
        Limits(a_max=math.nan)

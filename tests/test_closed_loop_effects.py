"""The plant effects of the ROS-free loop (core/closed_loop.py) a controller is not told of."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import pose_from_paper_state
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvsResult
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.feature_filter import FEATURE
from ibvs_ilqg_ros.core.policy import DEAD_RECKONING, ControlPolicy, PolicySettings
from ibvs_ilqg_ros.core.visibility import pixels


class Constant:
    """A law that always asks for the same input (the loop's plant is what is tested)."""

    def __init__(self, u) -> None:
        self.u = np.asarray(u, dtype=float)

    def reset(self) -> None:
        pass

    def solve(self, state, u_prev=None):
        u = self.u.copy()
        return ClassicIbvsResult(u, u, np.zeros(2), 0.0, True, 'x', inputs=np.tile(u, (20, 1)))


def policy(u) -> ControlPolicy:
    return ControlPolicy(ControllerConfig(), PolicySettings(identify_base=False), Constant(u))


@pytest.mark.parametrize(('gv', 'gw'), [(1.0, 0.85), (0.8, 1.2)])
def test_the_base_executes_its_gains_times_the_command(gv, gw):
    loop = cl.LoopConfig(time_limit_s=0.9, linear_gain=gv, angular_gain=gw)
    r = cl.run(policy((0.2, 0.1)), (0.0, 0.1, 0.0), loop)
    dtheta = r.records[-1].state[2] - r.records[0].state[2]
    # 6 records: 5 periods of motion between the first and the last
    assert dtheta == pytest.approx(gw * 0.1 * 0.15 * (len(r.records) - 1), rel=1e-9)
    p0, p1 = (pose_from_paper_state(r.records[i].state, FEATURE, 1.0) for i in (0, -1))
    chord = math.hypot(p1.X - p0.X, p1.Z - p0.Z)  # of an arc turning 0.09 rad at most
    assert chord == pytest.approx(gv * 0.2 * 0.15 * (len(r.records) - 1), rel=1e-3)


def test_frames_drop_at_the_rate_and_in_one_burst():
    drops = cl.frame_drops(cl.LoopConfig(drop_rate=0.2, seed=3), 4000)
    assert not drops[0] and drops.mean() == pytest.approx(0.2, abs=0.02)
    burst = cl.frame_drops(cl.LoopConfig(drop_burst=5, seed=3), 400)
    (idx,) = np.nonzero(burst)
    assert len(idx) == 5 and np.all(np.diff(idx) == 1) and 5 <= idx[0] <= 60


def test_a_dropped_frame_is_a_step_without_a_measurement():
    r = cl.run(policy((0.1, 0.0)), (0.0, 0.1, 0.0), cl.LoopConfig(time_limit_s=15, drop_burst=3))
    statuses = [rec.status for rec in r.records]
    assert statuses.count(DEAD_RECKONING) == 3


def test_a_pitched_camera_and_an_offset_principal_point_move_the_pixel():
    s = np.array([0.1, 0.3, 0.0])
    level = cl.LoopConfig()
    np.testing.assert_allclose(cl.camera_pixels(s, level), pixels(s, level.bounds))
    off = cl.camera_pixels(s, cl.LoopConfig(principal_offset_px=(10.0, -8.0)))
    np.testing.assert_allclose(np.subtract(off, pixels(s, level.bounds)), (10.0, -8.0))
    # pitched down by phi: the ray at angle atan(y) below the axis appears atan(y) - phi below
    phi = 5.0
    px, py = cl.camera_pixels(s, cl.LoopConfig(camera_pitch_deg=phi))
    b = level.bounds
    yn = (py - b.cy) / b.fy
    assert (
        math.degrees(math.atan(yn))
        == pytest.approx(math.degrees(math.atan(0.3)) - phi, abs=0.05 * abs(s[0]) + 1e-6)
        or abs(yn - math.tan(math.atan(0.3) - math.radians(phi))) < 0.02
    )


def test_period_jitter_moves_the_stamps_within_its_bound():
    seen: list[float] = []

    class Spy(ControlPolicy):
        def step(self, z, stamp, now=None):
            seen.append(stamp)
            return super().step(z, stamp, now)

    pol = Spy(ControllerConfig(), PolicySettings(identify_base=False), Constant((0.0, 0.0)))
    cl.run(pol, (0.0, 0.1, 0.0), cl.LoopConfig(time_limit_s=3.0, period_jitter_s=0.03))
    periods = np.diff(seen)
    assert np.all((periods >= 0.12 - 1e-12) & (periods <= 0.18 + 1e-12))
    assert periods.std() > 0.005


def test_bad_effects_are_refused():
    with pytest.raises(ValueError, match='drop_rate'):
        cl.LoopConfig(drop_rate=1.0)
    with pytest.raises(ValueError, match='period_jitter'):
        cl.LoopConfig(period_jitter_s=0.2)

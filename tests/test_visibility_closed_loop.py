"""The ROS-free closed loop of plant, measurement, feature filter, run bookkeeping."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core import feature_filter as ff
from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvs, ClassicIbvsResult
from ibvs_ilqg_ros.core.supervisor import GoalTolerance


def test_prediction_is_the_plant():
    s = np.array([0.3, 0.12, 0.2])
    u = np.array([0.7, -0.4])
    pose = integrate_unicycle(pose_from_paper_state(s, ff.FEATURE, 1.0), 0.7, -0.4, 0.15)
    assert np.allclose(ff.predict_state(s, u, 0.15, 1.0), paper_state(pose, ff.FEATURE, 1.0))
    # the filter predicts over the time given (a node's stamp difference), else over T
    filt = ff.FeatureFilter((1e-9, 1e-9, 1e-9), 0.15, 1.0)
    filt.update(s, None)
    assert np.allclose(filt.update(s, u, dt=0.3), ff.predict_state(s, u, 0.3, 1.0), atol=1e-8)


def test_filter_without_noise_tracks_exactly_and_averages_noise():
    rng = np.random.default_rng(0)
    filt = ff.FeatureFilter((0.1, 0.1, 0.1), 0.15, 1.0, predict=True)
    lag = ff.FeatureFilter((0.1, 0.1, 0.1), 0.15, 1.0, predict=False)
    s = np.array([0.4, 0.1, 0.0])
    u = np.array([0.5, 0.3])
    filt.update(s, None)
    lag.update(s, None)
    for _ in range(20):
        s = ff.predict_state(s, u, 0.15, 1.0)
        est = filt.update(s, u)
        lagged = lag.update(s, u)
    assert np.allclose(est, s, atol=1e-12)  # the predictor follows the motion exactly
    assert np.linalg.norm(lagged - s) > 1e-2  # the plain low-pass lags behind it
    # at rest, the filtered noise is far smaller than the measurement noise
    filt.reset()
    s = np.array([0.0, 0.35, 0.5])
    errs = [filt.update(s + rng.normal(0.0, 1e-3, 3), np.zeros(2)) - s for _ in range(400)]
    assert np.std(np.array(errs[100:])[:, 0]) < 0.4e-3
    with pytest.raises(ValueError, match='gain'):
        ff.FeatureFilter((0.0, 1.0, 1.0), 0.15, 1.0)


def test_tracking_bound_keeps_a_biased_prediction_near_the_measurement():
    """A prediction 5 % short each step leaves a gain-0.1 estimate about ten steps' bias behind;
    with the bound it stays within it. Noise far inside the bound is still averaged."""
    T, h = 0.15, 1.0
    track = np.array([3.0 / 542.5, 3.0 / 542.5, math.radians(1.0)])
    free = ff.FeatureFilter((0.1, 0.1, 0.1), T, h)
    bound = ff.FeatureFilter((0.1, 0.1, 0.1), T, h, track=tuple(track))
    s = np.array([-0.5, 0.3, 0.0])
    u = np.array([0.0, 0.8])  # turning: the feature sweeps ~70 px per step
    free.update(s, None)
    bound.update(s, None)
    for _ in range(8):
        s = ff.predict_state(s, 1.05 * u, T, h)  # the plant turns 5 % faster than predicted
        lagged = free.update(s, u)
        held = bound.update(s, u)
    assert np.all(np.abs(held - s) <= track + 1e-12)
    assert abs(lagged[0] - s[0]) > 3.0 * track[0]  # without the bound the bias accumulates
    rng = np.random.default_rng(3)
    bound.reset()
    s = np.array([0.0, 0.35, 0.5])
    noise = 0.5 / 542.5  # 0.5 px
    errs = [
        bound.update(s + rng.normal(0.0, noise, 3) * [1, 1, 0], np.zeros(2)) - s for _ in range(400)
    ]
    assert np.std(np.array(errs[100:])[:, 0]) < 0.4 * noise
    with pytest.raises(ValueError, match='track'):
        ff.FeatureFilter((0.1, 0.1, 0.1), T, h, track=(-1.0, 1.0, 1.0))


def test_proportional_ibvs_reaches_the_pixel_target_but_not_the_heading():
    ctl = ClassicIbvs()
    res = cl.run(ctl, cl.PAPER_START, cl.LoopConfig(time_limit_s=30.0))
    assert res.in_view_all and not res.lost
    assert res.final_error_px < 1e-3
    assert res.final_error_deg > 0.3  # two inputs, two features: the heading is not controlled
    assert not res.success and res.settled_step is None
    assert np.all(res.max_abs_u <= 1.0 + 1e-12)
    assert len(res.records) == 200


class _Failing:
    """Solves fail every other step and leave no plan: the policy (as the node) applies zero."""

    def __init__(self) -> None:
        self.calls = 0
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def solve(self, state, u_prev=None):
        self.calls += 1
        ok = self.calls % 2 == 0
        u = np.array([0.5, math.nan if not ok else 0.1])
        return ClassicIbvsResult(u, u, np.zeros(2), 0.0, ok, 'scripted')


def test_failed_solves_without_a_plan_apply_zero():
    ctl = _Failing()
    res = cl.run(ctl, cl.PAPER_START, cl.LoopConfig(time_limit_s=1.5))
    assert res.failed_solves == 5 and ctl.calls == 10
    assert all(not np.any(r.u) for r in res.records if not r.solved)
    # the command is the planned velocity over the identified linear gain (1 within 1 % here)
    assert all(abs(r.u[0] - 0.5) < 5e-3 for r in res.records if r.solved)


def test_goal_hysteresis_holds_still_and_noise_is_seeded():
    ctl = ClassicIbvs()
    cfg = cl.LoopConfig(  # this law cannot steer the heading: judge the pixels only
        time_limit_s=30.0,
        pixel_noise_px=0.5,
        seed=3,
        filter_gain=(0.1, 0.1, 1.0),
        goal=GoalTolerance(deg=180.0, resume_deg=180.0),
        success_deg=180.0,
        extra_steps=40,
    )
    a = cl.run(ctl, (0.2, 0.3, 0.0), cfg)
    b = cl.run(ctl, (0.2, 0.3, 0.0), cfg)
    assert [r.error_px for r in a.records] == [r.error_px for r in b.records]
    assert a.success and any(r.holding for r in a.records)
    px_jit, deg_jit = cl.pixel_jitter(a, cfg.bounds, 40)
    assert px_jit < 1.0 and deg_jit < 0.1

"""The camera's pitch identified online (core/camera_pitch.py) and its use by the policy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.geometry import (
    Pose,
    integrate_unicycle,
    level_from_pitched,
    paper_state,
    pitched_from_level,
)
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.camera_pitch import PitchEstimator, PitchSettings
from ibvs_ilqg_ros.core.controller_params import deployed_policy
from ibvs_ilqg_ros.core.feature_filter import FEATURE
from ibvs_ilqg_ros.core.policy import ControlPolicy, level_camera

T, H, F = 0.15, 1.0, -542.5


def test_levelling_undoes_the_pitch_and_the_rows_map_alone():
    x, y = np.array([-0.4, 0.0, 0.3]), np.array([0.05, 0.2, 0.45])
    phi = math.radians(5.0)
    xp, yp = pitched_from_level(x, y, phi)
    assert np.all(yp < y)  # a camera pitched down sees the ground higher in its image
    xl, yl = level_from_pitched(xp, yp, phi)
    np.testing.assert_allclose(xl, x, atol=1e-12)
    np.testing.assert_allclose(yl, y, atol=1e-12)
    # the levelled row depends on the measured row only (level_camera relies on it)
    assert level_from_pitched(0.0, 0.1, phi)[1] == pytest.approx(
        level_from_pitched(0.4, 0.1, phi)[1]
    )


def approach(
    pitch_deg: float, w: float = 0.0, steps: int = 60, noise_px: float = 0.0, seed: int = 0
):
    """A base driving at 0.8 m/s (turning at ``w``) from 14 m towards a ground feature seen
    by a camera pitched down by ``pitch_deg``, its travel fed to the estimator."""
    rng = np.random.default_rng(seed)
    est = PitchEstimator(PitchSettings(), H, F)
    pose, out = Pose(0.6, -14.0, 0.0), None
    for _ in range(steps):
        s = paper_state(pose, FEATURE, H)
        assert s is not None
        xm, ym = pitched_from_level(s[0], s[1], math.radians(pitch_deg))
        xm, ym = (float(v) + noise_px / abs(F) * rng.standard_normal() for v in (xm, ym))
        out = est.update(xm, ym, s[2], np.array([pose.X, pose.Z]))  # travel from the origin
        pose = integrate_unicycle(pose, 0.8, w, T)
    assert out is not None
    return out


@pytest.mark.parametrize('pitch_deg', [-4.0, 4.0, 5.0, 8.0])
def test_the_pitch_of_a_synthetic_approach_is_found(pitch_deg):
    out = approach(pitch_deg, w=0.05)
    assert math.degrees(out.pitch) == pytest.approx(pitch_deg, abs=0.3)
    assert out.used == out.pitch and math.degrees(out.pitch_std) < 0.5


def test_a_level_camera_stays_level_and_a_small_pitch_is_found_but_not_used():
    assert approach(0.0).used == 0.0
    small = approach(2.5, w=0.05)  # within the deadband: the level model is kept
    assert math.degrees(small.pitch) == pytest.approx(2.5, abs=0.3) and small.used == 0.0
    noisy = approach(5.0, noise_px=0.5, seed=3)
    assert math.degrees(noisy.pitch) == pytest.approx(5.0, abs=0.75)


def test_standing_still_says_nothing_of_the_pitch():
    est = PitchEstimator(PitchSettings(), H, F)
    for _ in range(30):
        out = est.update(0.1, 0.05, 0.0, np.zeros(2))
    assert out.used == 0.0 and math.isinf(out.pitch_std)


def test_a_base_standing_still_after_its_approach_leaves_the_estimate_as_it_was():
    """Copies of one position fill no window: only motion (or a turn) adds a measurement."""
    est = PitchEstimator(PitchSettings(), H, F)
    travel = np.array([0.0, 0.0])
    for k in range(40):  # 0.1 m a step
        travel = np.array([0.0, 0.1 * k])
        moving = est.update(0.1, 0.5 - 0.005 * k, 0.0, travel)
    for _ in range(200):  # at rest (a 1 mm creep), the image as it was
        still = est.update(0.1, 0.5 - 0.005 * 39, 0.0, travel + np.array([0.0, 1e-3]))
    assert still == moving
    turned = est.update(0.1, 0.5 - 0.005 * 39, 0.05, travel)
    assert turned.samples == moving.samples + 1


def test_a_feature_above_the_horizon_rules_out_the_pitches_that_cannot_see_it():
    """Seen 2 deg above the principal row, the camera is pitched down by more than 2 deg."""
    est = PitchEstimator(PitchSettings(min_travel=0.0), H, F)
    for k in range(25):
        out = est.update(0.0, -math.tan(math.radians(2.0)), 0.0, np.array([0.0, 0.02 * k]))
    assert math.degrees(out.pitch) > 2.0


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match='window'):
        PitchSettings(window=2)
    with pytest.raises(ValueError, match='pitch_max_deg'):
        PitchSettings(pitch_max_deg=60.0)


def test_the_level_camera_spans_the_pitched_image_rows():
    policy = deployed_policy()
    cfg = policy.config
    phi = math.radians(5.0)
    cam = level_camera(cfg, phi)
    for row in (cfg.margin, cfg.height - cfg.margin):
        yl = float(level_from_pitched(0.0, (row - cfg.cy) / cfg.fy, phi)[1])
        assert cam['cy'] + cam['fy'] * yl == pytest.approx(row)
    assert abs(cam['fx']) >= abs(cfg.fx)  # the narrower column span: never more than seen
    assert level_camera(cfg, 0.0) == {}


def test_a_pitched_camera_far_start_converges_and_reports_its_pitch():
    """5 deg down, a start 13 m away whose feature the level model puts above the horizon:
    the policy (the node's defaults) finds the pitch on the way and ends on the target pixel."""
    policy = deployed_policy()
    assert isinstance(policy, ControlPolicy)
    loop = cl.LoopConfig(camera_pitch_deg=5.0, time_limit_s=60.0)
    start = paper_state(Pose(-0.5, -13.0, 0.1), FEATURE, loop.h)
    assert start is not None
    assert pitched_from_level(start[0], start[1], math.radians(5.0))[1] < 0.0
    r = cl.run(policy, start, loop)
    assert r.success and r.in_view_all
    est = policy.pitch_estimate()
    assert est is not None and math.degrees(est.used) == pytest.approx(5.0, abs=0.5)
    assert 'camera_pitch_deg' in policy.diagnostics()


def test_a_level_camera_never_levels_with_a_pitch():
    """The paper's start, level camera: the levelling pitch stays 0 at every step."""
    policy = deployed_policy()
    used: list[float] = []
    r = cl.run(
        policy,
        paper_scenario.START,
        cl.LoopConfig(),
        progress=lambda k, rec: used.append(policy.pitch_estimate().used),
    )
    assert r.success and len(used) == len(r.records)
    assert set(used) == {0.0}


def test_the_measurement_of_the_step_that_takes_a_pitch_is_levelled_with_it():
    """The step on which the pitch is taken plans with the levelled camera's rows and target,
    so its measurement and estimate are levelled with the new pitch too (not the old one);
    the base's linear gain, read from positions of the old camera model, starts afresh."""
    policy = deployed_policy()
    loop = cl.LoopConfig(camera_pitch_deg=5.0, time_limit_s=60.0)
    start = paper_state(Pose(-0.5, -13.0, 0.1), FEATURE, loop.h)
    taken: list[tuple] = []

    def progress(k, rec):
        used = policy.pitch_estimate().used
        if used != 0.0 and not taken:
            taken.append((rec.measured.copy(), policy._last, used, policy.base_estimate()))

    cl.run(policy, start, loop, progress=progress)
    assert taken, 'the pitch was never taken'
    raw, step, used, base = taken[0]
    level = np.array(level_from_pitched(raw[0], raw[1], used), dtype=float)
    assert abs(level[1] - raw[1]) > 0.01  # the levelling moves this measurement
    np.testing.assert_allclose(step.measured[:2], level, atol=1e-12)
    np.testing.assert_allclose(step.estimate[:2], level, atol=1e-9)  # the filter restarted
    assert base.linear_gain == 1.0 and base.linear_used == 1.0

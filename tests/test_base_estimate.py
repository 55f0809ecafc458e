"""The base identified online (core/base_estimate.py) and its use by the policy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import Pose, paper_state
from ibvs_ilqg_ros.core.actuation import Actuation
from ibvs_ilqg_ros.core.base_estimate import BaseEstimateSettings, BaseEstimator
from ibvs_ilqg_ros.core.feature_filter import FEATURE

T, H, F = 0.15, 1.0, -542.5


def drive(
    linear_gain: float,
    angular_gain: float,
    delay: float,
    steps: int = 60,
    pixel_noise: float = 0.0,
    prior_delay: float = 0.0,
    settings: BaseEstimateSettings | None = None,
    seed: int = 0,
    start_z: float = -8.0,
) -> BaseEstimator:
    """A synthetic base (``Actuation`` with gains and delay) driven by a rich command, each
    period measured as the paper state (pixel noise on x, y) and fed to the estimator."""
    rng = np.random.default_rng(seed)
    plant = Actuation(delay)
    plant.gains = np.array([linear_gain, angular_gain])
    est = BaseEstimator(settings or BaseEstimateSettings(), prior_delay, T, H, F)
    pose, applied = Pose(0.0, start_z, 0.0), np.zeros(2)
    for k in range(steps):
        t = k * T
        s = paper_state(pose, FEATURE, H)
        assert s is not None and s[1] > 0.0
        z = s.copy()
        z[:2] += rng.normal(0.0, pixel_noise / abs(F), 2)
        est.update(t, z)
        u = np.array([0.4 + 0.2 * math.sin(0.9 * t), 0.5 * math.sin(1.7 * t + 0.3)])
        plant.send(t, u)
        est.record(t, u)
        pose, applied = plant.move(pose, applied, t, t + T, T)
        plant.prune(t + T)
    return est


@pytest.mark.parametrize(
    ('gv', 'gw', 'delay'),
    [(1.0, 1.0, 0.0), (1.0, 0.85, 0.15), (0.85, 1.15, 0.07), (1.1, 0.85, 0.3)],
)
def test_the_gains_and_the_delay_of_a_synthetic_base_are_found(gv, gw, delay):
    e = drive(gv, gw, delay, prior_delay=0.1).estimate()
    assert e.linear_gain == pytest.approx(gv, abs=0.01)
    assert e.angular_gain == pytest.approx(gw, abs=0.005)
    assert e.delay == pytest.approx(delay, abs=0.011)
    assert e.linear_used == pytest.approx(gv, abs=0.01)  # confident: used
    assert e.angular_used == pytest.approx(gw, abs=0.005)
    assert e.delay_used == pytest.approx(delay, abs=0.011)
    assert e.angular_gain_std < 0.01 and e.delay_std < 0.011


def test_before_any_motion_the_prior_is_used():
    e = BaseEstimator(BaseEstimateSettings(), 0.1, T, H, F).estimate()
    assert (e.linear_used, e.angular_used, e.delay_used) == (1.0, 1.0, 0.1)
    assert e.delay_std > 0.03  # the prior's spread, not a measured one


def test_the_first_measurement_that_contradicts_the_prior_delay_moves_it():
    """Told 0.075 s, the base acts after 0.15 s: the first period without motion rules out
    every delay below 0.15 s, and the closest to the prior that remains is taken."""
    e = drive(1.0, 1.0, 0.15, steps=2, prior_delay=0.075).estimate()
    assert e.delay_used == pytest.approx(0.15, abs=1e-9)


def test_the_used_gains_stay_within_their_plausible_range():
    s = BaseEstimateSettings(gain_min=0.7, gain_max=1.3)
    e = drive(1.0, 2.0, 0.0, settings=s).estimate()
    assert e.angular_gain == pytest.approx(2.0, abs=0.01)  # reported as measured ...
    assert e.angular_used == 1.3  # ... used within the bounds


def test_pixel_noise_leaves_the_estimates_close_and_widens_the_uncertainty():
    clean = drive(1.1, 0.85, 0.15).estimate()
    noisy = drive(1.1, 0.85, 0.15, steps=90, pixel_noise=1.0, seed=3, start_z=-9.0).estimate()
    assert noisy.linear_gain == pytest.approx(1.1, abs=0.05)
    assert noisy.angular_gain == pytest.approx(0.85, abs=0.005)  # odometry heading: no noise
    assert noisy.delay == pytest.approx(0.15, abs=0.02)
    assert noisy.linear_gain_std > clean.linear_gain_std
    assert abs(noisy.linear_gain - 1.1) < 4.0 * noisy.linear_gain_std + 1e-3


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match='gain_min'):
        BaseEstimateSettings(gain_min=0.0)
    with pytest.raises(ValueError, match='forgetting'):
        BaseEstimateSettings(forgetting=1.5)

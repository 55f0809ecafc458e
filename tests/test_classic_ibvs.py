"""The classic IBVS baseline: interaction matrix, saturation, convergence, errors."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.classic_ibvs import (
    ClassicIbvs,
    ClassicIbvsConfig,
    interaction_matrix,
    saturate,
)
from ibvs_ilqg_ros.core.model import continuous

FEATURE = np.zeros(2)
H = 1.0
FX = -542.5  # the paper's focal length (px), docs/spec.md §1


def features(state: np.ndarray) -> np.ndarray:
    """s = (x, log Z) with Z = h / y."""
    return np.array([state[0], math.log(H / state[1])])


def test_interaction_matrix_matches_the_model() -> None:
    """ds/dt = L u along eqs (6)-(8), checked by central differences in time."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = np.array([rng.uniform(-0.6, 0.6), rng.uniform(0.05, 0.6), rng.uniform(-2, 2)])
        u = rng.uniform(-1, 1, 2)
        dt = 1e-6
        xdot = continuous(s, u, H)
        fd = (features(s + dt * xdot) - features(s - dt * xdot)) / (2 * dt)
        np.testing.assert_allclose(interaction_matrix(s[0], s[1], H) @ u, fd, rtol=1e-6, atol=1e-8)


def test_zero_input_at_the_target_and_exponential_decay_near_it() -> None:
    ctrl = ClassicIbvs()
    tgt = np.array(ctrl.config.target)
    np.testing.assert_allclose(ctrl.solve(tgt).u, 0.0, atol=1e-15)
    # near s*, with L at s*, the feature error decays by (1 - lambda dt) per small step
    s = tgt + np.array([0.01, -0.005, 0.3])
    e0 = ctrl.solve(s).feature_error
    dt = 1e-3
    s1 = s + dt * continuous(s, ctrl.solve(s).u, H)
    e1 = ctrl.solve(s1).feature_error
    np.testing.assert_allclose(e1, (1 - ctrl.config.gain * dt) * e0, rtol=0.02, atol=1e-7)


def test_saturation_keeps_the_direction_and_the_bounds() -> None:
    np.testing.assert_allclose(saturate(np.array([2.0, 1.0]), (-1, -1), (1, 1)), [1.0, 0.5])
    np.testing.assert_allclose(saturate(np.array([-0.5, 3.0]), (-1, -1), (1, 1)), [-0.5 / 3, 1.0])
    np.testing.assert_allclose(saturate(np.array([0.2, -0.1]), (-1, -1), (1, 1)), [0.2, -0.1])
    ctrl = ClassicIbvs(ClassicIbvsConfig(u_min=(-0.3, -0.2), u_max=(0.3, 0.2)))
    r = ctrl.solve([0.5, 0.1, 0.0])
    assert np.all(np.abs(r.u) <= [0.3, 0.2]) and np.max(np.abs(r.u_unclamped)) > 0.3
    # direction kept: u is a positive multiple of the unsaturated law
    cross = r.u[0] * r.u_unclamped[1] - r.u[1] * r.u_unclamped[0]
    assert abs(cross) < 1e-12 and r.u @ r.u_unclamped > 0


@pytest.mark.parametrize('interaction', ['desired', 'current'])
def test_closed_loop_on_the_exact_unicycle_reaches_the_feature_target(interaction: str) -> None:
    """From the paper's start the point reaches (x*, Z*) within 1 px; theta is not controlled."""
    ctrl = ClassicIbvs(ClassicIbvsConfig(interaction=interaction))
    T = 0.15
    pose = pose_from_paper_state(np.array([0.5, 0.1, 0.0]), FEATURE, H)
    tgt = np.array(ctrl.config.target)
    max_u = 0.0
    for _ in range(400):  # 60 s
        state = paper_state(pose, FEATURE, H)
        assert state is not None
        u = ctrl.solve(state).u
        max_u = max(max_u, float(np.max(np.abs(u))))
        pose = integrate_unicycle(pose, u[0], u[1], T)
    state = paper_state(pose, FEATURE, H)
    err_px = abs(FX) * np.abs(state[:2] - tgt[:2])
    assert np.all(err_px < 1.0), err_px
    assert max_u <= 1.0 + 1e-12


def test_invalid_configuration_and_state_raise() -> None:
    with pytest.raises(ValueError, match='gain'):
        ClassicIbvsConfig(gain=0.0)
    with pytest.raises(ValueError, match='h ='):
        ClassicIbvsConfig(h=-1.0)
    with pytest.raises(ValueError, match='target'):
        ClassicIbvsConfig(target=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match='u_min'):
        ClassicIbvsConfig(u_min=(0.1, -1.0))
    with pytest.raises(ValueError, match='interaction'):
        ClassicIbvsConfig(interaction='mean')
    with pytest.raises(ValueError, match='y = 0'):
        ClassicIbvs().solve([0.1, 0.0, 0.0])
    with pytest.raises(ValueError, match='finite'):
        ClassicIbvs().solve([math.nan, 0.2, 0.0])

"""The IBVS error model (docs/spec.md §2, eqs 6-9): derivatives, Euler vs continuous, and the
geometry."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.model import ErrorModel, check_state, continuous, interaction

TARGET = paper_scenario.TARGET


def random_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Errors of valid states (y in [0.05, 0.8]) and inputs in [-1.5, 1.5]."""
    X = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0.05, 0.8, n), rng.uniform(-3, 3, n)))
    return X - np.array(TARGET), rng.uniform(-1.5, 1.5, (n, 2))


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))


def test_jacobians_match_central_differences() -> None:
    rng = np.random.default_rng(1)
    m = ErrorModel(0.15, 1.3, TARGET)
    e, u = random_points(rng, 25)
    fe, fu = m.jacobians(e, u)
    d = 1e-6
    for i in range(3):
        de = np.zeros(3)
        de[i] = d
        fd = (m.step(e + de, u) - m.step(e - de, u)) / (2 * d)
        assert rel_err(fe[:, :, i], fd) < 1e-6
    for i in range(2):
        du = np.zeros(2)
        du[i] = d
        fd = (m.step(e, u + du) - m.step(e, u - du)) / (2 * d)
        assert rel_err(fu[:, :, i], fd) < 1e-6


def test_second_derivatives_match_central_differences() -> None:
    rng = np.random.default_rng(2)
    m = ErrorModel(0.15, 0.8, TARGET)
    e, u = random_points(rng, 25)
    fee, fue = m.hessians(e, u)
    d = 1e-6
    for b in range(3):
        de = np.zeros(3)
        de[b] = d
        fd = (m.jacobians(e + de, u)[0] - m.jacobians(e - de, u)[0]) / (2 * d)  # [k, i, a]
        assert rel_err(fee[:, :, :, b], fd) < 1e-6
        fd_u = (m.jacobians(e + de, u)[1] - m.jacobians(e - de, u)[1]) / (2 * d)  # [k, i, a]
        assert rel_err(fue[:, :, :, b], fd_u) < 1e-6


def test_step_scalar_equals_vectorised_step() -> None:
    rng = np.random.default_rng(3)
    m = ErrorModel(0.15, 1.0, TARGET)
    e, u = random_points(rng, 10)
    vec = m.step(e, u)
    for k in range(10):
        np.testing.assert_allclose(m.step_scalar(*e[k], *u[k]), vec[k], rtol=1e-14, atol=1e-15)


def test_euler_model_converges_to_continuous_model_for_small_T() -> None:
    """Eq (9) is the Euler discretisation of eqs (6)-(8): its one-step error is O(T^2)."""
    X0 = np.array([0.3, 0.2, 0.1])
    u = np.array([0.6, -0.4])

    def rk4(X: np.ndarray, t: float, n: int = 200) -> np.ndarray:
        dt = t / n
        for _ in range(n):
            k1 = continuous(X, u, 1.0)
            k2 = continuous(X + 0.5 * dt * k1, u, 1.0)
            k3 = continuous(X + 0.5 * dt * k2, u, 1.0)
            k4 = continuous(X + dt * k3, u, 1.0)
            X = X + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return X

    errs = []
    for T in (0.02, 0.01, 0.005):
        m = ErrorModel(T, 1.0, TARGET)
        euler = m.step(X0 - np.array(TARGET), u) + np.array(TARGET)
        errs.append(np.max(np.abs(euler - rk4(X0, T))))
    assert errs[0] < 1e-3
    # halving T divides the local error by about 4
    assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5


def test_continuous_model_is_the_unicycle_seen_through_the_camera() -> None:
    """eqs (6)-(8) equal the time derivative of the exact camera projection of the world."""
    h = 1.0
    feature = np.zeros(2)
    rng = np.random.default_rng(4)
    for _ in range(5):
        X = np.array([rng.uniform(-0.8, 0.8), rng.uniform(0.1, 0.6), rng.uniform(-2, 2)])
        u = rng.uniform(-1, 1, 2)
        pose = pose_from_paper_state(X, feature, h)
        dt = 1e-6
        ahead = paper_state(integrate_unicycle(pose, u[0], u[1], dt), feature, h)
        behind = paper_state(integrate_unicycle(pose, u[0], u[1], -dt), feature, h)
        fd = (ahead - behind) / (2 * dt)
        np.testing.assert_allclose(continuous(X, u, h), fd, rtol=1e-6, atol=1e-8)


def test_interaction_matrix_has_the_papers_form() -> None:
    x, y, h = 0.2, 0.5, 2.0
    zc = h / y
    expected = np.array([[x / zc, -(1 + x * x)], [y / zc, -x * y], [0.0, 1.0]])
    np.testing.assert_allclose(interaction([x, y, 0.3], h), expected)


@pytest.mark.parametrize(
    'state',
    [(0.1, 0.0, 0.0), (0.1, -0.2, 0.0), (math.nan, 0.2, 0.0), (0.1, 0.2, math.inf), (0.1, 0.2)],
)
def test_invalid_state_is_refused(state: tuple) -> None:
    with pytest.raises(ValueError, match='state'):
        check_state(state)


def test_valid_flags_states_above_the_horizon() -> None:
    m = ErrorModel(0.15, 1.0, TARGET)
    e = np.zeros((3, 3))
    assert m.valid(e)
    e[1, 1] = -0.35  # y = 0
    assert not m.valid(e)
    e[1, 1] = math.nan
    assert not m.valid(e)


@pytest.mark.parametrize('kw', [{'T': 0.0}, {'T': -1.0}, {'h': 0.0}, {'target': (0, -0.1, 0)}])
def test_invalid_model_parameters_raise(kw: dict) -> None:
    args = {'T': 0.15, 'h': 1.0, 'target': TARGET} | kw
    with pytest.raises(ValueError):
        ErrorModel(**args)

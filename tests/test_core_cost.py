"""The costs of docs/spec.md §3: analytic gradients and exact Hessians against central
differences."""

import math

import numpy as np
import pytest

from ibvs_ilqg_ros.core.cost import (
    InputDualTerm,
    LorentzianCost,
    QuadraticCost,
    SumCost,
    trajectory_cost,
)

D = 1e-6


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12))


def costs() -> list:
    lam = np.random.default_rng(9).uniform(0, 1, (12, 2))
    eta = np.random.default_rng(10).uniform(0, 1, (12, 2))
    return [
        LorentzianCost((1.0, 3.0, 0.5), (0.05, 0.05), 0.01, 0.001, 2.0),
        LorentzianCost((1.0, 3.0, 0.5), (0.05, 0.05), 0.1, 0.001, 2.0),
        QuadraticCost((2.0, 2.0, 2.0), (0.05, 0.05), (1.0, 1.0, 1.0)),
        SumCost(
            LorentzianCost((1.0, 3.0, 0.5), (0.05, 0.05), 0.01, 0.001, 2.0),
            InputDualTerm(lam, eta, (-1.0, -1.0), (1.0, 1.0)),
        ),
    ]


def sample(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Errors spanning the indefinite range of the log term (q from ~1e-3 to ~2) and inputs."""
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(12, 3)) * np.logspace(-1.5, 0, 12)[:, None]
    return e, rng.uniform(-1.2, 1.2, (12, 2))


@pytest.mark.parametrize('index', range(4))
def test_stage_derivatives_match_central_differences(index: int) -> None:
    cost = costs()[index]
    e, u = sample(index)
    d = cost.stage(e, u)
    np.testing.assert_allclose(d.value, cost.stage_value(e, u), rtol=1e-14)
    for i in range(3):
        de = np.zeros(3)
        de[i] = D
        fd = (cost.stage_value(e + de, u) - cost.stage_value(e - de, u)) / (2 * D)
        assert rel_err(d.le[:, i], fd) < 1e-6
        s_p, s_m = cost.stage(e + de, u), cost.stage(e - de, u)
        assert rel_err(d.lee[:, :, i], (s_p.le - s_m.le) / (2 * D)) < 1e-6
        assert np.allclose(d.lue[:, :, i], (s_p.lu - s_m.lu) / (2 * D), atol=1e-7)
    for i in range(2):
        du = np.zeros(2)
        du[i] = D
        fd = (cost.stage_value(e, u + du) - cost.stage_value(e, u - du)) / (2 * D)
        assert rel_err(d.lu[:, i], fd) < 1e-6
        s_p, s_m = cost.stage(e, u + du), cost.stage(e, u - du)
        assert rel_err(d.luu[:, :, i], (s_p.lu - s_m.lu) / (2 * D)) < 1e-6
    np.testing.assert_allclose(d.lee, np.swapaxes(d.lee, 1, 2))


@pytest.mark.parametrize('index', range(4))
def test_terminal_derivatives_match_central_differences(index: int) -> None:
    cost = costs()[index]
    e_all, _ = sample(20 + index)
    for e in e_all:
        d = cost.terminal(e)
        assert d.value == pytest.approx(cost.terminal_value(e), rel=1e-14)
        fd = np.zeros(3)
        hd = np.zeros((3, 3))
        for i in range(3):
            de = np.zeros(3)
            de[i] = D
            fd[i] = (cost.terminal_value(e + de) - cost.terminal_value(e - de)) / (2 * D)
            hd[:, i] = (cost.terminal(e + de).le - cost.terminal(e - de).le) / (2 * D)
        assert rel_err(d.le, fd) < 1e-6
        assert rel_err(d.lee, hd) < 1e-6


def test_lorentzian_values_are_the_papers_formula() -> None:
    c = LorentzianCost((1.0, 3.0, 0.5), (0.05, 0.05), 0.01, 0.001, 2.0)
    e = np.array([[0.1, -0.2, 0.3]])
    u = np.array([[0.4, -0.5]])
    q = 0.1**2 + 3 * 0.2**2 + 0.5 * 0.3**2
    expected = q + 0.05 * (0.16 + 0.25) + 0.01 * math.log(q + 1e-3)
    assert c.stage_value(e, u)[0] == pytest.approx(expected)
    assert c.terminal_value(e[0]) == pytest.approx(q + 2.0 * math.log(q + 1e-3))


def test_lorentzian_terminal_hessian_is_indefinite_in_the_middle_range() -> None:
    """Why the solver regularises Q_uu (docs/spec.md §3): eigenvalue < 0 along the gradient."""
    c = LorentzianCost((1.0, 3.0, 0.5), (0.05, 0.05), 0.01, 0.001, 2.0)
    assert np.min(np.linalg.eigvalsh(c.terminal(np.array([0.1, 0.05, 0.2])).lee)) < 0.0
    assert np.min(np.linalg.eigvalsh(c.terminal(np.array([2.0, 1.0, 1.0])).lee)) > 0.0


def test_trajectory_cost_sums_stages_and_terminal() -> None:
    c = QuadraticCost((2.0, 2.0, 2.0), (0.05, 0.05), (1.0, 1.0, 1.0))
    e = np.ones((4, 3))
    u = np.ones((3, 2))
    assert trajectory_cost(c, e, u) == pytest.approx(3 * (6.0 + 0.1) + 3.0)


@pytest.mark.parametrize(
    'kw',
    [
        {'W1': (1.0, -3.0, 0.5)},
        {'Rw': (0.0, 0.05)},
        {'W2': -0.01},
        {'r': 0.0},
        {'WN': math.nan},
        {'W1': (1.0, 3.0)},
    ],
)
def test_invalid_lorentzian_weights_raise(kw: dict) -> None:
    args = {'W1': (1.0, 3.0, 0.5), 'Rw': (0.05, 0.05), 'W2': 0.01, 'r': 0.001, 'WN': 2.0} | kw
    with pytest.raises(ValueError, match=next(iter(kw))):
        LorentzianCost(**args)


def test_invalid_quadratic_weights_raise() -> None:
    with pytest.raises(ValueError, match='Qw'):
        QuadraticCost((2.0, -1.0, 2.0), (0.05, 0.05), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match='Rw'):
        QuadraticCost((2.0, 2.0, 2.0), (0.05, -0.05), (1.0, 1.0, 1.0))

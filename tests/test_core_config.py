"""ControllerConfig: the paper's defaults and a clear ValueError for every invalid value."""

import math

import pytest

from ibvs_ilqg_ros.core.config import ControllerConfig


def test_defaults_are_the_papers_values_and_spec_choices() -> None:
    c = ControllerConfig()
    assert (c.N, c.T, c.h, c.cost, c.constraints) == (20, 0.15, 1.0, 'lorentzian', 'box')
    assert c.W1 == (1.0, 3.0, 0.5) and c.Rw == (0.05, 0.05)
    assert (c.W2, c.r, c.WN, c.L1, c.L2) == (0.01, 0.001, 2.0, 2, 5)
    assert c.u_min == (-1.0, -1.0) and c.u_max == (1.0, 1.0)
    assert c.target == (0.0, 0.35, math.pi / 4)


BAD = [
    ('N', 0),
    ('N', 2.5),
    ('N', True),
    ('T', 0.0),
    ('T', -0.1),
    ('T', math.inf),
    ('h', 0.0),
    ('cost', 'huber'),
    ('constraints', 'none'),
    ('W1', (1.0, -3.0, 0.5)),
    ('W1', (1.0, 3.0)),
    ('W1', (1.0, math.nan, 0.5)),
    ('Rw', (0.0, 0.05)),
    ('Rw', (0.05, -0.05)),
    ('W2', -0.01),
    ('r', 0.0),
    ('r', -1e-3),
    ('WN', math.nan),
    ('Qw', (2.0, -2.0, 2.0)),
    ('Pw', (1.0, 1.0)),
    ('L1', 0),
    ('L2', 0),
    ('dual_rate', 0.0),
    ('u_min', (-1.0, math.nan)),
    ('u_max', 'ab'),
    ('target', (0.0, 0.0, 0.0)),
    ('target', (0.0, -0.35, 0.0)),
    ('target', (math.inf, 0.3, 0.0)),
    ('max_iterations', 0),
    ('tol_cost', -1.0),
    ('tol_grad', math.nan),
    ('mu_init', -1.0),
    ('mu_min', 0.0),
    ('mu_max', 1e-9),
    ('mu_factor', 1.0),
    ('line_search_factor', 1.0),
    ('line_search_factor', 0.0),
    ('line_search_steps', 0),
    ('accept_ratio', 1.0),
    ('second_order', 1),
    ('warm_start', 'yes'),
]


@pytest.mark.parametrize(('name', 'value'), BAD)
def test_invalid_value_raises_naming_the_field(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=name):
        ControllerConfig(**{name: value})


def test_bounds_must_be_ordered() -> None:
    with pytest.raises(ValueError, match=r'u_min\[1\].*u_max'):
        ControllerConfig(u_min=(-1.0, 0.5), u_max=(1.0, 0.2))


def test_replace_validates_and_refuses_unknown_fields() -> None:
    c = ControllerConfig()
    assert c.replace(N=30).N == 30 and c.N == 20
    with pytest.raises(ValueError, match='T'):
        c.replace(T=-1.0)
    with pytest.raises(ValueError, match='horizon'):
        c.replace(horizon=3)


def test_numbers_are_normalised_to_floats_and_tuples() -> None:
    c = ControllerConfig(T=1, W1=[1, 3, 0.5], u_max=[1, 1])
    assert isinstance(c.T, float) and c.W1 == (1.0, 3.0, 0.5) and c.u_max == (1.0, 1.0)
    assert hash(c) == hash(ControllerConfig(T=1.0, u_max=(1.0, 1.0)))

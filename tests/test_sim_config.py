"""config/sim.yaml is the paper's scenario; the checks beyond ranges name the parameter."""

import numpy as np
import pytest
import yaml
from conftest import REPO

from ibvs_sim_ros.core.sim_config import build_simulator


def defaults() -> dict:
    text = (REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text()
    return yaml.safe_load(text)['sim_node']['ros__parameters']


def test_defaults_are_the_papers_scenario():
    cfg = defaults()
    sim = build_simulator(cfg)
    assert (sim.pose.X, sim.pose.Z, sim.pose.theta) == pytest.approx((-5.0, -10.0, 0.0))
    np.testing.assert_allclose(sim.ground_truth(), [0.5, 0.1, 0.0], atol=1e-12)
    np.testing.assert_array_equal(sim.camera.K, [[-542.5, 0, 320], [0, -542.5, 240], [0, 0, 1]])
    assert (sim.camera.width, sim.camera.height, sim.camera.encoding) == (640, 480, 'mono8')
    assert 1.0 / cfg['rate'] == pytest.approx(0.15)
    assert (sim.limits.v_max, sim.limits.w_max) == (1.0, 1.0)
    # the world-pose alternative gives the same start
    cfg.update(initial_state_source='pose')
    p = build_simulator(cfg).pose
    assert (p.X, p.Z, p.theta) == pytest.approx((-5.0, -10.0, 0.0))


@pytest.mark.parametrize(
    'name, value',
    [
        ('fx', 0.0),
        ('fy', 0.0),
        ('features', [1.0, 2.0, 3.0]),
        ('initial_state', [0.5, 0.0, 0.0]),
        ('initial_pose', [0.0]),
    ],
)
def test_invalid_values_name_the_parameter(name, value):
    cfg = defaults()
    cfg[name] = value
    if name == 'initial_pose':
        cfg['initial_state_source'] = 'pose'
    with pytest.raises(ValueError, match=name):
        build_simulator(cfg)

"""The orchestrator's pieces without running nodes: parameters, arguments, the goal test."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.tools.bag_io import Run, latencies_ms
from ibvs_ilqg_ros.tools.orchestration import DEMO_NODES, node_params, parse_sets, ros_args
from ibvs_ilqg_ros.tools.run_summary import Goal, GoalWatch

SIM, PERCEPTION, CONTROLLER = DEMO_NODES


def test_parse_sets_reads_yaml_values_and_names_bad_items():
    sets = parse_sets(
        ['controller_node.N=30', 'controller_node.u_max=[0.5, 0.5]', 'sim_node.mode=lockstep'],
        DEMO_NODES,
    )
    assert sets == {
        'controller_node': {'N': 30, 'u_max': [0.5, 0.5]},
        'sim_node': {'mode': 'lockstep'},
    }
    with pytest.raises(ValueError, match='unknown node'):
        parse_sets(['robot.N=3'], DEMO_NODES)
    with pytest.raises(ValueError, match='node.param=value'):
        parse_sets(['controller_node.N'], DEMO_NODES)


def test_node_params_precedence_installed_base_file_set(tmp_path):
    installed = node_params(CONTROLLER)
    assert installed['N'] == 20 and installed['T'] == 0.15  # the package's config file
    f = tmp_path / 'p.yaml'
    f.write_text(
        yaml.safe_dump(
            {
                'controller_node': {'ros__parameters': {'N': 25, 'W2': 0.1}},
                'sim_node': {'ros__parameters': {'rate': 5.0}},
            }
        )
    )
    p = node_params(CONTROLLER, [f], {'N': 30}, base={'N': 10, 'WN': 3.0})
    assert (p['N'], p['W2'], p['WN'], p['T']) == (30, 0.1, 3.0, 0.15)
    assert node_params(SIM, [f])['rate'] == 5.0


def test_node_params_refuses_unknown_names(tmp_path):
    with pytest.raises(ValueError, match="controller_node has no parameter 'Nn'"):
        node_params(CONTROLLER, sets={'Nn': 3})
    f = tmp_path / 'p.yaml'
    f.write_text(yaml.safe_dump({'/**': {'ros__parameters': {'no_such': 1}}}))
    with pytest.raises(ValueError, match='no_such'):
        node_params(PERCEPTION, [f])


def test_ros_args(tmp_path):
    args = ros_args(
        tmp_path / 'x.yaml', use_sim_time=True, namespace='robot1/', remaps=['cmd_vel:=cmd']
    )
    assert args == [
        '--ros-args',
        '--params-file',
        str(tmp_path / 'x.yaml'),
        '-p',
        'use_sim_time:=true',
        '-r',
        '__ns:=/robot1',
        '-r',
        'cmd_vel:=cmd',
    ]
    assert '-p' not in ros_args(tmp_path / 'x.yaml', use_sim_time=False)
    with pytest.raises(ValueError, match='from:=to'):
        ros_args(tmp_path / 'x.yaml', use_sim_time=False, remaps=['cmd_vel'])


def test_goal_watch_needs_the_whole_hold_inside():
    w = GoalWatch(Goal(px_tol=1.0, deg_tol=0.5, hold_s=1.0))
    small = math.radians(0.1)
    assert not w.update(0.0, 0.5, 0.5, small)
    assert not w.update(0.9, 0.5, 0.5, small)
    assert not w.update(1.0, 0.9, 0.9, small)  # norm 1.27 px: out, the hold restarts
    assert not w.update(1.5, 0.0, 0.0, small)
    assert not w.update(2.0, 0.0, 0.0, math.radians(0.6))  # heading out
    assert not w.update(2.1, 0.0, 0.0, small)
    assert not w.update(3.0, 0.2, -0.3, -small)
    assert w.update(3.1, 0.2, -0.3, -small)
    assert not w.update(3.2, math.nan, 0.0, 0.0)  # a NaN is never inside
    with pytest.raises(ValueError, match='hold_s'):
        Goal(hold_s=-1.0)


def test_node_params_takes_the_mode_preset_fields():
    """constraints, WN, ... are declared by the controller (its mode's preset), not in its
    config file: --set accepts them."""
    p = node_params(CONTROLLER, sets={'WN': 2.0, 'constraints': 'box'})
    assert (p['WN'], p['constraints']) == (2.0, 'box')


def test_goal_held_names_the_same_step_whatever_follows():
    from pathlib import Path

    import numpy as np

    from ibvs_ilqg_ros.common import conventions
    from ibvs_ilqg_ros.tools.bag_io import Run
    from ibvs_ilqg_ros.tools.run_summary import first_held

    def run(rows: int, settle: float) -> Run:
        r = Run(path=Path('.'), storage='mcap', counts={}, types={})
        e = np.zeros((rows, 1 + len(conventions.ERROR_FIELDS)))
        e[:, 1] = 1.0 + 0.15 * np.arange(rows)  # stamp_s
        col = 1 + conventions.ERROR_FIELDS.index('ex_px')
        e[:, col] = np.r_[np.linspace(50.0, 0.5, 10), 0.5 - settle * np.arange(rows - 10)]
        r.error = e
        return r

    goal = Goal(px_tol=1.0, deg_tol=0.5, hold_s=1.0)
    short, long = run(25, 1e-6), run(30, 1e-6)  # the same run, stopped 5 steps apart
    assert first_held(short, goal) == first_held(long, goal) == 9 + 7  # 7 steps >= 1.0 s
    assert short.column('ex_px')[-1] != long.column('ex_px')[-1]
    assert first_held(run(12, 0.0), goal) is None


def test_latency_pairs_each_image_with_a_command_received_after_it():
    """Across processes the previous step's command can reach the recorder after this step's
    image and nearer to this step's error than its own answer: it is not the answer."""
    n = 1 + len(conventions.ERROR_FIELDS)
    run = Run(Path('.'), 'mcap', {}, {})
    run.error = np.zeros((2, n))
    run.error[:, 0] = [1.010, 1.153]  # reception of the two steps' errors
    run.error[:, 1 + conventions.ERROR_FIELDS.index('stamp_s')] = [1.0, 1.15]  # their images
    run.image = np.array([[1.002, 1.0], [1.145, 1.15]])  # reception, stamp
    # a command at 1.140, before image 1 and nearer to error 1 than step 1's answer (1.170)
    run.cmd = np.array([[1.012, 0.1, 0.0], [1.140, 0.1, 0.0], [1.170, 0.2, 0.0]])
    lat = latencies_ms(run)
    assert lat == pytest.approx([10.0, 25.0])  # not the 1.140 command, received before image 1
    run.cmd = run.cmd[:2]  # step 1 never answered: no sample for it
    assert latencies_ms(run) == pytest.approx([10.0])

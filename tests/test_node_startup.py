"""One start-up convention for the three node executables (node_support/node_main.py).

A bad start-up parameter: one fatal line of the node's logger on stderr naming it, exit code 2,
no traceback, nothing on stdout. An error while spinning is a crash, not a refusal.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import rclpy
from rclpy.node import Node

from ibvs_ilqg_ros.node_support.node_main import EXIT_BAD_PARAMETER, run_executable

BAD_START = [
    ('ibvs_ilqg_ros.nodes.controller_node', 'N:=0', 'N out of range'),
    ('ibvs_ilqg_ros.nodes.controller_node', 'filter_gain:=[0.0, 1.0, 1.0]', 'filter_gain'),
    ('ibvs_ilqg_ros.nodes.perception_node', 'threshold:=300', 'threshold'),
    ('ibvs_sim_ros.nodes.sim_node', 'camera_height:=-1.0', 'camera_height'),
]


@pytest.mark.slow
@pytest.mark.parametrize(('module', 'arg', 'name'), BAD_START)
def test_every_executable_refuses_a_bad_parameter_alike(module, arg, name):
    cmd = [sys.executable, '-m', module, '--ros-args', '-p', arg]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == EXIT_BAD_PARAMETER == 2, done.stderr
    fatal = [line for line in done.stderr.splitlines() if 'bad start-up parameter' in line]
    assert len(fatal) == 1 and '[FATAL]' in fatal[0] and name in fatal[0], done.stderr
    assert 'Traceback' not in done.stderr
    assert done.stdout == ''


class Refusing(Node):
    def __init__(self) -> None:
        super().__init__('refusing_node')
        self.destroy_node()
        raise ValueError("parameter 'x' = 5 out of range [0, 1]")


def test_run_executable_turns_a_refusal_into_exit_2_and_one_fatal_line(capfd):
    assert run_executable(Refusing, 'refusing_node', []) == EXIT_BAD_PARAMETER
    err = capfd.readouterr().err
    assert err.count('bad start-up parameter') == 1 and "parameter 'x' = 5" in err
    assert '[FATAL]' in err and 'refusing_node' in err
    assert not rclpy.ok()  # the context was shut down


class Crashing(Node):
    def __init__(self) -> None:
        super().__init__('crashing_node')
        self.create_timer(0.0, self.tick)

    def tick(self) -> None:
        raise ValueError('not a start-up problem')


def test_an_error_while_spinning_is_a_crash_not_a_refusal():
    with pytest.raises(ValueError, match='not a start-up problem'):
        run_executable(Crashing, 'crashing_node', [])
    assert not rclpy.ok()

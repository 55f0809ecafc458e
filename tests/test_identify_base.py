"""scripts/identify_base.py against sim_node (processes): a lagged, mis-scaled base identified
from cmd_vel and odom; Ctrl-C mid-excitation leaves the base commanded zero."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
import yaml
from geometry_msgs.msg import Twist
from rclpy.node import Node
from ros_harness import REPO, LineReader, Rig

from ibvs_ilqg_ros.common import conventions

pytestmark = pytest.mark.slow

BASE = ['cmd_delay:=0.15', 'angular_gain:=0.85', 'linear_gain:=1.1', 'a_max:=1.0']


def start_sim(speed: float) -> subprocess.Popen:
    args = ['mode:=simtime', f'speed:={speed}', *BASE]
    cmd = [sys.executable, '-m', 'ibvs_sim_ros.nodes.sim_node', '--ros-args']
    for a in args:
        cmd += ['-p', a]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def identify(*args: str) -> subprocess.Popen:
    cmd = [sys.executable, str(REPO / 'scripts' / 'identify_base.py'), *args]
    cmd += ['--ros-args', '-p', 'use_sim_time:=true']
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGINT)
    return proc.wait(timeout=30)


def test_the_simulated_base_is_identified_within_the_tolerances(tmp_path):
    sim = start_sim(speed=2.0)
    try:
        out, data = tmp_path / 'base.yaml', tmp_path / 'base.json'
        proc = identify('--out', str(out), '--json', str(data))
        text = LineReader(proc).finish(timeout=240)
        assert proc.returncode == 0, text
    finally:
        assert stop(sim) == 0
    values = yaml.safe_load(out.read_text())['controller_node']['ros__parameters']
    assert abs(values['actuation_delay'] - 0.15) <= 0.015
    assert abs(values['a_max'] - 1.0) <= 0.1
    assert values['alpha_max'] == 0.0  # the simulated base has no angular limit
    ident = json.loads(data.read_text())['identification']
    assert ident['linear_gain']['value'] == pytest.approx(1.1, rel=0.03)
    assert ident['angular_gain']['value'] == pytest.approx(0.85, rel=0.03)
    assert ident['span_s'] < 30.0


def test_ctrl_c_mid_excitation_stops_the_base_with_zero(rclpy_context, tmp_path):
    sim = start_sim(speed=1.0)
    node = Node('cmd_listener', context=rclpy_context)
    cmds: list[tuple[float, float]] = []
    node.create_subscription(
        Twist, conventions.CMD_VEL, lambda m: cmds.append((m.linear.x, m.angular.z)), 100
    )
    rig = Rig(rclpy_context, node)
    try:
        # a long excitation (about 40 s): a loaded machine's discovery cannot outlast it
        args = ('--hold', '10', '--max-distance', '5', '--rounds', '1')
        proc = identify('--out', str(tmp_path / 'base.yaml'), *args)
        reader = LineReader(proc)
        reader.wait_for('excitation:', timeout=60)
        rig.spin_until(lambda: any(v != 0.0 for v, _ in cmds), 30.0)
        time.sleep(0.3)  # let it drive: the signal must come while it moves
        proc.send_signal(signal.SIGINT)
        reader.finish(timeout=30)
        rig.spin_for(1.0)  # the zeros in flight
    finally:
        rig.close()
        assert stop(sim) == 0
    assert proc.returncode == 128 + signal.SIGINT, reader.text()
    assert 'identify_base: signal 2' in reader.text()
    assert cmds[-1] == (0.0, 0.0)
    assert not (tmp_path / 'base.yaml').exists(), 'stopped early: nothing written'


def test_without_odometry_nothing_moves_and_it_says_why(rclpy_context):
    node = Node('cmd_listener', context=rclpy_context)
    cmds: list[tuple[float, float]] = []
    node.create_subscription(
        Twist, conventions.CMD_VEL, lambda m: cmds.append((m.linear.x, m.angular.z)), 100
    )
    rig = Rig(rclpy_context, node)
    try:
        proc = subprocess.Popen(
            [sys.executable, str(REPO / 'scripts' / 'identify_base.py'), '--startup-timeout', '2'],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        reader = LineReader(proc)
        rig.spin_until(lambda: proc.poll() is not None, 60.0)
        text = reader.finish(timeout=30)
        rig.spin_for(0.5)
    finally:
        rig.close()
    assert proc.returncode == 1 and 'no odometry on /odom within 2.0 s' in text, text
    assert all(c == (0.0, 0.0) for c in cmds)

"""controller_node's parameters through the parameter services: what they show is what runs.

A second node plays ``ros2 param`` (get, set, dump, load) with rclpy's AsyncParameterClient;
each value read back is compared with the core configuration the node solves with.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import (
    Parameter,
    parameter_dict_from_yaml_file,
    parameter_value_to_python,
)
from rclpy.parameter_client import AsyncParameterClient

from ibvs_ilqg_ros.core.config import MODE_PRESETS, PRESET_FIELDS, ControllerConfig
from ibvs_ilqg_ros.nodes.controller_node import NODE_NAME, PARAMS, ControllerNode, build_config

CORE = [p.name for p in PARAMS if hasattr(ControllerConfig, p.name)]


class ParamRig:
    """The node under test and a client node, spun together."""

    def __init__(self, ctx, overrides: dict | None = None):
        params = [Parameter(k, value=v) for k, v in (overrides or {}).items()]
        self.node = ControllerNode(context=ctx, parameter_overrides=params)
        self.cli_node = rclpy.create_node('param_cli', context=ctx)
        self.client = AsyncParameterClient(self.cli_node, NODE_NAME)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.cli_node)
        assert self.wait(lambda: self.client.services_are_ready()), 'parameter services'

    def wait(self, done, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)
        return done()

    def call(self, future):
        assert self.wait(future.done), 'no answer from the parameter service'
        return future.result()

    def get_all(self) -> dict:
        """Every parameter as ``ros2 param dump`` reads it: list, then get."""
        names = list(self.call(self.client.list_parameters()).result.names)
        values = self.call(self.client.get_parameters(names)).values
        return {n: parameter_value_to_python(v) for n, v in zip(names, values, strict=True)}

    def set(self, **values) -> list:
        params = [Parameter(k, value=v) for k, v in values.items()]
        return list(self.call(self.client.set_parameters(params)).results)

    def live_config(self) -> ControllerConfig:
        """The configuration of the next solve, once the node has applied the last change (its
        worker applies a change before solving; here it is applied if still pending)."""
        node = self.node
        end = time.monotonic() + 5.0
        while True:
            with node._lock:
                values, camera, dirty = dict(node._values), node._camera, node._config_dirty
                node._config_dirty = False
            if dirty:
                node._apply_config(values, camera)
            cfg = node.policy.controller.config
            if cfg == build_config(values, camera) or time.monotonic() > end:
                return cfg  # (the worker may be applying it this moment: wait for it)
            time.sleep(0.01)

    def close(self) -> None:
        for n in (self.node, self.cli_node):
            self.executor.remove_node(n)
        self.node.destroy_node()
        self.cli_node.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def prig(rclpy_context, request):
    r = ParamRig(rclpy_context, getattr(request, 'param', None))
    yield r
    r.close()


def plain(v):
    return tuple(v) if isinstance(v, (list, tuple)) else v


def assert_shown_is_running(rig: ParamRig) -> dict:
    shown = rig.get_all()
    cfg = rig.live_config()
    for name in CORE:
        assert plain(shown[name]) == plain(getattr(cfg, name)), (name, shown[name])
    return shown


def test_robust_defaults_shown_are_the_ones_in_effect(prig):
    shown = assert_shown_is_running(prig)
    robust = MODE_PRESETS['robust']
    assert {k: shown[k] for k in PRESET_FIELDS} == {k: robust[k] for k in PRESET_FIELDS}
    assert (shown['mode'], shown['constraints'], shown['WN'], shown['max_iterations']) == (
        'robust',
        'box',
        2000.0,
        30,
    )
    assert prig.node.policy.controller.config.mode == 'robust'


def test_a_set_takes_effect_or_is_refused_with_a_reason(prig):
    # the paper's terminal weight in robust mode: it runs, it is not replaced by the preset
    assert prig.set(WN=2.0)[0].successful
    assert prig.live_config().WN == 2.0
    # numbers as the command line and PyYAML write them: an int or '1e-08' for a float
    assert prig.set(tol_cost='1e-08')[0].successful
    assert prig.set(WN=50)[0].successful
    assert prig.set(W1=[1, 3, 0])[0].successful
    cfg = prig.live_config()
    assert (cfg.tol_cost, cfg.WN, cfg.W1) == (1e-08, 50.0, (1.0, 3.0, 0.0))
    assert prig.get_all()['tol_cost'] == 1e-08 and isinstance(prig.get_all()['WN'], float)
    # refused with the reason, nothing changes
    for name, value, why in [
        ('constraints', 'dual', "'box' in mode 'robust'"),
        ('tol_cost', 'small', 'type'),
        ('max_iterations', 2.5, 'type'),
    ]:
        res = prig.set(**{name: value})[0]
        assert not res.successful and why in res.reason, (name, res.reason)
    assert_shown_is_running(prig)
    # the mode switch writes its preset: the server shows the paper's dual scheme
    assert prig.set(mode='paper')[0].successful
    shown = assert_shown_is_running(prig)
    paper = MODE_PRESETS['paper']
    assert {k: shown[k] for k in PRESET_FIELDS} == {k: paper[k] for k in PRESET_FIELDS}
    assert shown['tol_cost'] == 1e-08, 'fields outside the preset keep their value'
    assert prig.set(mode='robust')[0].successful
    assert assert_shown_is_running(prig)['constraints'] == 'box'


@pytest.mark.parametrize('style', ['pyyaml', 'repr'])
def test_a_dump_loads_back_unchanged(prig, tmp_path: Path, style: str):
    before = prig.get_all()
    section = dict(before)
    dump = {f'/{NODE_NAME}': {'ros__parameters': section}}
    path = tmp_path / 'dump.yaml'
    if style == 'pyyaml':  # as ros2 param dump writes it (1.0e-06)
        path.write_text(yaml.dump(dump, default_flow_style=False))
    else:  # floats as Python prints them (1e-06: a string to PyYAML)
        lines = [f'/{NODE_NAME}:', '  ros__parameters:']
        for k, v in section.items():
            text = repr(v) if not isinstance(v, (str, bool)) else yaml.safe_dump(v).split('\n')[0]
            lines.append(f'    {k}: {text}')
        path.write_text('\n'.join(lines) + '\n')
        assert '1e-06' in path.read_text()
    results = prig.call(prig.client.load_parameter_file(str(path))).results
    loaded = list(parameter_dict_from_yaml_file(str(path)))  # the order of the set requests
    refused = [n for n, r in zip(loaded, results, strict=True) if not r.successful]
    # rclpy declares this one read-only in every node (so ros2 param load refuses it anywhere)
    assert refused == ['start_type_description_service']
    after = prig.get_all()
    assert after == before
    assert all(type(after[k]) is type(before[k]) for k in before)
    assert_shown_is_running(prig)


@pytest.mark.parametrize(
    'prig',
    [{'mode': 'paper', 'WN': 2000, 'tol_grad': '1e-07', 'u_min': [-1, -1]}],
    indirect=True,
)
def test_startup_overrides_win_over_the_preset_and_take_loose_numbers(prig):
    shown = assert_shown_is_running(prig)
    assert (shown['mode'], shown['constraints'], shown['WN']) == ('paper', 'dual', 2000.0)
    assert shown['tol_grad'] == 1e-07 and shown['u_min'] == [-1.0, -1.0]
    assert math.isclose(prig.node.policy.controller.config.WN, 2000.0)


def test_startup_refuses_a_word_for_a_number(rclpy_context):
    with pytest.raises(ValueError, match="'tol_cost'.*DOUBLE"):
        ControllerNode(
            context=rclpy_context, parameter_overrides=[Parameter('tol_cost', value='x')]
        )

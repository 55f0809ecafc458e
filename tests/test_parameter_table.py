"""Each controller parameter is written once: its homes are tested against the table.

The table is ``core/controller_params.py`` (the ``ControllerConfig`` fields carry theirs in
``core/config.py``). Against it: ``config/controller.yaml``, the node's declarations (ranges
and descriptions as ``ros2 param describe`` shows them), the range checks and the parameter
table of ``msg_conventions.md``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from dataclasses import fields

import pytest
import yaml
from conftest import REPO

from ibvs_ilqg_ros.core import controller_params as cp
from ibvs_ilqg_ros.core.config import CONFIG_PARAMS, MODE_PRESETS, PRESET_FIELDS, ControllerConfig
from ibvs_ilqg_ros.tools import parameter_docs

YAML = REPO / 'ibvs_ilqg_ros' / 'config' / 'controller.yaml'
DOC = REPO / 'msg_conventions.md'


def _yaml_values() -> dict:
    return yaml.safe_load(YAML.read_text())['controller_node']['ros__parameters']


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return isinstance(a, (list, tuple)) and list(a) == list(b)
    return a == b and type(a) is type(b) or (isinstance(b, float) and a == b)


def test_every_yaml_key_is_a_declared_parameter_with_the_tables_default():
    values = _yaml_values()
    unknown = sorted(set(values) - set(cp.SPECS))
    assert unknown == []
    differ = {k: (v, cp.DEFAULTS[k]) for k, v in values.items() if not _same(v, cp.DEFAULTS[k])}
    assert differ == {}
    # the yaml leaves out exactly the fields the mode writes (its preset)
    assert sorted(set(cp.SPECS) - set(values)) == sorted(PRESET_FIELDS)
    assert values['mode'] == cp.DEPLOYED_MODE


def test_node_defaults_are_the_cores_outside_the_deployed_modes_preset():
    preset = MODE_PRESETS[cp.DEPLOYED_MODE]
    core = {f.name: f.default for f in fields(ControllerConfig)}
    differ = sorted(p.name for p in cp.CORE_PARAMS if not _same(p.default, core[p.name]))
    assert differ and set(differ) <= set(preset)  # only the preset's fields, mode included
    for name in differ:
        assert cp.DEFAULTS[name] == preset[name]


def test_every_default_passes_its_own_check_and_a_value_outside_fails():
    for p in cp.PARAMS:
        assert _same(p.check(p.default), p.default), p.name
        if p.max is not None and not isinstance(p.default, (tuple, list)):
            beyond = p.max + 1 if isinstance(p.default, int) else p.max * 2 + 1.0
            with pytest.raises(ValueError, match=p.name):
                p.check(beyond)


def test_the_core_checks_each_field_with_its_parameter():
    assert set(CONFIG_PARAMS) == {f.name for f in fields(ControllerConfig)}
    for name in ('T', 'h', 'N', 'margin_growth', 'heading_hysteresis_deg'):
        p = CONFIG_PARAMS[name]
        bad = p.max * 2 + 1 if p.max is not None else -1.0
        with pytest.raises(ValueError, match=f"'{name}'"):
            ControllerConfig(**{name: int(bad) if isinstance(p.default, int) else bad})


def test_msg_conventions_shows_the_table_as_written_from_the_code():
    text = DOC.read_text()
    assert parameter_docs.written(text) == text, 'run scripts/write_parameter_docs.py'
    block = text[text.index(parameter_docs.begin_marker('controller_node')) :]
    block = block[: block.index(parameter_docs.end_marker('controller_node'))]
    for p in cp.PARAMS:
        assert f'| `{p.name}` |' in block, p.name


def test_the_node_declares_the_table(rclpy_context):
    from ibvs_ilqg_ros.nodes.controller_node import ControllerNode

    node = ControllerNode(context=rclpy_context)
    try:
        assert set(cp.SPECS) <= {n for n in node._parameters}
        for p in cp.PARAMS:
            d = node.describe_parameter(p.name)
            assert d.description.startswith(p.description), p.name
            value = node.get_parameter(p.name).value
            assert _same(tuple(value) if isinstance(p.default, tuple) else value, p.default)
            if d.floating_point_range:
                r = d.floating_point_range[0]
                lo = -1e300 if p.min is None else p.min
                hi = 1e300 if p.max is None else p.max
                assert (r.from_value, r.to_value) == (lo, hi), p.name
            elif d.integer_range:
                r = d.integer_range[0]
                assert (r.from_value, r.to_value) == (p.min, p.max), p.name
    finally:
        node.destroy_node()


def test_deployed_policy_takes_a_params_file_then_overrides(tmp_path):
    f = tmp_path / 'mine.yaml'
    f.write_text('controller_node:\n  ros__parameters:\n    mode: paper\n    WN: 5\n    N: 12\n')
    policy = cp.deployed_policy({'N': 15}, f)
    c = policy.config
    assert (c.mode, c.constraints, c.WN, c.N) == ('paper', 'dual', 5.0, 15)
    with pytest.raises(ValueError, match="'T'"):
        cp.deployed_policy({'T': -1.0})
    with pytest.raises(ValueError, match='unknown'):
        cp.deployed_policy({'no_such_parameter': 1})
    assert math.isclose(cp.deployed_policy().config.WN, MODE_PRESETS['robust']['WN'])


NO_ROS = r"""
import importlib.abc, json, os, sys
class NoRclpy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('rclpy', 'ament_index_python'):
            raise ImportError(f'{name} is not importable in this test')
sys.meta_path.insert(0, NoRclpy())
assert 'AMENT_PREFIX_PATH' not in os.environ
from ibvs_ilqg_ros.core import deployed_policy
from ibvs_ilqg_ros.tools import evaluation
import numpy as np
K = np.array([[-542.5, 0, 320], [0, -542.5, 240], [0, 0, 1.0]])
p = evaluation.deployed_policy({}, K)
ros = sorted({m.split('.')[0] for m in sys.modules} & {'rclpy', 'ament_index_python'})
print(json.dumps({'mode': deployed_policy().config.mode, 'N': p.config.N, 'ros': ros}))
"""


def test_the_evaluation_builds_the_deployed_policy_without_ros():
    env = {k: v for k, v in os.environ.items() if k != 'AMENT_PREFIX_PATH'}
    proc = subprocess.run(
        [sys.executable, '-c', NO_ROS],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=REPO / 'tests',
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.splitlines()[-1]) == {'mode': 'robust', 'N': 20, 'ros': []}


def _doc_rows(section_title: str) -> dict[str, str]:
    """Name -> default cell of each parameter row of a node's section of msg_conventions.md
    (a row naming several parameters gives each its value of the cell, in order)."""
    import re

    text = DOC.read_text()
    section = text.split(f'### {section_title}')[1].split('\n### ')[0]
    rows: dict[str, str] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) < 4 or not cells[0].startswith('`'):
            continue
        names = re.findall(r'`([A-Za-z_0-9]+)`', cells[0])
        values = [cells[1]] if len(names) == 1 else [v.strip() for v in cells[1].split(', ')]
        if len(values) == 1:  # one value for all the row's names
            values = values * len(names)
        for name, value in zip(names, values, strict=False):
            rows[name] = value
    return rows


def _same_default(cell: str, value) -> bool:
    shown = yaml.safe_load(cell.strip('`'))
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        # (a default shown rounded, as 1/0.15 = 6.6667, is the same default)
        return isinstance(shown, (int, float)) and math.isclose(shown, value, rel_tol=1e-4)
    if isinstance(value, list):
        return (
            isinstance(shown, list)
            and len(shown) == len(value)
            and all(
                math.isclose(a, b) if isinstance(b, float) else a == b
                for a, b in zip(shown, value, strict=True)
            )
        )
    return shown == value


@pytest.mark.parametrize(
    ('package', 'config', 'node', 'module'),
    [
        ('ibvs_sim_ros', 'sim.yaml', 'sim_node', 'ibvs_sim_ros.nodes.sim_node'),
        (
            'ibvs_ilqg_ros',
            'perception.yaml',
            'perception_node',
            'ibvs_ilqg_ros.nodes.perception_node',
        ),
    ],
)
def test_the_simulator_and_the_perception_are_declared_configured_and_documented_alike(
    package, config, node, module
):
    """Each declared parameter has its default in the node's config file and a row in
    msg_conventions.md showing that default, and nothing else is there."""
    import importlib

    mod = importlib.import_module(module)
    params = getattr(mod, 'PARAMS', None) or (
        mod.DETECTOR_PARAMS + mod.FEATURE_PARAMS + mod.NODE_PARAMS
    )
    declared = {p.name for p in params}
    values = yaml.safe_load((REPO / package / 'config' / config).read_text())[node][
        'ros__parameters'
    ]
    assert declared == set(values)
    rows = _doc_rows(node)
    assert set(rows) == declared, sorted(set(rows) ^ declared)
    wrong = {k: (rows[k], v) for k, v in values.items() if not _same_default(rows[k], v)}
    assert wrong == {}

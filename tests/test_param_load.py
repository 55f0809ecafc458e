"""``ros2 param load`` of a dump onto each running node, through the parameter services.

What ``ros2 param load`` does (Jazzy's ros2cli): rclpy's
``AsyncParameterClient.load_parameter_file`` sends every parameter of the file in one
SetParameters request, in the file's order (a dump's keys are sorted), and rclpy's service sets
them one at a time; arrays arrive as ``array.array``.
A dump must load back with no refusal but rclpy's own read-only
``start_type_description_service``, and end with the file's values whatever the node was running.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_dict_from_yaml_file, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from ibvs_ilqg_ros.core.config import MODE_PRESETS, PRESET_FIELDS
from ibvs_ilqg_ros.node_support.ros_params import as_plain
from ibvs_ilqg_ros.nodes.controller_node import ControllerNode
from ibvs_ilqg_ros.nodes.perception_node import PerceptionNode
from ibvs_sim_ros.nodes.sim_node import SimNode

RCLPY_READ_ONLY = ['start_type_description_service']  # rclpy's, refused by any node


class Loader:
    """The node under test and a client node playing ``ros2 param dump`` / ``load``."""

    def __init__(self, ctx, make, overrides: dict | None = None) -> None:
        params = [Parameter(k, value=v) for k, v in (overrides or {}).items()]
        self.node = make(context=ctx, parameter_overrides=params)
        self.cli = rclpy.create_node('param_load_cli', context=ctx)
        self.client = AsyncParameterClient(self.cli, self.node.get_name())
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)
        self.executor.add_node(self.cli)
        assert self.wait(self.client.services_are_ready), 'parameter services'

    def wait(self, done, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while not done() and time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)
        return bool(done())

    def call(self, future):
        assert self.wait(future.done), 'no answer from the parameter service'
        return future.result()

    def dump(self) -> dict:
        """Every parameter as ``ros2 param dump`` reads it (values as the service gives them)."""
        names = list(self.call(self.client.list_parameters()).result.names)
        values = self.call(self.client.get_parameters(names)).values
        return {n: parameter_value_to_python(v) for n, v in zip(names, values, strict=True)}

    def load(self, section: dict, path: Path) -> list[str]:
        """Write ``section`` as a dump file (sorted keys) and load it; the names refused."""
        dump = {f'/{self.node.get_name()}': {'ros__parameters': as_plain(section)}}
        path.write_text(yaml.dump(dump, default_flow_style=False))  # sorted, as ros2 writes
        results = self.call(self.client.load_parameter_file(str(path))).results
        names = list(parameter_dict_from_yaml_file(str(path)))  # the order of the sets
        assert names == sorted(names)
        return [n for n, r in zip(names, results, strict=True) if not r.successful]

    def close(self) -> None:
        for n in (self.node, self.cli):
            self.executor.remove_node(n)
            n.destroy_node()
        self.executor.shutdown()


@pytest.fixture
def loader(rclpy_context):
    made: list[Loader] = []

    def make(node_class, overrides=None) -> Loader:
        made.append(Loader(rclpy_context, node_class, overrides))
        return made[-1]

    yield make
    for m in made:
        m.close()


@pytest.mark.parametrize('node_class', [SimNode, PerceptionNode, ControllerNode])
def test_a_dump_loads_back_with_no_refusal(loader, tmp_path: Path, node_class):
    rig = loader(node_class)
    before = rig.dump()
    assert rig.load(before, tmp_path / 'dump.yaml') == RCLPY_READ_ONLY
    assert as_plain(rig.dump()) == as_plain(before)


def test_read_only_arrays_as_the_service_delivers_them(loader):
    """sim_node's features, initial_pose and initial_state are fixed at start-up: their own
    value (an ``array.array`` from the service, a list on the node) is no change."""
    rig = loader(SimNode)
    shown = rig.dump()
    fixed = ['features', 'initial_pose', 'initial_state']
    params = [Parameter(n, value=shown[n]) for n in fixed]
    seen: list[str] = []

    def record(changes):
        seen.extend(type(c.value).__name__ for c in changes)
        return SetParametersResult(successful=True)

    rig.node.add_on_set_parameters_callback(record)
    assert all(r.successful for r in rig.call(rig.client.set_parameters(params)).results)
    assert seen == ['array'] * 3  # as the node receives them
    moved = Parameter('initial_pose', value=[1.0, -10.0, 0.0])
    res = rig.call(rig.client.set_parameters([moved])).results[0]
    assert not res.successful and 'read-only' in res.reason


def paper_dump(robust: dict, WN: float) -> dict:
    """What ``ros2 param dump`` gives for a node running ``mode: paper`` with ``WN`` set."""
    section = dict(robust)
    section.update({k: MODE_PRESETS['paper'][k] for k in PRESET_FIELDS}, mode='paper', WN=WN)
    return section


def test_a_paper_dump_loads_into_a_robust_node(loader, tmp_path: Path):
    """Sorted, ``WN`` and ``constraints`` come before ``mode``: the file's values win over the
    preset of its mode, and paper's dual scheme is not refused as a robust node's."""
    rig = loader(ControllerNode)
    assert rig.dump()['mode'] == 'robust'
    dump = paper_dump(rig.dump(), 5.0)
    assert rig.load(dump, tmp_path / 'paper.yaml') == RCLPY_READ_ONLY
    shown = rig.dump()
    assert (shown['mode'], shown['constraints'], shown['WN']) == ('paper', 'dual', 5.0)
    assert as_plain(shown) == as_plain(dump)
    rig.node._apply_config(dict(rig.node._values), rig.node._camera)  # what the worker does
    cfg = rig.node._policy.controller.config
    assert (cfg.mode, cfg.constraints, cfg.WN) == ('paper', 'dual', 5.0)


def test_a_robust_dump_loads_into_a_paper_node(loader, tmp_path: Path):
    robust = loader(ControllerNode).dump()
    rig = loader(ControllerNode, {'mode': 'paper'})
    assert rig.load(robust, tmp_path / 'robust.yaml') == RCLPY_READ_ONLY
    assert as_plain(rig.dump()) == as_plain(robust)


@pytest.mark.parametrize('how', ['service', 'node'])
def test_a_list_set_one_at_a_time_takes_the_mode_first(loader, how: str):
    """A list set through the SetParameters service or ``Node.set_parameters`` (both set one
    parameter at a time, in order): the mode goes first, the explicit values after it."""
    rig = loader(ControllerNode)
    params = [Parameter('WN', value=5.0), Parameter('mode', value='paper')]
    if how == 'service':
        results = rig.call(rig.client.set_parameters(params)).results
    else:
        results = rig.node.set_parameters(params)
    assert [r.successful for r in results] == [True, True]
    shown = rig.dump()
    assert (shown['mode'], shown['constraints'], shown['WN']) == ('paper', 'dual', 5.0)


def test_a_mode_set_alone_writes_its_preset(loader):
    rig = loader(ControllerNode)
    rig.call(rig.client.set_parameters([Parameter('WN', value=5.0)]))
    rig.call(rig.client.set_parameters([Parameter('mode', value='paper')]))
    shown = rig.dump()
    assert {k: shown[k] for k in PRESET_FIELDS} == {
        k: MODE_PRESETS['paper'][k] for k in PRESET_FIELDS
    }


def test_an_accepted_change_is_logged_once_with_old_and_new(loader, capfd):
    rig = loader(PerceptionNode)
    before = rig.dump()['min_contrast']
    assert before != 7.5
    capfd.readouterr()
    res = rig.call(rig.client.set_parameters([Parameter('min_contrast', value=7.5)])).results
    assert res[0].successful
    rig.call(rig.client.set_parameters([Parameter('min_contrast', value=7.5)]))  # no change
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if 'parameter min_contrast' in line]
    assert len(lines) == 1 and '[INFO]' in lines[0], err
    assert lines[0].endswith(f'parameter min_contrast: {before:g} -> 7.5'), lines[0]

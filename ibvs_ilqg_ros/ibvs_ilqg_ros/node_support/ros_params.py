"""Declaring a node's parameters: descriptors with ranges, defaults from ``config/*.yaml``.

The package's ``config/<file>.yaml`` (installed in ``share/<pkg>/config``) is the one source of
every default; a node declares each parameter with a description and a range, so a bad value
from a params file or ``--ros-args -p`` is refused at start-up naming the parameter, and rclpy
rejects an out-of-range runtime change with a reason.

What the parameter server shows is what runs. A *switch* (controller_node's ``mode``) is a
parameter whose value chooses the defaults of others: they are declared with the preset of the
switch's start-up value, and a runtime change of the switch writes its preset into them in the
same atomic set (unless the set names them too). In a set of several parameters one at a
time (``ros2 param load``, ``Node.set_parameters``) the switch goes first
(:func:`switch_first`), so the values set with it win over its preset, in any order, as at
start-up. Numbers are typed loosely, as YAML and the
command line write them: an integer (``-p WN:=2000``) or a string such as ``'1e-06'`` (which
PyYAML, and so ``ros2 param set`` and ``ros2 param load``, read as a string) is accepted where a
float is declared, so a ``ros2 param dump`` loads back.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import yaml
from ament_index_python.packages import get_package_share_directory
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rcl_interfaces.srv import SetParameters
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ibvs_ilqg_ros.common.parameters import Param, Switch
from ibvs_ilqg_ros.common.text import plain


def config_path(package: str, file_name: str) -> Path:
    """Path of an installed config file, ``share/<package>/config/<file_name>``."""
    return Path(get_package_share_directory(package)) / 'config' / file_name


def load_defaults(package: str, file_name: str, node_name: str) -> dict[str, Any]:
    """The ``<node_name>: ros__parameters`` section of the package's config file."""
    data = yaml.safe_load(config_path(package, file_name).read_text()) or {}
    section = data.get(node_name) or data.get('/**') or {}
    return dict(section.get('ros__parameters', {}))


def descriptor(p: Param) -> ParameterDescriptor:
    """A ParameterDescriptor with the description, allowed choices and numeric range.

    A ``read_only`` parameter is fixed after start-up by :func:`declare`'s on-set callback (a
    set to another value is refused), not by the descriptor's flag: rclpy refuses every set of
    a read-only parameter, its own value included, so a dump would not load back.
    """
    text = p.description + (f' (one of: {", ".join(p.choices)})' if p.choices else '')
    if p.read_only:
        text += ' (fixed at start-up)'
    return ParameterDescriptor(description=text)


def declare(
    node: Node, params: list[Param], defaults: dict[str, Any], switch: Switch | None = None
) -> None:
    """Declare every parameter with its default from the config file and its descriptor.

    With a ``switch``, it is declared first and the preset of its value supplies the defaults of
    the parameters it presets (an explicit override still wins). A default missing from the
    config file is a packaging error and raises KeyError. Values outside their range or choices
    raise ValueError naming the parameter. Installs the node's pre-set callback (loose number
    types, switch presets).
    """
    defaults = dict(defaults)
    if switch is not None:
        first = [p for p in params if p.name == switch.name]
        params = first + [p for p in params if p.name != switch.name]
    for p in params:
        if p.name not in defaults:
            raise KeyError(f'parameter {p.name!r} has no default in the config file')
        if p.default is None:  # the config file's default gives the parameter its type
            p = replace(p, default=defaults[p.name])
        _declare_one(node, p, defaults[p.name])
        if switch is not None and p.name == switch.name:
            defaults.update(switch.presets[node.get_parameter(p.name).value])
    node.add_pre_set_parameters_callback(lambda changes: _pre_set(node, changes, switch))
    if switch is not None:
        switch_first(node, switch.name)
    fixed = {p.name for p in params if p.read_only}
    node.add_on_set_parameters_callback(lambda changes: _keep_fixed(node, changes, fixed))


def as_plain(value: Any) -> Any:
    """A parameter value with its arrays as lists: the parameter services deliver arrays as
    ``array.array`` (``ros2 param load``, ``set_parameters``), the config file as lists."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        return value
    return [as_plain(v) for v in value]


def same_value(a: Any, b: Any) -> bool:
    """Whether two parameter values are equal, an ``array.array`` and a list alike."""
    return as_plain(a) == as_plain(b)


def _switch_first_order(names: list[str], switch: str) -> list[int]:
    """Indices of ``names`` with the switch's first, the others in their order."""
    return sorted(range(len(names)), key=lambda i: names[i] != switch)


def switch_first(node: Node, switch: str) -> None:
    """Set the switch before the other parameters of one request, whatever their order.

    ``ros2 param load`` sends a dump (keys sorted: ``WN`` and ``constraints`` before
    ``mode``) in one SetParameters request, and rclpy's service, like ``Node.set_parameters``,
    sets its parameters one at a time in that order: a preset applied after them would
    overwrite the file's values, and a value that only the file's mode allows (``constraints:
    dual`` in paper mode) would be refused before the mode it needs arrives. With the switch
    first, its preset comes first and the file's explicit values after it, as at start-up. The
    results keep the request's order.
    """
    for srv in node.services:
        if srv.srv_type is SetParameters and srv.srv_name.endswith('/set_parameters'):
            inner = srv.callback

            def on_request(request, response, inner=inner):
                names = [p.name for p in request.parameters]
                order = _switch_first_order(names, switch)
                if order == sorted(order):
                    return inner(request, response)
                ordered = SetParameters.Request(parameters=[request.parameters[i] for i in order])
                results = inner(ordered, SetParameters.Response()).results
                response.results = [results[order.index(i)] for i in range(len(order))]
                return response

            srv.callback = on_request
    set_each = node.set_parameters

    def set_parameters(parameter_list: list[Parameter]) -> list[SetParametersResult]:
        order = _switch_first_order([p.name for p in parameter_list], switch)
        results = set_each([parameter_list[i] for i in order])
        return [results[order.index(i)] for i in range(len(order))]

    node.set_parameters = set_parameters  # one at a time too, like the service


def _keep_fixed(node: Node, changes: list[Parameter], fixed: set[str]) -> SetParametersResult:
    for c in changes:
        if c.name in fixed and not same_value(c.value, node.get_parameter(c.name).value):
            return SetParametersResult(successful=False, reason=_fixed_reason(c.name))
    return SetParametersResult(successful=True)


def _declare_one(node: Node, p: Param, default: Any) -> None:
    d = descriptor(p)
    numeric = isinstance(default, (int, float)) and not isinstance(default, bool)
    if numeric and (p.min is not None or p.max is not None):
        if isinstance(default, int):
            lo = -(2**62) if p.min is None else int(p.min)
            hi = 2**62 if p.max is None else int(p.max)
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
        else:
            lo = -1e300 if p.min is None else float(p.min)
            hi = 1e300 if p.max is None else float(p.max)
            d.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi, step=0.0)]
    try:
        node.declare_parameter(p.name, default, d)
    except InvalidParameterTypeException:
        # an override of another type (an int or '1e-06' for a float): read it untyped, then
        # declare the parameter with its own type and the converted value (or refuse it)
        loose = ParameterDescriptor(dynamic_typing=True)
        given = node.declare_parameter(p.name, default, loose).value
        node.undeclare_parameter(p.name)
        expected = Parameter.Type.from_parameter_value(default)
        value = _as_type(given, expected)
        if value is None:
            raise ValueError(
                f'parameter {p.name!r} = {given!r}: must be of type {expected.name}'
            ) from None
        node.declare_parameter(p.name, value, d, ignore_override=True)
    p.check(node.get_parameter(p.name).value)


def _as_type(value: Any, expected: Parameter.Type) -> Any:
    """``value`` converted to a DOUBLE or DOUBLE_ARRAY parameter's type, None if it is no number."""
    if isinstance(value, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            return None
        if isinstance(value, str):
            try:
                return float(value) if expected == Parameter.Type.DOUBLE else None
            except ValueError:
                return None
    if expected == Parameter.Type.DOUBLE:
        return float(value) if _is_number(value) else None
    if expected == Parameter.Type.DOUBLE_ARRAY and not isinstance(value, (str, bytes, dict)):
        try:
            value = list(value)
        except TypeError:
            return None
        items = [_as_type(v, Parameter.Type.DOUBLE) for v in value]
        return None if any(v is None for v in items) else items
    return None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _pre_set(node: Node, changes: list[Parameter], switch: Switch | None) -> list[Parameter]:
    """rclpy's pre-set callback: loose number types converted, a switch change's preset added."""
    out = []
    for c in changes:
        if not node.has_parameter(c.name):
            out.append(c)
            continue
        declared = Parameter.Type(node.describe_parameter(c.name).type)
        kind = c.type_
        if declared != kind and declared in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY):
            value = _as_type(c.value, declared)
            if value is not None:
                c = Parameter(c.name, declared, value)
        out.append(c)
    if switch is None:
        return out
    named = {c.name for c in out}
    for c in list(out):
        if c.name == switch.name and not same_value(c.value, node.get_parameter(c.name).value):
            preset = switch.presets.get(c.value, {})
            out += [Parameter(k, value=v) for k, v in preset.items() if k not in named]
    return out


def checked_changes(
    specs: dict[str, Param], params: list[Any], current: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Name -> value of the changed parameters found in ``specs``, each passed through
    ``Param.check`` (the first bad one raises ValueError naming it); others are left out. With
    the ``current`` values, a change of a parameter fixed at start-up raises too."""
    changes = {}
    for p in params:
        if p.name in specs:
            spec = specs[p.name]
            if (
                spec.read_only
                and current is not None
                and not same_value(p.value, current.get(p.name))
            ):
                raise ValueError(_fixed_reason(p.name))
            spec.check(p.value)
            changes[p.name] = p.value
    return changes


def _fixed_reason(name: str) -> str:
    return f'parameter {name!r} is fixed at start-up (restart the node to change it)'


Validate = Callable[[dict[str, Any], set[str]], None]
Apply = Callable[[dict[str, Any], set[str]], None]


def watch_parameters(
    node: Node,
    specs: Mapping[str, Param],
    current: Callable[[], dict[str, Any]],
    validate: Validate,
    apply: Apply,
) -> None:
    """The one way the project's nodes take runtime parameter changes.

    On set, before anything changes: each changed parameter of ``specs`` is checked on its own
    (range, choices, not read-only: ``Param.check``), then ``validate(values, changed)`` sees the
    node's ``current()`` values with the whole change applied and raises ValueError to refuse it
    (the reason goes back to the caller, e.g. ``ros2 param set``). Only after every on-set
    callback accepted, ``apply(values, changed)`` takes the change over (rclpy's post-set
    callback), so a change refused elsewhere is never half applied. ``changed`` holds the names
    set; names outside ``specs`` that ``current()`` holds (e.g. ``use_sim_time``) are passed
    through unchecked.
    """

    def merged(params: list[Parameter]) -> tuple[dict[str, Any], set[str]]:
        values = current()
        changed = set()
        for p in params:
            spec = specs.get(p.name)
            if spec is not None:
                if spec.read_only and not same_value(p.value, values.get(p.name)):
                    raise ValueError(f'parameter {p.name!r} is read-only at run time')
                spec.check(p.value)
            elif p.name not in values:
                continue
            values[p.name] = p.value
            changed.add(p.name)
        return values, changed

    def on_set(params: list[Parameter]) -> SetParametersResult:
        try:
            values, changed = merged(params)
            if changed:
                validate(values, changed)
        except (ValueError, KeyError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    logged = {name: as_plain(v) for name, v in current().items()}

    def post_set(params: list[Parameter]) -> None:
        values, changed = merged(params)
        for p in params:  # once per accepted change, with the value it replaces
            new = as_plain(p.value)
            if p.name in logged and logged[p.name] != new:
                node.get_logger().info(
                    f'parameter {p.name}: {plain(logged[p.name])} -> {plain(new)}'
                )
                logged[p.name] = new
        if changed:
            apply(values, changed)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def parameter_help(
    node_name: str, params: list[Param], defaults: Mapping[str, Any], switch: Switch | None = None
) -> str:
    """The ``--help`` text of a node executable: each parameter with its default (the config
    file's, with the preset of the switch's default), its range or choices and description."""
    values = dict(defaults)
    if switch is not None:
        values.update(switch.presets.get(values.get(switch.name), {}))
    lines = [
        f'usage: {node_name} [-h] [--ros-args [-p NAME:=VALUE ...] [--params-file FILE]]',
        '',
        f'Parameters of {node_name} (default from the config file; range; description):',
    ]
    for p in params:
        allowed = p.range_text() if p.default is not None or p.choices else _allowed(p)
        fixed = ', fixed at start-up' if p.read_only else ''
        preset = f', preset by {switch.name}' if switch and _in_presets(switch, p.name) else ''
        lines.append(f'  {p.name} = {plain(values.get(p.name))}  ({allowed}{fixed}{preset})')
        lines.append(f'      {p.description}')
    return '\n'.join(lines)


def _allowed(p: Param) -> str:
    """An untyped parameter's range (its type is the config file's value)."""
    if p.min is None and p.max is None:
        return 'any'
    lo = '-inf' if p.min is None else plain(p.min)
    hi = 'inf' if p.max is None else plain(p.max)
    return f'[{lo}, {hi}]'


def _in_presets(switch: Switch, name: str) -> bool:
    return any(name in preset for preset in switch.presets.values())

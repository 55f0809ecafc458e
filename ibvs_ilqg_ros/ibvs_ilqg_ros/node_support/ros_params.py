"""Declaring a node's parameters: descriptors with ranges, defaults from ``config/*.yaml``.

The package's ``config/<file>.yaml`` (installed in ``share/<pkg>/config``) is the one source of
every default; a node declares each parameter with a description and a range, so a bad value
from a params file or ``--ros-args -p`` is refused at start-up naming the parameter, and rclpy
rejects an out-of-range runtime change with a reason.

What the parameter server shows is what runs. A *switch* (controller_node's ``mode``) is a
parameter whose value chooses the defaults of others: they are declared with the preset of the
switch's start-up value, and a runtime change of the switch writes its preset into them in the
same atomic set (unless the set names them too). Numbers are typed loosely, as YAML and the
command line write them: an integer (``-p WN:=2000``) or a string such as ``'1e-06'`` (which
PyYAML, and so ``ros2 param set`` and ``ros2 param load``, read as a string) is accepted where a
float is declared, so a ``ros2 param dump`` loads back.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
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
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ibvs_ilqg_ros.common.parameters import Param, Switch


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
    fixed = {p.name for p in params if p.read_only}
    node.add_on_set_parameters_callback(lambda changes: _keep_fixed(node, changes, fixed))


def _keep_fixed(node: Node, changes: list[Parameter], fixed: set[str]) -> SetParametersResult:
    for c in changes:
        if c.name in fixed and c.value != node.get_parameter(c.name).value:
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
    check(p, node.get_parameter(p.name).value)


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
        if c.name == switch.name and c.value != node.get_parameter(c.name).value:
            preset = switch.presets.get(c.value, {})
            out += [Parameter(k, value=v) for k, v in preset.items() if k not in named]
    return out


def check(p: Param, value: Any) -> None:
    """Raise ValueError naming the parameter when value is outside its range or choices."""
    p.check(value)


def checked_changes(
    specs: dict[str, Param], params: list[Any], current: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Name -> value of the changed parameters found in ``specs``, each passed through
    :func:`check` (the first bad one raises ValueError naming it); others are left out. With
    the ``current`` values, a change of a parameter fixed at start-up raises too."""
    changes = {}
    for p in params:
        if p.name in specs:
            spec = specs[p.name]
            if spec.read_only and current is not None and p.value != current.get(p.name):
                raise ValueError(_fixed_reason(p.name))
            check(spec, p.value)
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
    (range, choices, not read-only: :func:`check`), then ``validate(values, changed)`` sees the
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
                if spec.read_only and p.value != values.get(p.name):
                    raise ValueError(f'parameter {p.name!r} is read-only at run time')
                check(spec, p.value)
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

    def post_set(params: list[Parameter]) -> None:
        values, changed = merged(params)
        if changed:
            apply(values, changed)

    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)

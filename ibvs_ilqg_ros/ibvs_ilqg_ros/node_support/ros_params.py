"""Declaring a node's parameters: descriptors with ranges, defaults from ``config/*.yaml``.

The package's ``config/<file>.yaml`` (installed in ``share/<pkg>/config``) is the one source of
every default; a node declares each parameter with a description and a range, so a bad value
from a params file or ``--ros-args -p`` is refused at start-up naming the parameter, and rclpy
rejects an out-of-range runtime change with a reason.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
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
from rclpy.node import Node
from rclpy.parameter import Parameter

from ibvs_ilqg_ros.common.text import plain


@dataclass(frozen=True)
class Param:
    """One parameter: name, description and, for numbers, an inclusive range."""

    name: str
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False


def config_path(package: str, file_name: str) -> Path:
    """Path of an installed config file, ``share/<package>/config/<file_name>``."""
    return Path(get_package_share_directory(package)) / 'config' / file_name


def load_defaults(package: str, file_name: str, node_name: str) -> dict[str, Any]:
    """The ``<node_name>: ros__parameters`` section of the package's config file."""
    data = yaml.safe_load(config_path(package, file_name).read_text()) or {}
    section = data.get(node_name) or data.get('/**') or {}
    return dict(section.get('ros__parameters', {}))


def descriptor(p: Param) -> ParameterDescriptor:
    """A ParameterDescriptor with the description, allowed choices and numeric range."""
    text = p.description + (f' (one of: {", ".join(p.choices)})' if p.choices else '')
    return ParameterDescriptor(description=text, read_only=p.read_only)


def declare(node: Node, params: list[Param], defaults: dict[str, Any]) -> None:
    """Declare every parameter with its default from the config file and its descriptor.

    A default missing from the config file is a packaging error and raises KeyError. Values
    outside their range or choices raise ValueError naming the parameter.
    """
    for p in params:
        if p.name not in defaults:
            raise KeyError(f'parameter {p.name!r} has no default in the config file')
        default = defaults[p.name]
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
        node.declare_parameter(p.name, default, d)
        check(p, node.get_parameter(p.name).value)


def check(p: Param, value: Any) -> None:
    """Raise ValueError naming the parameter when value is outside its range or choices."""
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if p.choices is not None and v not in p.choices:
            raise ValueError(f'parameter {p.name!r} = {plain(value)}: must be one of {p.choices}')
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if v != v or v in (float('inf'), float('-inf')):
                raise ValueError(f'parameter {p.name!r} = {plain(value)}: must be finite')
            if p.min is not None and v < p.min:
                raise ValueError(
                    f'parameter {p.name!r} = {plain(value)}: must be >= {plain(p.min)}'
                )
            if p.max is not None and v > p.max:
                raise ValueError(
                    f'parameter {p.name!r} = {plain(value)}: must be <= {plain(p.max)}'
                )


def checked_changes(specs: dict[str, Param], params: list[Any]) -> dict[str, Any]:
    """Name -> value of the changed parameters found in ``specs``, each passed through
    :func:`check` (the first bad one raises ValueError naming it); others are left out."""
    changes = {}
    for p in params:
        if p.name in specs:
            check(specs[p.name], p.value)
            changes[p.name] = p.value
    return changes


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

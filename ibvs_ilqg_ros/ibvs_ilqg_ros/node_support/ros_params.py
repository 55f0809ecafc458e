"""Declaring a node's parameters: descriptors with ranges, defaults from ``config/*.yaml``.

The package's ``config/<file>.yaml`` (installed in ``share/<pkg>/config``) is the one source of
every default; a node declares each parameter with a description and a range, so a bad value
from a params file or ``--ros-args -p`` is refused at start-up naming the parameter, and rclpy
rejects an out-of-range runtime change with a reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from ament_index_python.packages import get_package_share_directory
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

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

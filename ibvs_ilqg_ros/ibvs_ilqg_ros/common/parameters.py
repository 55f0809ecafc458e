"""A parameter written once: name, default, range, unit and description, without rclpy.

Every node parameter and every field of ``core/config.py`` ``ControllerConfig`` is one
:class:`Param`. The node plumbing (``node_support/ros_params.py``) turns it into a ROS
parameter descriptor, the core checks values with :meth:`Param.check`, and
:func:`markdown_table` writes the parameter list of ``msg_conventions.md``, so the declaration,
the range check and the documentation cannot disagree.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from ibvs_ilqg_ros.common.text import plain


@dataclass(frozen=True)
class Param:
    """One parameter. ``min``/``max`` bound a number (or each value of an array), inclusive
    unless ``open_min``/``open_max``; ``default`` None means "given by the node's config file"
    (the simulator and the perception node)."""

    name: str
    description: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    default: Any = None
    unit: str = ''
    open_min: bool = False
    open_max: bool = False

    @property
    def size(self) -> int | None:
        """Number of values of an array parameter (from its default), None for a scalar."""
        return len(self.default) if isinstance(self.default, (tuple, list)) else None

    def range_text(self) -> str:
        """The allowed values as a reader writes them: ``(0, 10]``, ``one of a, b``, ``bool``."""
        if self.choices is not None:
            return 'one of ' + ', '.join(self.choices)
        if isinstance(self.default, bool):
            return 'bool'
        if isinstance(self.default, str):
            return 'a string'
        if self.min is None and self.max is None:
            return 'any finite number'
        lo = '-inf' if self.min is None else plain(self.min)
        hi = 'inf' if self.max is None or math.isinf(self.max) else plain(self.max)
        return f'{"(" if self.open_min else "["}{lo}, {hi}{")" if self.open_max else "]"}'

    def check(self, value: Any) -> Any:
        """``value`` as this parameter holds it (a float for an integer given to a float, a
        tuple for an array); ValueError naming the parameter and the allowed values else."""
        default = self.default
        if default is None:  # untyped (the value of a config file): each value's own type
            items = _items(value) if not isinstance(value, (str, bytes)) else None
            if items is None:
                return self._scalar(value, value, value)
            return tuple(self._scalar(v, value, v) for v in items)
        if isinstance(default, (tuple, list)):
            # a tuple default (the core's) fixes the number of values; a list (a config file's)
            # does not
            items = _items(value)
            if items is None or (isinstance(default, tuple) and len(items) != len(default)):
                count = f'{len(default)} values' if isinstance(default, tuple) else 'values'
                raise self._error(value, f'{count}, each {self.range_text()}')
            like = default[0] if default else 0.0
            return tuple(self._scalar(v, value, like) for v in items)
        return self._scalar(value, value, default)

    def _scalar(self, v: Any, whole: Any, like: Any) -> Any:
        if self.choices is not None:
            if v not in self.choices:
                raise self._error(whole, self.range_text())
            return v
        if isinstance(like, bool):
            if not isinstance(v, bool):
                raise self._error(whole, 'a bool')
            return v
        if isinstance(like, str):
            if not isinstance(v, str):
                raise self._error(whole, 'a string')
            return v
        number = isinstance(v, numbers.Real) and not isinstance(v, bool)
        if isinstance(like, int) and not (isinstance(v, numbers.Integral) and number):
            raise self._error(whole, f'an integer in {self.range_text()}')
        if not number or not math.isfinite(v):
            raise self._error(whole, f'a finite number in {self.range_text()}')
        if self.min is not None and (v <= self.min if self.open_min else v < self.min):
            raise self._error(whole, self.range_text())
        if self.max is not None and (v >= self.max if self.open_max else v > self.max):
            raise self._error(whole, self.range_text())
        return int(v) if isinstance(like, int) else float(v)

    def _error(self, value: Any, allowed: str) -> ValueError:
        return ValueError(f'parameter {self.name!r} = {plain(value)}: allowed {allowed}')


def _items(value: Any) -> list[Any] | None:
    if isinstance(value, (str, bytes, dict)):
        return None
    try:
        return list(value)
    except TypeError:
        return None


@dataclass(frozen=True)
class Switch:
    """A parameter whose value selects presets: value -> {parameter name: default}."""

    name: str
    presets: Mapping[str, Mapping[str, Any]]


def markdown_table(params: Iterable[Param], defaults: Mapping[str, Any] | None = None) -> str:
    """The Markdown table of ``params``: name, default, range with unit, description."""
    rows = ['| parameter | default | range | meaning |', '|---|---|---|---|']
    for p in params:
        value = p.default if defaults is None else defaults.get(p.name, p.default)
        allowed = p.range_text() + (f' {p.unit}' if p.unit else '')
        if p.read_only:
            allowed += ' (start-up only)'
        rows.append(f'| `{p.name}` | {_shown(value)} | {allowed} | {p.description} |')
    return '\n'.join(rows) + '\n'


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return f'`{str(value).lower()}`'
    if isinstance(value, (tuple, list)):
        return '`[' + ', '.join(plain(v) for v in value) + ']`'
    return f'`{value}`' if isinstance(value, str) else f'`{plain(value)}`'

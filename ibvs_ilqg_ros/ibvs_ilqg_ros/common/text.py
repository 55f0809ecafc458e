"""Numbers in messages as people write them: ``0.3``, ``[0.3, -1]``, never ``np.float64(0.3)``.

Warnings, diagnostics and refused-parameter reasons quote the values they refuse; numpy scalars,
numpy arrays and rclpy's ``array('d', ...)`` parameter values print their reprs through
``{x!r}`` or ``list(x)``. :func:`plain` gives the same text for every one of them. No rclpy.
"""

from __future__ import annotations

import math
import numbers
import re
from typing import Any


def plain(value: Any, digits: int = 6) -> str:
    """A number, string, bool or (nested) sequence of them as plain text."""
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (bool,)) or value is None:
        return str(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        v = float(value)
        return str(v) if not math.isfinite(v) else f'{v:.{digits}g}'
    try:
        items = list(value)
    except TypeError:
        return str(value)
    return '[' + ', '.join(plain(v, digits) for v in items) + ']'


def plain_text(text: str) -> str:
    """A message written by another module with its numbers in numpy reprs, made plain:
    ``np.float64(0.3)`` -> ``0.3``."""
    return _NUMPY_REPR.sub(r'\1', text)


_NUMPY_REPR = re.compile(r'np\.(?:float|int|uint)\d*\(([^()]*)\)')

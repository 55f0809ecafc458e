"""Warnings throttled per call site (or per named kind), not one throttle for a whole node.

rclpy's ``throttle_duration_sec`` keys its throttle by the line that calls the logger. A node
that funnels every warning through one helper method (``self._warn(text)``) therefore shares a
single throttle among all of them: after a "plan leaves the image" warning, a "feature stale"
one two lines later is swallowed. :class:`WarnThrottle` keys by the helper's caller instead (or
by an explicit ``kind``), so each problem is reported at most once per period, and a new
problem at once.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Protocol


class _Logger(Protocol):
    def warning(self, message: str) -> object: ...


class WarnThrottle:
    """At most one warning per ``period_s`` for each kind; the first of a kind always passes.

    ``logger`` is a getter (``lambda: node.get_logger()``), called for each warning logged;
    ``period_s`` may be a callable too, read at each call (a node parameter that can change).
    """

    def __init__(
        self,
        logger: Callable[[], _Logger],
        period_s: float | Callable[[], float],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._period = period_s if callable(period_s) else (lambda: float(period_s))
        self._clock = clock
        self._last: dict[object, float] = {}
        self.suppressed: dict[object, int] = {}  # per kind, warnings dropped since the last one

    def warn(self, text: str, kind: object = None, depth: int = 1) -> bool:
        """Log ``text`` unless a warning of the same kind was logged within the period.

        Without ``kind`` the kind is the call site ``depth`` frames up (1: the caller of
        ``warn``; 2: the caller of a node's ``_warn`` helper). Returns True when logged.
        """
        if kind is None:
            frame = sys._getframe(depth)
            kind = (frame.f_code.co_filename, frame.f_lineno)
        now = self._clock()
        last = self._last.get(kind)
        if last is not None and now - last < self._period():
            self.suppressed[kind] = self.suppressed.get(kind, 0) + 1
            return False
        self._last[kind] = now
        dropped = self.suppressed.pop(kind, 0)
        self._logger().warning(text if not dropped else f'{text} ({dropped} more since the last)')
        return True


class ChangeThrottle:
    """Whether a status is due: at once when its key changes, else once per period (a node's
    unchanged ``/diagnostics``). ``period_s`` is read at each call (a node parameter)."""

    def __init__(
        self, period_s: Callable[[], float], clock: Callable[[], float] = time.monotonic
    ) -> None:
        self._period, self._clock = period_s, clock
        self.last: tuple[float, object] = (-float('inf'), None)  # (time, key) last due

    def due(self, key: object) -> bool:
        now = self._clock()
        last_time, last_key = self.last
        if key == last_key and now - last_time < self._period():
            return False
        self.last = (now, key)
        return True

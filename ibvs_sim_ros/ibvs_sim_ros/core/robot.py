"""The simulated robot base's safety layer: hardware limits, bad commands, command watchdog.

A real base protects itself from its controller: a command with a NaN or infinite
field is ignored, one beyond the hardware limits is clamped, and with no command for longer than
``timeout`` the robot stops. Optional acceleration limits shape the applied velocity from step
to step, as a motor controller would, and an optional ``delay`` makes each command act that long
after it arrives (a base's command pipeline: bus, motor driver, velocity loop). Commands are
the paper's ``(v, w)`` (docs/spec.md §2). No rclpy.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """Hardware limits: ``|v| <= v_max`` (m/s), ``|w| <= w_max`` (rad/s); accelerations
    ``a_max`` (m/s^2) and ``alpha_max`` (rad/s^2), where 0 means unlimited."""

    v_max: float = 1.0
    w_max: float = 1.0
    a_max: float = 0.0
    alpha_max: float = 0.0

    def __post_init__(self) -> None:
        for name in ('v_max', 'w_max', 'a_max', 'alpha_max'):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f'{name} must be finite and >= 0, got {val}')


def clamp_to_limits(v: float, w: float, limits: Limits) -> tuple[float, float, bool]:
    """Clamp ``(v, w)`` into the velocity limits; the flag says whether anything changed."""
    vc = min(max(v, -limits.v_max), limits.v_max)
    wc = min(max(w, -limits.w_max), limits.w_max)
    return vc, wc, (vc != v or wc != w)


def rate_limit(
    v: float, w: float, v_prev: float, w_prev: float, limits: Limits, dt: float
) -> tuple[float, float]:
    """The velocity reachable from ``(v_prev, w_prev)`` within one step under the
    acceleration limits (held constant over the step, so the exact arc still applies)."""
    if limits.a_max > 0.0:
        dv = limits.a_max * dt
        v = min(max(v, v_prev - dv), v_prev + dv)
    if limits.alpha_max > 0.0:
        dw = limits.alpha_max * dt
        w = min(max(w, w_prev - dw), w_prev + dw)
    return v, w


class Verdict(enum.Enum):
    """What :meth:`CommandFilter.receive` did with a command."""

    ACCEPTED = 'accepted'
    CLAMPED = 'clamped'
    REJECTED = 'rejected'


class CommandFilter:
    """The last valid command, clamped to the limits, and its age for the watchdog.

    With ``delay`` (s) a command acts from ``delay`` after its arrival; until the first one
    acts the robot is commanded zero. Times are in seconds of whatever clock the caller steps
    with (wall or simulated).
    """

    def __init__(self, limits: Limits, timeout: float, delay: float = 0.0) -> None:
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ValueError(f'cmd_delay must be finite and >= 0, got {delay}')
        self.limits = limits
        self.timeout = timeout
        self.delay = float(delay)
        self.v = 0.0
        self.w = 0.0
        self.stamp: float | None = None
        self._queue: list[tuple[float, float, float]] = []  # (arrival, v, w), oldest first

    def receive(self, v: float, w: float, now: float) -> Verdict:
        """Take a command arriving at ``now``; a non-finite one is ignored (REJECTED)."""
        if not (math.isfinite(v) and math.isfinite(w)):
            return Verdict.REJECTED
        self.v, self.w, clamped = clamp_to_limits(v, w, self.limits)
        self.stamp = now
        self._queue.append((now, self.v, self.w))
        return Verdict.CLAMPED if clamped else Verdict.ACCEPTED

    def timed_out(self, now: float) -> bool:
        """True when a command was received once but none for longer than ``timeout``."""
        return self.stamp is not None and now - self.stamp > self.timeout

    def command(self, now: float) -> tuple[float, float]:
        """The command to apply at ``now``: zero before the first and after a timeout.

        Clamped again to the current limits, which may have changed since it arrived.
        """
        if self.stamp is None or self.timed_out(now):
            return 0.0, 0.0
        acting = [c for c in self._queue if c[0] + self.delay <= now + 1e-9]
        if not acting:
            return 0.0, 0.0  # nothing has reached the wheels yet
        self._queue = self._queue[len(acting) - 1 :]  # older ones never act again
        v, w, _ = clamp_to_limits(acting[-1][1], acting[-1][2], self.limits)
        return v, w

    def segments(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        """The commands over ``[t0, t1)`` as ``(duration, v, w)`` pieces: a delayed command
        that starts to act inside the interval (one sent between two steps: a late frame's
        answer, or steps of a jittered length) acts from then, as a base's does and as the
        ROS-free plant has it (``ibvs_ilqg_ros/ibvs_ilqg_ros/core/actuation.py``), not from
        the next step."""
        acts = {a + self.delay for a, _, _ in self._queue}
        cuts = sorted(c for c in acts if t0 + 1e-9 < c < t1 - 1e-9)
        pieces, t = [], t0
        for c in [*cuts, t1]:
            if c > t:
                pieces.append((c - t, *self.command(t)))
            t = c
        return pieces

"""What a robot base does with the commands it is sent: a delay, then acceleration limits.

A command sent at time ``t`` acts from ``t + delay``; the applied velocity then follows it
under the acceleration limits ``a_max`` (m/s^2) and ``alpha_max`` (rad/s^2), 0 = unlimited.
Each stretch of constant command is integrated along the exact arc of the unicycle
(``common.geometry.integrate_unicycle``) with the velocity reached at the stretch's start held
over it (the semantics of ``ibvs_sim_ros.core.robot.rate_limit``). The controller predicts the
measured state forward with it (``policy.ControlPolicy``) and the ROS-free plant of
``closed_loop.run`` moves with it, so with known effects the prediction is exact. No rclpy.
"""

from __future__ import annotations

import math

import numpy as np

from ibvs_ilqg_ros.common.geometry import Pose, integrate_unicycle

_EPS = 1e-9  # s: a command acting at t acts at every time within _EPS of it


def rate_limited(u: np.ndarray, applied: np.ndarray, a_max: float, alpha_max: float, dt: float):
    """The velocity reachable from ``applied`` towards ``u`` within ``dt`` (0 limit: at once)."""
    out = np.array(u, dtype=float)
    for i, lim in enumerate((a_max, alpha_max)):
        if lim > 0.0:
            out[i] = min(max(out[i], applied[i] - lim * dt), applied[i] + lim * dt)
    return out


class Actuation:
    """The commands sent so far, what acts when, and the motion they produce."""

    def __init__(self, delay: float = 0.0, a_max: float = 0.0, alpha_max: float = 0.0) -> None:
        for name, v in (('delay', delay), ('a_max', a_max), ('alpha_max', alpha_max)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'{name} = {v!r}: must be finite and >= 0')
        self.delay, self.a_max, self.alpha_max = float(delay), float(a_max), float(alpha_max)
        self._sent: list[tuple[float, np.ndarray]] = []  # (time it acts, command), in order
        self.gains = np.ones(2)  # the base executes gains x the command (v, w)

    def set_delay(self, delay: float) -> None:
        """A new delay for the commands recorded and to come (an identified delay)."""
        delay = float(delay)
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ValueError(f'delay = {delay!r}: must be finite and >= 0')
        shift, self.delay = delay - self.delay, delay
        if shift:
            self._sent = [(a + shift, c) for a, c in self._sent]

    def reset(self) -> None:
        """Forget every command (the base is taken to be at rest, commanded zero)."""
        self._sent.clear()

    def send(self, t: float, u: np.ndarray) -> None:
        """Record ``u`` sent at ``t``; it acts from ``t + delay``."""
        act = float(t) + self.delay
        while self._sent and self._sent[-1][0] >= act - _EPS:
            self._sent.pop()  # a later send replaces one that has not acted yet
        self._sent.append((act, np.array(u, dtype=float)))

    def prune(self, t: float) -> None:
        """Drop commands superseded before ``t`` (keeps the one acting at ``t``)."""
        while len(self._sent) > 1 and self._sent[1][0] <= t + _EPS:
            self._sent.pop(0)

    def command_at(self, t: float) -> np.ndarray:
        """The command acting at ``t``: the last one sent that acts by then, else zero."""
        u = np.zeros(2)
        for act, cmd in self._sent:
            if act <= t + _EPS:
                u = cmd
            else:
                break
        return u.copy()

    def pending(self) -> list[tuple[float, np.ndarray]]:
        """(time it acts, command) of every recorded command, oldest first."""
        return [(a, c.copy()) for a, c in self._sent]

    def move(
        self, pose: Pose, applied: np.ndarray, t0: float, t1: float, step: float | None = None
    ) -> tuple[Pose, np.ndarray]:
        """The pose and applied velocity at ``t1`` from ``pose`` moving with ``applied`` at ``t0``.

        Stretches end where a command starts to act and, with ``step``, every ``step`` seconds
        after ``t0`` (the rate limit re-applies each period, as a base's control loop does).
        """
        applied = np.array(applied, dtype=float)
        if not t1 > t0 + _EPS:
            return pose, applied
        cuts = {t1}
        cuts.update(a for a, _ in self._sent if t0 + _EPS < a < t1 - _EPS)
        if step is not None and step > 0.0:
            k = 1
            while t0 + k * step < t1 - _EPS:
                cuts.add(t0 + k * step)
                k += 1
        t = t0
        for c in sorted(cuts):
            dt = c - t
            if dt <= _EPS:
                continue
            u = self.gains * self.command_at(t)
            applied = rate_limited(u, applied, self.a_max, self.alpha_max, dt)
            pose = integrate_unicycle(pose, float(applied[0]), float(applied[1]), dt)
            t = c
        return pose, applied

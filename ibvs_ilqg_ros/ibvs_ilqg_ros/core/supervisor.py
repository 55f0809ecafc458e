"""What the controller node does around the solve: stale input, goal hysteresis, fallback plans.

The iLQG core only maps a state to a plan. A node driving a robot must also decide when not to
trust its input (a feature or an odometry message older than a timeout, or none yet), when the
goal is reached (with hysteresis, so pixel noise does not toggle the robot between stopping and
moving), and what to send when a solve fails (the previous plan's next input while it is still
valid, else zero). Those decisions live here, as plain Python that tests can drive
without ROS. Times are seconds on the node's clock (simulated time when ``use_sim_time``).
No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Why the node holds (sends zero) instead of solving; also the diagnostic message.
NO_CAMERA_INFO = 'no camera_info yet'
NO_FEATURE = 'no feature yet'
NO_ODOM = 'no odometry yet'
STALE_FEATURE = 'feature stale (lost)'
STALE_ODOM = 'odometry stale'
WALL_STALE_FEATURE = 'feature stale (lost) on wall time: no feature since the last answer'
WALL_STALE_ODOM = 'odometry stale on wall time: none since the last answer'


def input_problem(
    now: float,
    feature_time: float | None,
    odom_time: float | None,
    have_camera_info: bool,
    feature_timeout: float,
    odom_timeout: float,
) -> str | None:
    """The reason not to solve now, or None when every input is present and fresh.

    Ages are ``now`` minus the arrival time; a negative age (clock reset, e.g. a restarted
    simulation) counts as fresh rather than as stale forever.
    """
    if not have_camera_info:
        return NO_CAMERA_INFO
    if feature_time is None:
        return NO_FEATURE
    if now - feature_time > feature_timeout:
        return STALE_FEATURE
    if odom_time is None:
        return NO_ODOM
    if now - odom_time > odom_timeout:
        return STALE_ODOM
    return None


def wall_input_problem(
    now: float,
    feature_wall: float,
    odom_wall: float,
    answered_wall: float,
    feature_timeout: float,
    odom_timeout: float,
    since_wall: float = -math.inf,
) -> str | None:
    """The same timeouts on wall time (``time.monotonic()`` seconds), or None.

    With ``use_sim_time`` the node clock is ``/clock``: a simulator that dies stops it, and
    ages measured on it never grow. A stopped clock is itself a lost input, so the ages are
    also measured on wall time, from the latest of the arrival, the node's last answer (in
    lock-step the next input only comes after the answer, however long the solve took) and
    ``since_wall`` (:class:`WallAges`: the clock's last advance, the node's own resume).
    """
    if now - max(feature_wall, answered_wall, since_wall) > feature_timeout:
        return WALL_STALE_FEATURE
    if now - max(odom_wall, answered_wall, since_wall) > odom_timeout:
        return WALL_STALE_ODOM
    return None


class WallAges:
    """Where wall-time input ages start besides arrivals and answers.

    - The node clock's last advance: a clock that still runs (a live ``/clock``, or no
      simulated time at all) makes the ages measured on it the authority; the wall check is
      for a clock that stopped. In lock-step the clock moves once per answered step, so
      a healthy loop whose perception or simulator needs longer than the timeout on a loaded
      machine (a first image, a compile on another core) is not a lost input.
    - The node's own resume: when the checks stopped for longer than ``gap_s`` (the process
      was suspended, or starved of CPU), the wall time that passed says nothing about the
      inputs; they get a full timeout from the resume.
    """

    def __init__(self, gap_s: float) -> None:
        self.gap_s = gap_s
        self._clock_ns: int | None = None
        self._last_check = -math.inf
        self.since = -math.inf

    def update(self, clock_ns: int, wall: float) -> float:
        """Record one check at node-clock ``clock_ns`` and wall time ``wall``; the start of
        the ages (``wall_input_problem``'s ``since_wall``)."""
        if clock_ns != self._clock_ns:
            self._clock_ns = clock_ns
            self.since = wall
        elif wall - self._last_check > self.gap_s:
            self.since = wall
        self._last_check = wall
        return self.since


class HoldLatch:
    """Sends one zero command when a hold starts, then stays quiet until fresh input returns."""

    def __init__(self) -> None:
        self.reason: str | None = None

    def enter(self, reason: str) -> bool:
        """Record a hold for ``reason``; True when this starts it (a zero must be sent now)."""
        first = self.reason is None
        self.reason = reason
        return first

    def release(self) -> bool:
        """Input is fresh again; True when a hold just ended (the warm start is then stale)."""
        was = self.reason is not None
        self.reason = None
        return was


@dataclass(frozen=True)
class GoalTolerance:
    """Goal test with hysteresis (pixel error px, heading error deg).

    The robot is at the goal once inside ``(px, deg)``, or once inside ``(settle_px,
    settle_deg)`` for ``settle_steps`` steps in a row (0: never): a unicycle corrects the last
    fraction of a degree only by a parking manoeuvre, so a controller may hover there, and
    it is better parked. It resumes once beyond ``(resume_px, resume_deg)`` for
    ``resume_steps`` steps in a row, so a single noisy measurement does not move it. Keep the
    resume band inside the tolerance that counts as success: a robot pushed out of it then
    re-approaches instead of staying parked outside.
    """

    px: float = 0.5
    deg: float = 0.15
    resume_px: float = 3.0
    resume_deg: float = 1.0
    settle_px: float = 0.0
    settle_deg: float = 0.0
    settle_steps: int = 0
    resume_steps: int = 1

    def __post_init__(self) -> None:
        for name in ('px', 'deg', 'resume_px', 'resume_deg', 'settle_px', 'settle_deg'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'goal tolerance {name} = {v!r}: must be finite and >= 0')
        if self.resume_px < self.px or self.resume_deg < self.deg:
            raise ValueError(
                f'resume tolerances ({self.resume_px} px, {self.resume_deg} deg) must be >= '
                f'the goal tolerances ({self.px} px, {self.deg} deg)'
            )
        if self.settle_steps > 0 and (
            self.resume_px < self.settle_px or self.resume_deg < self.settle_deg
        ):
            raise ValueError(
                f'resume tolerances ({self.resume_px} px, {self.resume_deg} deg) must be >= '
                f'the settle tolerances ({self.settle_px} px, {self.settle_deg} deg)'
            )
        for name, low in (('settle_steps', 0), ('resume_steps', 1)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= 10_000:
                raise ValueError(f'goal {name} = {v!r}: must be an integer in [{low}, 10000]')


class GoalLatch:
    """Whether the robot is at the goal, from the pixel and heading errors (goal hysteresis)."""

    def __init__(self, tolerance: GoalTolerance) -> None:
        self.tolerance = tolerance
        self.reset()

    def reset(self) -> None:
        """Not at the goal, nothing counted (a new approach)."""
        self.at_goal = False
        self._settling = 0  # steps in a row inside the settle tolerance
        self._leaving = 0  # steps in a row beyond the resume tolerance

    def update(self, error_px: float, error_deg: float) -> bool:
        """Feed |pixel error| (px) and |heading error| (deg); returns the new at-goal state."""
        t = self.tolerance
        if self.at_goal:
            beyond = error_px > t.resume_px or error_deg > t.resume_deg
            self._leaving = self._leaving + 1 if beyond else 0
            if self._leaving >= t.resume_steps:
                self.at_goal, self._leaving, self._settling = False, 0, 0
            return self.at_goal
        settling = t.settle_steps > 0 and error_px <= t.settle_px and error_deg <= t.settle_deg
        self._settling = self._settling + 1 if settling else 0
        if (error_px <= t.px and error_deg <= t.deg) or (
            t.settle_steps > 0 and self._settling >= t.settle_steps
        ):
            self.at_goal, self._settling, self._leaving = True, 0, 0
        return self.at_goal


class PlanFallback:
    """The last successful plan, to fall back on when a solve fails.

    The plan's input ``k`` was meant for ``k T`` seconds after the plan was made, so after a
    failure the node applies the input at ``round(age / T)`` (at least 1: input 0 was already
    sent). Past the horizon, or with no plan, there is nothing valid and the node sends zero.
    """

    def __init__(self) -> None:
        self._inputs: np.ndarray | None = None
        self._time = 0.0
        self._T = 1.0

    def store(self, inputs: np.ndarray, time: float, T: float) -> None:
        """Keep a successful plan (N, 2), made at ``time`` with sampling period ``T``."""
        inputs = np.asarray(inputs, dtype=float)
        if inputs.ndim != 2 or inputs.shape[1] != 2 or not np.all(np.isfinite(inputs)):
            self._inputs = None
            return
        self._inputs, self._time, self._T = inputs.copy(), float(time), float(T)

    def clear(self) -> None:
        """Forget the plan (after a hold: it was made for a situation that is gone)."""
        self._inputs = None

    def next_input(self, now: float, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray | None:
        """The plan's input for ``now``, clamped to the bounds; None when no valid one exists."""
        if self._inputs is None:
            return None
        k = max(1, round((now - self._time) / self._T))
        if k >= len(self._inputs):
            return None
        return np.clip(self._inputs[k], u_min, u_max)


def safe_command(u: np.ndarray, u_min: np.ndarray, u_max: np.ndarray) -> np.ndarray | None:
    """``u`` clamped to the bounds, or None when it is not a finite 2-vector."""
    u = np.asarray(u, dtype=float)
    if u.shape != (2,) or not np.all(np.isfinite(u)):
        return None
    return np.clip(u, u_min, u_max)

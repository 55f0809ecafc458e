"""When a run has reached its goal, and the run's summary (``summary.json``) from its bag.

The orchestrator watches ``ibvs/error`` live with :class:`GoalWatch` to stop the run; the summary
applies the same test to the recorded error series, so the verdict can be checked from the bag.
No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.tools.bag_io import Run, absolute, latencies_ms


@dataclass(frozen=True)
class Goal:
    """The goal: pixel error (norm) and heading error below tolerances for ``hold_s`` (sim s)."""

    px_tol: float = 1.0
    deg_tol: float = 0.5
    hold_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ('px_tol', 'deg_tol', 'hold_s'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f'goal {name} = {v}: must be finite and >= 0')

    def inside(self, ex_px: float, ey_px: float, etheta: float) -> bool:
        return math.hypot(ex_px, ey_px) < self.px_tol and abs(math.degrees(etheta)) < self.deg_tol


class GoalWatch:
    """Feeds on error samples in time order; ``held`` once inside the goal for ``hold_s``."""

    def __init__(self, goal: Goal) -> None:
        self.goal = goal
        self.since: float | None = None
        self.held = False

    def update(self, stamp_s: float, ex_px: float, ey_px: float, etheta: float) -> bool:
        values = (stamp_s, ex_px, ey_px, etheta)
        if all(math.isfinite(v) for v in values) and self.goal.inside(ex_px, ey_px, etheta):
            if self.since is None:
                self.since = stamp_s
            self.held = stamp_s - self.since >= self.goal.hold_s
        else:
            self.since, self.held = None, False
        return self.held


def goal_held(run: Run, goal: Goal) -> bool:
    """Whether the recorded error ends inside the goal, held for ``goal.hold_s``."""
    watch = GoalWatch(goal)
    fields = ('stamp_s', 'ex_px', 'ey_px', 'etheta')
    for sample in zip(*(run.column(f) for f in fields), strict=True):
        watch.update(*sample)
    return watch.held


def first_held(run: Run, goal: Goal) -> int | None:
    """Row of ``run.error`` at which the goal was first held for ``goal.hold_s`` (None: never).

    In lock-step it names the same step in every run, while how many steps follow it before
    the run is stopped depends on the wall clock (msg_conventions.md, reproducibility).
    """
    watch = GoalWatch(goal)
    fields = ('stamp_s', 'ex_px', 'ey_px', 'etheta')
    for i, sample in enumerate(zip(*(run.column(f) for f in fields), strict=True)):
        if watch.update(*sample):
            return i
    return None


def summarize(
    run: Run,
    goal: Goal,
    *,
    wall_time_s: float,
    nodes_exit: dict[str, int],
    bag: str = 'bag',
    namespace: str = '',
) -> dict:
    """The summary schema (msg_conventions.md), computed from the bag's series."""
    if len(run.clock):
        sim_time = float(run.clock[-1, 1] - run.clock[0, 1])
    elif len(run.error):
        sim_time = float(run.column('stamp_s')[-1] - run.column('stamp_s')[0])
    else:
        sim_time = 0.0
    if len(run.error):
        final = [float(run.column(f)[-1]) for f in ('ex', 'ey', 'etheta')]
        final_px = [float(run.column(f)[-1]) for f in ('ex_px', 'ey_px')]
        solve = run.column('solve_ms')
    else:
        final, final_px, solve = [math.nan] * 3, [math.nan] * 2, np.zeros(0)
    held = first_held(run, goal)
    if held is not None:
        at_goal = {
            'stamp_s': float(run.column('stamp_s')[held]),
            'step': held + 1,
            'error_px': [float(run.column(f)[held]) for f in ('ex_px', 'ey_px')],
            'error_deg': abs(math.degrees(float(run.column('etheta')[held]))),
        }
    else:
        at_goal = None
    max_cmd = np.abs(run.cmd[:, 1:]).max(axis=0).tolist() if len(run.cmd) else [0.0, 0.0]
    lat = latencies_ms(run)
    return {
        'converged': bool(goal_held(run, goal)),
        'sim_time_s': sim_time,
        'wall_time_s': float(wall_time_s),
        'steps': int(len(run.error)),
        'final_error': final,
        'final_error_px': final_px,
        'final_error_deg': abs(math.degrees(final[2])),
        'max_abs_cmd': [float(v) for v in max_cmd],
        'bag': bag,
        'storage': run.storage,
        'message_counts': dict(sorted(run.counts.items())),
        'latency_ms': {
            'median': float(np.median(lat)) if len(lat) else math.nan,
            'p99': float(np.percentile(lat, 99)) if len(lat) else math.nan,
            'samples': len(lat),
        },
        'nodes_exit': dict(nodes_exit),
        # Fields beyond the schema.
        'goal': {'px_tol': goal.px_tol, 'deg_tol': goal.deg_tol, 'hold_s': goal.hold_s},
        # the step at which the goal was first held: the same in every lock-step run
        'goal_held': at_goal,
        'solve_ms': {
            'median': float(np.median(solve)) if len(solve) else math.nan,
            'max': float(np.max(solve)) if len(solve) else math.nan,
        },
        'cmd_vel_count': run.counts.get(absolute(conventions.CMD_VEL, namespace), 0),
    }

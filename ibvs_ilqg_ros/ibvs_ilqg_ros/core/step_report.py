"""What a policy step tells the world: diagnostics level, message, fields and warnings.

``nodes/controller_node.py`` publishes what :class:`StepReporter` writes for each
``core/policy.py`` ``PolicyStep``; the mapping from a step's status and its solve's result to a
level and a message lives here, without rclpy, so it is tested without a node.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.text import plain
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.planner import MpcResult
from ibvs_ilqg_ros.core.policy import (
    AT_GOAL,
    BAD_MEASUREMENT,
    DEAD_RECKONING,
    DIVERGED,
    FALLBACK_PLAN,
    FALLBACK_ZERO,
    NO_MEASUREMENT,
    PolicyStep,
)

# this many control steps in a row longer than the period T make /diagnostics an ERROR
OVERRUNS_ERROR = 3


class Level(IntEnum):
    """diagnostic_msgs/DiagnosticStatus levels (the node maps them onto the message's bytes)."""

    OK = 0
    WARN = 1
    ERROR = 2


@dataclass
class StepReport:
    """One step's report. ``warnings``: (kind, text), each throttled by its kind; ``error``:
    the error topic's (solve_ms, cost, iterations), None when nothing is published on it;
    ``path``: the plan's inputs to draw, None for none."""

    level: Level
    message: str
    info: dict[str, str]
    error_px: np.ndarray | None = None
    warnings: list[tuple[str, str]] = field(default_factory=list)
    error: tuple[float, float, int] | None = None
    path: np.ndarray | None = None


class StepReporter:
    """Writes the report of each step; counts the infeasible plans applied (robust mode)."""

    def __init__(self) -> None:
        self.infeasible_plans = 0

    def report(
        self,
        step: PolicyStep,
        config: ControllerConfig,
        camera: PinholeCamera,
        measured: tuple[float, float],
        normalized: tuple[float, float],
        mode: str,
        counters: Mapping[str, int],
    ) -> StepReport:
        """The report of ``step``: ``measured`` is the feature as received (px or normalised),
        ``normalized`` the state's (x, y) from it, ``mode`` the mode's text, ``counters`` the
        node's input counters (reported as they are)."""
        if step.status == BAD_MEASUREMENT:
            reason = (
                f'bad feature ({plain(measured[0])}, {plain(measured[1])}) -> (x, y) = '
                f'({plain(normalized[0])}, {plain(normalized[1])}): needs finite y > 0'
            )
            return StepReport(
                Level.WARN, reason, {'mode': mode}, warnings=[('bad', reason + ', sent zero')]
            )
        base = {} if step.base is None else step.base.diagnostics()
        if step.pitch is not None:
            base.update(step.pitch.diagnostics())
        if step.status == NO_MEASUREMENT or step.error is None:
            reason = f'{step.failure or "no measurement"}: sent zero'
            return StepReport(
                Level.WARN, reason, {'mode': mode, **base}, warnings=[('none', reason)]
            )
        e = step.error
        e_px = np.array(camera.pixel_offset(e[0], e[1]))
        info = {
            'error': f'({e[0]:.6f}, {e[1]:.6f}, {e[2]:.6f})',
            'error_px': f'{step.error_px:.3f}',
            'error_deg': f'{step.error_deg:.4f}',
            'mode': mode,
            **{k: str(v) for k, v in counters.items()},
            'depth_m': f'{step.depth:.3f}',
            'depth_bound_m': f'{step.depth_bound:.3f}',
            **base,
        }
        no_solve = (0.0, -1.0, 0)
        if step.status == DIVERGED:
            warn = ('diverged', f'{step.failure} (set a parameter or restart to resume)')
            return StepReport(
                Level.ERROR, f'diverged, stopped: {step.failure}', info, e_px, [warn], no_solve
            )
        if step.status == AT_GOAL:
            return StepReport(Level.OK, 'goal reached, holding', info, e_px, [], no_solve)
        if step.status in (FALLBACK_PLAN, FALLBACK_ZERO):
            used = 'the previous plan' if step.status == FALLBACK_PLAN else 'zero'
            warnings = [] if step.repeated else [('fallback', f'{step.failure}; applying {used}')]
            info.update(fallback=f'{step.failure}; applied {used}', solve_ms=f'{step.solve_ms:.3f}')
            error = (step.solve_ms, -1.0, 0)
            return StepReport(Level.WARN, f'fallback to {used}', info, e_px, warnings, error)
        return self._solved(step, config, info, e_px)

    def _solved(
        self, step: PolicyStep, config: ControllerConfig, info: dict[str, str], e_px: np.ndarray
    ) -> StepReport:
        result, u = step.result, step.u
        path = result.inputs if result.inputs is not None and not step.repeated else None
        cost = float(result.cost) if math.isfinite(result.cost) else -1.0
        info.update(
            cost=f'{cost:.6g}',
            iterations=str(result.iterations),
            solve_ms=f'{step.solve_ms:.3f}',
            u=f'({u[0]:.4f}, {u[1]:.4f})',
        )
        error = (step.solve_ms, cost, result.iterations)
        if not isinstance(result, MpcResult):  # a control law: no plan, no budget
            if step.status == DEAD_RECKONING:
                level, message = Level.WARN, 'controlling without a new feature (dead reckoning)'
                return StepReport(level, message, info, e_px, [], error, path)
            return StepReport(Level.OK, 'controlling', info, e_px, [], error, path)
        info['converged'] = str(result.converged)
        warnings: list[tuple[str, str]] = []
        # a plan that leaves the image is applied (it is the best there is) but never
        # silently: WARN with its excess, and a count for the run's statistics
        excess = result.pixel_bound_excess
        if math.isfinite(excess):
            info['pixel_bound_excess_px'] = f'{excess:.3f}'
        # the real-time budget: a step longer than the period is a WARN, several in a row an
        # ERROR (the robot acts on stale commands); a budget cut is reported with the count
        info.update(
            overruns=str(result.overruns),
            overruns_in_a_row=str(result.overruns_in_a_row),
            budget_exhausted=str(result.budget_exhausted),
        )
        if not result.feasible:
            if not step.repeated:
                self.infeasible_plans += 1
            info['infeasible_plans'] = str(self.infeasible_plans)
            margin = config.margin
            warnings.append(
                (
                    'infeasible',
                    f'plan leaves the image by {excess - margin:.2f} px'
                    if excess > margin
                    else f'plan breaks its pixel bounds: {excess:.2f} px into the {margin:g} px '
                    'margin',
                )
            )
        if result.overruns_in_a_row >= OVERRUNS_ERROR:
            text = f'{result.overruns_in_a_row} control steps in a row overran T = {config.T} s'
            warnings.append(('overrun', text))
            level, message = Level.ERROR, 'controlling, steps overrun the period'
        elif result.overrun:
            level, message = Level.WARN, 'controlling, step overran the period'
        elif not result.feasible:
            level, message = Level.WARN, 'controlling, plan infeasible'
        elif step.at_goal:
            level, message = Level.OK, 'goal reached, regulating'
        elif step.status == DEAD_RECKONING:
            level, message = Level.WARN, 'controlling without a new feature (dead reckoning)'
        else:
            level, message = Level.OK, 'controlling'
        return StepReport(level, message, info, e_px, warnings, error, path)

"""What every receding-horizon planner of the controller shares (``mpc.MpcController``,
``rate_plan.RateMpc``): the :class:`Planner` protocol the policy calls, the result it returns,
and the pieces both solve with (cost and solver settings from the configuration, the heading
branch, the second guess, the stall test, the overrun count).

Per-step data reaches a planner through :meth:`Planner.shape` (the depth bound as the pixel
rows' ``y_min``, the share of the heading weight): numbers changed on the live problem, as
acados' ``cost_set``/``constraints_set`` do, not a new configuration and a rebuild. No rclpy
import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvs, ClassicIbvsConfig
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.constrained import ConstrainedSettings
from ibvs_ilqg_ros.core.cost import Cost, LorentzianCost, QuadraticCost
from ibvs_ilqg_ros.core.ilqg import IlqgSettings
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.visibility import pixel_distance


@dataclass(frozen=True)
class Shaping:
    """Per-step data of a plan (``ControlPolicy`` sets it each step): the pixel rows'
    smallest normalised ``y`` (the depth bound) and the share of ``W1``'s heading weight."""

    y_min: float
    heading_weight: float = 1.0


class Planner(Protocol):
    """A receding-horizon planner as ``core/policy.py`` uses it."""

    @property
    def config(self) -> ControllerConfig: ...

    shaping: Shaping

    def set_config(self, config: ControllerConfig) -> None: ...

    def shape(self, shaping: Shaping) -> None: ...

    def reset(self) -> None: ...

    def solve(self, state: ArrayLike, u_prev: ArrayLike | None = None) -> MpcResult: ...


def shape_cost(cost: Cost, config: ControllerConfig, heading_weight: float) -> None:
    """The Lorentzian cost's heading weight set to ``heading_weight`` times the configured
    ``W1[2]`` on the live cost (a quadratic cost has no ``W1``)."""
    if isinstance(cost, LorentzianCost):
        cost.W1 = np.array([config.W1[0], config.W1[1], config.W1[2] * heading_weight])


@dataclass
class MpcResult:
    """One control step's answer (see the package docs, docs/controller.md)."""

    u: np.ndarray  # (2,) input (v, w) to apply, clamped, always finite (zero on a failed solve)
    u_unclamped: np.ndarray  # (2,) before clamping
    states: np.ndarray  # (N+1, 3) predicted paper states (x, y, theta), states[0] = current
    inputs: np.ndarray  # (N, 2) planned inputs
    cost: float
    iterations: int
    regularization: float
    input_bound_excess: float  # largest input-bound excess of the plan before clamping
    converged: bool
    success: bool  # False on a failed solve: then u is a safe stop, not the plan
    solve_time_s: float
    message: str
    # the plan's largest pixel-bound excess (px, states 1..N; <= 0 inside the margin, above
    # the margin: outside the image) and whether it satisfies, within feasibility_tol_px, the
    # rows it was solved under (robust mode: from inside the margin band a plan may start in
    # it, visibility.tube_offsets) or the margin (paper mode, reported only)
    pixel_bound_excess: float = math.nan
    feasible: bool = True
    # real-time budget (robust mode): the step stopped on its budget (step_iterations or
    # step_time_budget) and used the best feasible plan so far; the step took longer than
    # the period T; how many steps in a row did, and how many since the start
    budget_exhausted: bool = False
    overrun: bool = False
    overruns_in_a_row: int = 0
    overruns: int = 0
    second_guess: bool = False  # the second guess ran at this step (robust mode)


@dataclass
class Overruns:
    """Steps that took longer than the period T: since the start, and in a row."""

    total: int = 0
    in_a_row: int = 0

    def count(self, elapsed_s: float, T: float) -> bool:
        """Record one step's wall time; True when it overran."""
        overrun = elapsed_s > T
        self.total += int(overrun)
        self.in_a_row = self.in_a_row + 1 if overrun else 0
        return overrun


def make_cost(config: ControllerConfig) -> Cost:
    """The configured performance index (docs/spec.md §3)."""
    if config.cost == 'quadratic':
        return QuadraticCost(config.Qw, config.Rw, config.Pw)
    return LorentzianCost(config.W1, config.Rw, config.W2, config.r, config.WN)


def make_settings(config: ControllerConfig, max_iterations: int | None = None) -> IlqgSettings:
    """Solver settings from the configuration (``max_iterations`` overrides, for the dual)."""
    return IlqgSettings(
        max_iterations=config.max_iterations if max_iterations is None else max_iterations,
        tol_cost=config.tol_cost,
        tol_grad=config.tol_grad,
        mu_min=config.mu_min,
        mu_max=config.mu_max,
        mu_factor=config.mu_factor,
        line_search_factor=config.line_search_factor,
        line_search_steps=config.line_search_steps,
        accept_ratio=config.accept_ratio,
        second_order=config.second_order,
    )


def make_constrained_settings(config: ControllerConfig) -> ConstrainedSettings:
    """Robust mode's constrained solver (constrained.py) from the configuration."""
    c = config
    return ConstrainedSettings(
        inner=make_settings(c),
        later=make_settings(c, c.al_inner_iterations),
        outer_iterations=c.al_iterations,
        rho_init=c.al_mu,
        phi=c.al_phi,
        project_tol=c.al_tol_px,
        feasibility_tol=c.feasibility_tol_px,
        max_iterations=c.step_iterations or None,
        max_time_s=c.step_time_budget or None,
    )


def heading_branch(e2: float, previous: float | None, hysteresis_deg: float) -> float:
    """The heading error ``e2`` (wrapped to [-pi, pi)) moved by whole turns to the branch of
    ``previous`` (the last solve's) while that stays within 180 + ``hysteresis_deg`` degrees.

    Near 180 deg off, the wrapped error jumps between +pi and -pi as the heading dithers, and
    each jump turns the plan the other way round (a warm start on the other branch): the robot
    rocks on the spot of the wrap. Kept on one branch, it turns one way until past it.
    """
    if previous is None or hysteresis_deg <= 0.0 or not math.isfinite(previous):
        return e2
    turns = round((previous - e2) / (2.0 * math.pi))
    moved = e2 + 2.0 * math.pi * turns
    return moved if abs(moved) <= math.pi + math.radians(hysteresis_deg) else e2


def other_branch(e2: float, hysteresis_deg: float) -> float | None:
    """The heading error ``e2`` one turn the other way round when that is within 180 +
    ``hysteresis_deg`` degrees too (None: it is not, or the hysteresis is 0).

    Near 180 deg off both ways round are about as far, but the plan's cost is not periodic:
    on one branch, a turn that centres the feature crosses 180 deg and costs heading although
    it brings the true heading closer. A first solve tries both branches (the solve of lower
    cost keeps its branch, ``heading_branch``); from 12 to 23 m away and 170 deg off, the
    wrapped branch alone reversed for 4 s before it turned and approached.
    """
    if hysteresis_deg <= 0.0:
        return None
    moved = e2 - 2.0 * math.pi if e2 > 0.0 else e2 + 2.0 * math.pi
    return moved if abs(moved) <= math.pi + math.radians(hysteresis_deg) else None


def better_plan(alt, res) -> bool:
    """``alt`` succeeds, keeps the bounds and costs less than ``res`` (or ``res`` failed or
    does not keep them)."""
    if not (alt.success and alt.feasible):
        return False
    return not (res.success and res.feasible) or alt.cost < res.cost


def solve_both_branches(attempt, x0: np.ndarray, turn: float | None, save, restore):
    """``attempt(x0)``, an outcome led by its result and its iterations; with ``turn``
    (``other_branch``) also ``attempt`` from ``x0`` with the heading error ``turn``, from the
    warm start of before the first (``save()`` takes it, ``restore`` puts it back). The better
    plan (``better_plan``) wins and keeps the warm start it left.

    Returns ``(start, outcome, iterations)``: the start kept, its attempt's outcome and the
    iterations of both attempts.
    """
    if turn is None:
        first = attempt(x0)
        return x0, first, first[1]
    before = save()
    first = attempt(x0)
    kept = save()
    restore(before)
    x1 = x0.copy()
    x1[2] = turn
    alt = attempt(x1)
    if better_plan(alt[0], first[0]):
        return x1, alt, first[1] + alt[1]
    restore(kept)
    return x0, first, first[1] + alt[1]


def plan_stalled(config: ControllerConfig, bounds, e0: np.ndarray, e_end: np.ndarray) -> bool:
    """``MpcController._stalled`` for the errors ``e0`` now and ``e_end`` at the plan's end."""
    target = np.asarray(config.target, dtype=float)
    now = pixel_distance(np.asarray(e0[:3]) + target, target, bounds)
    end = pixel_distance(np.asarray(e_end[:3]) + target, target, bounds)
    return end >= config.stall_px and end > (1.0 - config.stall_progress) * now


def ibvs_rollout(
    config: ControllerConfig, model: ErrorModel, e0: np.ndarray, u_prev=None, du_max=None
) -> np.ndarray:
    """The classic IBVS law (interaction at the current features) rolled out over the horizon
    on the plan's model from the error ``e0``: the second guess's inputs. With ``u_prev`` and
    ``du_max`` each input is within ``du_max`` of the one before (acceleration limits)."""
    c = config
    target = np.asarray(c.target, dtype=float)
    law = ClassicIbvs(
        ClassicIbvsConfig(
            h=c.h, target=c.target, u_min=c.u_min, u_max=c.u_max, interaction='current'
        )
    )
    e = np.array(e0[:3], dtype=float)
    u = None if u_prev is None else np.array(u_prev, dtype=float)
    guess = np.zeros((c.N, 2))
    for k in range(c.N):
        if not e[1] + target[1] > 0.0:
            if u is not None:  # hold the last input: the rate guess stays a valid rollout
                guess[k:] = u
            break
        want = law.solve(e + target).u
        if u is not None and du_max is not None:
            want = u + np.clip(want - u, -du_max, du_max)
            u = want
        guess[k] = want
        e = model.step(e, guess[k])
    return guess


def input_bound_excess(inputs: np.ndarray, u_min: ArrayLike, u_max: ArrayLike) -> float:
    """Largest excess of any planned input over its bounds (0 when all are inside)."""
    lo = np.asarray(u_min, dtype=float)
    hi = np.asarray(u_max, dtype=float)
    if inputs.size == 0:
        return 0.0
    return float(max(0.0, np.max(inputs - hi), np.max(lo - inputs)))

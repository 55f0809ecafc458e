"""The receding-horizon controller (docs/spec.md §4-5): one iLQG solve per control step, warm
started.

``MpcController.solve(state)`` takes the current paper state ``(x, y, theta)``, optimises the
inputs over the next N steps towards the configured target and returns the first input,
clamped to ``[u_min, u_max]`` (a real robot must never see more), with the predicted trajectory
and solve statistics. Input constraints: ``box`` (box-constrained iLQG, the default) or
``dual`` (the paper's dual-gradient scheme, eqs 11-15, kept to reproduce it). No rclpy import.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.constrained import (
    ConstrainedResult,
    ConstrainedWarm,
    solve_constrained,
)
from ibvs_ilqg_ros.core.cost import (
    InputDualTerm,
    SumCost,
    trajectory_cost,
)
from ibvs_ilqg_ros.core.ilqg import IlqgResult, Termination, solve
from ibvs_ilqg_ros.core.model import ErrorModel, check_state
from ibvs_ilqg_ros.core.planner import (
    MpcResult,
    Overruns,
    Shaping,
    better_plan,
    heading_branch,
    ibvs_rollout,
    input_bound_excess,
    make_constrained_settings,
    make_cost,
    make_settings,
    other_branch,
    plan_stalled,
    shape_cost,
    solve_both_branches,
)
from ibvs_ilqg_ros.core.visibility import pixel_bound_excess, pixel_constraints


class MpcController:
    """Receding-horizon iLQG-NMPC; keeps the warm start (inputs, duals, mu) between solves."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self._config = ControllerConfig() if config is None else config
        self._pending: ControllerConfig | None = None
        self.shaping = Shaping(self._config.y_min)
        # what the last control step reports beside its plan (budget, second guess)
        self._step_info = {'budget_exhausted': False, 'second_guess': False}
        self._build()

    @property
    def config(self) -> ControllerConfig:
        """The configuration in use (a pending ``set_config`` applies at the next solve)."""
        return self._config if self._pending is None else self._pending

    def set_config(self, config: ControllerConfig) -> None:
        """Use ``config`` from the next solve on; the warm start survives if N is unchanged."""
        if not isinstance(config, ControllerConfig):
            raise ValueError(f'config must be a ControllerConfig, got {type(config).__name__}')
        self._pending = config

    def shape(self, shaping: Shaping) -> None:
        """Per-step data on the live problem (``planner.Planner.shape``): the pixel rows'
        ``y_min`` and the heading weight's share; the warm start and the regularisation stay."""
        if shaping != self.shaping:
            self.shaping = shaping
            self._apply_shaping()

    def _apply_shaping(self) -> None:
        c = self._config
        self._bounds = replace(c.image_bounds(), y_min=self.shaping.y_min)
        self._cons = pixel_constraints(self._bounds, self._target) if c.mode == 'robust' else None
        shape_cost(self._cost, c, self.shaping.heading_weight)

    def reset(self) -> None:
        """Forget the warm start (planned inputs, dual variables, regularisation)."""
        N = self._config.N
        self._us = np.zeros((N, 2))
        self._lam = np.zeros((N, 2))
        self._eta = np.zeros((N, 2))
        self._mu = self._config.mu_init
        self._delta = 1.0
        self._cwarm: ConstrainedWarm | None = None
        self._heading: float | None = None  # the last solve's heading error (heading_branch)

    def _build(self) -> None:
        c = self._config
        self._model = ErrorModel(c.T, c.h, c.target)
        self._cost = make_cost(c)
        self._target = np.asarray(c.target, dtype=float)
        self._apply_shaping()
        self._csettings = make_constrained_settings(c)
        self._overruns = Overruns()
        self.reset()

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        old_us, old_N = self._us, self._config.N
        old_lam, old_eta, old_cwarm = self._lam, self._eta, self._cwarm
        overruns, heading = self._overruns, self._heading
        self._config, self._pending = self._pending, None
        self._build()
        self._overruns, self._heading = overruns, heading
        if old_N == self._config.N and self._config.warm_start:
            self._us, self._lam, self._eta = old_us, old_lam, old_eta
            self._cwarm = old_cwarm

    def error(self, state: ArrayLike) -> np.ndarray:
        """``e = X - X*`` with the heading error wrapped to [-pi, pi)."""
        s = check_state(state)
        e = s - self._target
        e[2] = wrap_angle(float(e[2]))
        return e

    def solve(self, state: ArrayLike, u_prev: ArrayLike | None = None) -> MpcResult:
        """One control step from the current paper state ``(x, y, theta)``; ``u_prev`` (the
        base's velocity when the input acts) is not used: this plan model has no rate states.

        Raises ValueError if the state is not 3 finite numbers with ``y > 0``.
        """
        t0 = time.perf_counter()
        self._apply_pending()
        c = self._config
        e0 = self.error(state)
        if c.mode == 'robust':
            e0[2] = heading_branch(float(e0[2]), self._heading, c.heading_hysteresis_deg)
        if self._cons is not None and c.margin_growth > 0.0:
            self._cons = pixel_constraints(
                self._bounds, self._target, origin=e0 + self._target, growth=c.margin_growth
            )
        solve_step = self._solve_box if c.constraints == 'box' else self._solve_dual
        fresh = c.mode == 'robust' and self._heading is None  # no branch yet: try both
        turn = other_branch(float(e0[2]), c.heading_hysteresis_deg) if fresh else None
        e0, (res, _), iterations = solve_both_branches(
            lambda e: self._attempt(solve_step, e), e0, turn, self._warm_state, self._set_warm
        )
        u_plan = res.inputs[0].copy() if res.inputs.shape[0] else np.zeros(2)
        if res.success and np.all(np.isfinite(u_plan)):
            u = np.clip(u_plan, c.u_min, c.u_max)
            self._us = (
                np.vstack((res.inputs[1:], res.inputs[-1:]))
                if c.warm_start
                else np.zeros_like(res.inputs)
            )
            if c.constraints == 'dual' and c.warm_start:
                self._lam = np.vstack((self._lam[1:], self._lam[-1:]))
                self._eta = np.vstack((self._eta[1:], self._eta[-1:]))
            self._mu, self._delta = res.mu, res.delta
            if self._cwarm is not None:
                self._cwarm = self._cwarm.shifted() if c.warm_start else None
        else:
            u = np.zeros(2)
            self.reset()
        self._heading = float(e0[2])
        states = res.states + self._target
        vis_excess = pixel_bound_excess(states[1:], self._bounds) if len(states) > 1 else -math.inf
        # robust mode: feasible = the rows it was solved under hold (a feature already inside
        # the margin band gets rows that start where it is, visibility.tube_offsets); paper
        # mode: the plan keeps the margin
        if isinstance(res, ConstrainedResult):
            feasible = res.feasible
        else:
            feasible = vis_excess <= c.feasibility_tol_px
        elapsed = time.perf_counter() - t0
        overrun = self._overruns.count(elapsed, c.T)
        return MpcResult(
            u=u,
            u_unclamped=u_plan,
            states=states,
            inputs=res.inputs.copy(),
            cost=float(res.cost),
            iterations=int(iterations),
            regularization=float(res.mu),
            input_bound_excess=input_bound_excess(res.inputs, c.u_min, c.u_max),
            converged=bool(res.converged),
            success=bool(res.success and np.all(np.isfinite(u_plan))),
            solve_time_s=elapsed,
            message=res.message,
            pixel_bound_excess=vis_excess,
            feasible=bool(feasible),
            budget_exhausted=bool(self._step_info['budget_exhausted']),
            overrun=overrun,
            overruns_in_a_row=self._overruns.in_a_row,
            overruns=self._overruns.total,
            second_guess=bool(self._step_info['second_guess']),
        )

    def _attempt(self, solve_step, e0: np.ndarray):
        """One solve from ``e0``; a failed one again from a cold start."""
        self._step_info = {'budget_exhausted': False, 'second_guess': False}
        res, iterations = solve_step(e0)
        if not res.success:
            # a cold start from zero inputs is always a valid rollout (e stays put)
            self.reset()
            res, more = solve_step(e0)
            iterations += more
        return res, iterations

    def _warm_state(self) -> tuple:
        """What the next solve starts from, with the step's report (``solve_both_branches``)."""
        return (self._us.copy(), self._lam.copy(), self._eta.copy(), self._mu, self._delta,
                self._cwarm, self._step_info)  # fmt: skip

    def _set_warm(self, warm: tuple) -> None:
        us, lam, eta, self._mu, self._delta, self._cwarm, self._step_info = warm
        self._us, self._lam, self._eta = us.copy(), lam.copy(), eta.copy()

    def _solve_box(self, e0: np.ndarray) -> tuple[IlqgResult | ConstrainedResult, int]:
        """Box-constrained iLQG; in robust mode with the pixel bounds (constrained.py)."""
        c = self._config
        if self._cons is not None:
            t0 = time.perf_counter()
            res = solve_constrained(
                self._model,
                self._cost,
                e0,
                self._us,
                self._csettings,
                c.u_min,
                c.u_max,
                self._cons,
                self._cwarm,
                self._mu,
                self._delta,
            )
            it = res.iterations
            self._step_info['budget_exhausted'] = res.budget_exhausted
            if c.second_guess and res.success and self._stalled(e0, res):
                res, it = self._second_guess(e0, res, it, time.perf_counter() - t0)
            self._cwarm = res.warm
            return res, it
        res = solve(
            self._model,
            self._cost,
            e0,
            self._us,
            make_settings(c),
            self._mu,
            self._delta,
            c.u_min,
            c.u_max,
        )
        return res, res.iterations

    def _stalled(self, e0: np.ndarray, res: ConstrainedResult) -> bool:
        """A plan has stalled when it ends ``stall_px`` or more from the target and removes
        less than the share ``stall_progress`` of the current pixel error (0: it ends no closer
        than the feature is now): a long approach that makes progress is no stall
        (docs/robust_mode.md)."""
        return plan_stalled(self._config, self._bounds, e0, res.states[-1])

    def _second_guess(
        self, e0: np.ndarray, res: ConstrainedResult, it: int, spent_s: float
    ) -> tuple[ConstrainedResult, int]:
        """Robust mode, on a stall: solve again from the classic IBVS law rolled out on the
        model and keep the plan of lower base cost that satisfies the pixel bounds
        (docs/robust_mode.md: this is what turns the stalls of a single local solve into
        successes). It shares the step's budget.
        """
        c = self._config
        if not all(lo <= 0.0 <= hi for lo, hi in zip(c.u_min, c.u_max, strict=True)):
            return res, it  # the IBVS law saturates towards zero: it needs 0 within the bounds
        s = self._csettings
        if s.max_iterations is not None and s.max_iterations - it < 1:
            return res, it
        if s.max_time_s is not None and s.max_time_s - spent_s <= 0.0:
            return res, it
        self._step_info['second_guess'] = True
        guess = ibvs_rollout(c, self._model, e0)
        settings = make_settings(c, c.guess_iterations)  # first and later inner solves alike
        budget_it = None if s.max_iterations is None else s.max_iterations - it
        budget_t = None if s.max_time_s is None else s.max_time_s - spent_s
        alt = solve_constrained(
            self._model,
            self._cost,
            e0,
            guess,
            replace(
                s, inner=settings, later=settings, max_iterations=budget_it, max_time_s=budget_t
            ),
            c.u_min,
            c.u_max,
            self._cons,
            None,
            c.mu_init,
            1.0,
        )
        it += alt.iterations
        self._step_info['budget_exhausted'] |= alt.budget_exhausted
        return (alt, it) if better_plan(alt, res) else (res, it)  # res.success: see caller

    def _solve_dual(self, e0: np.ndarray) -> tuple[IlqgResult, int]:
        """The paper's scheme (docs/spec.md §5): L2 dual updates, each after up to L1 iLQG
        iterations.

        The inner problem is unconstrained with the dual term of eq (12); then
        ``lambda <- max(0, lambda + a (u_min - u))``, ``eta <- max(0, eta + a (u - u_max))``.
        """
        c = self._config
        lo = np.asarray(c.u_min, dtype=float)
        hi = np.asarray(c.u_max, dtype=float)
        term = InputDualTerm(self._lam, self._eta, lo, hi)
        cost = SumCost(self._cost, term)
        settings = make_settings(c, max_iterations=c.L1)
        us, mu, delta = self._us, self._mu, self._delta
        iterations = accepted = 0
        converged = False
        res: IlqgResult | None = None
        for _ in range(c.L2):
            res = solve(self._model, cost, e0, us, settings, mu, delta)
            iterations += res.iterations
            if not math.isfinite(res.cost):
                break  # invalid rollout: a failed solve
            # an inner solve without an accepted step keeps the plan and its grown mu
            accepted += res.accepted
            converged = res.converged
            us, mu, delta = res.inputs, res.mu, res.delta
            lam = np.maximum(0.0, term.lam + c.dual_rate * (lo - us))
            eta = np.maximum(0.0, term.eta + c.dual_rate * (us - hi))
            settled = converged and np.array_equal(lam, term.lam) and np.array_equal(eta, term.eta)
            term.lam[:], term.eta[:] = lam, eta
            if settled:
                break  # converged and the duals did not move: further updates change nothing
        assert res is not None
        if math.isfinite(res.cost):
            res.success = bool(accepted > 0 or converged)
            res.converged = converged
            if not res.success:
                res.termination = Termination.NO_ACCEPTED_INNER
        if res.success:
            # report the base cost of the plan, without the dual term
            res.cost = trajectory_cost(self._cost, res.states, res.inputs)
            if not math.isfinite(res.cost):
                res.success = False
        return res, iterations

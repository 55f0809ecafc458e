"""Plans that respect the base's acceleration limits: the last applied input joins the state.

State ``z = (e_x, e_y, e_theta, v_prev, w_prev)`` (the error of docs/spec.md §2 and the input
applied in the previous period), decision ``du = (dv, dw)``, the change of the input:
``u_k = u_prev_k + du_k``, ``z_{k+1} = (f(e_k, u_k), u_k)`` with ``f`` eq (9). The acceleration
limits are the input box ``|dv| <= a_max T``, ``|dw| <= alpha_max T``; the velocity bounds
``u_min <= u_k <= u_max`` are linear rows on the velocity components of ``z_1..z_N``, beside
the pixel and depth rows of ``visibility.pixel_constraints`` (zero columns for the velocities),
all solved exactly by ``constrained.solve_constrained`` (augmented-Lagrangian iLQG of any state
size, then a Newton polish on the active rows). State 0 holds the velocity the base executes
when the plan's first input acts (``policy.ControlPolicy`` predicts it), so the first input is
reachable. The cost is the base cost of ``(e_k, u_k)`` plus ``rate_weight |du|^2``. No rclpy
import.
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
    LinearStateConstraints,
    solve_constrained,
)
from ibvs_ilqg_ros.core.cost import StageDerivatives, TerminalDerivatives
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

RATE_WEIGHT = 1e-3  # weight of |du|^2: small beside Rw = 0.05 on |u|^2, enough to settle du
# at most this many iLQG iterations per control step (fewer if step_iterations says so): the
# general 5-state passes cost about 3x the 3-state ones, and a warm step rarely needs more
STEP_ITERATIONS = 25
# row units per m/s (rad/s) of the velocity rows: the solver's tolerances are in row units
# (px for the pixel rows), so al_tol_px = 0.5 hands a plan 5 mm/s beyond a bound to the polish
VELOCITY_ROW_SCALE = 100.0


class RateModel:
    """Eq (9) with the last applied input as state and its change as input (n = 5, m = 2)."""

    def __init__(self, base: ErrorModel) -> None:
        self.base = base
        self.T = base.T

    def packed_rate(self) -> tuple[float, float, float, float]:
        """The base model's packed form: the compiled forward pass of the rate model
        (``ibvs_kernels.forward_rate``) takes it."""
        return self.base.packed()

    @staticmethod
    def applied(z: np.ndarray, du: np.ndarray) -> np.ndarray:
        """The input ``u = u_prev + du`` the step applies."""
        return z[..., 3:5] + du

    def step(self, z: np.ndarray, du: np.ndarray) -> np.ndarray:
        if np.ndim(z) == 1:  # the forward pass: one state at a time, on plain floats
            v = float(z[3]) + float(du[0])
            w = float(z[4]) + float(du[1])
            e0, e1, e2 = self.base.step_scalar(float(z[0]), float(z[1]), float(z[2]), v, w)
            return np.array((e0, e1, e2, v, w))
        u = self.applied(z, du)
        out = np.empty(np.shape(z))
        out[..., :3] = self.base.step(z[..., :3], u)
        out[..., 3:5] = u
        return out

    def valid(self, z: np.ndarray) -> bool:
        return self.base.valid(z[..., :3])

    def jacobians(self, z: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fe, fu = self.base.jacobians(z[:, :3], self.applied(z, du))
        n = len(z)
        fz = np.zeros((n, 5, 5))
        fd = np.zeros((n, 5, 2))
        fz[:, :3, :3] = fe
        fz[:, :3, 3:5] = fu  # d u / d u_prev = d u / d du = I
        fz[:, 3, 3] = fz[:, 4, 4] = 1.0
        fd[:, :3, :] = fu
        fd[:, 3, 0] = fd[:, 4, 1] = 1.0
        return fz, fd

    def hessians(self, z: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        fee, fue = self.base.hessians(z[:, :3], self.applied(z, du))  # f_uu = 0: linear in u
        n = len(z)
        fzz = np.zeros((n, 5, 5, 5))
        fdz = np.zeros((n, 5, 2, 5))
        fzz[:, :3, :3, :3] = fee  # fue: [k, i, a(u), b(e)]
        fzz[:, :3, 3:5, :3] = fue
        fzz[:, :3, :3, 3:5] = np.swapaxes(fue, 2, 3)
        fdz[:, :3, :, :3] = fue
        return fzz, fdz


def velocity_constraints(
    u_min: ArrayLike, u_max: ArrayLike, scale: float = VELOCITY_ROW_SCALE
) -> LinearStateConstraints:
    """``u_min <= (v, w) <= u_max`` as rows on the velocity columns 3, 4 of ``z_1..z_N``
    (``scale`` row units per m/s, rad/s)."""
    lo = np.asarray(u_min, dtype=float)
    hi = np.asarray(u_max, dtype=float)
    C = np.zeros((4, 5))
    C[0, 3] = C[1, 4] = scale
    C[2, 3] = C[3, 4] = -scale
    return LinearStateConstraints(C, scale * np.concatenate((hi, -lo)))


class RateCost:
    """The base cost of ``(e_k, u_k)`` plus ``rate_weight |du_k|^2`` over ``(z, du)``."""

    def __init__(self, base, model: RateModel, rate_weight: float = RATE_WEIGHT) -> None:
        self.base, self.model, self.r = base, model, float(rate_weight)

    def packed(self) -> tuple | None:
        """The compiled rate passes' form (``ibvs_kernels.backward_rate``): the base cost's
        ``(W1, Rw, W2, r, WN)``, the rate weight, no state rows; None if the base has none."""
        base = getattr(self.base, 'packed', None)
        p = base() if base is not None else None
        if p is None:
            return None
        return (*p[:5], self.r, np.zeros((0, 5)), np.zeros(0), np.zeros((1, 0)), 0.0, 0)

    def stage_value(self, z: np.ndarray, du: np.ndarray) -> np.ndarray:
        u = self.model.applied(z, du)
        return self.base.stage_value(z[:, :3], u) + self.r * np.sum(du * du, axis=1)

    def terminal_value(self, z: np.ndarray) -> float:
        return float(self.base.terminal_value(z[:3]))

    def stage(self, z: np.ndarray, du: np.ndarray) -> StageDerivatives:
        b = self.base.stage(z[:, :3], self.model.applied(z, du))
        n = len(z)
        le = np.zeros((n, 5))
        le[:, :3], le[:, 3:5] = b.le, b.lu  # d u / d u_prev = I
        lee = np.zeros((n, 5, 5))
        lee[:, :3, :3] = b.lee
        lee[:, 3:5, :3] = b.lue
        lee[:, :3, 3:5] = np.swapaxes(b.lue, 1, 2)
        lee[:, 3:5, 3:5] = b.luu
        ldz = np.zeros((n, 2, 5))
        ldz[:, :, :3], ldz[:, :, 3:5] = b.lue, b.luu
        value = b.value + self.r * np.sum(du * du, axis=1)
        return StageDerivatives(
            value, le, b.lu + 2.0 * self.r * du, lee, b.luu + 2.0 * self.r * np.eye(2), ldz
        )

    def terminal(self, z: np.ndarray) -> TerminalDerivatives:
        t = self.base.terminal(z[:3])
        le = np.zeros(5)
        le[:3] = t.le
        lee = np.zeros((5, 5))
        lee[:3, :3] = t.lee
        return TerminalDerivatives(t.value, le, lee)


class RateMpc:
    """Robust mode's receding-horizon solve on the rate model (acceleration limits in the plan).

    ``solve(state, u_prev)``: ``u_prev`` is the velocity the base executes when the first
    input acts. Same configuration, cost, pixel and depth rows and constrained solver
    (``constrained.solve_constrained`` with ``planner.make_constrained_settings``) as
    ``mpc.MpcController`` in robust mode; warm started from the previous plan and multipliers
    shifted by one step; a failed warm solve is retried from braking to a stop.
    """

    def __init__(self, config: ControllerConfig) -> None:
        self._config = config
        self._pending: ControllerConfig | None = None
        self.shaping = Shaping(config.y_min)
        self._overruns = Overruns()
        self._build()

    @property
    def config(self) -> ControllerConfig:
        return self._config if self._pending is None else self._pending

    def set_config(self, config: ControllerConfig) -> None:
        self._pending = config

    def _build(self) -> None:
        c = self._config
        self._model = RateModel(ErrorModel(c.T, c.h, c.target))
        self._cost = RateCost(make_cost(c), self._model)
        self._target = np.asarray(c.target, dtype=float)
        self._velocity_rows = velocity_constraints(c.u_min, c.u_max)
        self._apply_shaping()
        settings = make_constrained_settings(c)
        cap = settings.max_iterations or STEP_ITERATIONS
        settings = replace(settings, max_iterations=min(cap, STEP_ITERATIONS))
        self._settings = settings
        span = np.asarray(c.u_max) - np.asarray(c.u_min)
        rate = np.array([c.a_max * c.T, c.alpha_max * c.T])
        self._du_max = np.where(rate > 0.0, np.minimum(rate, span), span)
        self.reset()

    def shape(self, shaping: Shaping) -> None:
        """Per-step data on the live problem (``planner.Planner.shape``)."""
        if shaping != self.shaping:
            self.shaping = shaping
            self._apply_shaping()

    def _apply_shaping(self) -> None:
        self._bounds = replace(self._config.image_bounds(), y_min=self.shaping.y_min)
        self._cons = self._constraints(s=self._target)
        shape_cost(self._cost.base, self._config, self.shaping.heading_weight)

    def _constraints(self, s: np.ndarray) -> LinearStateConstraints:
        """Pixel and depth rows (margin growing from the pixel of state ``s``), then the
        velocity rows."""
        c = self._config
        return LinearStateConstraints.stack(
            pixel_constraints(self._bounds, self._target, 5, origin=s, growth=c.margin_growth),
            self._velocity_rows,
        )

    def reset(self) -> None:
        """Forget the warm start (planned changes, multipliers, regularisation)."""
        self._dus = np.zeros((self._config.N, 2))
        self._mu, self._delta = self._config.mu_init, 1.0
        self._warm: ConstrainedWarm | None = None
        self._heading: float | None = None  # the last solve's heading error (heading_branch)

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        old, old_warm, old_N = self._dus, self._warm, self._config.N
        heading = self._heading
        self._config, self._pending = self._pending, None
        self._build()
        self._heading = heading
        if old_N == self._config.N and self._config.warm_start:
            self._dus, self._warm = old, old_warm

    def solve(self, state: ArrayLike, u_prev: ArrayLike | None = None) -> MpcResult:
        t0 = time.perf_counter()
        self._apply_pending()
        c = self._config
        s = check_state(state)
        e = s - self._target
        e[2] = heading_branch(wrap_angle(float(e[2])), self._heading, c.heading_hysteresis_deg)
        up = np.zeros(2) if u_prev is None else np.clip(np.asarray(u_prev, float), c.u_min, c.u_max)
        z0 = np.concatenate((e, up))
        if c.margin_growth > 0.0:
            self._cons = self._constraints(s)
        turn = (
            other_branch(float(e[2]), c.heading_hysteresis_deg) if self._heading is None else None
        )
        z0, (res, _, second), it = solve_both_branches(  # no branch yet: try both
            lambda z: self._attempt(z, up), z0, turn, self._warm_state, self._set_warm
        )
        e[2] = z0[2]
        us = res.states[1:, 3:5] if len(res.states) > 1 else np.zeros((0, 2))
        ok = bool(res.success and us.shape[0] and np.all(np.isfinite(us)))
        if ok:
            u = np.clip(us[0], c.u_min, c.u_max)
            if c.warm_start:
                self._dus = np.vstack((res.inputs[1:], np.zeros((1, 2))))
                self._warm = res.warm.shifted()
            else:
                self.reset()
            self._mu, self._delta = res.mu, res.delta
        else:
            u = np.zeros(2)
            self.reset()
        self._heading = float(e[2])
        states = res.states[:, :3] + self._target
        excess = pixel_bound_excess(states[1:], self._bounds) if len(states) > 1 else -math.inf
        elapsed = time.perf_counter() - t0
        overrun = self._overruns.count(elapsed, c.T)
        return MpcResult(
            u=u,
            u_unclamped=us[0].copy() if us.shape[0] else np.zeros(2),
            states=states,
            inputs=us.copy(),
            cost=float(res.cost),
            iterations=int(it),
            regularization=float(res.mu),
            input_bound_excess=input_bound_excess(us, c.u_min, c.u_max),
            converged=bool(res.converged),
            success=ok,
            solve_time_s=elapsed,
            message=res.message,
            pixel_bound_excess=excess,
            # every row holds: pixels, depth and the velocity bounds
            feasible=bool(res.feasible),
            budget_exhausted=bool(res.budget_exhausted),
            overrun=overrun,
            overruns_in_a_row=self._overruns.in_a_row,
            overruns=self._overruns.total,
            second_guess=second,
        )

    def _warm_state(self) -> tuple:
        """What the next solve starts from (``mpc.solve_both_branches``)."""
        return self._dus.copy(), self._mu, self._delta, self._warm

    def _set_warm(self, warm: tuple) -> None:
        self._dus, self._mu, self._delta, self._warm = warm

    def _attempt(self, z0: np.ndarray, up: np.ndarray) -> tuple[ConstrainedResult, int, bool]:
        """One solve from ``z0``: a failed one again from braking, a stalled one also from the
        second guess; (result, iterations, whether the second guess ran)."""
        c = self._config
        res = self._solve(z0)
        it = res.iterations
        if not res.success:
            self.reset()
            self._dus = self._braking(up)
            res = self._solve(z0)
            it += res.iterations
        e = z0[:3]
        if c.second_guess and res.success and plan_stalled(c, self._bounds, e, res.states[-1]):
            res, it = self._second_guess(z0, res, it)
            return res, it, True
        return res, it, False

    def _second_guess(
        self, z0: np.ndarray, res: ConstrainedResult, it: int
    ) -> tuple[ConstrainedResult, int]:
        """On a stall, as ``MpcController._second_guess``: solve again from the classic IBVS
        law rolled out on the model within the acceleration limits (fresh multipliers, its own
        ``STEP_ITERATIONS`` budget) and keep the plan of lower cost that satisfies every row.

        Close to the target with a large heading error, the manoeuvre that works sweeps the
        feature across the image and circles it; a warm start that holds the feature on one
        border rocks there at the depth bound instead (docs/robust_mode.md).
        """
        c = self._config
        if not all(lo <= 0.0 <= hi for lo, hi in zip(c.u_min, c.u_max, strict=True)):
            return res, it
        us = ibvs_rollout(c, self._model.base, z0[:3], z0[3:5], self._du_max)
        dus = np.diff(np.vstack((z0[3:5], us)), axis=0)
        inner = make_settings(c, c.guess_iterations)
        settings = replace(self._settings, inner=inner, later=inner)
        alt = solve_constrained(
            self._model,
            self._cost,
            z0,
            np.clip(dus, -self._du_max, self._du_max),
            settings,
            -self._du_max,
            self._du_max,
            self._cons,
            None,
            c.mu_init,
            1.0,
        )
        it += alt.iterations
        return (alt, it) if better_plan(alt, res) else (res, it)  # res.success: see _attempt

    def _braking(self, u_prev: np.ndarray) -> np.ndarray:
        """Changes that stop the base as fast as the limits allow: a rollout that holds a
        fast velocity may lose the feature (y <= 0), one that stops soon rarely does."""
        u = np.array(u_prev, dtype=float)
        out = np.zeros((self._config.N, 2))
        for k in range(self._config.N):
            out[k] = np.clip(-u, -self._du_max, self._du_max)
            u = u + out[k]
        return out

    def _solve(self, z0: np.ndarray) -> ConstrainedResult:
        return solve_constrained(
            self._model,
            self._cost,
            z0,
            self._dus,
            self._settings,
            -self._du_max,
            self._du_max,
            self._cons,
            self._warm,
            self._mu,
            self._delta,
        )

"""Plans that respect the base's acceleration limits: the last applied input joins the state.

State ``z = (e_x, e_y, e_theta, v_prev, w_prev)`` (the error of docs/spec.md §2 and the input
applied in the previous period), decision ``du = (dv, dw)``, the change of the input:
``u_k = clip(u_prev_k + du_k, u_min, u_max)``, ``z_{k+1} = (f(e_k, u_k), u_k)`` with ``f`` eq (9).
The acceleration limits are the box ``|dv| <= a_max T``, ``|dw| <= alpha_max T`` of the
box-constrained iLQG (``core/ilqg.py``, any n and m); the velocity bounds are kept by the clip
(its derivative is 1 inside the bounds and 0 beyond, so a plan never gains by pushing past
them, and a small rate weight draws ``du`` back). State 0 holds the velocity the base executes
when the plan's first input acts (``policy.ControlPolicy`` predicts it), so the first input is
reachable. The cost is the base cost of ``(e_k, u_k)`` plus ``rate_weight |du|^2``; the pixel
and depth bounds act on ``e`` as in robust mode (``visibility.pixel_constraints`` padded to the
5 states, solved exactly by ``constrained.solve_constrained``).
No rclpy import.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.constrained import ConstrainedWarm, solve_constrained
from ibvs_ilqg_ros.core.cost import StageDerivatives, TerminalDerivatives
from ibvs_ilqg_ros.core.model import ErrorModel, check_state
from ibvs_ilqg_ros.core.mpc import MpcResult, make_constrained_settings, make_cost
from ibvs_ilqg_ros.core.visibility import pixel_bound_excess, pixel_constraints

RATE_WEIGHT = 1e-3  # weight of |du|^2: small beside Rw = 0.05 on |u|^2, enough to settle du
# at most this many iLQG iterations per control step (fewer if step_iterations says so): the
# general 5-state passes cost about 3x the 3-state ones, and a warm step rarely needs more
STEP_ITERATIONS = 25


class RateModel:
    """Eq (9) with the last applied input as state and its change as input (n = 5, m = 2)."""

    def __init__(self, base: ErrorModel, u_min: ArrayLike, u_max: ArrayLike) -> None:
        self.base = base
        self.T = base.T
        self.lo = np.asarray(u_min, dtype=float)
        self.hi = np.asarray(u_max, dtype=float)
        (self._lo0, self._lo1), (self._hi0, self._hi1) = self.lo.tolist(), self.hi.tolist()

    def applied(self, z: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The input ``u = clip(u_prev + du)`` and the clip's derivative (1 inside, 0 beyond)."""
        raw = z[..., 3:5] + du
        u = np.clip(raw, self.lo, self.hi)
        inside = ((raw >= self.lo - 1e-12) & (raw <= self.hi + 1e-12)).astype(float)
        return u, inside

    def step(self, z: np.ndarray, du: np.ndarray) -> np.ndarray:
        if np.ndim(z) == 1:  # the forward pass: one state at a time, on plain floats
            v = min(max(float(z[3]) + float(du[0]), self._lo0), self._hi0)
            w = min(max(float(z[4]) + float(du[1]), self._lo1), self._hi1)
            e0, e1, e2 = self.base.step_scalar(float(z[0]), float(z[1]), float(z[2]), v, w)
            return np.array((e0, e1, e2, v, w))
        u, _ = self.applied(z, du)
        out = np.empty(np.shape(z))
        out[..., :3] = self.base.step(z[..., :3], u)
        out[..., 3:5] = u
        return out

    def valid(self, z: np.ndarray) -> bool:
        return self.base.valid(z[..., :3])

    def jacobians(self, z: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, d = self.applied(z, du)
        fe, fu = self.base.jacobians(z[:, :3], u)
        n = len(z)
        fz = np.zeros((n, 5, 5))
        fd = np.zeros((n, 5, 2))
        fud = fu * d[:, None, :]  # d u / d du = d u / d u_prev = diag(inside)
        fz[:, :3, :3] = fe
        fz[:, :3, 3:5] = fud
        fz[:, 3, 3], fz[:, 4, 4] = d[:, 0], d[:, 1]
        fd[:, :3, :] = fud
        fd[:, 3, 0], fd[:, 4, 1] = d[:, 0], d[:, 1]
        return fz, fd

    def hessians(self, z: np.ndarray, du: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, d = self.applied(z, du)
        fee, fue = self.base.hessians(z[:, :3], u)  # f_uu = 0: the model is linear in u
        n = len(z)
        fzz = np.zeros((n, 5, 5, 5))
        fdz = np.zeros((n, 5, 2, 5))
        fue_d = fue * d[:, None, :, None]  # [k, i, a(u), b(e)]
        fzz[:, :3, :3, :3] = fee
        fzz[:, :3, 3:5, :3] = fue_d
        fzz[:, :3, :3, 3:5] = np.swapaxes(fue_d, 2, 3)
        fdz[:, :3, :, :3] = fue_d
        return fzz, fdz


class RateCost:
    """The base cost of ``(e_k, u_k)`` plus ``rate_weight |du_k|^2`` over ``(z, du)``."""

    def __init__(self, base, model: RateModel, rate_weight: float = RATE_WEIGHT) -> None:
        self.base, self.model, self.r = base, model, float(rate_weight)

    def stage_value(self, z: np.ndarray, du: np.ndarray) -> np.ndarray:
        u, _ = self.model.applied(z, du)
        return self.base.stage_value(z[:, :3], u) + self.r * np.sum(du * du, axis=1)

    def terminal_value(self, z: np.ndarray) -> float:
        return float(self.base.terminal_value(z[:3]))

    def stage(self, z: np.ndarray, du: np.ndarray) -> StageDerivatives:
        u, d = self.model.applied(z, du)
        b = self.base.stage(z[:, :3], u)
        n = len(z)
        lu = b.lu * d  # chain through the clip
        luu = b.luu * d[:, :, None] * d[:, None, :]
        lue = b.lue * d[:, :, None]
        le = np.zeros((n, 5))
        le[:, :3], le[:, 3:5] = b.le, lu
        lee = np.zeros((n, 5, 5))
        lee[:, :3, :3] = b.lee
        lee[:, 3:5, :3] = lue
        lee[:, :3, 3:5] = np.swapaxes(lue, 1, 2)
        lee[:, 3:5, 3:5] = luu
        ldz = np.zeros((n, 2, 5))
        ldz[:, :, :3], ldz[:, :, 3:5] = lue, luu
        value = b.value + self.r * np.sum(du * du, axis=1)
        return StageDerivatives(
            value, le, lu + 2.0 * self.r * du, lee, luu + 2.0 * self.r * np.eye(2), ldz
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
    input acts. Same configuration, cost, pixel bounds and augmented Lagrangian as
    ``mpc.MpcController`` in robust mode; warm started from the previous plan shifted by one
    step; a failed warm solve is retried from holding the velocity (``du = 0``).
    """

    takes_applied_input = True  # ControlPolicy passes the base's velocity to solve()

    def __init__(self, config: ControllerConfig) -> None:
        self._config = config
        self._pending: ControllerConfig | None = None
        self._build()

    @property
    def config(self) -> ControllerConfig:
        return self._config if self._pending is None else self._pending

    def set_config(self, config: ControllerConfig) -> None:
        self._pending = config

    def _build(self) -> None:
        c = self._config
        self._base_model = ErrorModel(c.T, c.h, c.target)
        self._model = RateModel(self._base_model, c.u_min, c.u_max)
        self._base_cost = make_cost(c)
        self._cost = RateCost(self._base_cost, self._model)
        self._target = np.asarray(c.target, dtype=float)
        self._bounds = c.image_bounds()
        # the pixel and depth rows on (x, y, theta); the velocity columns are zero (the clip
        # keeps the velocity bounds)
        self._cons = pixel_constraints(self._bounds, self._target, n=5)
        settings = make_constrained_settings(c)
        cap = settings.max_iterations or STEP_ITERATIONS
        settings = replace(settings, max_iterations=min(cap, STEP_ITERATIONS))
        self._csettings = settings
        span = np.asarray(c.u_max) - np.asarray(c.u_min)
        rate = np.array([c.a_max * c.T, c.alpha_max * c.T])
        self._du_max = np.where(rate > 0.0, np.minimum(rate, span), span)
        self.reset()

    def reset(self) -> None:
        self._dus = np.zeros((self._config.N, 2))
        self._mu, self._delta = self._config.mu_init, 1.0
        self._warm: ConstrainedWarm | None = None

    def _apply_pending(self) -> None:
        if self._pending is None:
            return
        old, old_N = self._dus, self._config.N
        self._config, self._pending = self._pending, None
        self._build()
        if old_N == self._config.N:
            self._dus = old

    def solve(self, state: ArrayLike, u_prev: ArrayLike | None = None) -> MpcResult:
        t0 = time.perf_counter()
        self._apply_pending()
        c = self._config
        s = check_state(state)
        e = s - self._target
        e[2] = wrap_angle(float(e[2]))
        up = np.zeros(2) if u_prev is None else np.clip(np.asarray(u_prev, float), c.u_min, c.u_max)
        z0 = np.concatenate((e, up))
        res, it = self._solve(z0, self._dus)
        if not res.success:
            self.reset()
            res, more = self._solve(z0, self._dus)
            it += more
        us = res.states[1:, 3:5] if len(res.states) > 1 else np.zeros((0, 2))
        ok = bool(res.success and us.shape[0] and np.all(np.isfinite(us)))
        if ok:
            u = np.clip(us[0], c.u_min, c.u_max)
            self._dus = np.vstack((res.inputs[1:], np.zeros((1, 2))))
            self._mu, self._delta = res.mu, res.delta
            self._warm = res.warm.shifted()
        else:
            u = np.zeros(2)
            self.reset()
        states = res.states[:, :3] + self._target
        excess = pixel_bound_excess(states[1:], self._bounds) if len(states) > 1 else -math.inf
        return MpcResult(
            u=u,
            u_unclamped=us[0].copy() if us.shape[0] else np.zeros(2),
            states=states,
            inputs=us.copy(),
            cost=float(res.cost),
            iterations=int(it),
            regularization=float(res.mu),
            input_bound_excess=0.0,
            converged=bool(res.converged),
            success=ok,
            solve_time_s=time.perf_counter() - t0,
            message=res.message,
            pixel_bound_excess=excess,
            feasible=bool(res.feasible),
            budget_exhausted=bool(res.budget_exhausted),
        )

    def _solve(self, z0: np.ndarray, dus: np.ndarray):
        res = solve_constrained(
            self._model,
            self._cost,
            z0,
            dus,
            self._csettings,
            -self._du_max,
            self._du_max,
            self._cons,
            self._warm,
            self._mu,
            self._delta,
        )
        return res, res.iterations

"""The optimality reference: the controller's receding-horizon OCP in CasADi + IPOPT.

The same problem the iLQG solves at each control step (docs/spec.md §2-5), transcribed by multiple
shooting: decision variables ``e_0..e_N`` and ``u_0..u_{N-1}``, ``e_0`` fixed to the current
error, the Euler model eq (9) ``e_{k+1} = e_k + T Lcob(e_k + X*) u_k`` (depth ``zc = h / y``)
as equality constraints, the input box of eq (11) and, optionally, the pixel bounds of
``visibility.py`` (``margin <= px <= width - margin``, ``margin <= py <= height - margin``, ``y >=
y_min``, through the intrinsics of :class:`ImageBounds`) on ``e_1..e_N``, tightened at each
state by the controller's growing margin (``margin_growth``, ``visibility.tube_offsets``) so
both solve the same rows. Cost: docs/spec.md §3 exactly, the stage sum over ``k = 0..N-1`` plus
the terminal term.

Gaps are compared apples to apples: :func:`plan_cost` is OUR cost of an input sequence (simulate
eq (9) from ``e_0`` with the core's :class:`ErrorModel`, sum the terms of
``planner.make_cost``), and
every IPOPT solution is scored with it too. CasADi is a benchmark-only extra: only the
benchmark scripts (``scripts/bench_solver.py``) and their tests import this module; nothing the
nodes run does.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.cost import trajectory_cost
from ibvs_ilqg_ros.core.model import ErrorModel, check_state
from ibvs_ilqg_ros.core.planner import input_bound_excess, make_cost
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixels, tube_offsets

# Receding-horizon warm start: primal and dual values of the previous solution shifted by one
# step, with IPOPT told to start near them (small barrier parameter and bound push).
WARM_OPTIONS = {
    'ipopt.warm_start_init_point': 'yes',
    'ipopt.warm_start_bound_push': 1e-9,
    'ipopt.warm_start_mult_bound_push': 1e-9,
    'ipopt.mu_init': 1e-4,
}
# A polish must start where our plan is: IPOPT's default start moves every input at a bound
# 1e-2 inside the box (bound_push, bound_frac) and solves a barrier problem with mu = 0.1
# first, which can carry it to another local minimum. These keep the start at the plan.
POLISH_OPTIONS = {
    'ipopt.mu_init': 1e-6,
    'ipopt.bound_push': 1e-9,
    'ipopt.bound_frac': 1e-9,
}
IPOPT_OPTIONS = {
    'ipopt.tol': 1e-10,
    'ipopt.acceptable_iter': 0,  # no early "acceptable" exit: converge to tol
    'ipopt.max_iter': 500,
    'ipopt.print_level': 0,
    'ipopt.sb': 'yes',
    'print_time': False,
    'record_time': True,  # t_wall_total: IPOPT's own time, without the CasADi call
}


def initial_error(config: ControllerConfig, state: np.ndarray) -> np.ndarray:
    """``e_0 = X - X*`` with the heading error wrapped to [-pi, pi), as the controller does."""
    e = check_state(state) - np.asarray(config.target, dtype=float)
    e[2] = wrap_angle(float(e[2]))
    return e


def rollout(config: ControllerConfig, state: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """Errors ``e_0..e_N`` (N+1, 3) of eq (9) from ``state`` (paper state) under ``inputs``."""
    model = ErrorModel(config.T, config.h, config.target)
    u = np.asarray(inputs, dtype=float)
    e = np.empty((len(u) + 1, 3))
    e[0] = initial_error(config, state)
    with np.errstate(over='ignore', invalid='ignore'):  # a wild guess may diverge: inf, not noise
        for k in range(len(u)):
            e[k + 1] = model.step(e[k], u[k])
    return e


def plan_cost(config: ControllerConfig, state: np.ndarray, inputs: np.ndarray) -> float:
    """OUR cost ``J`` of an input plan: simulate eq (9) from ``state``, sum the terms of
    docs/spec.md §3."""
    e = rollout(config, state, inputs)
    if not np.all(np.isfinite(e)):
        return math.inf
    return trajectory_cost(make_cost(config), e, np.asarray(inputs))


def relative_gap(j: float, j_ref: float) -> float:
    """``(J - J_ref) / max(|J_ref|, 1)``: > 0 when the reference is better.

    The Lorentzian cost is negative near the target (``log(q + r)`` with ``r = 1e-3``), so the
    scale is ``|J_ref|`` floored at 1 to keep a near-zero ``J_ref`` from inflating the ratio.
    """
    return (j - j_ref) / max(abs(j_ref), 1.0)


@dataclass
class IpoptSolution:
    """One IPOPT solve: plan, OUR cost of it, timing and IPOPT's status."""

    inputs: np.ndarray  # (N, 2)
    errors: np.ndarray  # (N+1, 3), IPOPT's shooting states
    cost: float  # plan_cost of inputs (not IPOPT's objective, though equal to ~1e-10)
    objective: float  # IPOPT's objective value
    solve_time_s: float  # wall time of the call, CasADi overhead included
    iterations: int
    success: bool
    status: str
    input_bound_excess: float  # largest input-bound excess of IPOPT's raw plan, before clipping
    start: str = ''  # which initial guess produced it
    primal_dual: tuple = ()  # IPOPT's (x, lam_x, lam_g), for the next warm start
    internal_time_s: float = math.nan  # IPOPT's own wall time (CasADi's t_wall_total), no call


class IpoptReference:
    """The receding-horizon OCP for one configuration, built once, solved at many states."""

    def __init__(
        self,
        config: ControllerConfig,
        image_bounds: ImageBounds | None = None,
        options: dict | None = None,
    ) -> None:
        if image_bounds is not None and image_bounds.feature_radius > 0.0:
            # its pixel rows are bounds on single decision variables; the extent's couple x, y
            raise ValueError('IpoptReference: feature_radius > 0 is not modelled, only a point')
        self.config = config
        self.image_bounds = image_bounds
        self.N = config.N
        self._build(dict(IPOPT_OPTIONS, **(options or {})))
        self._warm: IpoptSolution | None = None  # previous solution, for warm starts

    def _build(self, options: dict) -> None:
        cfg, N = self.config, self.N
        xs, ys, _ = cfg.target
        E = ca.SX.sym('E', 3, N + 1)
        U = ca.SX.sym('U', 2, N)
        e0 = ca.SX.sym('e0', 3)
        W1, Rw = cfg.W1, cfg.Rw
        J = 0
        g = [E[:, 0] - e0]
        for k in range(N):
            e, u = E[:, k], U[:, k]
            x, y = e[0] + xs, e[1] + ys
            # eq (9) with Lcob of eqs (6)-(8), x / zc = x y / h, y / zc = y^2 / h
            nxt = ca.vertcat(
                e[0] + cfg.T * (x * y / cfg.h * u[0] - (1 + x * x) * u[1]),
                e[1] + cfg.T * (y * y / cfg.h * u[0] - x * y * u[1]),
                e[2] + cfg.T * u[1],
            )
            g.append(E[:, k + 1] - nxt)
            J += Rw[0] * u[0] ** 2 + Rw[1] * u[1] ** 2
            if cfg.cost == 'quadratic':
                J += sum(cfg.Qw[i] * e[i] ** 2 for i in range(3))
            else:
                q = sum(W1[i] * e[i] ** 2 for i in range(3))
                J += q + cfg.W2 * ca.log(q + cfg.r)
        eN = E[:, N]
        if cfg.cost == 'quadratic':
            J += sum(cfg.Pw[i] * eN[i] ** 2 for i in range(3))
        else:
            q = sum(W1[i] * eN[i] ** 2 for i in range(3))
            J += q + cfg.WN * ca.log(q + cfg.r)
        w = ca.vertcat(ca.vec(E), ca.vec(U))  # column-major: e_0, e_1, ..., u_0, u_1, ...
        self._nE = 3 * (N + 1)
        nlp = {'x': w, 'p': e0, 'f': J, 'g': ca.vertcat(*g)}
        self._solver = ca.nlpsol('ocp', 'ipopt', nlp, options)
        self._warm_solver = ca.nlpsol('ocp_warm', 'ipopt', nlp, dict(options, **WARM_OPTIONS))
        self._polish_solver = ca.nlpsol('ocp_polish', 'ipopt', nlp, dict(options, **POLISH_OPTIONS))
        lbx = -np.inf * np.ones(w.shape[0])
        ubx = np.inf * np.ones(w.shape[0])
        lbu = np.tile(np.asarray(cfg.u_min), N)
        ubu = np.tile(np.asarray(cfg.u_max), N)
        lbx[self._nE :], ubx[self._nE :] = lbu, ubu
        self._lbx, self._ubx = lbx, ubx
        self._ng = 3 * (N + 1)

    def bounds_at(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the decision vector for a solve at paper ``state``: the
        input box and, with image bounds, the pixel box of ``e_1..e_N`` with the margin grown
        from the state's pixel as the controller grows it (``visibility.tube_offsets``)."""
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        if self.image_bounds is None:
            return lbx, ubx
        xs, ys, _ = self.config.target
        (xl, xu), (yl, yu) = self._pixel_box(
            self.image_bounds, tube_offsets(self.image_bounds, state, self.config.margin_growth)
        )
        for k in range(1, self.N + 1):  # e_0 is the measurement, not a decision
            lbx[3 * k], ubx[3 * k] = xl - xs, xu - xs
            lbx[3 * k + 1], ubx[3 * k + 1] = yl - ys, yu - ys
        return lbx, ubx

    @staticmethod
    def _pixel_box(
        b: ImageBounds, offsets: np.ndarray
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """Normalised ``(x, y)`` intervals of the pixel bounds (eq 1, either focal sign), each
        pixel row tightened by its ``offsets`` entry (``visibility.tube_offsets`` order)."""
        x_lo, x_hi = b.margin + offsets[0], b.width - b.margin - offsets[1]
        y_lo, y_hi = b.margin + offsets[2], b.height - b.margin - offsets[3]
        xa, xb = (x_lo - b.cx) / b.fx, (x_hi - b.cx) / b.fx
        ya, yb = (y_lo - b.cy) / b.fy, (y_hi - b.cy) / b.fy
        return (min(xa, xb), max(xa, xb)), (max(min(ya, yb), b.y_min), max(ya, yb))

    def pixel_excess(self, state: np.ndarray, errors: np.ndarray) -> float:
        """Largest excess (px) of a plan's states ``e_1..e_N`` over the pixel rows of a solve at
        ``state`` (the grown margin included); nan without image bounds."""
        b = self.image_bounds
        if b is None:
            return math.nan
        off = tube_offsets(b, state, self.config.margin_growth)
        p = pixels(np.asarray(errors, dtype=float)[1:] + np.asarray(self.config.target), b)
        y = np.asarray(errors, dtype=float)[1:, 1] + self.config.target[1]
        rows = np.stack(
            (
                b.margin + off[0] - p[:, 0],
                p[:, 0] - (b.width - b.margin - off[1]),
                b.margin + off[2] - p[:, 1],
                p[:, 1] - (b.height - b.margin - off[3]),
                abs(b.fy) * (b.y_min - y),
            ),
            axis=1,
        )
        return float(np.max(rows))

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def solve(
        self,
        state: np.ndarray,
        init_inputs: np.ndarray | None = None,
        start: str = '',
        local: bool = False,
    ) -> IpoptSolution:
        """Solve at paper ``state``, from ``init_inputs`` (N, 2) or from zero inputs (cold).

        The initial shooting states are the rollout of the initial inputs, so the guess is
        dynamically feasible (the input guess is clipped into the box first). ``local``: start
        at the guess itself (``POLISH_OPTIONS``) instead of IPOPT's default start.
        """
        cfg, N = self.config, self.N
        s = check_state(state)
        u0 = np.zeros((N, 2)) if init_inputs is None else np.asarray(init_inputs, dtype=float)
        if u0.shape != (N, 2):
            raise ValueError(f'init_inputs must have shape ({N}, 2), got {u0.shape}')
        u0 = np.clip(u0, cfg.u_min, cfg.u_max)
        e_init = rollout(cfg, s, u0)
        if not np.all(np.isfinite(e_init)):
            e_init = np.tile(initial_error(cfg, s), (N + 1, 1))
        x0 = np.concatenate((e_init.reshape(-1), u0.reshape(-1)))
        return self._run(s, {'x0': x0}, self._polish_solver if local else self._solver, start)

    def _run(self, s: np.ndarray, init: dict, solver: ca.Function, start: str) -> IpoptSolution:
        cfg, N = self.config, self.N
        p = initial_error(cfg, s)
        lbx, ubx = self.bounds_at(s)
        t0 = time.perf_counter()
        out = solver(
            p=p,
            lbx=lbx,
            ubx=ubx,
            lbg=np.zeros(self._ng),
            ubg=np.zeros(self._ng),
            **init,
        )
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(out['x']).reshape(-1)
        errors = w[: self._nE].reshape(N + 1, 3)
        raw = w[self._nE :].reshape(N, 2)
        inputs = np.clip(raw, cfg.u_min, cfg.u_max)
        cost = plan_cost(cfg, s, inputs)
        ok = bool(stats.get('success', False)) and math.isfinite(cost)
        sol = IpoptSolution(
            inputs,
            errors,
            cost,
            float(out['f']),
            elapsed,
            int(stats.get('iter_count', -1)),
            ok,
            str(stats.get('return_status', '')),
            input_bound_excess(raw, cfg.u_min, cfg.u_max),
            start,
        )
        sol.internal_time_s = float(stats.get('t_wall_total', math.nan))
        sol.primal_dual = (
            w,
            np.asarray(out['lam_x']).reshape(-1),
            np.asarray(out['lam_g']).reshape(-1),
        )
        return sol

    def _shifted(self, s: np.ndarray) -> dict:
        """The previous primal-dual solution shifted by one step, ``e_0`` set to the new error."""
        w, lam_x, lam_g = self._warm.primal_dual  # type: ignore[union-attr]
        nE = self._nE

        def shift(v: np.ndarray, block: int) -> np.ndarray:
            return np.concatenate((v[block:], v[-block:]))

        x0 = np.concatenate((shift(w[:nE], 3), shift(w[nE:], 2)))
        x0[:3] = initial_error(self.config, s)
        lx = np.concatenate((shift(lam_x[:nE], 3), shift(lam_x[nE:], 2)))
        return {'x0': x0, 'lam_x0': lx, 'lam_g0': shift(lam_g, 3)}

    def solve_warm(self, state: np.ndarray) -> IpoptSolution:
        """Receding-horizon use: warm start (primal and dual) from the previous solution shifted
        by one step, cold from zero inputs at the first call or after a failure."""
        s = check_state(state)
        if self._warm is None:
            sol = self.solve(s, None, start='zero')
        else:
            sol = self._run(s, self._shifted(s), self._warm_solver, 'warm')
            if not sol.success:  # a warm start that fails falls back to a cold one
                sol = self.solve(s, None, start='zero')
        self._warm = sol if sol.success else None
        return sol

    def polish(self, state: np.ndarray, inputs: np.ndarray, local: bool = True) -> IpoptSolution:
        """IPOPT started from a given plan (e.g. ours): how much a local solver still gains.

        ``local`` (the default) starts at the plan itself; ``local=False`` uses IPOPT's default
        start options, which move inputs at their bounds inside the box first.
        """
        return self.solve(state, inputs, start='polish' if local else 'polish_default', local=local)

    def feasible(self, state: np.ndarray, inputs: np.ndarray, tol: float = 1e-6) -> bool:
        """True when the plan meets the input box and, if set, the pixel bounds (to ``tol``)."""
        u = np.asarray(inputs)
        if np.any(u < np.asarray(self.config.u_min) - tol):
            return False
        if np.any(u > np.asarray(self.config.u_max) + tol):
            return False
        e = rollout(self.config, state, u)
        lbx, ubx = self.bounds_at(state)
        lo, hi = lbx[3 : self._nE], ubx[3 : self._nE]
        flat = e[1:].reshape(-1)
        return bool(np.all(flat >= lo - tol) and np.all(flat <= hi + tol))

    def best_of_starts(
        self,
        state: np.ndarray,
        guesses: dict[str, np.ndarray] | None = None,
        n_random: int = 3,
        seed: int = 0,
    ) -> IpoptSolution:
        """The best (lowest OUR-cost, feasible) of IPOPT runs from several initial guesses.

        Starts: zero inputs, each of ``guesses`` (e.g. ours, the warm start), and ``n_random``
        plans drawn uniformly in the input box with ``seed``.
        """
        cfg, N = self.config, self.N
        starts: dict[str, np.ndarray | None] = {'zero': None}
        starts.update(guesses or {})
        rng = np.random.default_rng(seed)
        for i in range(n_random):
            starts[f'random{i}'] = rng.uniform(cfg.u_min, cfg.u_max, size=(N, 2))
        best: IpoptSolution | None = None
        for name, guess in starts.items():
            sol = self.solve(state, guess, start=name)
            if not (sol.success and self.feasible(state, sol.inputs)):
                continue
            if best is None or sol.cost < best.cost:
                best = sol
        if best is None:  # nothing converged: report the zero start's failure
            best = self.solve(state, None, start='zero')
        return best

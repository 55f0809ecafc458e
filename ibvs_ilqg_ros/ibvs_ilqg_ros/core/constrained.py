"""Input bounds and linear state constraints, solved exactly: augmented-Lagrangian iLQG with a
final active-set projection (ALTRO: Howell, Jackson, Manchester, IROS 2019).

The problem: minimise ``J = sum l_k(x_k, u_k) + l_N(x_N)`` over the inputs, subject to the
model, ``u_min <= u_k <= u_max`` and ``C_k x_k <= d_k`` for ``k = first..N`` (for the IBVS
model: the pixel bounds and the depth bound of ``visibility.py``; for a model with more states,
bounds on any state rows). Any state size ``n`` and input size ``m`` (``ilqg.py``).

1. Outer loop of the augmented Lagrangian: box-constrained iLQG on
   ``J + sum lam'c + 1/2 rho sum_active c^2`` (``c = C x - d``; a row is active where
   ``c > 0`` or ``lam > 0``), then ``lam <- max(0, lam + rho c)`` and ``rho <- phi rho`` while the
   excess does not shrink fast enough. The multipliers and the penalty are kept between control
   steps (shifted by one step), so a warm step usually needs one outer iteration. An inner solve
   that stopped at its iteration cap with no row active has nothing to update: it continues,
   without counting as an outer iteration, until it converges or the step's budget ends.
2. Projection: once the excess is below ``project_tol``, Newton steps on the active rows
   (``lam + rho c > 0`` or ``c > 0``), minimum-norm in the inputs that are not on a bound:
   ``dU = -J'(J J')^-1 c_A`` with ``J = C_k dx_k/dU`` from the linearised model. It converges
   quadratically to a plan that satisfies every row to ``feasibility_tol`` (in the rows' own
   units, px for the pixel bounds) and moves the plan by about the AL's excess, which changes
   the cost in second order only.

The step has a budget (iterations and wall time); when it runs out the best plan that
satisfies the constraints so far is returned (or the last one, marked infeasible). No rclpy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.core import condensed_kernels as ck
from ibvs_ilqg_ros.core import kernel_warmup
from ibvs_ilqg_ros.core.cost import Cost, StageDerivatives, TerminalDerivatives, trajectory_cost
from ibvs_ilqg_ros.core.ilqg import IlqgResult, IlqgSettings, Termination, rollout, solve
from ibvs_ilqg_ros.core.model import ErrorModel

POLISH_BACKOFF_MAX = 8  # outer iterations between polish attempts after repeated refusals


@dataclass(frozen=True)
class LinearStateConstraints:
    """Rows ``C_k x_k <= d_k`` on the solver's states (for the IBVS model ``e = X - X*``).

    ``C`` is ``(r, n)`` (the same at every step) or ``(N+1, r, n)``; ``d`` is ``(r,)`` or
    ``(N+1, r)``. Steps before ``first`` are not constrained (step 0 is the current state: no
    input can change it).
    """

    C: np.ndarray
    d: np.ndarray
    first: int = 1

    def __post_init__(self) -> None:
        C = np.asarray(self.C, dtype=float)
        d = np.asarray(self.d, dtype=float)
        if C.ndim not in (2, 3) or d.ndim != C.ndim - 1 or d.shape[-1] != C.shape[-2]:
            raise ValueError(
                f'LinearStateConstraints: C must be (r, n) or (N+1, r, n) and d (r,) or '
                f'(N+1, r), got {C.shape}, {d.shape}'
            )
        if not (np.all(np.isfinite(C)) and np.all(np.isfinite(d))):
            raise ValueError('LinearStateConstraints: C and d must be finite')
        if self.first < 0:
            raise ValueError(f'LinearStateConstraints.first must be >= 0, got {self.first}')
        object.__setattr__(self, 'C', C)
        object.__setattr__(self, 'd', d)

    @property
    def rows(self) -> int:
        return self.C.shape[-2]

    def residual(self, states: np.ndarray) -> np.ndarray:
        """``c = C x - d`` ``(N+1, r)``; rows before ``first`` are ``-inf`` (never active)."""
        if self.C.ndim == 2:
            c = states @ self.C.T - self.d
        else:
            c = np.einsum('kri,ki->kr', self.C, states) - self.d
        c[: self.first] = -math.inf
        return c

    def matrices(self, N: int) -> np.ndarray:
        """``C_k`` for every step ``(N+1, r, n)``."""
        if self.C.ndim == 3:
            return self.C
        return np.broadcast_to(self.C, (N + 1, *self.C.shape))

    def max_excess(self, states: np.ndarray) -> float:
        """Largest excess ``max(C x - d)`` over the constrained steps (<= 0 when feasible)."""
        c = self.residual(np.asarray(states, dtype=float))[self.first :]
        return float(np.max(c)) if c.size else -math.inf

    @staticmethod
    def stack(*parts: LinearStateConstraints) -> LinearStateConstraints:
        """All rows of several constraint sets (the same ``first``; per-step ones broadcast)."""
        firsts = {p.first for p in parts}
        if len(firsts) != 1:
            raise ValueError('LinearStateConstraints.stack: the parts must share `first`')
        if all(p.C.ndim == 2 for p in parts):
            C = np.concatenate([p.C for p in parts], axis=0)
            d = np.concatenate([p.d for p in parts], axis=0)
        else:
            Ns = {p.C.shape[0] for p in parts if p.C.ndim == 3}
            (N1,) = Ns
            C = np.concatenate([p.matrices(N1 - 1) for p in parts], axis=1)
            d = np.concatenate([np.broadcast_to(p.d, (N1, p.rows)) for p in parts], axis=1)
        return LinearStateConstraints(C, d, firsts.pop())


@dataclass(frozen=True)
class ConstrainedSettings:
    """Outer loop, projection and budget (the controller fills them from ControllerConfig)."""

    inner: IlqgSettings  # the first inner solve of a step
    later: IlqgSettings  # the inner solves after a multiplier update (warm from the last one)
    outer_iterations: int = 10
    rho_init: float = 0.1  # penalty at a cold start (the warm penalty is kept between steps)
    rho_max: float = 1e8
    phi: float = 10.0  # penalty growth when the excess did not shrink by `shrink`
    shrink: float = 0.25
    project_tol: float = 0.5  # excess (row units) below which the projection takes over
    feasibility_tol: float = 1e-7  # the plan satisfies every row to this (row units)
    projection_iterations: int = 8
    max_iterations: int | None = None  # budget: iLQG iterations of the whole step
    max_time_s: float | None = None  # budget: wall time of the whole step


@dataclass
class ConstrainedWarm:
    """What a step leaves for the next: multipliers ``(N+1, r)`` and penalty."""

    lam: np.ndarray
    rho: float

    def shifted(self) -> ConstrainedWarm:
        return ConstrainedWarm(np.vstack((self.lam[1:], self.lam[-1:])), self.rho)


class Outcome(Enum):
    """How a constrained solve ended (``ConstrainedResult.outcome``); the value is its message."""

    CONVERGED = 'converged'  # the converged iLQG plan is the KKT point (no row near its bound)
    POLISHED = 'converged (polished)'  # the Newton polish reached the KKT point
    OUTER_ITERATIONS = 'outer iterations exhausted'
    ITERATION_BUDGET = 'iteration budget exhausted'
    TIME_BUDGET = 'time budget exhausted'
    INNER_FAILED = 'inner solve failed'


@dataclass
class ConstrainedResult:
    """A plan of :func:`solve_constrained`; ``cost`` is the base cost (without the AL terms)."""

    states: np.ndarray
    inputs: np.ndarray
    cost: float
    max_excess: float  # largest row excess of the plan (row units; <= 0 inside)
    feasible: bool  # max_excess <= feasibility_tol (after the projection)
    converged: bool  # the last inner solve converged and the plan is feasible
    success: bool  # a finite plan (possibly infeasible)
    iterations: int  # iLQG iterations (projection steps not counted)
    outer: int  # outer iterations
    projected: bool  # the projection ran and reached feasibility_tol
    budget_exhausted: bool
    mu: float
    delta: float
    warm: ConstrainedWarm
    outcome: Outcome
    ilqg: IlqgResult | None = field(default=None, repr=False)  # the last inner solve

    @property
    def message(self) -> str:
        if self.outcome is Outcome.INNER_FAILED and self.ilqg is not None:
            return f'{self.outcome.value}: {self.ilqg.message}'
        return self.outcome.value


class _AlCost:
    """``base + lam'c + 1/2 rho sum_active c^2`` over the states (``Cost`` protocol)."""

    def __init__(self, base: Cost, cons: LinearStateConstraints, lam: np.ndarray, rho: float):
        self.base, self.cons, self.lam, self.rho = base, cons, lam, rho
        N1 = lam.shape[0]
        self.Ck = cons.matrices(N1 - 1)
        if cons.C.ndim == 2:  # the same rows at every step: products precomputed
            r, n = cons.C.shape
            self.CC = np.einsum('ri,rj->rij', cons.C, cons.C).reshape(r, n * n)

    def packed(self) -> tuple | None:
        """The base cost's packed form (``LorentzianCost.packed``, ``RateCost.packed``) with
        these rows, multipliers and penalty in place of its own (none); None when the base has
        no packed form or the rows differ per step."""
        base = getattr(self.base, 'packed', None)
        p = base() if base is not None else None
        C = self.cons.C
        if p is None or C.ndim != 2 or C.shape[1] != p[-5].shape[1]:
            return None
        lam = np.ascontiguousarray(self.lam, dtype=float)
        C, d = np.ascontiguousarray(C), np.ascontiguousarray(self.cons.d)
        return (*p[:-5], C, d, lam, float(self.rho), int(self.cons.first))

    def _value(self, c: np.ndarray, lam: np.ndarray) -> np.ndarray:
        ok = np.isfinite(c)
        cz = np.where(ok, c, 0.0)
        active = ok & ((cz > 0.0) | (lam > 0.0))
        return np.sum(lam * cz + np.where(active, 0.5 * self.rho * cz * cz, 0.0), axis=1)

    def _terms(self, e: np.ndarray, rows: slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = _residual(self.cons, e, rows)
        lam = self.lam[rows]
        ok = np.isfinite(c)
        cz = np.where(ok, c, 0.0)
        w = np.where(ok & ((cz > 0.0) | (lam > 0.0)), self.rho, 0.0)
        val = np.sum(lam * cz + 0.5 * w * cz * cz, axis=1)
        mult = np.where(ok, lam + w * cz, 0.0)
        if self.cons.C.ndim == 2:
            n = self.cons.C.shape[1]
            return val, mult @ self.cons.C, (w @ self.CC).reshape(-1, n, n)
        Ck = self.Ck[rows]
        grad = np.einsum('kr,kri->ki', mult, Ck)
        hess = np.einsum('kr,kri,krj->kij', w, Ck, Ck)
        return val, grad, hess

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        rows = slice(0, len(e))
        return self.base.stage_value(e, u) + self._value(
            _residual(self.cons, e, rows), self.lam[rows]
        )

    def terminal_value(self, e: np.ndarray) -> float:
        rows = slice(-1, None)
        c = _residual(self.cons, e[None, :], rows)
        return self.base.terminal_value(e) + float(self._value(c, self.lam[rows])[0])

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives:
        s = self.base.stage(e, u)
        val, grad, hess = self._terms(e, slice(0, len(e)))
        return StageDerivatives(s.value + val, s.le + grad, s.lu, s.lee + hess, s.luu, s.lue)

    def terminal(self, e: np.ndarray) -> TerminalDerivatives:
        t = self.base.terminal(e)
        val, grad, hess = self._terms(e[None, :], slice(-1, None))
        return TerminalDerivatives(t.value + float(val[0]), t.le + grad[0], t.lee + hess[0])


def _residual(cons: LinearStateConstraints, e: np.ndarray, rows: slice) -> np.ndarray:
    """``C_k e_k - d_k`` for the steps ``rows`` of the horizon (``-inf`` before ``first``)."""
    if cons.C.ndim == 2:
        c = e @ cons.C.T - cons.d
    else:
        c = np.einsum('kri,ki->kr', cons.C[rows], e) - cons.d[rows]
    start = rows.start or 0
    if start >= 0:
        c[: max(0, cons.first - start)] = -math.inf
    return c


def sensitivities(fe: np.ndarray, fu: np.ndarray) -> np.ndarray:
    """``dx_k / dU`` ``(N+1, n, N*m)`` of the linearised model (``x_0`` fixed)."""
    N, n, m = fu.shape
    S = np.zeros((N + 1, n, N * m))
    for k in range(N):
        c = k * m  # columns of later inputs stay zero
        if c:
            S[k + 1, :, :c] = fe[k] @ S[k, :, :c]
        S[k + 1, :, c : c + m] = fu[k]
    return S


def project(
    model: ErrorModel,
    cons: LinearStateConstraints,
    e0: np.ndarray,
    us: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    lam: np.ndarray,
    rho: float,
    tol: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Newton projection of the plan onto its active rows (module docstring, step 2).

    Returns ``(states, inputs, ok)``; ``ok`` when every row is satisfied to ``tol``. An input
    on a bound that the correction would push outwards is held there; a step that takes a free
    input over its bound is clipped (the next Newton step corrects the rest).
    """
    N, m = us.shape
    us = us.copy()
    es = rollout(model, e0, us)
    for _ in range(iterations):
        c = cons.residual(es)
        worst = float(np.max(c[cons.first :])) if N >= cons.first else -math.inf
        active = np.isfinite(c) & ((c > -tol) | (lam + rho * c > 0.0))
        if worst <= tol and not np.any(np.abs(c[active]) > tol):
            return es, us, True
        if not active.any():
            return es, us, worst <= tol
        fe, fu = model.jacobians(es[:-1], us)
        S = sensitivities(fe, fu)
        Ck = cons.matrices(N)
        ks, rs = np.nonzero(active)
        J = np.einsum('ai,aij->aj', Ck[ks, rs], S[ks])
        rhs = c[ks, rs]
        lo_f = np.broadcast_to(u_min, (N, m)).reshape(-1)
        hi_f = np.broadcast_to(u_max, (N, m)).reshape(-1)
        U = us.reshape(-1)
        held = np.zeros(N * m, dtype=bool)
        for _ in range(N * m):
            # minimum-norm correction on the free inputs: dU = -Jf'(Jf Jf')^-1 c_A (lstsq if
            # rank deficient: more active rows than the free inputs can move)
            Jf = J[:, ~held]
            y, *_ = np.linalg.lstsq(Jf @ Jf.T, rhs, rcond=1e-12)
            dU = np.zeros(N * m)
            dU[~held] = -Jf.T @ y
            # an input on a bound that the step pushes outwards stays on it
            out = ~held & (((U <= lo_f) & (dU < 0.0)) | ((U >= hi_f) & (dU > 0.0)))
            if not out.any():
                break
            held |= out
        us = np.clip(us + dU.reshape(N, m), u_min, u_max)
        es_new = rollout(model, e0, us)
        if not model.valid(es_new):
            return es, us, False
        es = es_new
    c = cons.residual(es)
    return es, us, bool(float(np.max(c[cons.first :])) <= tol)


def _derivatives(model, cost, es, us, second_order):
    """The model's and the cost's derivatives along the plan: ``fe, fu, stage, terminal, fee,
    fue`` (the second derivatives zero without ``second_order``)."""
    N, m = us.shape
    n = es.shape[1]
    ex = es[:-1]
    fe, fu = model.jacobians(ex, us)
    if second_order:
        fee, fue = model.hessians(ex, us)
    else:
        fee, fue = np.zeros((N, n, n, n)), np.zeros((N, n, m, n))
    return fe, fu, cost.stage(ex, us), cost.terminal(es[-1]), fee, fue


def condensed(
    model: ErrorModel,
    cost: Cost,
    cons: LinearStateConstraints,
    es: np.ndarray,
    us: np.ndarray,
    nu: np.ndarray,
    second_order: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The problem in the inputs alone at the plan: Hessian of the Lagrangian ``(N m, N m)``,
    gradient of ``J`` ``(N m,)`` and the state sensitivities ``(N+1, n, N m)``.

    ``H = sum_k Z_k'(L_k + sum_i p_{k+1,i} f_k,zz^i) Z_k + S_N' l_N,xx S_N`` with
    ``Z_k = [dx_k/dU; du_k/dU]`` and the costate ``p_k = l_x + C_k' nu_k + f_x' p_{k+1}``
    (``nu`` the rows' multipliers), exact for the model's second derivatives.
    """
    N, m = us.shape
    n = es.shape[1]
    fe, fu, st, tm, fee, fue = _derivatives(model, cost, es, us, second_order)
    S = sensitivities(fe, fu)
    Ck = cons.matrices(N)
    nz = n + m
    W = np.empty((N, nz, nz))
    W[:, :n, :n] = st.lee
    W[:, n:, n:] = st.luu
    W[:, n:, :n] = st.lue
    W[:, :n, n:] = np.swapaxes(st.lue, 1, 2)
    if second_order:
        P = np.empty((N + 1, n))
        P[N] = tm.le + Ck[N].T @ nu[N]
        Cnu = nu[:N] @ cons.C if cons.C.ndim == 2 else np.einsum('kri,kr->ki', Ck[:N], nu[:N])
        for k in range(N - 1, 0, -1):
            P[k] = st.le[k] + Cnu[k] + P[k + 1] @ fe[k]
        F = np.zeros((N, n, nz, nz))
        F[:, :, :n, :n] = fee
        F[:, :, n:, :n] = fue
        F[:, :, :n, n:] = np.swapaxes(fue, 2, 3)
        W += np.einsum('ki,kiab->kab', P[1:], F)
    Z = np.zeros((N, nz, N * m))
    Z[:, :n] = S[:N]
    steps = np.arange(N)[:, None]
    Z[steps, n + np.arange(m)[None, :], steps * m + np.arange(m)[None, :]] = 1.0
    Zf = Z.reshape(N * nz, N * m)
    H = Zf.T @ (W @ Z).reshape(N * nz, N * m) + S[N].T @ tm.lee @ S[N]
    lz = np.concatenate((st.le, st.lu), axis=1)
    g = lz.reshape(-1) @ Zf + S[N].T @ tm.le
    return 0.5 * (H + H.T), g, S


class Polished(NamedTuple):
    """What :func:`polish` ends with; ``ok`` when the plan is a KKT point."""

    states: np.ndarray
    inputs: np.ndarray
    multipliers: np.ndarray  # (N+1, r)
    ok: bool


def _condensed_fast(model, cost, cons, es, us, nu, second_order):
    """:func:`condensed` through the compiled kernel (``condensed_kernels.py``)."""
    fe, fu, st, tm, fee, fue = _derivatives(model, cost, es, us, second_order)
    Cnu = nu @ cons.C if cons.C.ndim == 2 else np.einsum('kri,kr->ki', cons.C, nu)
    a = np.ascontiguousarray
    return ck.condensed(
        a(fe), a(fu), a(fee), a(fue), a(st.lee), a(st.luu), a(st.lue), a(st.le), a(st.lu),
        a(tm.lee), a(tm.le), a(Cnu), bool(second_order),
    )  # fmt: skip


def polish(
    model: ErrorModel,
    cost: Cost,
    cons: LinearStateConstraints,
    e0: np.ndarray,
    us: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    nu: np.ndarray,
    tol: float,
    iterations: int,
    second_order: bool,
) -> Polished:
    """Newton (SQP) steps on the KKT conditions with the active set of the AL plan.

    Active: rows with ``c > -tol`` or a positive multiplier, inputs on a bound. Each step solves
    ``[H_ff J_f'; J_f 0] (dU_f, nu) = (-g_f, -c_A)`` on the free inputs
    (``condensed_kernels.active_set_step``): a row whose multiplier comes out negative leaves
    the active set, an input on a bound whose multiplier says it wants inside is freed, a row
    the step violates joins. Stops when the step is below ``tol`` (the plan is a KKT point to
    about ``tol``) and every row holds to ``tol``. Not ok when the reduced Hessian is not
    positive definite (no local minimum there) or the active set does not settle.
    """
    N, m = us.shape
    lo_f = np.ascontiguousarray(np.broadcast_to(u_min, (N, m)).reshape(-1), dtype=float)
    hi_f = np.ascontiguousarray(np.broadcast_to(u_max, (N, m)).reshape(-1), dtype=float)
    us = us.copy()
    es = rollout(model, e0, us)
    c = cons.residual(es)
    rows = np.isfinite(c) & ((c > -tol) | (nu > 0.0))
    Ck = np.ascontiguousarray(cons.matrices(N), dtype=float)
    kernels = kernel_warmup.condensed()  # compiled, or plain Python while they compile
    for _ in range(iterations):
        U = us.reshape(-1).copy()
        if kernels is ck and ck.AVAILABLE:
            H, g, S = _condensed_fast(model, cost, cons, es, us, nu, second_order)
        else:
            H, g, S = condensed(model, cost, cons, es, us, nu, second_order)
        J_all = kernels.row_jacobians(Ck, np.ascontiguousarray(S))
        # the augmented Hessian's weight: H_ff + sigma J'J is positive definite exactly when H
        # is on the active rows' null space
        sigma = 1e3 * max(1.0, float(np.max(np.abs(np.diag(H))))) if H.size else 1.0
        cz = np.where(np.isfinite(c), c, 0.0)
        status, dU, nu_new = kernels.active_set_step(H, g, J_all, cz, rows, U, lo_f, hi_f, sigma)
        if status != ck.SETTLED:
            return Polished(es, us, nu, False)
        nu = nu_new
        us = np.clip(U + dU, lo_f, hi_f).reshape(N, m)
        es_new = rollout(model, e0, us)
        if not model.valid(es_new):
            return Polished(es, us, nu, False)
        es = es_new
        c = cons.residual(es)
        newly = np.isfinite(c) & (c > tol) & ~rows
        rows |= newly
        step = float(np.max(np.abs(dU))) if dU.size else 0.0
        worst_c = float(np.max(c[cons.first :])) if N >= cons.first else -math.inf
        if step <= tol and worst_c <= tol and not newly.any():
            return Polished(es, us, nu, True)
    return Polished(es, us, nu, False)


def solve_constrained(
    model: ErrorModel,
    cost: Cost,
    e0: np.ndarray,
    us: np.ndarray,
    settings: ConstrainedSettings,
    u_min: ArrayLike,
    u_max: ArrayLike,
    cons: LinearStateConstraints,
    warm: ConstrainedWarm | None = None,
    mu: float = 0.0,
    delta: float = 1.0,
) -> ConstrainedResult:
    """Minimise the cost subject to the input box and ``cons`` (module docstring).

    After each outer iteration whose plan exceeds the rows by at most ``project_tol``, the
    Newton polish (:func:`polish`) is tried; when it reaches a KKT point the step is done
    (converged). A plan with no row near its bound is done when its inner solve converged.
    """
    t0 = time.perf_counter()
    s = settings
    N = us.shape[0]
    lo = np.asarray(u_min, dtype=float)
    hi = np.asarray(u_max, dtype=float)
    if warm is None or warm.lam.shape != (N + 1, cons.rows):
        warm = ConstrainedWarm(np.zeros((N + 1, cons.rows)), s.rho_init)
    lam = warm.lam.copy()
    lam[: cons.first] = 0.0
    rho = float(warm.rho)
    deadline = None if s.max_time_s is None else t0 + s.max_time_s
    iterations = outer = 0
    best: tuple[float, np.ndarray, np.ndarray] | None = None  # feasible: (cost, states, inputs)
    last: IlqgResult | None = None
    res: IlqgResult | None = None
    last_excess = math.inf
    exhausted = converged = False
    outcome = Outcome.OUTER_ITERATIONS
    plan: tuple[np.ndarray, np.ndarray] | None = None
    nu = lam

    def dual(c: np.ndarray) -> np.ndarray:
        out = np.maximum(0.0, lam + rho * np.where(np.isfinite(c), c, -math.inf))
        out[: cons.first] = 0.0
        return out

    outer = 0
    carry_on = False  # the last inner solve stopped at its cap with no row active
    refusals, polish_wait = 0, 0  # polishes refused so far; outer iterations until the next
    while True:
        if not carry_on:
            if outer == s.outer_iterations:
                break
            outer += 1
        # a solve that only continues the last one (no multiplier to update) is not an outer
        # iteration: it runs on, with the first solve's cap, until the step's budget ends
        inner = s.inner if outer == 1 or carry_on else s.later
        if s.max_iterations is not None:
            left = s.max_iterations - iterations
            if left < 1:
                exhausted, outcome = True, Outcome.ITERATION_BUDGET
                break
            inner = replace(inner, max_iterations=min(inner.max_iterations, left))
        res = solve(
            model, _AlCost(cost, cons, lam, rho), e0, us, inner, mu, delta, lo, hi, deadline
        )
        iterations += res.iterations
        if not res.success:
            outcome = Outcome.INNER_FAILED
            break
        last = res
        us, mu, delta = res.inputs, res.mu, res.delta
        c = cons.residual(res.states)
        excess = float(np.max(c[cons.first :])) if N >= cons.first else -math.inf
        if excess <= s.feasibility_tol:
            base = trajectory_cost(cost, res.states, res.inputs)
            if best is None or base < best[0]:
                best = (base, res.states, res.inputs)
        nu = dual(c)
        if excess < -s.feasibility_tol and not np.any(nu > 0.0) and res.converged:
            # no row near its bound: the converged iLQG plan is the KKT point
            plan, converged, outcome = (res.states, res.inputs), True, Outcome.CONVERGED
            break
        # after a refused polish the next 1, then 2, 4 and 8 outer iterations skip it (unless
        # their inner solve converged): where the Lagrangian is indefinite on the active rows
        # each refusal costs a condensed Hessian, about a dozen iLQG iterations at N = 20, and
        # the next outer iteration rarely changes that
        polish_wait -= 1
        if excess <= s.project_tol and (polish_wait < 0 or res.converged):
            p = polish(
                model,
                cost,
                cons,
                e0,
                res.inputs,
                lo,
                hi,
                nu,
                s.feasibility_tol,
                s.projection_iterations,
                s.inner.second_order,
            )
            if p.ok:
                plan, nu, converged = (p.states, p.inputs), p.multipliers, True
                outcome = Outcome.POLISHED
                break
            polish_wait = min(2**refusals, POLISH_BACKOFF_MAX)
            refusals += 1
        timed_out = deadline is not None and time.perf_counter() > deadline
        if timed_out or res.termination is Termination.TIME_BUDGET:
            exhausted, outcome = True, Outcome.TIME_BUDGET
            break
        idle = excess < -s.feasibility_tol and not np.any(nu > 0.0)
        carry_on = (
            s.max_iterations is not None
            and idle
            and not res.converged
            and res.termination is Termination.MAX_ITERATIONS
        )
        lam = nu
        if excess > s.shrink * last_excess and excess > s.project_tol:
            rho = min(rho * s.phi, s.rho_max)
        last_excess = excess
    if last is None:
        assert res is not None
        return ConstrainedResult(
            res.states,
            res.inputs,
            math.inf,
            math.inf,
            False,
            False,
            False,
            iterations,
            outer,
            False,
            exhausted,
            res.mu,
            res.delta,
            ConstrainedWarm(np.zeros((N + 1, cons.rows)), s.rho_init),
            outcome,
            res,
        )
    projected = plan is not None
    if plan is None:
        # not converged: restore feasibility at least (minimum-norm projection)
        es_p, us_p, ok = project(
            model,
            cons,
            e0,
            last.inputs,
            lo,
            hi,
            lam,
            rho,
            s.feasibility_tol,
            s.projection_iterations,
        )
        plan = (es_p, us_p) if ok else (last.states, last.inputs)
        projected = ok
        nu = dual(cons.residual(plan[0]))
    es, us_out = plan
    excess = cons.max_excess(es)
    feasible = excess <= s.feasibility_tol
    base = trajectory_cost(cost, es, us_out)
    if best is not None and (not feasible or (not converged and best[0] < base)):
        base, es, us_out = best
        excess, feasible = cons.max_excess(es), True
    lam_next = np.maximum(nu, 0.0)
    lam_next[: cons.first] = 0.0
    return ConstrainedResult(
        es,
        us_out,
        base,
        excess,
        feasible,
        bool(converged and feasible),
        True,
        iterations,
        outer,
        projected,
        exhausted,
        last.mu,
        last.delta,
        ConstrainedWarm(lam_next, rho),
        outcome,
        res if outcome is Outcome.INNER_FAILED else last,
    )

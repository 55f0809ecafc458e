"""Box-constrained iLQG / iLQR for n states and m inputs (docs/spec.md §4, paper eqs 16-23).

Textbook structure (Tassa, Erez, Todorov IROS 2012; Tassa, Mansard, Todorov ICRA 2014): a
backward pass computing gains from the value function's expansion, a forward pass applying them
with a line-search step ``alpha``, Levenberg-Marquardt regularisation of ``Q_uu``, stopping
tolerances. What is not sequential (model Jacobians, cost derivatives) is evaluated over the
whole horizon at once by the model and cost objects.

Two implementations of the passes share one contract and one solver loop (``_solve``): a
general one with small numpy operations for any ``n`` and ``m`` (the box QP on ``Q_uu`` by
projected Newton, Tassa 2014's ``boxQP``, exact enumeration of the active sets for ``m = 2``;
its recursion compiled for two inputs, ``ibvs_kernels.backward_dense``), and, for the IBVS
model with the Lorentzian cost (and linear state rows) and the rate model, the passes compiled
with numba with the derivatives evaluated inline (``ibvs_kernels.py``, 3 states unrolled;
``tests/test_core_ibvs_kernels.py`` checks them against the general pass).
``IlqgSettings.compiled = False`` or a missing numba selects the numpy passes.

Contract for a model (``ErrorModel``): ``step(e (..., n), u (..., m))``, ``valid(e)``,
``jacobians(e (N, n), u (N, m)) -> (N, n, n), (N, n, m)``, ``hessians -> (N, n, n, n),
(N, n, m, n)`` (index [k, i, a, b]); optional ``step_scalar`` (plain floats, n = 3, m = 2
only: the rollout).
For a cost (``cost.Cost``): ``stage`` with shapes (N,), (N, n), (N, m), (N, n, n), (N, m, m),
(N, m, n) and ``terminal`` with (), (n,), (n, n); optional ``packed()`` (the numbers the
compiled passes take: ``ErrorModel.packed``, ``LorentzianCost.packed``).

The solver knows the model and the cost only through their interfaces (``ErrorModel``,
``cost.Cost``), so extra cost terms or constraint penalties join without changing the passes
(a term without a packed form selects the Python passes). No rclpy import.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.core import ibvs_kernels, kernel_warmup
from ibvs_ilqg_ros.core.cost import Cost, StageDerivatives, TerminalDerivatives, trajectory_cost
from ibvs_ilqg_ros.core.model import ErrorModel

INF = math.inf


@dataclass(frozen=True)
class IlqgSettings:
    """Solver settings; the controller fills them from ``ControllerConfig`` (one source)."""

    max_iterations: int
    tol_cost: float
    tol_grad: float
    mu_min: float
    mu_max: float
    mu_factor: float
    line_search_factor: float
    line_search_steps: int
    accept_ratio: float
    second_order: bool
    compiled: bool = True  # the compiled passes where they apply (ibvs_kernels.py)


@dataclass
class BackwardResult:
    """Gains and expected reduction of one backward pass.

    ``k`` (N, m) and ``K`` (N, m, n), or (N, m n) rows from the compiled passes (``gains``
    gives both as (N, m), (N, m, n)). ``dV = (sum k'Q_u, sum k'Q_uu k / 2)`` gives the
    expected reduction ``-(alpha dV[0] + alpha^2 dV[1])``. ``Vx``, ``Vxx`` are the value
    function's gradient and Hessian at the first step.
    """

    k: np.ndarray
    K: np.ndarray
    dV: tuple[float, float]
    Vx: np.ndarray
    Vxx: np.ndarray
    n_clamped: int
    step_norm: float  # max over steps of |k| / (1 + |u|) (u = 0 if not given): Tassa's test

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Feed-forward ``k`` (N, m) and feedback ``K`` (N, m, n) as arrays."""
        k = np.array(self.k, dtype=float)
        return k, np.array(self.K, dtype=float).reshape(k.shape[0], k.shape[1], len(self.Vx))


class Termination(Enum):
    """How a solve ended (``IlqgResult.termination``); the value is the human message."""

    CONVERGED_STEP = 'converged (step below tol_grad or no expected reduction)'
    CONVERGED_COST = 'converged (relative cost reduction below tol_cost)'
    REGULARISATION_EXCEEDED = 'regularisation exceeded mu_max (Q_uu not positive definite)'
    LINE_SEARCH_FAILED = 'line search failed up to mu_max'
    MAX_ITERATIONS = 'maximum iterations'
    NO_ACCEPTED_STEP = 'no accepted step within max_iterations'
    TIME_BUDGET = 'time budget exhausted'
    BAD_ROLLOUT = 'initial rollout is not finite or reaches y <= 0'
    BAD_COST = 'initial cost is not finite'
    NO_ACCEPTED_INNER = 'no accepted step in any inner solve'  # the dual scheme (mpc.py)


@dataclass
class IlqgResult:
    """Outcome of :func:`solve`: the optimised trajectory and what happened on the way."""

    states: np.ndarray  # (N+1, n) errors e
    inputs: np.ndarray  # (N, m)
    cost: float
    iterations: int  # iterations run (a pass redone after a non-PD Q_uu is not counted)
    accepted: int  # accepted iterations
    mu: float  # regularisation at exit (warm start for the next solve)
    delta: float  # regularisation step at exit
    converged: bool
    success: bool
    termination: Termination
    costs: list[float] = field(default_factory=list)  # cost after each accepted iteration

    @property
    def message(self) -> str:
        return self.termination.value


@dataclass
class NotPositiveDefinite:
    """A backward pass stopped: ``Q_uu + mu I`` at ``step`` is not positive definite.

    ``min_eig`` is the smallest eigenvalue of the unregularised ``Q_uu`` there, so a
    regularisation ``mu > -min_eig`` fixes that step (earlier steps may need more).
    """

    step: int
    min_eig: float


def _scalar_rollout(model: ErrorModel, n: int, m: int) -> bool:
    """The rollout on plain floats applies: 3 states, 2 inputs and a scalar step."""
    return n == 3 and m == 2 and hasattr(model, 'step_scalar')


def rollout(model: ErrorModel, e0: np.ndarray, us: np.ndarray) -> np.ndarray:
    """States (N+1, n) of the model (eq (9) for the IBVS model) from ``e0`` under ``us`` (N, m)."""
    e0 = np.asarray(e0, dtype=float)
    if not _scalar_rollout(model, e0.shape[0], us.shape[1]):
        out = np.empty((us.shape[0] + 1, e0.shape[0]))
        out[0] = e0
        for j, u in enumerate(us):
            out[j + 1] = model.step(out[j], u)
        return out
    step = model.step_scalar
    x0, x1, x2 = (float(v) for v in e0)
    res = [(x0, x1, x2)]
    for v, w in us.tolist():
        x0, x1, x2 = step(x0, x1, x2, v, w)
        res.append((x0, x1, x2))
    return np.array(res)


def _box_qp(
    h00: float,
    h01: float,
    h11: float,
    g0: float,
    g1: float,
    lo0: float,
    hi0: float,
    lo1: float,
    hi1: float,
) -> tuple[float, float, bool, bool]:
    """Exact minimiser of ``d'Hd/2 + g'd`` over the box (2-D, ``H`` positive definite).

    The optimum is the unconstrained one if feasible; otherwise one coordinate sits on a bound
    and the other is its clipped 1-D minimiser: four candidates. Returns (d0, d1, free0, free1).
    """
    det = h00 * h11 - h01 * h01
    d0 = (h01 * g1 - h11 * g0) / det
    d1 = (h01 * g0 - h00 * g1) / det
    if lo0 <= d0 <= hi0 and lo1 <= d1 <= hi1:
        return d0, d1, True, True
    best = INF
    b0 = b1 = 0.0
    f0 = f1 = False
    for b in (lo0, hi0):
        if math.isinf(b):
            continue
        c1 = min(max(-(g1 + h01 * b) / h11, lo1), hi1)
        val = 0.5 * (h00 * b * b + 2.0 * h01 * b * c1 + h11 * c1 * c1) + g0 * b + g1 * c1
        if val < best:
            best, b0, b1, f0, f1 = val, b, c1, False, lo1 < c1 < hi1
    for b in (lo1, hi1):
        if math.isinf(b):
            continue
        c0 = min(max(-(g0 + h01 * b) / h00, lo0), hi0)
        val = 0.5 * (h00 * c0 * c0 + 2.0 * h01 * c0 * b + h11 * b * b) + g0 * c0 + g1 * b
        if val < best:
            best, b0, b1, f0, f1 = val, c0, b, lo0 < c0 < hi0, False
    return b0, b1, f0, f1


def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    x0: np.ndarray | None = None,
    max_iterations: int = 100,
    tol_grad: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Minimiser of ``x'Hx/2 + g'x`` over ``lo <= x <= hi`` for any size (projected Newton).

    Tassa, Mansard, Todorov ICRA 2014 (``boxQP``; crocoddyl's box-DDP): Newton steps on the free
    coordinates, the clamped ones being on a bound with the gradient pushing outwards, an Armijo
    search along the projected arc. ``H`` need be positive definite on the free coordinates only.
    Returns ``(x, free, Hff_inv)``; ``Hff_inv`` (the inverse on the free coordinates, for the
    feedback gains) is None when ``H`` is not positive definite there. For two coordinates and
    a positive definite ``H`` the exact enumeration ``_box_qp`` is used.
    """
    m = g.shape[0]
    if m == 2:
        h00, h01, h11 = float(H[0, 0]), float(H[0, 1]), float(H[1, 1])
        det = h00 * h11 - h01 * h01
        if h00 > 0.0 and det > 1e-14 * (h00 * h11) and math.isfinite(det):
            g0, g1 = float(g[0]), float(g[1])
            lo0, lo1, hi0, hi1 = float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
            d0, d1, f0, f1 = _box_qp(h00, h01, h11, g0, g1, lo0, hi0, lo1, hi1)
            if f0 and f1:
                inv = np.array([[h11 / det, -h01 / det], [-h01 / det, h00 / det]])
            elif f0:
                inv = np.array([[1.0 / h00]])
            elif f1:
                inv = np.array([[1.0 / h11]])
            else:
                inv = np.zeros((0, 0))
            return np.array([d0, d1]), np.array([f0, f1]), inv
    x = np.clip(np.zeros(m) if x0 is None else x0, lo, hi)
    value = x @ g + 0.5 * x @ H @ x
    free = np.ones(m, dtype=bool)
    inv: np.ndarray | None = None
    for it in range(max_iterations):
        grad = g + H @ x
        clamped = ((x <= lo) & (grad > 0.0)) | ((x >= hi) & (grad < 0.0))
        new_free = ~clamped
        if not new_free.any():
            return x, new_free, np.zeros((0, 0))
        if it == 0 or not np.array_equal(new_free, free):
            free = new_free
            inv = _free_inverse(H, free)
            if inv is None:
                return x, free, None
        if np.linalg.norm(grad[free]) < tol_grad:
            break
        # Newton step on the free coordinates, the clamped ones held where they are
        grad_c = g + H[:, clamped] @ x[clamped]
        search = np.zeros(m)
        search[free] = -inv @ grad_c[free] - x[free]
        sdotg = float(search @ grad)
        if sdotg >= 0.0:
            break
        step = 1.0
        while True:
            xc = np.clip(x + step * search, lo, hi)
            vc = xc @ g + 0.5 * xc @ H @ xc
            if (vc - value) / (step * sdotg) >= 0.1:
                break
            step *= 0.6
            if step < 1e-20:
                return x, free, inv
        converged = abs(value - vc) <= 1e-14 * max(abs(value), 1e-300)
        x, value = xc, vc
        if converged:
            break
    grad = g + H @ x
    free = ~(((x <= lo) & (grad > 0.0)) | ((x >= hi) & (grad < 0.0)))
    free &= (x > lo) & (x < hi)
    return x, free, _free_inverse(H, free)


def _free_inverse(H: np.ndarray, free: np.ndarray) -> np.ndarray | None:
    """``H[free, free]^-1`` by Cholesky; None when that block is not positive definite."""
    Hf = H if free.all() else H[np.ix_(free, free)]
    if Hf.size == 0:
        return Hf
    try:
        L = np.linalg.cholesky(Hf)
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.inv(L)
    return Li.T @ Li


def backward_pass(
    fe: np.ndarray,
    fu: np.ndarray,
    stage: StageDerivatives,
    terminal: TerminalDerivatives,
    mu: float,
    us: np.ndarray | None = None,
    u_min: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
    fee: np.ndarray | None = None,
    fue: np.ndarray | None = None,
) -> BackwardResult | NotPositiveDefinite:
    """Eqs (16)-(22) from the last step down, or where ``Q_uu + mu I`` is not positive definite.

    With bounds (``us`` and ``u_min``/``u_max`` given), the step ``k`` solves the box QP on the
    regularised ``Q_uu`` and the clamped inputs' feedback rows are zero (Tassa 2014); there
    ``Q_uu + mu I`` need only be positive definite on the free inputs, so an input held on its
    bound (gradient pushing outwards) does not inflate ``mu`` through its curvature. The value
    update uses the form valid for any gains,
    ``V_e = Q_e + K'Q_uu k + K'Q_u + Q_ue'k``, ``V_ee = Q_ee + K'Q_uu K + K'Q_ue + Q_ue'K``.
    ``fee``/``fue`` (index [k, i, a, b]) add the second-order dynamics terms ``V_e' f_ee``.
    Shapes: ``fe`` (N, n, n), ``fu`` (N, n, m). Small numpy operations per step, the
    expansion written on the joint variable ``z = (e, u)``:
    ``Q = L + AB' V_ee AB (+ V_e . f_zz)``, ``q = l + AB' V_e`` with ``AB = [f_e f_u]``; the
    value update is ``V = G' Q G``, ``v = G'(q + Q g)`` with ``G = [I; K]``, ``g = [0; k]``.
    """
    u_min = None if u_min is None else np.asarray(u_min, dtype=float)
    u_max = None if u_max is None else np.asarray(u_max, dtype=float)
    N, n, m = fu.shape
    nz = n + m
    AB = np.concatenate((fe, fu), axis=2)
    L = np.empty((N, nz, nz))
    L[:, :n, :n] = stage.lee
    L[:, n:, n:] = stage.luu
    L[:, n:, :n] = stage.lue
    L[:, :n, n:] = np.swapaxes(stage.lue, 1, 2)
    lz = np.concatenate((stage.le, stage.lu), axis=1)
    second = fee is not None and fue is not None
    if second:
        F = np.zeros((N, n, nz, nz))
        F[:, :, :n, :n] = fee
        F[:, :, n:, :n] = fue
        F[:, :, :n, n:] = np.swapaxes(fue, 2, 3)
        F = F.reshape(N, n, nz * nz)
    boxed = us is not None and u_min is not None and u_max is not None
    u_arr = np.zeros((N, m)) if us is None else np.asarray(us, dtype=float)
    Vx = np.asarray(terminal.le, dtype=float).copy()
    Vxx = np.asarray(terminal.lee, dtype=float).copy()
    ks = np.zeros((N, m))
    Ks = np.zeros((N, m, n))
    eye = mu * np.eye(m)
    dV1 = dV2 = gmax = 0.0
    n_clamped = 0
    G = np.zeros((nz, n))
    G[:n] = np.eye(n)
    for j in range(N - 1, -1, -1):
        A = AB[j]
        q = lz[j] + Vx @ A
        Q = L[j] + A.T @ (Vxx @ A)
        if second:
            Q += (Vx @ F[j]).reshape(nz, nz)
        Qu, Quu, Qux = q[n:], Q[n:, n:], Q[n:, :n]
        H = Quu + eye
        if boxed:
            k, free, inv = box_qp(H, Qu, u_min - u_arr[j], u_max - u_arr[j], ks[j])
        else:
            free = np.ones(m, dtype=bool)
            inv = _free_inverse(H, free)
            k = -inv @ Qu if inv is not None else None
        if inv is None:
            return NotPositiveDefinite(j, float(np.linalg.eigvalsh(0.5 * (Quu + Quu.T))[0]))
        K = np.zeros((m, n))
        if free.all():
            K = -inv @ Qux
        else:
            n_clamped += 1
            if free.any():
                K[free] = -inv @ Qux[free]
        g = float(np.max(np.abs(k) / (1.0 + np.abs(u_arr[j]))))
        gmax = max(gmax, g)
        ks[j], Ks[j] = k, K
        t = Quu @ k
        dV1 += float(k @ Qu)
        dV2 += 0.5 * float(k @ t)
        G[n:] = K
        QG = Q @ G
        Vxx = G.T @ QG
        Vxx = 0.5 * (Vxx + Vxx.T)
        Vx = G.T @ q + QG[n:].T @ k
    return BackwardResult(ks, Ks, (dV1, dV2), Vx, Vxx, n_clamped, gmax)


def forward_pass(
    model: ErrorModel,
    e0: np.ndarray,
    es: np.ndarray,
    us: np.ndarray,
    bp: BackwardResult,
    alpha: float,
    u_min: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq (23): ``u_k <- u_k + alpha k_k + K_k (e_new_k - e_k)``, clamped when bounded.

    Shapes: ``es`` (N+1, n), ``us`` (N, m); returns the new states and inputs alike.
    """
    es = np.asarray(es, dtype=float)
    us = np.asarray(us, dtype=float)
    k, K = bp.gains()
    ak = alpha * k
    bounded = u_min is not None and u_max is not None
    lo = np.asarray(u_min, dtype=float) if bounded else None
    hi = np.asarray(u_max, dtype=float) if bounded else None
    xs = np.empty_like(es)
    uo = np.empty_like(us)
    x = np.asarray(e0, dtype=float)
    xs[0] = x
    for j in range(us.shape[0]):
        u = us[j] + ak[j] + K[j] @ (x - es[j])
        if bounded:
            u = np.minimum(np.maximum(u, lo), hi)
        uo[j] = u
        x = model.step(x, u)
        xs[j + 1] = x
    return xs, uo


class _Regularization:
    """Tassa's Levenberg-Marquardt schedule: quadratic growth of mu, reset to 0 below mu_min."""

    def __init__(self, s: IlqgSettings, mu: float, delta: float) -> None:
        self.s, self.mu, self.delta = s, mu, delta

    def increase(self, floor: float = 0.0) -> bool:
        """Grow mu (at least to ``floor`` plus a margin); False once it exceeds mu_max."""
        f = self.s.mu_factor
        self.delta = max(f, self.delta * f)
        self.mu = max(self.s.mu_min, self.mu * self.delta, f * floor + self.s.mu_min)
        return self.mu <= self.s.mu_max

    def decrease(self) -> None:
        f = self.s.mu_factor
        self.delta = min(1.0 / f, self.delta / f)
        self.mu = self.mu * self.delta if self.mu * self.delta > self.s.mu_min else 0.0


def solve(
    model: ErrorModel,
    cost: Cost,
    e0: np.ndarray,
    us: np.ndarray,
    settings: IlqgSettings,
    mu: float = 0.0,
    delta: float = 1.0,
    u_min: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
    deadline: float | None = None,
) -> IlqgResult:
    """Minimise ``J = sum l_k + l_N`` (docs/spec.md §3) over inputs from the initial guess ``us``
    (N, m).

    With ``u_min``/``u_max`` it is box-constrained iLQG (the guess is clipped into the box).
    Stops after ``settings.max_iterations`` iterations or earlier on convergence: relative
    cost reduction below ``tol_cost``, step below ``tol_grad`` or no expected reduction left.
    An accepted iteration never increases the cost. ``deadline`` (``time.perf_counter()``
    seconds): no iteration starts after it (``Termination.TIME_BUDGET``).
    """
    with np.errstate(over='ignore', invalid='ignore'):  # a diverging trial is just rejected
        return _solve(model, cost, e0, us, settings, mu, delta, u_min, u_max, deadline)


class _PythonPasses:
    """The passes over the model's and the cost's interfaces: derivatives over the whole horizon
    (numpy), then the sequential pass (compiled for two inputs, numpy otherwise)."""

    def __init__(
        self, model: ErrorModel, cost: Cost, second_order: bool, n: int, m: int, dense: bool
    ):
        self.model, self.cost, self.second = model, cost, second_order
        # the general recursion compiled (ibvs_kernels.backward_dense) for two inputs
        self.dense = dense and m == 2 and kernel_warmup.compiled_ready()
        self._at: tuple[np.ndarray, np.ndarray] | None = None

    def start(self, e0: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """Rollout from ``e0``, its cost and whether every state is valid."""
        es = rollout(self.model, e0, us)
        if not self.model.valid(es):
            return es, INF, False
        return es, trajectory_cost(self.cost, es, us), True

    def backward(self, es, us, mu, u_min, u_max) -> BackwardResult | NotPositiveDefinite:
        if self._at is None or self._at[0] is not es or self._at[1] is not us:
            # derivatives once per trajectory: a pass redone with more mu reuses them
            ex = es[:-1]
            fe, fu = self.model.jacobians(ex, us)
            fee = fue = None
            if self.second:
                fee, fue = self.model.hessians(ex, us)
            self._d = (fe, fu, self.cost.stage(ex, us), self.cost.terminal(es[-1]), fee, fue)
            self._at = (es, us)
        fe, fu, st, tm, fee, fue = self._d
        if self.dense:
            return _backward_dense(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue)
        return backward_pass(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue)

    def forward(self, e0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        """The trial of step ``alpha`` from the trajectory of the last backward pass; its cost
        (inf when a state is not valid)."""
        with np.errstate(over='ignore', invalid='ignore'):  # a diverging trial is rejected
            es_n, us_n = forward_pass(self.model, e0, *self._at, bp, alpha, u_min, u_max)
        if not self.model.valid(es_n):
            return es_n, us_n, INF
        return es_n, us_n, trajectory_cost(self.cost, es_n, us_n)


class _CompiledPasses:
    """The same passes compiled for the IBVS problem (``ibvs_kernels.py``): derivatives inline."""

    def __init__(self, packed: tuple, second_order: bool) -> None:
        self.p, self.second = packed, second_order
        self._at: tuple[np.ndarray, np.ndarray] | None = None

    def start(self, e0: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, float, bool]:
        e0 = np.ascontiguousarray(e0, dtype=float)
        return ibvs_kernels.rollout_cost(e0, np.ascontiguousarray(us, dtype=float), *self.p)

    def backward(self, es, us, mu, u_min, u_max) -> BackwardResult | NotPositiveDefinite:
        self._at = (es, us)
        boxed, lo, hi = _box(u_min, u_max)
        k, K, dV1, dV2, Vx, Vxx, n_clamped, gmax, failed, min_eig = ibvs_kernels.backward(
            es, us, float(mu), boxed, lo, hi, self.second, *self.p
        )
        if failed >= 0:
            return NotPositiveDefinite(int(failed), float(min_eig))
        return BackwardResult(k, K, (dV1, dV2), Vx, Vxx, int(n_clamped), float(gmax))

    def forward(self, e0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        es, us = self._at  # type: ignore[misc]
        boxed, lo, hi = _box(u_min, u_max)
        e0 = np.ascontiguousarray(e0, dtype=float)
        es_n, us_n, J, _ = ibvs_kernels.forward(
            e0, es, us, bp.k, bp.K, float(alpha), boxed, lo, hi, *self.p
        )
        return es_n, us_n, J

    def iterate(self, e0, es, us, J, reg, iterations, s, alphas, u_min, u_max) -> tuple:
        """Up to ``iterations`` of ``_solve``'s iterations in one compiled call
        (``ibvs_kernels.iterate``); ``reg`` is updated. Returns ``(states, inputs, J,
        iterations, accepted, status, costs)``."""
        boxed, lo, hi = _box(u_min, u_max)
        es, us, J, it, acc, reg.mu, reg.delta, status, costs = ibvs_kernels.iterate(
            np.ascontiguousarray(e0, dtype=float), es, us, float(J), float(reg.mu),
            float(reg.delta), int(iterations), float(s.tol_grad), float(s.tol_cost),
            float(s.mu_min), float(s.mu_max), float(s.mu_factor), alphas,
            float(s.accept_ratio), boxed, lo, hi, self.second, *self.p,
        )  # fmt: skip
        return es, us, J, int(it), int(acc), int(status), costs

    def line_search(self, e0, bp, alphas, J, s, u_min, u_max) -> tuple:
        """The whole backtracking line search in one compiled call (``_solve``'s rule)."""
        es, us = self._at  # type: ignore[misc]
        boxed, lo, hi = _box(u_min, u_max)
        dV1, dV2 = bp.dV
        return ibvs_kernels.line_search(
            np.ascontiguousarray(e0, dtype=float), es, us, bp.k, bp.K, alphas, float(J),
            float(dV1), float(dV2), float(s.accept_ratio), boxed, lo, hi, *self.p,
        )  # fmt: skip


class _CompiledRatePasses:
    """The passes of the rate model (``rate_plan.RateModel``, ``RateCost``, linear rows on
    ``z``) compiled: derivatives over the horizon and the recursion in ``ibvs_kernels``."""

    def __init__(self, model_p: tuple, cost_p: tuple, second_order: bool) -> None:
        self.mp, self.cp, self.second = model_p, cost_p, second_order
        self._at: tuple[np.ndarray, np.ndarray] | None = None

    def start(self, z0: np.ndarray, dus: np.ndarray) -> tuple[np.ndarray, float, bool]:
        z0, dus = _bound(z0), _bound(dus)
        return ibvs_kernels.rollout_rate(z0, dus, *self.mp, *self.cp)

    def backward(self, zs, dus, mu, u_min, u_max) -> BackwardResult | NotPositiveDefinite:
        self._at = (zs, dus)
        boxed, lo, hi = _box(u_min, u_max)
        k, K, dV1, dV2, Vx, Vxx, n_clamped, gmax, failed, min_eig = ibvs_kernels.backward_rate(
            zs, dus, float(mu), boxed, lo, hi, self.second, *self.mp, *self.cp
        )
        if failed >= 0:
            return NotPositiveDefinite(int(failed), float(min_eig))
        return BackwardResult(k, K, (dV1, dV2), Vx, Vxx, int(n_clamped), float(gmax))

    def forward(self, z0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        zs, dus = self._at  # type: ignore[misc]
        boxed, lo, hi = _box(u_min, u_max)
        zn, dn, ok = ibvs_kernels.forward_rate(
            _bound(z0), zs, dus, bp.k, bp.K, float(alpha), boxed, lo, hi, *self.mp
        )
        if not ok:
            return zn, dn, INF
        return zn, dn, ibvs_kernels.rate_value(zn, dn, *self.cp)

    def line_search(self, z0, bp, alphas, J, s, u_min, u_max) -> tuple:
        """The whole backtracking line search in one compiled call (``_solve``'s rule)."""
        zs, dus = self._at  # type: ignore[misc]
        boxed, lo, hi = _box(u_min, u_max)
        dV1, dV2 = bp.dV
        return ibvs_kernels.line_search_rate(
            _bound(z0), zs, dus, bp.k, bp.K, alphas, float(J), float(dV1), float(dV2),
            float(s.accept_ratio), boxed, lo, hi, *self.mp, *self.cp,
        )  # fmt: skip


_NO_BOUND = np.zeros(2)


def _box(u_min: ArrayLike | None, u_max: ArrayLike | None) -> tuple[bool, np.ndarray, np.ndarray]:
    """The input box as the kernels take it: ``(boxed, lo, hi)``."""
    if u_min is None or u_max is None:
        return False, _NO_BOUND, _NO_BOUND
    return True, _bound(u_min), _bound(u_max)


_NO_SECOND = np.zeros((1, 1, 1, 1))


def _backward_dense(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue):
    """:func:`backward_pass`'s general recursion for two inputs, compiled."""
    boxed, lo, hi = _box(u_min, u_max)
    second = fee is not None and fue is not None
    c = np.ascontiguousarray
    k, K, dV1, dV2, Vx, Vxx, n_clamped, gmax, failed, min_eig = ibvs_kernels.backward_dense(
        c(fe, dtype=float),
        c(fu, dtype=float),
        c(st.le, dtype=float),
        c(st.lu, dtype=float),
        c(st.lee, dtype=float),
        c(st.luu, dtype=float),
        c(st.lue, dtype=float),
        c(tm.le, dtype=float),
        c(tm.lee, dtype=float),
        second,
        c(fee, dtype=float) if second else _NO_SECOND,
        c(fue, dtype=float) if second else _NO_SECOND,
        float(mu),
        boxed,
        lo,
        hi,
        c(us, dtype=float),
    )
    if failed >= 0:
        return NotPositiveDefinite(int(failed), float(min_eig))
    return BackwardResult(k, K, (dV1, dV2), Vx, Vxx, int(n_clamped), float(gmax))


def _bound(b: ArrayLike) -> np.ndarray:
    return np.ascontiguousarray(b, dtype=float)


def _passes(model: ErrorModel, cost: Cost, s: IlqgSettings, n: int, m: int):
    """The compiled passes when numba is installed and the model and cost offer their packed
    form (the IBVS model, or its rate model, with the Lorentzian cost, with or without linear
    rows); else the Python passes (their general recursion compiled for two inputs). While a
    background warm-up compiles them (``kernel_warmup.py``) the numpy passes serve."""
    if kernel_warmup.compiled_ready() and s.compiled and m == 2 and n in (3, 5):
        mp = getattr(model, 'packed' if n == 3 else 'packed_rate', None)
        cp = getattr(cost, 'packed', None)
        c = cp() if mp is not None and cp is not None else None
        if c is not None and n == 3 and len(c) == 10:
            return _CompiledPasses((*mp(), *c), s.second_order)
        if c is not None and n == 5 and len(c) == 11:
            return _CompiledRatePasses(mp(), c, s.second_order)
    return _PythonPasses(model, cost, s.second_order, n, m, s.compiled)


# how the compiled iteration loop ended (ibvs_kernels.iterate's codes)
_ENDS = {
    ibvs_kernels.CONVERGED_STEP: Termination.CONVERGED_STEP,
    ibvs_kernels.CONVERGED_COST: Termination.CONVERGED_COST,
    ibvs_kernels.REGULARISATION_EXCEEDED: Termination.REGULARISATION_EXCEEDED,
    ibvs_kernels.LINE_SEARCH_FAILED: Termination.LINE_SEARCH_FAILED,
}


def _iterate(passes, e0, es, us, J, reg, s, alphas, u_min, u_max, deadline, costs) -> tuple:
    """The iterations of :func:`solve` over ``passes``: backward pass (redone with more ``mu``
    where ``Q_uu`` is not positive definite), the convergence tests, the line search and the
    regularisation schedule. Returns ``(states, inputs, J, iterations, accepted, converged,
    termination)``; ``reg`` and ``costs`` are updated."""
    search = getattr(passes, 'line_search', None)  # the compiled passes: one call
    iterations = accepted = 0
    while iterations < s.max_iterations:
        if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
            return es, us, J, iterations, accepted, False, Termination.TIME_BUDGET
        iterations += 1
        bp = passes.backward(es, us, reg.mu, u_min, u_max)
        while isinstance(bp, NotPositiveDefinite):
            # Tassa: grow mu and redo the pass; jump at once past the failing step's deficit
            if not (reg.increase(floor=-bp.min_eig) and math.isfinite(bp.min_eig)):
                break
            bp = passes.backward(es, us, reg.mu, u_min, u_max)
        if isinstance(bp, NotPositiveDefinite):
            end = ibvs_kernels.REGULARISATION_EXCEEDED
            return es, us, J, iterations, accepted, False, _ENDS[end]
        dV1, dV2 = bp.dV
        # expected reduction of the full step: the larger of the linear term and the whole
        # model (a step along negative curvature of a clamped input can have dV1 >= 0)
        reduction = max(-dV1, -(dV1 + dV2))
        if bp.step_norm < s.tol_grad or reduction < s.tol_cost * max(abs(J), 1e-12):
            end = ibvs_kernels.CONVERGED_STEP
            return es, us, J, iterations, accepted, True, _ENDS[end]
        ok = False
        if search is not None:
            es_n, us_n, J_n, step = search(e0, bp, alphas, J, s, u_min, u_max)
            ok = step >= 0
        else:
            for alpha in alphas.tolist():
                # an invalid trial (not finite, y <= 0) costs inf: rejected
                es_n, us_n, J_n = passes.forward(e0, bp, alpha, u_min, u_max)
                expected = -(alpha * dV1 + alpha * alpha * dV2)
                actual = J - J_n
                if J_n < J and (expected <= 0.0 or actual > s.accept_ratio * expected):
                    ok = True
                    break
        if ok:
            reg.decrease()
            accepted += 1
            rel = (J - J_n) / max(abs(J), 1e-12)
            es, us, J = es_n, us_n, J_n
            costs.append(J)
            if rel < s.tol_cost:
                end = ibvs_kernels.CONVERGED_COST
                return es, us, J, iterations, accepted, True, _ENDS[end]
        elif not reg.increase():
            end = ibvs_kernels.LINE_SEARCH_FAILED
            return es, us, J, iterations, accepted, False, _ENDS[end]
    return es, us, J, iterations, accepted, False, Termination.MAX_ITERATIONS


def _iterate_compiled(passes, e0, es, us, J, reg, s, alphas, u_min, u_max, deadline, costs):
    """:func:`_iterate` as one compiled call (``ibvs_kernels.iterate``, the same arithmetic);
    under a deadline one call per iteration, the deadline checked between them."""
    es = np.ascontiguousarray(es, dtype=float)
    us = np.ascontiguousarray(us, dtype=float)
    iterations = accepted = 0
    while iterations < s.max_iterations:
        if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
            return es, us, J, iterations, accepted, False, Termination.TIME_BUDGET
        chunk = 1 if deadline is not None else s.max_iterations - iterations
        es, us, J, it, acc, end, more = passes.iterate(
            e0, es, us, J, reg, chunk, s, alphas, u_min, u_max
        )
        iterations += it
        accepted += acc
        costs.extend(more.tolist())
        if end != ibvs_kernels.RUNNING:
            converged = end in (ibvs_kernels.CONVERGED_STEP, ibvs_kernels.CONVERGED_COST)
            return es, us, J, iterations, accepted, converged, _ENDS[end]
    return es, us, J, iterations, accepted, False, Termination.MAX_ITERATIONS


def _solve(
    model: ErrorModel,
    cost: Cost,
    e0: np.ndarray,
    us: np.ndarray,
    settings: IlqgSettings,
    mu: float,
    delta: float,
    u_min: ArrayLike | None,
    u_max: ArrayLike | None,
    deadline: float | None = None,
) -> IlqgResult:
    s = settings
    bounded = u_min is not None and u_max is not None
    us = np.array(us, dtype=float)
    if bounded:
        us = np.clip(us, u_min, u_max)
    e0 = np.asarray(e0, dtype=float)
    passes = _passes(model, cost, s, e0.shape[0], us.shape[1])
    es, J, valid = passes.start(e0, us)
    if not valid:
        return IlqgResult(
            es,
            us,
            INF,
            0,
            0,
            mu,
            delta,
            False,
            False,
            Termination.BAD_ROLLOUT,
        )
    if not math.isfinite(J):
        return IlqgResult(es, us, J, 0, 0, mu, delta, False, False, Termination.BAD_COST)
    reg = _Regularization(s, mu, delta)
    alphas = np.array([s.line_search_factor**i for i in range(s.line_search_steps)])
    costs: list[float] = [J]
    loop = _iterate_compiled if hasattr(passes, 'iterate') else _iterate
    es, us, J, iterations, accepted, converged, end = loop(
        passes, e0, es, us, J, reg, s, alphas, u_min, u_max, deadline, costs
    )
    finite = bool(np.all(np.isfinite(es)) and np.all(np.isfinite(us)) and math.isfinite(J))
    success = finite and (accepted > 0 or converged)
    if not success and finite and end is Termination.MAX_ITERATIONS:
        end = Termination.NO_ACCEPTED_STEP
    return IlqgResult(
        es, us, J, iterations, accepted, reg.mu, reg.delta, converged, success, end, costs
    )

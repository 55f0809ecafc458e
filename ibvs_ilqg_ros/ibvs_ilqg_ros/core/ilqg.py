"""Box-constrained iLQG / iLQR for n states and m inputs (docs/spec.md §4, paper eqs 16-23).

Textbook structure (Tassa, Erez, Todorov IROS 2012; Tassa, Mansard, Todorov ICRA 2014): a
backward pass computing gains from the value function's expansion, a forward pass applying them
with a line-search step ``alpha``, Levenberg-Marquardt regularisation of ``Q_uu``, stopping
tolerances. What is not sequential (model Jacobians, cost derivatives) is evaluated over the
whole horizon at once by the model and cost objects.

Three implementations of the passes share one contract and one solver loop (``_solve``): a
general one with small numpy operations for any ``n`` and ``m`` (the box QP on ``Q_uu`` by
projected Newton, Tassa 2014's ``boxQP``, exact enumeration of the active sets for ``m = 2``),
the case ``n = 3``, ``m = 2`` unrolled into plain-float arithmetic (numpy calls on 3x3 arrays
cost more than the arithmetic itself; ``tests/test_core_ilqg.py`` checks that both give the same
gains), and, for the IBVS model with the Lorentzian cost (and linear state rows), the unrolled
passes compiled with numba with the derivatives evaluated inline (``ibvs_kernels.py``, about 8x
faster per iteration; ``tests/test_core_ibvs_kernels.py`` checks them against the Python
passes). ``IlqgSettings.compiled = False`` or a missing numba selects the Python passes.

Contract for a model (``ErrorModel``): ``step(e (..., n), u (..., m))``, ``valid(e)``,
``jacobians(e (N, n), u (N, m)) -> (N, n, n), (N, n, m)``, ``hessians -> (N, n, n, n),
(N, n, m, n)`` (index [k, i, a, b]); optional ``step_scalar`` (plain floats, n = 3, m = 2 only).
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

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.core import ibvs_kernels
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

    The unrolled pass (n = 3, m = 2) gives plain lists for its forward pass: ``k[j] = (k0, k1)``,
    ``K[j] = (K00, K01, K02, K10, K11, K12)``; the general pass gives arrays ``k`` (N, m) and
    ``K`` (N, m, n). ``dV = (sum k'Q_u, sum k'Q_uu k / 2)`` gives the expected reduction
    ``-(alpha dV[0] + alpha^2 dV[1])``. ``Vx``, ``Vxx`` are the value function's gradient and
    Hessian at the first step.
    """

    k: list[tuple[float, ...]] | np.ndarray
    K: list[tuple[float, ...]] | np.ndarray
    dV: tuple[float, float]
    Vx: np.ndarray
    Vxx: np.ndarray
    n_clamped: int
    step_norm: float  # max over steps of |k| / (1 + |u|) (u = 0 if not given): Tassa's test

    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """Feed-forward ``k`` (N, m) and feedback ``K`` (N, m, n) as arrays."""
        k = np.array(self.k, dtype=float)
        return k, np.array(self.K, dtype=float).reshape(k.shape[0], k.shape[1], len(self.Vx))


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
    message: str
    costs: list[float] = field(default_factory=list)  # cost after each accepted iteration


@dataclass
class NotPositiveDefinite:
    """A backward pass stopped: ``Q_uu + mu I`` at ``step`` is not positive definite.

    ``min_eig`` is the smallest eigenvalue of the unregularised ``Q_uu`` there, so a
    regularisation ``mu > -min_eig`` fixes that step (earlier steps may need more).
    """

    step: int
    min_eig: float


def _fast(model: ErrorModel, n: int, m: int) -> bool:
    """The unrolled plain-float passes apply: 3 states, 2 inputs and a scalar step."""
    return n == 3 and m == 2 and hasattr(model, 'step_scalar')


def rollout(model: ErrorModel, e0: np.ndarray, us: np.ndarray) -> np.ndarray:
    """States (N+1, n) of the model (eq (9) for the IBVS model) from ``e0`` under ``us`` (N, m)."""
    e0 = np.asarray(e0, dtype=float)
    if not _fast(model, e0.shape[0], us.shape[1]):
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


def _backward_general(
    fe: np.ndarray,
    fu: np.ndarray,
    stage: StageDerivatives,
    terminal: TerminalDerivatives,
    mu: float,
    us: np.ndarray | None,
    u_min: np.ndarray | None,
    u_max: np.ndarray | None,
    fee: np.ndarray | None,
    fue: np.ndarray | None,
) -> BackwardResult | NotPositiveDefinite:
    """:func:`backward_pass` for any ``n``, ``m`` with small numpy operations per step.

    The expansion is written on the joint variable ``z = (e, u)``:
    ``Q = L + AB' V_ee AB (+ V_e . f_zz)``, ``q = l + AB' V_e`` with ``AB = [f_e f_u]``; the
    value update is ``V = G' Q G``, ``v = G'(q + Q g)`` with ``G = [I; K]``, ``g = [0; k]``.
    """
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
    general: bool = False,
) -> BackwardResult | NotPositiveDefinite:
    """Eqs (16)-(22) from the last step down, or where ``Q_uu + mu I`` is not positive definite.

    With bounds (``us`` and ``u_min``/``u_max`` given), the step ``k`` solves the box QP on the
    regularised ``Q_uu`` and the clamped inputs' feedback rows are zero (Tassa 2014); there
    ``Q_uu + mu I`` need only be positive definite on the free inputs, so an input held on its
    bound (gradient pushing outwards) does not inflate ``mu`` through its curvature. The value
    update uses the form valid for any gains,
    ``V_e = Q_e + K'Q_uu k + K'Q_u + Q_ue'k``, ``V_ee = Q_ee + K'Q_uu K + K'Q_ue + Q_ue'K``.
    ``fee``/``fue`` (index [k, i, a, b]) add the second-order dynamics terms ``V_e' f_ee``.
    Shapes: ``fe`` (N, n, n), ``fu`` (N, n, m); the plain-float pass runs for n = 3, m = 2
    unless ``general``.
    """
    if general or fu.shape[1:] != (3, 2):
        lo = None if u_min is None else np.asarray(u_min, dtype=float)
        hi = None if u_max is None else np.asarray(u_max, dtype=float)
        return _backward_general(fe, fu, stage, terminal, mu, us, lo, hi, fee, fue)
    n = fe.shape[0]
    A_l = fe.reshape(n, 9).tolist()
    B_l = fu.reshape(n, 6).tolist()
    lx_l = stage.le.tolist()
    lu_l = stage.lu.tolist()
    lxx_l = stage.lee.reshape(n, 9).tolist()
    luu_l = stage.luu.reshape(n, 4).tolist()
    lux_l = stage.lue.reshape(n, 6).tolist()
    boxed = us is not None and u_min is not None and u_max is not None
    u_l = us.tolist() if us is not None else [(0.0, 0.0)] * n
    if boxed:
        umin0, umin1 = float(u_min[0]), float(u_min[1])
        umax0, umax1 = float(u_max[0]), float(u_max[1])
    second = fee is not None and fue is not None
    if second:
        F_l = fee.reshape(n, 27).tolist()
        G_l = fue.reshape(n, 18).tolist()
    v0, v1, v2 = (float(x) for x in terminal.le)
    P = terminal.lee
    V00, V01, V02 = float(P[0, 0]), float(P[0, 1]), float(P[0, 2])
    V11, V12, V22 = float(P[1, 1]), float(P[1, 2]), float(P[2, 2])
    ks: list[tuple[float, float]] = [(0.0, 0.0)] * n
    Ks: list[tuple[float, ...]] = [(0.0,) * 6] * n
    dV1 = dV2 = gmax = 0.0
    n_clamped = 0
    for j in range(n - 1, -1, -1):
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = A_l[j]
        b00, b01, b10, b11, b20, b21 = B_l[j]
        lx0, lx1, lx2 = lx_l[j]
        lu0, lu1 = lu_l[j]
        l00, l01, l02, _, l11, l12, _, _, l22 = lxx_l[j]
        r00, r01, _, r11 = luu_l[j]
        c00, c01, c02, c10, c11, c12 = lux_l[j]
        # Q_e, Q_u (eqs 16, 17)
        qx0 = lx0 + a00 * v0 + a10 * v1 + a20 * v2
        qx1 = lx1 + a01 * v0 + a11 * v1 + a21 * v2
        qx2 = lx2 + a02 * v0 + a12 * v1 + a22 * v2
        qu0 = lu0 + b00 * v0 + b10 * v1 + b20 * v2
        qu1 = lu1 + b01 * v0 + b11 * v1 + b21 * v2
        # M = V_ee' f_e
        m00 = V00 * a00 + V01 * a10 + V02 * a20
        m01 = V00 * a01 + V01 * a11 + V02 * a21
        m02 = V00 * a02 + V01 * a12 + V02 * a22
        m10 = V01 * a00 + V11 * a10 + V12 * a20
        m11 = V01 * a01 + V11 * a11 + V12 * a21
        m12 = V01 * a02 + V11 * a12 + V12 * a22
        m20 = V02 * a00 + V12 * a10 + V22 * a20
        m21 = V02 * a01 + V12 * a11 + V22 * a21
        m22 = V02 * a02 + V12 * a12 + V22 * a22
        # Q_ee = l_ee + f_e' M, Q_ue = l_ue + f_u' M (eqs 18, 20)
        q00 = l00 + a00 * m00 + a10 * m10 + a20 * m20
        q01 = l01 + a00 * m01 + a10 * m11 + a20 * m21
        q02 = l02 + a00 * m02 + a10 * m12 + a20 * m22
        q11 = l11 + a01 * m01 + a11 * m11 + a21 * m21
        q12 = l12 + a01 * m02 + a11 * m12 + a21 * m22
        q22 = l22 + a02 * m02 + a12 * m12 + a22 * m22
        s00 = c00 + b00 * m00 + b10 * m10 + b20 * m20
        s01 = c01 + b00 * m01 + b10 * m11 + b20 * m21
        s02 = c02 + b00 * m02 + b10 * m12 + b20 * m22
        s10 = c10 + b01 * m00 + b11 * m10 + b21 * m20
        s11 = c11 + b01 * m01 + b11 * m11 + b21 * m21
        s12 = c12 + b01 * m02 + b11 * m12 + b21 * m22
        # Q_uu = l_uu + f_u' V_ee' f_u (eq 19)
        p00 = V00 * b00 + V01 * b10 + V02 * b20
        p01 = V00 * b01 + V01 * b11 + V02 * b21
        p10 = V01 * b00 + V11 * b10 + V12 * b20
        p11 = V01 * b01 + V11 * b11 + V12 * b21
        p20 = V02 * b00 + V12 * b10 + V22 * b20
        p21 = V02 * b01 + V12 * b11 + V22 * b21
        u00 = r00 + b00 * p00 + b10 * p10 + b20 * p20
        u01 = r01 + b00 * p01 + b10 * p11 + b20 * p21
        u11 = r11 + b01 * p01 + b11 * p11 + b21 * p21
        if second:
            F = F_l[j]
            G = G_l[j]
            q00 += v0 * F[0] + v1 * F[9] + v2 * F[18]
            q01 += v0 * F[1] + v1 * F[10] + v2 * F[19]
            q02 += v0 * F[2] + v1 * F[11] + v2 * F[20]
            q11 += v0 * F[4] + v1 * F[13] + v2 * F[22]
            q12 += v0 * F[5] + v1 * F[14] + v2 * F[23]
            q22 += v0 * F[8] + v1 * F[17] + v2 * F[26]
            s00 += v0 * G[0] + v1 * G[6] + v2 * G[12]
            s01 += v0 * G[1] + v1 * G[7] + v2 * G[13]
            s02 += v0 * G[2] + v1 * G[8] + v2 * G[14]
            s10 += v0 * G[3] + v1 * G[9] + v2 * G[15]
            s11 += v0 * G[4] + v1 * G[10] + v2 * G[16]
            s12 += v0 * G[5] + v1 * G[11] + v2 * G[17]
        # regularised Q_uu must be positive definite, on the free inputs when bounded
        h00 = u00 + mu
        h11 = u11 + mu
        det = h00 * h11 - u01 * u01
        uj0, uj1 = u_l[j]
        pd = h00 > 0.0 and det > 1e-14 * (h00 * h11) and math.isfinite(det)
        if pd:
            k0 = (u01 * qu1 - h11 * qu0) / det
            k1 = (u01 * qu0 - h00 * qu1) / det
            free0 = free1 = True
        if boxed and not (pd and umin0 <= uj0 + k0 <= umax0 and umin1 <= uj1 + k1 <= umax1):
            if pd:
                k0, k1, free0, free1 = _box_qp(
                    h00, u01, h11, qu0, qu1, umin0 - uj0, umax0 - uj0, umin1 - uj1, umax1 - uj1
                )
            else:
                # Tassa 2014: Q_uu must be positive definite on the free inputs only; an input
                # on its bound with the gradient pushing outwards stays there
                hold0 = (uj0 <= umin0 and qu0 > 0.0) or (uj0 >= umax0 and qu0 < 0.0)
                hold1 = (uj1 <= umin1 and qu1 > 0.0) or (uj1 >= umax1 and qu1 < 0.0)
                if hold0 and hold1:
                    k0 = k1 = 0.0
                    free0 = free1 = False
                    pd = True
                elif hold0 and h11 > 0.0:
                    k0, k1 = 0.0, min(max(-qu1 / h11, umin1 - uj1), umax1 - uj1)
                    free0, free1 = False, umin1 - uj1 < k1 < umax1 - uj1
                    pd = True
                elif hold1 and h00 > 0.0:
                    k0, k1 = min(max(-qu0 / h00, umin0 - uj0), umax0 - uj0), 0.0
                    free0, free1 = umin0 - uj0 < k0 < umax0 - uj0, False
                    pd = True
        if not pd:
            half = 0.5 * (u00 + u11)
            return NotPositiveDefinite(j, half - math.hypot(0.5 * (u00 - u11), u01))
        g = max(abs(k0) / (1.0 + abs(uj0)), abs(k1) / (1.0 + abs(uj1)))
        if g > gmax:
            gmax = g
        if free0 and free1:
            i00, i01, i11 = h11 / det, -u01 / det, h00 / det
            K00 = -(i00 * s00 + i01 * s10)
            K01 = -(i00 * s01 + i01 * s11)
            K02 = -(i00 * s02 + i01 * s12)
            K10 = -(i01 * s00 + i11 * s10)
            K11 = -(i01 * s01 + i11 * s11)
            K12 = -(i01 * s02 + i11 * s12)
        else:
            n_clamped += 1
            K00 = K01 = K02 = K10 = K11 = K12 = 0.0
            if free0:
                K00, K01, K02 = -s00 / h00, -s01 / h00, -s02 / h00
            elif free1:
                K10, K11, K12 = -s10 / h11, -s11 / h11, -s12 / h11
        ks[j] = (k0, k1)
        Ks[j] = (K00, K01, K02, K10, K11, K12)
        # value function update with the unregularised Q_uu (eqs 21, 22 in general form)
        t0 = u00 * k0 + u01 * k1
        t1 = u01 * k0 + u11 * k1
        dV1 += k0 * qu0 + k1 * qu1
        dV2 += 0.5 * (k0 * t0 + k1 * t1)
        z0 = t0 + qu0
        z1 = t1 + qu1
        v0 = qx0 + K00 * z0 + K10 * z1 + s00 * k0 + s10 * k1
        v1 = qx1 + K01 * z0 + K11 * z1 + s01 * k0 + s11 * k1
        v2 = qx2 + K02 * z0 + K12 * z1 + s02 * k0 + s12 * k1
        # W = Q_uu K + Q_ue; V_ee[a, b] = Q_ee[a, b] + sum_i K[i, a] W[i, b] + Q_ue[i, a] K[i, b]
        w00 = u00 * K00 + u01 * K10 + s00
        w01 = u00 * K01 + u01 * K11 + s01
        w02 = u00 * K02 + u01 * K12 + s02
        w10 = u01 * K00 + u11 * K10 + s10
        w11 = u01 * K01 + u11 * K11 + s11
        w12 = u01 * K02 + u11 * K12 + s12
        V00 = q00 + K00 * w00 + K10 * w10 + s00 * K00 + s10 * K10
        V01 = q01 + K00 * w01 + K10 * w11 + s00 * K01 + s10 * K11
        V02 = q02 + K00 * w02 + K10 * w12 + s00 * K02 + s10 * K12
        V11 = q11 + K01 * w01 + K11 * w11 + s01 * K01 + s11 * K11
        V12 = q12 + K01 * w02 + K11 * w12 + s01 * K02 + s11 * K12
        V22 = q22 + K02 * w02 + K12 * w12 + s02 * K02 + s12 * K12
    Vxx = np.array([[V00, V01, V02], [V01, V11, V12], [V02, V12, V22]])
    return BackwardResult(ks, Ks, (dV1, dV2), np.array([v0, v1, v2]), Vxx, n_clamped, gmax)


def forward_pass(
    model: ErrorModel,
    e0: np.ndarray,
    es: list[list[float]] | np.ndarray,
    us: list[list[float]] | np.ndarray,
    bp: BackwardResult,
    alpha: float,
    u_min: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq (23): ``u_k <- u_k + alpha k_k + K_k (e_new_k - e_k)``, clamped when bounded.

    Plain floats for the unrolled pass's gains (lists), numpy for the general pass's (arrays).
    """
    if isinstance(bp.k, np.ndarray) or not hasattr(model, 'step_scalar'):
        return _forward_general(model, e0, es, us, bp, alpha, u_min, u_max)
    step = model.step_scalar
    x0, x1, x2 = (float(v) for v in e0)
    xs = [(x0, x1, x2)]
    uo = []
    bounded = u_min is not None and u_max is not None
    if bounded:
        lo0, lo1 = float(u_min[0]), float(u_min[1])
        hi0, hi1 = float(u_max[0]), float(u_max[1])
    for (r0, r1, r2), (w0, w1), (k0, k1), (K00, K01, K02, K10, K11, K12) in zip(
        es, us, bp.k, bp.K, strict=False
    ):
        d0, d1, d2 = x0 - r0, x1 - r1, x2 - r2
        a = w0 + alpha * k0 + K00 * d0 + K01 * d1 + K02 * d2
        b = w1 + alpha * k1 + K10 * d0 + K11 * d1 + K12 * d2
        if bounded:
            a = lo0 if a < lo0 else (hi0 if a > hi0 else a)
            b = lo1 if b < lo1 else (hi1 if b > hi1 else b)
        uo.append((a, b))
        x0, x1, x2 = step(x0, x1, x2, a, b)
        xs.append((x0, x1, x2))
    return np.array(xs), np.array(uo)


def _forward_general(
    model: ErrorModel,
    e0: np.ndarray,
    es: list[list[float]] | np.ndarray,
    us: list[list[float]] | np.ndarray,
    bp: BackwardResult,
    alpha: float,
    u_min: ArrayLike | None,
    u_max: ArrayLike | None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`forward_pass` for any ``n``, ``m`` (the model's vectorised ``step``)."""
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
    seconds): no iteration starts after it (message 'time budget exhausted').
    """
    with np.errstate(over='ignore', invalid='ignore'):  # a diverging trial is just rejected
        return _solve(model, cost, e0, us, settings, mu, delta, u_min, u_max, deadline)


class _PythonPasses:
    """The passes over the model's and the cost's interfaces: derivatives over the whole horizon
    (numpy), then the sequential pass (unrolled for n = 3, m = 2, general otherwise)."""

    def __init__(
        self, model: ErrorModel, cost: Cost, second_order: bool, n: int, m: int, dense: bool
    ):
        self.model, self.cost, self.second = model, cost, second_order
        self.fast = _fast(model, n, m)
        # the general recursion compiled (ibvs_kernels.backward_dense) for two inputs
        self.dense = dense and not self.fast and m == 2 and ibvs_kernels.AVAILABLE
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
            self._lists = (es.tolist(), us.tolist()) if self.fast else (es, us)
            self._at = (es, us)
        fe, fu, st, tm, fee, fue = self._d
        if self.dense:
            return _backward_dense(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue)
        return backward_pass(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue)

    def forward(self, e0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        """The trial of step ``alpha`` from the trajectory of the last backward pass; its cost
        (inf when a state is not valid)."""
        es_n, us_n = forward_pass(self.model, e0, *self._lists, bp, alpha, u_min, u_max)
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
        boxed = u_min is not None and u_max is not None
        lo, hi = (_bound(u_min), _bound(u_max)) if boxed else (_NO_BOUND, _NO_BOUND)
        k, K, dV1, dV2, Vx, Vxx, n_clamped, gmax, failed, min_eig = ibvs_kernels.backward(
            es, us, float(mu), boxed, lo, hi, self.second, *self.p
        )
        if failed >= 0:
            return NotPositiveDefinite(int(failed), float(min_eig))
        return BackwardResult(k, K, (dV1, dV2), Vx, Vxx, int(n_clamped), float(gmax))

    def forward(self, e0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        es, us = self._at  # type: ignore[misc]
        boxed = u_min is not None and u_max is not None
        lo, hi = (_bound(u_min), _bound(u_max)) if boxed else (_NO_BOUND, _NO_BOUND)
        e0 = np.ascontiguousarray(e0, dtype=float)
        es_n, us_n, J, _ = ibvs_kernels.forward(
            e0, es, us, bp.k, bp.K, float(alpha), boxed, lo, hi, *self.p
        )
        return es_n, us_n, J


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
        boxed = u_min is not None and u_max is not None
        lo, hi = (_bound(u_min), _bound(u_max)) if boxed else (_NO_BOUND, _NO_BOUND)
        k, K, dV1, dV2, Vx, Vxx, n_clamped, gmax, failed, min_eig = ibvs_kernels.backward_rate(
            zs, dus, float(mu), boxed, lo, hi, self.second, *self.mp, *self.cp
        )
        if failed >= 0:
            return NotPositiveDefinite(int(failed), float(min_eig))
        return BackwardResult(k, K, (dV1, dV2), Vx, Vxx, int(n_clamped), float(gmax))

    def forward(self, z0, bp, alpha, u_min, u_max) -> tuple[np.ndarray, np.ndarray, float]:
        zs, dus = self._at  # type: ignore[misc]
        boxed = u_min is not None and u_max is not None
        lo, hi = (_bound(u_min), _bound(u_max)) if boxed else (_NO_BOUND, _NO_BOUND)
        zn, dn, ok = ibvs_kernels.forward_rate(
            _bound(z0), zs, dus, bp.k, bp.K, float(alpha), boxed, lo, hi, *self.mp
        )
        if not ok:
            return zn, dn, INF
        return zn, dn, ibvs_kernels.rate_value(zn, dn, *self.cp)


_NO_BOUND = np.zeros(2)
_NO_SECOND = np.zeros((1, 1, 1, 1))


def _backward_dense(fe, fu, st, tm, mu, us, u_min, u_max, fee, fue):
    """:func:`backward_pass`'s general recursion for two inputs, compiled."""
    boxed = u_min is not None and u_max is not None
    lo, hi = (_bound(u_min), _bound(u_max)) if boxed else (_NO_BOUND, _NO_BOUND)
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
    rows); else the Python passes (their general recursion compiled for two inputs)."""
    if ibvs_kernels.AVAILABLE and s.compiled and m == 2 and n in (3, 5):
        mp = getattr(model, 'packed' if n == 3 else 'packed_rate', None)
        cp = getattr(cost, 'packed', None)
        c = cp() if mp is not None and cp is not None else None
        if c is not None and n == 3 and len(c) == 10:
            return _CompiledPasses((*mp(), *c), s.second_order)
        if c is not None and n == 5 and len(c) == 11:
            return _CompiledRatePasses(mp(), c, s.second_order)
    return _PythonPasses(model, cost, s.second_order, n, m, s.compiled)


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
            'initial rollout is not finite or reaches y <= 0',
        )
    if not math.isfinite(J):
        return IlqgResult(es, us, J, 0, 0, mu, delta, False, False, 'initial cost is not finite')
    reg = _Regularization(s, mu, delta)
    alphas = [s.line_search_factor**i for i in range(s.line_search_steps)]
    costs: list[float] = [J]
    iterations = accepted = 0
    converged = False
    message = 'maximum iterations'
    while iterations < s.max_iterations:
        if deadline is not None and iterations > 0 and time.perf_counter() > deadline:
            message = 'time budget exhausted'
            break
        iterations += 1
        bp = passes.backward(es, us, reg.mu, u_min, u_max)
        while isinstance(bp, NotPositiveDefinite):
            # Tassa: grow mu and redo the pass; jump at once past the failing step's deficit
            if not (reg.increase(floor=-bp.min_eig) and math.isfinite(bp.min_eig)):
                break
            bp = passes.backward(es, us, reg.mu, u_min, u_max)
        if isinstance(bp, NotPositiveDefinite):
            message = 'regularisation exceeded mu_max (Q_uu not positive definite)'
            break
        dV1, dV2 = bp.dV
        # expected reduction of the full step: the larger of the linear term and the whole
        # model (a step along negative curvature of a clamped input can have dV1 >= 0)
        reduction = max(-dV1, -(dV1 + dV2))
        if bp.step_norm < s.tol_grad or reduction < s.tol_cost * max(abs(J), 1e-12):
            converged = True
            message = 'converged (step below tol_grad or no expected reduction)'
            break
        ok = False
        for alpha in alphas:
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
                converged = True
                message = 'converged (relative cost reduction below tol_cost)'
                break
        elif not reg.increase():
            message = 'line search failed up to mu_max'
            break
    finite = bool(np.all(np.isfinite(es)) and np.all(np.isfinite(us)) and math.isfinite(J))
    success = finite and (accepted > 0 or converged)
    if not success and finite and message == 'maximum iterations':
        message = 'no accepted step within max_iterations'
    return IlqgResult(
        es, us, J, iterations, accepted, reg.mu, reg.delta, converged, success, message, costs
    )

"""The Newton polish of ``constrained.py`` in machine code: the problem condensed to the inputs
and one active-set step on its KKT system, for any state size ``n`` and input size ``m``.

Why: the polish works on dense ``(N m, N m)`` matrices built from per-step blocks, and its
active set changes a row or an input at a time; in numpy each of those small operations costs
more interpreter time than arithmetic (about 1 ms per Newton step at ``N = 20``). Here the
same sums run as loops, with a Cholesky factorisation written out (numba's ``np.linalg`` needs
SciPy, which the package does not install). Without numba the same functions run as Python.

Shapes: ``fe`` (N, n, n), ``fu`` (N, n, m), ``fee`` (N, n, n, n) and ``fue`` (N, n, m, n) the
model's first and second derivatives (``fue[k, i, a, b] = d2 f_i / du_a de_b``), stage cost
derivatives ``lee`` (N, n, n), ``luu`` (N, m, m), ``lue`` (N, m, n), ``le`` (N, n), ``lu``
(N, m), terminal ``tlee`` (n, n), ``tle`` (n,), ``Cnu`` (N+1, n) the rows' term ``C_k' nu_k``
of the costate. ``tests/test_core_constrained.py`` checks them against the numpy formulas.
"""

from __future__ import annotations

import math

import numpy as np

try:
    import numba
except ImportError:  # the same functions run as Python
    numba = None

AVAILABLE = numba is not None

SETTLED = 0  # the step's active set settled: dU and the multipliers hold
NOT_CONVEX = 1  # the Hessian is not positive definite on the active rows' null space
DEGENERATE = 2  # more active rows than free inputs, or rows no free input moves


def _jit(f):
    return numba.njit(cache=True, nogil=True)(f) if AVAILABLE else f


@_jit
def cholesky(A: np.ndarray, L: np.ndarray) -> bool:
    """``A = L L'`` into ``L`` (lower, ``(p, p)``); False when ``A`` is not positive definite."""
    p = A.shape[0]
    for j in range(p):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:  # also catches nan
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, p):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@_jit
def _forward_sub(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L^-1 b`` for ``b`` (p,)."""
    x = b.copy()
    p = L.shape[0]
    for i in range(p):
        s = x[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    return x


@_jit
def _back_sub(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``L'^-1 b`` for ``b`` (p,)."""
    x = b.copy()
    p = L.shape[0]
    for i in range(p - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, p):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@_jit
def _curvature(L, p, F, second_order, out):
    """``out = L + sum_i p_i F_i`` (the model's curvature weighted by the costate) or ``L``."""
    for a in range(L.shape[0]):
        for b in range(L.shape[1]):
            s = L[a, b]
            if second_order:
                for i in range(p.shape[0]):
                    s += p[i] * F[i, a, b]
            out[a, b] = s


@_jit
def condensed(fe, fu, fee, fue, lee, luu, lue, le, lu, tlee, tle, Cnu, second_order):
    """Hessian of the Lagrangian in the inputs ``H`` (N m, N m), gradient of ``J`` ``g``
    (N m,) and the state sensitivities ``S = dx_k / dU`` (N+1, n, N m) (``constrained.condensed``
    states the formulas)."""
    N, n, m = fu.shape
    nv = N * m
    S = np.zeros((N + 1, n, nv))
    for k in range(N):
        c = k * m
        for i in range(n):
            for j in range(c):
                s = 0.0
                for q in range(n):
                    s += fe[k, i, q] * S[k, q, j]
                S[k + 1, i, j] = s
            for j in range(m):
                S[k + 1, i, c + j] = fu[k, i, j]
    P = np.zeros((N + 1, n))  # costate
    for i in range(n):
        P[N, i] = tle[i] + Cnu[N, i]
    for k in range(N - 1, 0, -1):
        for i in range(n):
            s = le[k, i] + Cnu[k, i]
            for q in range(n):
                s += P[k + 1, q] * fe[k, q, i]
            P[k, i] = s
    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    Wxx = np.empty((n, n))
    Wux = np.empty((m, n))
    T = np.empty((n, nv))
    for k in range(N + 1):
        c = k * m if k < N else nv  # S_k's non-zero columns
        if k < N:
            _curvature(lee[k], P[k + 1], fee[k], second_order, Wxx)
            _curvature(lue[k], P[k + 1], fue[k], second_order, Wux)
        else:
            for a in range(n):
                for b in range(n):
                    Wxx[a, b] = tlee[a, b]
        for a in range(n):  # T = Wxx S_k
            for j in range(c):
                s = 0.0
                for b in range(n):
                    s += Wxx[a, b] * S[k, b, j]
                T[a, j] = s
        for i in range(c):  # H += S_k' Wxx S_k
            for j in range(i + 1):
                s = 0.0
                for a in range(n):
                    s += S[k, a, i] * T[a, j]
                H[i, j] += s
        for j in range(c):  # g += S_k' l_e
            s = 0.0
            for a in range(n):
                s += S[k, a, j] * (le[k, a] if k < N else tle[a])
            g[j] += s
        if k < N:
            for a in range(m):
                for j in range(c):  # H[u_k, :] += Wux S_k
                    s = 0.0
                    for b in range(n):
                        s += Wux[a, b] * S[k, b, j]
                    H[c + a, j] += s
                for b in range(a + 1):
                    H[c + a, c + b] += luu[k, a, b]
                g[c + a] += lu[k, a]
    for i in range(nv):  # symmetric from its lower triangle
        for j in range(i):
            H[j, i] = H[i, j]
    return H, g, S


@_jit
def row_jacobians(Ck: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``C_k dx_k / dU`` (N+1, r, N m) from ``Ck`` (N+1, r, n) and ``S`` (N+1, n, N m)."""
    N1, r, n = Ck.shape
    nv = S.shape[2]
    J = np.zeros((N1, r, nv))
    for k in range(N1):
        for i in range(r):
            for j in range(nv):
                s = 0.0
                for q in range(n):
                    s += Ck[k, i, q] * S[k, q, j]
                J[k, i, j] = s
    return J


@_jit
def _kkt(H, g, Ja, ca, free, dfix, sigma):
    """One equality-constrained QP on the free inputs: ``min 1/2 dU'H dU + g'dU`` subject to
    ``Ja dU = -ca``, the held inputs moved by ``dfix``. Solved through the augmented Hessian
    ``A = H_ff + sigma Ja_f'Ja_f`` (the same solution; positive definite exactly when the QP is
    convex on the rows' null space, for ``sigma`` large) and the Schur complement
    ``Ja_f A^-1 Ja_f'``. Returns ``(status, dU (nv,), nu (na,))``."""
    na = Ja.shape[0]
    fi = np.flatnonzero(free)
    hi_ = np.flatnonzero(~free)
    nf = fi.size
    dU = dfix.copy()
    nu = np.zeros(na)
    if na > nf:
        return DEGENERATE, dU, nu
    # right-hand sides with the held inputs' move folded in
    gf = np.empty(nf)
    for a in range(nf):
        s = g[fi[a]]
        for b in hi_:
            s += H[fi[a], b] * dfix[b]
        gf[a] = s
    cf = np.empty(na)
    Jf = np.empty((na, nf))
    for i in range(na):
        s = ca[i]
        for b in hi_:
            s += Ja[i, b] * dfix[b]
        cf[i] = s
        for a in range(nf):
            Jf[i, a] = Ja[i, fi[a]]
    A = np.empty((nf, nf))
    for a in range(nf):
        for b in range(a + 1):
            s = H[fi[a], fi[b]]
            for i in range(na):
                s += sigma * Jf[i, a] * Jf[i, b]
            A[a, b] = s
            A[b, a] = s
    L = np.zeros((nf, nf))
    if not cholesky(A, L):
        return NOT_CONVEX, dU, nu
    # b = -(gf + sigma Jf' cf); dUf = A^-1 (b - Jf' nu); (Jf A^-1 Jf') nu = Jf A^-1 b + cf
    b = -gf.copy()
    for a in range(nf):
        for i in range(na):
            b[a] -= sigma * Jf[i, a] * cf[i]
    Ab = _back_sub(L, _forward_sub(L, b))
    if na:
        Y = np.empty((nf, na))  # L^-1 Jf'
        for i in range(na):
            Y[:, i] = _forward_sub(L, Jf[i].copy())
        M = np.empty((na, na))
        for i in range(na):
            for j in range(i + 1):
                s = 0.0
                for a in range(nf):
                    s += Y[a, i] * Y[a, j]
                M[i, j] = s
                M[j, i] = s
        rhs = cf.copy()
        for i in range(na):
            for a in range(nf):
                rhs[i] += Jf[i, a] * Ab[a]
        LM = np.zeros((na, na))
        scale = 0.0
        for i in range(na):
            scale = max(scale, M[i, i])
        for i in range(na):
            M[i, i] += 1e-14 * scale  # dependent rows show as a tiny pivot, below
        if not cholesky(M, LM):
            return DEGENERATE, dU, nu
        for i in range(na):
            if LM[i, i] * LM[i, i] < 1e-10 * scale:
                return DEGENERATE, dU, nu
        nu = _back_sub(LM, _forward_sub(LM, rhs))
        for a in range(nf):
            for i in range(na):
                b[a] -= Jf[i, a] * nu[i]
    dUf = _back_sub(L, _forward_sub(L, b))
    for a in range(nf):
        dU[fi[a]] = dUf[a]
    return SETTLED, dU, nu


@_jit
def active_set_step(H, g, J_all, c, rows, U, lo, hi, sigma):
    """The Newton step of the polish with its active set: rows ``rows`` (N+1, r) on their
    bound, inputs on a bound held there unless their multiplier says they want inside, a row
    whose multiplier is negative dropped, a free input the step takes beyond its bound held.
    ``rows`` is updated in place. Returns ``(status, dU (nv,), nu (N+1, r))``."""
    nv = H.shape[0]
    N1, r = rows.shape
    held = (U <= lo) | (U >= hi)
    dfix = np.zeros(nv)
    nu_out = np.zeros((N1, r))
    dU = np.zeros(nv)
    for _ in range(2 * nv + 2):
        idx = np.flatnonzero(rows.ravel())
        na = idx.size
        Ja = np.empty((na, nv))
        ca = np.empty(na)
        for i in range(na):
            k, q = idx[i] // r, idx[i] % r
            Ja[i] = J_all[k, q]
            ca[i] = c[k, q]
        status, dU, nu = _kkt(H, g, Ja, ca, ~held, dfix, sigma)
        if status == DEGENERATE and na:
            # rows only held inputs move: free those inputs (they may move inwards)
            freed = False
            for i in range(na):
                moved = 0.0
                for j in range(nv):
                    if not held[j]:
                        moved += abs(Ja[i, j])
                if moved <= 1e-12:
                    for j in range(nv):
                        if held[j] and Ja[i, j] != 0.0:
                            held[j] = False
                            dfix[j] = 0.0
                            freed = True
            if freed:
                continue
        if status != SETTLED:
            return status, dU, nu_out
        # multipliers of the held inputs: g + H dU + Ja'nu = -(+/-) eta
        best_in, best_j = 0.0, -1
        for j in range(nv):
            if held[j]:
                s = g[j]
                for q in range(nv):
                    s += H[j, q] * dU[q]
                for i in range(na):
                    s += Ja[i, j] * nu[i]
                at_hi = U[j] + dU[j] >= hi[j]
                if (at_hi and s > 1e-12) or (not at_hi and s < -1e-12):
                    if abs(s) > best_in:
                        best_in, best_j = abs(s), j
        worst, wi = -1e-12, -1
        for i in range(na):
            if nu[i] < worst:
                worst, wi = nu[i], i
        if wi >= 0:
            rows[idx[wi] // r, idx[wi] % r] = False
            continue
        if best_j >= 0:
            held[best_j] = False
            dfix[best_j] = 0.0
            continue
        over, oj = 1e-12, -1
        for j in range(nv):
            if not held[j]:
                new = U[j] + dU[j]
                e = max(lo[j] - new, new - hi[j])
                if e > over:
                    over, oj = e, j
        if oj >= 0:
            held[oj] = True
            new = U[oj] + dU[oj]
            dfix[oj] = (lo[oj] if new < lo[oj] else hi[oj]) - U[oj]
            continue
        for i in range(na):
            nu_out[idx[i] // r, idx[i] % r] = nu[i]
        return SETTLED, dU, nu_out
    return DEGENERATE, dU, nu_out


def warm_up() -> None:
    """Load (or compile and cache) the kernels with a one-step problem (``ibvs_kernels.warm_up``
    calls it: a node's first polish does not pay for it)."""
    if not AVAILABLE:
        return
    n, m = 3, 2
    z3, z2 = np.zeros((1, n, n)), np.zeros((1, m, m))
    H, g, S = condensed(
        np.eye(n)[None], np.ones((1, n, m)), np.zeros((1, n, n, n)), np.zeros((1, n, m, n)),
        z3, z2 + np.eye(m), np.zeros((1, m, n)), np.zeros((1, n)), np.ones((1, m)),
        np.eye(n), np.ones(n), np.zeros((2, n)), True,
    )  # fmt: skip
    J = row_jacobians(np.ones((2, 1, n)), S)
    rows = np.array([[False], [True]])
    active_set_step(H, g, J, np.zeros((2, 1)), rows, np.zeros(m), -np.ones(m), np.ones(m), 1.0)

"""The IBVS problem's iLQG passes compiled with numba: eq (9), the Lorentzian cost and linear
state rows under an augmented Lagrangian, for ``n = 3`` states and ``m = 2`` inputs.

Why: the passes are sequential over the horizon, and in Python each step of a pass costs
microseconds of interpreter time for a few hundred flops; robust mode spends most of a control
step there. These kernels evaluate the model's and the cost's derivatives inline, step by step,
and run the same recursions as ``ilqg.backward_pass`` / ``ilqg.forward_pass`` (Tassa 2014's box
QP included), unrolled for ``n = 3``, ``m = 2``, in machine code; :func:`line_search` and
:func:`iterate` run ``ilqg._iterate``'s line search and whole loop the same way (a slow cold
solve spent more time in the Python calls around the kernels than in them).

They know the problem only as packed numbers, produced by the objects that own them
(``ErrorModel.packed``, ``LorentzianCost.packed``, the augmented-Lagrangian term of
``constrained.py``); ``ilqg.py`` uses them when a model and cost offer those numbers and numba
is installed, and the Python passes otherwise. ``tests/test_core_ibvs_kernels.py`` checks that
both give the same values, derivatives, gains and plans. No rclpy import.

Shapes: ``es`` (N+1, 3) errors ``e = X - X*``, ``us`` (N, 2), ``C`` (r, 3), ``d`` (r,),
``lam`` (N+1, r); rows of steps before ``first`` are not constrained.
"""

from __future__ import annotations

import math

import numpy as np

from ibvs_ilqg_ros.core import condensed_kernels

try:
    import numba
except ImportError:  # the Python passes of ilqg.py serve instead
    numba = None

AVAILABLE = numba is not None


def _jit(f):
    return numba.njit(cache=True, nogil=True)(f) if AVAILABLE else f


@_jit
def _step(e0, e1, e2, v, w, T, h, xs, ys):
    """Eq (9) on floats, as ``ErrorModel.step_scalar``."""
    x = e0 + xs
    y = e1 + ys
    yv = y * v / h
    return e0 + T * (x * yv - (1.0 + x * x) * w), e1 + T * (y * yv - x * y * w), e2 + T * w


@_jit
def _value(es, us, W1, Rw, W2, r, WN, C, d, lam, rho, first):
    """``J`` of a trajectory: Lorentzian stages and terminal plus the rows' AL terms."""
    N = us.shape[0]
    J = 0.0
    for k in range(N + 1):
        e0, e1, e2 = es[k, 0], es[k, 1], es[k, 2]
        q = e0 * e0 * W1[0] + e1 * e1 * W1[1] + e2 * e2 * W1[2]
        if k < N:
            v, w = us[k, 0], us[k, 1]
            J += q + W2 * math.log(q + r) + (v * v * Rw[0] + w * w * Rw[1])
        else:
            J += q + WN * math.log(q + r)
        if k >= first:
            for i in range(C.shape[0]):
                c = C[i, 0] * e0 + C[i, 1] * e1 + C[i, 2] * e2 - d[i]
                J += lam[k, i] * c
                if c > 0.0 or lam[k, i] > 0.0:
                    J += 0.5 * rho * c * c
    return J


@_jit
def rollout_cost(e0, us, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho, first):
    """States ``(N+1, 3)`` from ``e0`` under ``us`` and their cost (inf when a state is not
    finite or has ``y <= 0``)."""
    N = us.shape[0]
    es = np.empty((N + 1, 3))
    x0, x1, x2 = e0[0], e0[1], e0[2]
    es[0, 0], es[0, 1], es[0, 2] = x0, x1, x2
    ok = math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and x1 + ys > 0.0
    for k in range(N):
        x0, x1, x2 = _step(x0, x1, x2, us[k, 0], us[k, 1], T, h, xs, ys)
        es[k + 1, 0], es[k + 1, 1], es[k + 1, 2] = x0, x1, x2
        if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and x1 + ys > 0.0):
            ok = False
    if not ok:
        return es, math.inf, False
    return es, _value(es, us, W1, Rw, W2, r, WN, C, d, lam, rho, first), True


@_jit
def forward(
    e0, es, us, k, K, alpha, boxed, lo, hi, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho, first
):
    """Eq (23) ``u_k <- u_k + alpha k_k + K_k (e_new_k - e_k)`` (clamped when ``boxed``) and the
    new trajectory's cost: ``(states, inputs, J, valid)``."""
    N = us.shape[0]
    xs_n = np.empty((N + 1, 3))
    us_n = np.empty((N, 2))
    x0, x1, x2 = e0[0], e0[1], e0[2]
    xs_n[0, 0], xs_n[0, 1], xs_n[0, 2] = x0, x1, x2
    ok = True
    for j in range(N):
        d0, d1, d2 = x0 - es[j, 0], x1 - es[j, 1], x2 - es[j, 2]
        a = us[j, 0] + alpha * k[j, 0] + K[j, 0] * d0 + K[j, 1] * d1 + K[j, 2] * d2
        b = us[j, 1] + alpha * k[j, 1] + K[j, 3] * d0 + K[j, 4] * d1 + K[j, 5] * d2
        if boxed:
            a = lo[0] if a < lo[0] else (hi[0] if a > hi[0] else a)
            b = lo[1] if b < lo[1] else (hi[1] if b > hi[1] else b)
        us_n[j, 0], us_n[j, 1] = a, b
        x0, x1, x2 = _step(x0, x1, x2, a, b, T, h, xs, ys)
        xs_n[j + 1, 0], xs_n[j + 1, 1], xs_n[j + 1, 2] = x0, x1, x2
        if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and x1 + ys > 0.0):
            ok = False
    if not ok:
        return xs_n, us_n, math.inf, False
    return xs_n, us_n, _value(xs_n, us_n, W1, Rw, W2, r, WN, C, d, lam, rho, first), True


@_jit
def _accepted(J, J_n, a, dV1, dV2, accept_ratio):
    """``ilqg._iterate``'s rule for a trial step ``a``: it lowers ``J`` by more than
    ``accept_ratio`` of the expected reduction ``-(a dV1 + a^2 dV2)`` (any lowering where none
    is expected)."""
    expected = -(a * dV1 + a * a * dV2)
    return J_n < J and (expected <= 0.0 or J - J_n > accept_ratio * expected)


@_jit
def line_search(
    e0, es, us, k, K, alphas, J, dV1, dV2, accept_ratio, boxed, lo, hi,
    T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho, first,
):  # fmt: skip
    """``ilqg._iterate``'s backtracking line search over :func:`forward`: the first step of
    ``alphas`` that :func:`_accepted` takes. Returns ``(states, inputs, J, index of the
    step)``, the index -1 when none is accepted. One call instead of one per trial: the slow
    cold solves try about six steps per iteration."""
    for i in range(alphas.shape[0]):
        es_n, us_n, J_n, _ = forward(
            e0, es, us, k, K, alphas[i], boxed, lo, hi, T, h, xs, ys, W1, Rw, W2, r, WN, C, d,
            lam, rho, first,
        )  # fmt: skip
        if _accepted(J, J_n, alphas[i], dV1, dV2, accept_ratio):
            return es_n, us_n, J_n, i
    return es, us, J, -1


@_jit
def _box_qp(h00, h01, h11, g0, g1, lo0, hi0, lo1, hi1):
    """``ilqg._box_qp``: exact minimiser of ``d'Hd/2 + g'd`` over a 2-D box."""
    det = h00 * h11 - h01 * h01
    d0 = (h01 * g1 - h11 * g0) / det
    d1 = (h01 * g0 - h00 * g1) / det
    if lo0 <= d0 <= hi0 and lo1 <= d1 <= hi1:
        return d0, d1, True, True
    best = math.inf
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


@_jit
def _input_step(u00, u01, u11, qu0, qu1, mu, boxed, uj0, uj1, lo0, hi0, lo1, hi1):
    """The step ``k`` of one stage's two inputs from ``Q_uu`` (``u00, u01, u11``) regularised by
    ``mu`` and ``Q_u``: Newton, else the box QP within ``[lo - u, hi - u]``; where ``Q_uu + mu I``
    is not positive definite, an input held at its bound by the gradient leaves the other a
    1-D problem. Returns ``(k0, k1, free0, free1, pd, det, h00, h11)`` (``pd`` false: raise
    ``mu``)."""
    h00 = u00 + mu
    h11 = u11 + mu
    det = h00 * h11 - u01 * u01
    pd = h00 > 0.0 and det > 1e-14 * (h00 * h11) and math.isfinite(det)
    k0 = k1 = 0.0
    free0 = free1 = False
    if pd:
        k0 = (u01 * qu1 - h11 * qu0) / det
        k1 = (u01 * qu0 - h00 * qu1) / det
        free0 = free1 = True
    if boxed and not (pd and lo0 <= uj0 + k0 <= hi0 and lo1 <= uj1 + k1 <= hi1):
        if pd:
            k0, k1, free0, free1 = _box_qp(
                h00, u01, h11, qu0, qu1, lo0 - uj0, hi0 - uj0, lo1 - uj1, hi1 - uj1
            )
        else:
            hold0 = (uj0 <= lo0 and qu0 > 0.0) or (uj0 >= hi0 and qu0 < 0.0)
            hold1 = (uj1 <= lo1 and qu1 > 0.0) or (uj1 >= hi1 and qu1 < 0.0)
            if hold0 and hold1:
                k0 = k1 = 0.0
                free0 = free1 = False
                pd = True
            elif hold0 and h11 > 0.0:
                k0, k1 = 0.0, min(max(-qu1 / h11, lo1 - uj1), hi1 - uj1)
                free0, free1 = False, lo1 - uj1 < k1 < hi1 - uj1
                pd = True
            elif hold1 and h00 > 0.0:
                k0, k1 = min(max(-qu0 / h00, lo0 - uj0), hi0 - uj0), 0.0
                free0, free1 = lo0 - uj0 < k0 < hi0 - uj0, False
                pd = True
    return k0, k1, free0, free1, pd, det, h00, h11


@_jit
def _cost_terms(k, e0, e1, e2, c, W1, r, C, d, lam, rho, first, out):
    """Gradient and Hessian (upper triangle) of ``q + c log(q + r)`` plus the AL rows at one
    state into ``out[0:3]``, ``out[3:9]`` (00, 01, 02, 11, 12, 22)."""
    w0, w1, w2 = W1[0], W1[1], W1[2]
    g0, g1, g2 = 2.0 * w0 * e0, 2.0 * w1 * e1, 2.0 * w2 * e2
    q = e0 * e0 * w0 + e1 * e1 * w1 + e2 * e2 * w2
    qr = q + r
    a = 1.0 + c / qr
    b = -(c / (qr * qr))
    out[0], out[1], out[2] = a * g0, a * g1, a * g2
    out[3] = b * g0 * g0 + 2.0 * a * w0
    out[4] = b * g0 * g1
    out[5] = b * g0 * g2
    out[6] = b * g1 * g1 + 2.0 * a * w1
    out[7] = b * g1 * g2
    out[8] = b * g2 * g2 + 2.0 * a * w2
    if k >= first:
        for i in range(C.shape[0]):
            ci0, ci1, ci2 = C[i, 0], C[i, 1], C[i, 2]
            cv = ci0 * e0 + ci1 * e1 + ci2 * e2 - d[i]
            li = lam[k, i]
            wi = rho if (cv > 0.0 or li > 0.0) else 0.0
            m = li + wi * cv
            out[0] += m * ci0
            out[1] += m * ci1
            out[2] += m * ci2
            if wi > 0.0:
                out[3] += wi * ci0 * ci0
                out[4] += wi * ci0 * ci1
                out[5] += wi * ci0 * ci2
                out[6] += wi * ci1 * ci1
                out[7] += wi * ci1 * ci2
                out[8] += wi * ci2 * ci2


@_jit
def backward(
    es, us, mu, boxed, lo, hi, second, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho, first
):
    """Eqs (16)-(22) from the last step down, the derivatives evaluated on the way.

    Returns ``(k (N, 2), K (N, 6), dV1, dV2, Vx (3,), Vxx (3, 3), n_clamped, step_norm,
    failed_step, min_eig)``; ``failed_step >= 0`` where ``Q_uu + mu I`` is not positive definite
    (on the free inputs when boxed), ``min_eig`` the smallest eigenvalue of ``Q_uu`` there.
    The recursion is that of ``ilqg.backward_pass``, unrolled for 3 states and 2 inputs.
    """
    N = us.shape[0]
    ks = np.zeros((N, 2))
    Ks = np.zeros((N, 6))
    t = np.empty(9)
    _cost_terms(N, es[N, 0], es[N, 1], es[N, 2], WN, W1, r, C, d, lam, rho, first, t)
    v0, v1, v2 = t[0], t[1], t[2]
    V00, V01, V02, V11, V12, V22 = t[3], t[4], t[5], t[6], t[7], t[8]
    dV1 = dV2 = gmax = 0.0
    n_clamped = 0
    umin0, umin1, umax0, umax1 = lo[0], lo[1], hi[0], hi[1]
    ih = 1.0 / h
    for j in range(N - 1, -1, -1):
        e0, e1, e2 = es[j, 0], es[j, 1], es[j, 2]
        uj0, uj1 = us[j, 0], us[j, 1]
        x = e0 + xs
        y = e1 + ys
        # f_e, f_u of eq (9) (ErrorModel.jacobians)
        a00 = 1.0 + T * (y * uj0 * ih - 2.0 * x * uj1)
        a01 = T * (x * uj0 * ih)
        a10 = -T * (y * uj1)
        a11 = 1.0 + T * (2.0 * y * uj0 * ih - x * uj1)
        b00 = T * x * y * ih
        b01 = -T * (1.0 + x * x)
        b10 = T * y * y * ih
        b11 = -T * x * y
        b21 = T
        # l_e, l_ee of the stage (Lorentzian with W2, AL rows); l_u = 2 Rw u, l_uu = 2 Rw
        _cost_terms(j, e0, e1, e2, W2, W1, r, C, d, lam, rho, first, t)
        lu0, lu1 = 2.0 * Rw[0] * uj0, 2.0 * Rw[1] * uj1
        # Q_e, Q_u (eqs 16, 17); f_e = [[a00 a01 0] [a10 a11 0] [0 0 1]]
        qx0 = t[0] + a00 * v0 + a10 * v1
        qx1 = t[1] + a01 * v0 + a11 * v1
        qx2 = t[2] + v2
        qu0 = lu0 + b00 * v0 + b10 * v1
        qu1 = lu1 + b01 * v0 + b11 * v1 + b21 * v2
        # M = V_ee f_e
        m00 = V00 * a00 + V01 * a10
        m01 = V00 * a01 + V01 * a11
        m02 = V02
        m10 = V01 * a00 + V11 * a10
        m11 = V01 * a01 + V11 * a11
        m12 = V12
        m20 = V02 * a00 + V12 * a10
        m21 = V02 * a01 + V12 * a11
        m22 = V22
        # Q_ee = l_ee + f_e' M, Q_ue = f_u' M (eqs 18, 20; l_ue = 0)
        q00 = t[3] + a00 * m00 + a10 * m10
        q01 = t[4] + a00 * m01 + a10 * m11
        q02 = t[5] + a00 * m02 + a10 * m12
        q11 = t[6] + a01 * m01 + a11 * m11
        q12 = t[7] + a01 * m02 + a11 * m12
        q22 = t[8] + m22
        s00 = b00 * m00 + b10 * m10
        s01 = b00 * m01 + b10 * m11
        s02 = b00 * m02 + b10 * m12
        s10 = b01 * m00 + b11 * m10 + b21 * m20
        s11 = b01 * m01 + b11 * m11 + b21 * m21
        s12 = b01 * m02 + b11 * m12 + b21 * m22
        # Q_uu = l_uu + f_u' V_ee f_u (eq 19)
        p00 = V00 * b00 + V01 * b10
        p01 = V00 * b01 + V01 * b11 + V02 * b21
        p10 = V01 * b00 + V11 * b10
        p11 = V01 * b01 + V11 * b11 + V12 * b21
        p21 = V02 * b01 + V12 * b11 + V22 * b21
        u00 = 2.0 * Rw[0] + b00 * p00 + b10 * p10
        u01 = b00 * p01 + b10 * p11
        u11 = 2.0 * Rw[1] + b01 * p01 + b11 * p11 + b21 * p21
        if second:
            # V_e . f_ee and V_e . f_ue (ErrorModel.hessians; f_uu = 0)
            q00 += v0 * (-2.0 * T * uj1)
            q01 += v0 * (T * uj0 * ih) + v1 * (-T * uj1)
            q11 += v1 * (2.0 * T * uj0 * ih)
            s00 += v0 * (T * y * ih)
            s01 += v0 * (T * x * ih) + v1 * (2.0 * T * y * ih)
            s10 += v0 * (-2.0 * T * x) + v1 * (-T * y)
            s11 += v1 * (-T * x)
        k0, k1, free0, free1, pd, det, h00, h11 = _input_step(
            u00, u01, u11, qu0, qu1, mu, boxed, uj0, uj1, umin0, umax0, umin1, umax1
        )
        if not pd:
            half = 0.5 * (u00 + u11)
            min_eig = half - math.hypot(0.5 * (u00 - u11), u01)
            return ks, Ks, dV1, dV2, np.zeros(3), np.zeros((3, 3)), n_clamped, gmax, j, min_eig
        g = max(abs(k0) / (1.0 + abs(uj0)), abs(k1) / (1.0 + abs(uj1)))
        if g > gmax:
            gmax = g
        K00 = K01 = K02 = K10 = K11 = K12 = 0.0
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
            if free0:
                K00, K01, K02 = -s00 / h00, -s01 / h00, -s02 / h00
            elif free1:
                K10, K11, K12 = -s10 / h11, -s11 / h11, -s12 / h11
        ks[j, 0], ks[j, 1] = k0, k1
        Ks[j, 0], Ks[j, 1], Ks[j, 2] = K00, K01, K02
        Ks[j, 3], Ks[j, 4], Ks[j, 5] = K10, K11, K12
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
    Vx = np.array([v0, v1, v2])
    Vxx = np.array([[V00, V01, V02], [V01, V11, V12], [V02, V12, V22]])
    return ks, Ks, dV1, dV2, Vx, Vxx, n_clamped, gmax, -1, 0.0


@_jit
def _increase(mu, delta, f, mu_min, floor):
    """``ilqg._Regularization.increase``: ``(mu, delta)`` grown, ``mu`` at least ``f floor``
    beyond ``mu_min``; the order of Python's ``max`` arguments kept (the same floats)."""
    delta = f if not delta * f > f else delta * f
    m = mu_min
    if mu * delta > m:
        m = mu * delta
    t = f * floor + mu_min
    if t > m:
        m = t
    return m, delta


# how iterate() ended (ilqg._solve maps them to its messages)
RUNNING, CONVERGED_STEP, CONVERGED_COST, REGULARISATION_EXCEEDED, LINE_SEARCH_FAILED = range(5)


@_jit
def iterate(
    e0, es, us, J, mu, delta, iterations, tol_grad, tol_cost, mu_min, mu_max, mu_factor, alphas,
    accept_ratio, boxed, lo, hi, second, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho, first,
):  # fmt: skip
    """Up to ``iterations`` iterations of ``ilqg._iterate`` (backward pass, Tassa's
    regularisation schedule, :func:`line_search`, the convergence tests) in one call; the same
    arithmetic in the same order, so the same plans. Returns ``(states, inputs, J, iterations,
    accepted, mu, delta, status, costs after each accepted iteration)``."""
    f = mu_factor
    costs = np.empty(iterations)
    n_acc = 0
    it = 0
    status = RUNNING
    while it < iterations:
        it += 1
        k, K, dV1, dV2, _, _, _, gmax, failed, min_eig = backward(
            es, us, mu, boxed, lo, hi, second, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam, rho,
            first,
        )  # fmt: skip
        while failed >= 0:
            mu, delta = _increase(mu, delta, f, mu_min, -min_eig)
            if not (mu <= mu_max and math.isfinite(min_eig)):
                break
            k, K, dV1, dV2, _, _, _, gmax, failed, min_eig = backward(
                es, us, mu, boxed, lo, hi, second, T, h, xs, ys, W1, Rw, W2, r, WN, C, d, lam,
                rho, first,
            )  # fmt: skip
        if failed >= 0:
            status = REGULARISATION_EXCEEDED
            break
        whole = -(dV1 + dV2)
        reduction = whole if whole > -dV1 else -dV1
        if gmax < tol_grad or reduction < tol_cost * max(abs(J), 1e-12):
            status = CONVERGED_STEP
            break
        es_n, us_n, J_n, step = line_search(
            e0, es, us, k, K, alphas, J, dV1, dV2, accept_ratio, boxed, lo, hi, T, h, xs, ys,
            W1, Rw, W2, r, WN, C, d, lam, rho, first,
        )  # fmt: skip
        if step >= 0:
            # _Regularization.decrease()
            delta = 1.0 / f if not delta / f < 1.0 / f else delta / f
            mu = mu * delta if mu * delta > mu_min else 0.0
            rel = (J - J_n) / max(abs(J), 1e-12)
            es, us, J = es_n, us_n, J_n
            costs[n_acc] = J
            n_acc += 1
            if rel < tol_cost:
                status = CONVERGED_COST
                break
        else:
            mu, delta = _increase(mu, delta, f, mu_min, 0.0)
            if not mu <= mu_max:
                status = LINE_SEARCH_FAILED
                break
    return es, us, J, it, n_acc, mu, delta, status, costs[:n_acc]


@_jit
def backward_dense(
    fe, fu, lx, lu, lxx, luu, lux, VxN, VxxN, second, fee, fue, mu, boxed, lo, hi, us
):
    """The backward pass of any model with ``n`` states and 2 inputs from its derivative
    arrays (``ilqg.backward_pass``'s recursion, the 2-input box QP of ``_box_qp``).

    Shapes: ``fe`` (N, n, n), ``fu`` (N, n, 2), ``lx`` (N, n), ``lu`` (N, 2), ``lxx`` (N, n, n),
    ``luu`` (N, 2, 2), ``lux`` (N, 2, n), ``fee`` (N, n, n, n), ``fue`` (N, n, 2, n) (index
    [k, i, a, b]; ignored unless ``second``). Returns ``(k (N, 2), K (N, 2, n), dV1, dV2, Vx,
    Vxx, n_clamped, step_norm, failed_step, min_eig)`` as :func:`backward`.
    """
    N, n = fe.shape[0], fe.shape[1]
    ks = np.zeros((N, 2))
    Ks = np.zeros((N, 2, n))
    Vx = VxN.copy()
    Vxx = VxxN.copy()
    Qx = np.empty(n)
    Qxx = np.empty((n, n))
    Qux = np.empty((2, n))
    VA = np.empty((n, n))
    VB = np.empty((n, 2))
    K = np.zeros((2, n))
    dV1 = dV2 = gmax = 0.0
    n_clamped = 0
    for j in range(N - 1, -1, -1):
        A = fe[j]
        B = fu[j]
        for a in range(n):
            for b in range(n):
                acc = 0.0
                for c in range(n):
                    acc += Vxx[a, c] * A[c, b]
                VA[a, b] = acc
            for b in range(2):
                acc = 0.0
                for c in range(n):
                    acc += Vxx[a, c] * B[c, b]
                VB[a, b] = acc
        for a in range(n):
            acc = lx[j, a]
            for c in range(n):
                acc += A[c, a] * Vx[c]
            Qx[a] = acc
            for b in range(a, n):
                acc = lxx[j, a, b]
                for c in range(n):
                    acc += A[c, a] * VA[c, b]
                if second:
                    for i in range(n):
                        acc += Vx[i] * fee[j, i, a, b]
                Qxx[a, b] = acc
                Qxx[b, a] = acc
        qu0 = lu[j, 0]
        qu1 = lu[j, 1]
        u00 = luu[j, 0, 0]
        u01 = luu[j, 0, 1]
        u11 = luu[j, 1, 1]
        for c in range(n):
            qu0 += B[c, 0] * Vx[c]
            qu1 += B[c, 1] * Vx[c]
            u00 += B[c, 0] * VB[c, 0]
            u01 += B[c, 0] * VB[c, 1]
            u11 += B[c, 1] * VB[c, 1]
        for a in range(2):
            for b in range(n):
                acc = lux[j, a, b]
                for c in range(n):
                    acc += B[c, a] * VA[c, b]
                if second:
                    for i in range(n):
                        acc += Vx[i] * fue[j, i, a, b]
                Qux[a, b] = acc
        uj0, uj1 = us[j, 0], us[j, 1]
        k0, k1, free0, free1, pd, det, h00, h11 = _input_step(
            u00, u01, u11, qu0, qu1, mu, boxed, uj0, uj1, lo[0], hi[0], lo[1], hi[1]
        )
        if not pd:
            half = 0.5 * (u00 + u11)
            min_eig = half - math.hypot(0.5 * (u00 - u11), u01)
            return ks, Ks, dV1, dV2, Vx, Vxx, n_clamped, gmax, j, min_eig
        g = max(abs(k0) / (1.0 + abs(uj0)), abs(k1) / (1.0 + abs(uj1)))
        if g > gmax:
            gmax = g
        for b in range(n):
            if free0 and free1:
                i00, i01, i11 = h11 / det, -u01 / det, h00 / det
                K[0, b] = -(i00 * Qux[0, b] + i01 * Qux[1, b])
                K[1, b] = -(i01 * Qux[0, b] + i11 * Qux[1, b])
            else:
                K[0, b] = -Qux[0, b] / h00 if free0 else 0.0
                K[1, b] = -Qux[1, b] / h11 if free1 else 0.0
        if not (free0 and free1):
            n_clamped += 1
        ks[j, 0], ks[j, 1] = k0, k1
        Ks[j] = K
        t0 = u00 * k0 + u01 * k1
        t1 = u01 * k0 + u11 * k1
        dV1 += k0 * qu0 + k1 * qu1
        dV2 += 0.5 * (k0 * t0 + k1 * t1)
        # V_e = Q_e + K'Q_u + Q_ue'k + K'Q_uu k, V_ee = Q_ee + K'Q_ue + Q_ue'K + K'Q_uu K
        z0, z1 = qu0 + t0, qu1 + t1
        for a in range(n):
            Vx[a] = Qx[a] + K[0, a] * z0 + K[1, a] * z1 + Qux[0, a] * k0 + Qux[1, a] * k1
        for a in range(n):
            w0 = u00 * K[0, a] + u01 * K[1, a] + Qux[0, a]
            w1 = u01 * K[0, a] + u11 * K[1, a] + Qux[1, a]
            for b in range(a, n):
                v = Qxx[a, b] + K[0, b] * w0 + K[1, b] * w1 + Qux[0, b] * K[0, a]
                v += Qux[1, b] * K[1, a]
                Vxx[a, b] = v
                Vxx[b, a] = v
    return ks, Ks, dV1, dV2, Vx, Vxx, n_clamped, gmax, -1, 0.0


@_jit
def forward_rate(z0, zs, dus, k, K, alpha, boxed, lo, hi, T, h, xs, ys):
    """Eq (23) on the rate model of ``rate_plan.py`` (``z = (e, u_prev)``, decision ``du``,
    applied ``u = u_prev + du``): ``(states (N+1, 5), decisions (N, 2), valid)``; ``K`` is
    (N, 2, 5)."""
    N = dus.shape[0]
    zn = np.empty((N + 1, 5))
    dn = np.empty((N, 2))
    x = np.empty(5)
    for i in range(5):
        x[i] = z0[i]
        zn[0, i] = z0[i]
    ok = True
    for j in range(N):
        a = dus[j, 0] + alpha * k[j, 0]
        b = dus[j, 1] + alpha * k[j, 1]
        for i in range(5):
            dz = x[i] - zs[j, i]
            a += K[j, 0, i] * dz
            b += K[j, 1, i] * dz
        if boxed:
            a = lo[0] if a < lo[0] else (hi[0] if a > hi[0] else a)
            b = lo[1] if b < lo[1] else (hi[1] if b > hi[1] else b)
        dn[j, 0], dn[j, 1] = a, b
        v = x[3] + a
        w = x[4] + b
        x[0], x[1], x[2] = _step(x[0], x[1], x[2], v, w, T, h, xs, ys)
        x[3], x[4] = v, w
        for i in range(5):
            zn[j + 1, i] = x[i]
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            ok = False
        elif not x[1] + ys > 0.0:
            ok = False
    return zn, dn, ok


# --- the rate model (core/rate_plan.py): z = (e, u_prev), decision du, u = u_prev + du -------


@_jit
def rate_value(zs, dus, W1, Rw, W2, r, WN, rw, C, d, lam, rho, first):
    """``J`` of a rate-model trajectory: the Lorentzian cost of ``(e_k, u_k)``,
    ``rw |du_k|^2`` and the AL rows on ``z`` (``C`` (r, 5))."""
    N = dus.shape[0]
    J = 0.0
    for k in range(N + 1):
        e0, e1, e2 = zs[k, 0], zs[k, 1], zs[k, 2]
        q = e0 * e0 * W1[0] + e1 * e1 * W1[1] + e2 * e2 * W1[2]
        if k < N:
            a, b = dus[k, 0], dus[k, 1]
            v, w = zs[k, 3] + a, zs[k, 4] + b
            J += q + W2 * math.log(q + r) + (v * v * Rw[0] + w * w * Rw[1])
            J += rw * (a * a + b * b)
        else:
            J += q + WN * math.log(q + r)
        if k >= first:
            for i in range(C.shape[0]):
                c = -d[i]
                for j in range(5):
                    c += C[i, j] * zs[k, j]
                J += lam[k, i] * c
                if c > 0.0 or lam[k, i] > 0.0:
                    J += 0.5 * rho * c * c
    return J


@_jit
def line_search_rate(
    z0, zs, dus, k, K, alphas, J, dV1, dV2, accept_ratio, boxed, lo, hi, T, h, xs, ys,
    W1, Rw, W2, r, WN, rw, C, d, lam, rho, first,
):  # fmt: skip
    """:func:`line_search` for the rate model (:func:`forward_rate`, :func:`rate_value`)."""
    for i in range(alphas.shape[0]):
        zn, dn, ok = forward_rate(z0, zs, dus, k, K, alphas[i], boxed, lo, hi, T, h, xs, ys)
        J_n = rate_value(zn, dn, W1, Rw, W2, r, WN, rw, C, d, lam, rho, first) if ok else math.inf
        if _accepted(J, J_n, alphas[i], dV1, dV2, accept_ratio):
            return zn, dn, J_n, i
    return zs, dus, J, -1


@_jit
def rollout_rate(z0, dus, T, h, xs, ys, W1, Rw, W2, r, WN, rw, C, d, lam, rho, first):
    """States ``(N+1, 5)`` of the rate model from ``z0`` and their cost (inf if not valid)."""
    N = dus.shape[0]
    zs = np.empty((N + 1, 5))
    for i in range(5):
        zs[0, i] = z0[i]
    ok = math.isfinite(z0[0]) and math.isfinite(z0[1]) and math.isfinite(z0[2])
    ok = ok and z0[1] + ys > 0.0
    for k in range(N):
        v = zs[k, 3] + dus[k, 0]
        w = zs[k, 4] + dus[k, 1]
        x0, x1, x2 = _step(zs[k, 0], zs[k, 1], zs[k, 2], v, w, T, h, xs, ys)
        zs[k + 1, 0], zs[k + 1, 1], zs[k + 1, 2], zs[k + 1, 3], zs[k + 1, 4] = x0, x1, x2, v, w
        if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2) and x1 + ys > 0.0):
            ok = False
    if not ok:
        return zs, math.inf, False
    return zs, rate_value(zs, dus, W1, Rw, W2, r, WN, rw, C, d, lam, rho, first), True


@_jit
def _rows_terms(k, z, C, d, lam, rho, first, g, H):
    """The AL rows' gradient and Hessian at state ``k`` added into ``g`` (5,), ``H`` (5, 5)."""
    if k < first:
        return
    for i in range(C.shape[0]):
        c = -d[i]
        for j in range(5):
            c += C[i, j] * z[j]
        li = lam[k, i]
        wi = rho if (c > 0.0 or li > 0.0) else 0.0
        m = li + wi * c
        for a in range(5):
            g[a] += m * C[i, a]
            if wi > 0.0:
                for b in range(5):
                    H[a, b] += wi * C[i, a] * C[i, b]


@_jit
def backward_rate(
    zs, dus, mu, boxed, lo, hi, second, T, h, xs, ys, W1, Rw, W2, r, WN, rw, C, d, lam, rho, first
):
    """The derivatives of the rate problem (``RateModel``, ``RateCost``, the AL rows) over the
    horizon, then :func:`backward_dense` on them. Returns as :func:`backward_dense`."""
    N = dus.shape[0]
    fe = np.zeros((N, 5, 5))
    fu = np.zeros((N, 5, 2))
    lx = np.zeros((N, 5))
    lu = np.zeros((N, 2))
    lxx = np.zeros((N, 5, 5))
    luu = np.zeros((N, 2, 2))
    lux = np.zeros((N, 2, 5))
    fee = np.zeros((N, 5, 5, 5) if second else (1, 1, 1, 1))
    fue = np.zeros((N, 5, 2, 5) if second else (1, 1, 1, 1))
    t = np.empty(9)
    ih = 1.0 / h
    for k in range(N):
        e0, e1, e2 = zs[k, 0], zs[k, 1], zs[k, 2]
        v, w = zs[k, 3] + dus[k, 0], zs[k, 4] + dus[k, 1]
        x, y = e0 + xs, e1 + ys
        fe[k, 0, 0] = 1.0 + T * (y * v * ih - 2.0 * x * w)
        fe[k, 0, 1] = T * (x * v * ih)
        fe[k, 1, 0] = -T * (y * w)
        fe[k, 1, 1] = 1.0 + T * (2.0 * y * v * ih - x * w)
        fe[k, 2, 2] = 1.0
        b00, b01, b10, b11 = T * x * y * ih, -T * (1.0 + x * x), T * y * y * ih, -T * x * y
        fe[k, 0, 3], fe[k, 0, 4], fe[k, 1, 3], fe[k, 1, 4], fe[k, 2, 4] = b00, b01, b10, b11, T
        fe[k, 3, 3] = fe[k, 4, 4] = 1.0
        fu[k, 0, 0], fu[k, 0, 1], fu[k, 1, 0], fu[k, 1, 1], fu[k, 2, 1] = b00, b01, b10, b11, T
        fu[k, 3, 0] = fu[k, 4, 1] = 1.0
        # the Lorentzian part only (k = 0 < first = 1): the rows on z follow
        _cost_terms(0, e0, e1, e2, W2, W1, r, C, d, lam, rho, 1, t)
        lx[k, 0], lx[k, 1], lx[k, 2] = t[0], t[1], t[2]
        lx[k, 3], lx[k, 4] = 2.0 * Rw[0] * v, 2.0 * Rw[1] * w
        lxx[k, 0, 0], lxx[k, 0, 1], lxx[k, 0, 2] = t[3], t[4], t[5]
        lxx[k, 1, 0], lxx[k, 1, 1], lxx[k, 1, 2] = t[4], t[6], t[7]
        lxx[k, 2, 0], lxx[k, 2, 1], lxx[k, 2, 2] = t[5], t[7], t[8]
        lxx[k, 3, 3], lxx[k, 4, 4] = 2.0 * Rw[0], 2.0 * Rw[1]
        lu[k, 0] = 2.0 * Rw[0] * v + 2.0 * rw * dus[k, 0]
        lu[k, 1] = 2.0 * Rw[1] * w + 2.0 * rw * dus[k, 1]
        luu[k, 0, 0], luu[k, 1, 1] = 2.0 * Rw[0] + 2.0 * rw, 2.0 * Rw[1] + 2.0 * rw
        lux[k, 0, 3], lux[k, 1, 4] = 2.0 * Rw[0], 2.0 * Rw[1]
        _rows_terms(k, zs[k], C, d, lam, rho, first, lx[k], lxx[k])
        if second:
            # f_ee of eq (9) and f_ue at the applied input; f_uu = 0 (ErrorModel.hessians)
            fee[k, 0, 0, 0] = -2.0 * T * w
            fee[k, 0, 0, 1] = fee[k, 0, 1, 0] = T * v * ih
            fee[k, 1, 0, 1] = fee[k, 1, 1, 0] = -T * w
            fee[k, 1, 1, 1] = 2.0 * T * v * ih
            g = np.zeros((3, 2, 3))
            g[0, 0, 0], g[0, 0, 1], g[0, 1, 0] = T * y * ih, T * x * ih, -2.0 * T * x
            g[1, 0, 1], g[1, 1, 0], g[1, 1, 1] = 2.0 * T * y * ih, -T * y, -T * x
            for i in range(3):
                for a in range(2):
                    for b in range(3):
                        fee[k, i, 3 + a, b] = g[i, a, b]
                        fee[k, i, b, 3 + a] = g[i, a, b]
                        fue[k, i, a, b] = g[i, a, b]
    VxN = np.zeros(5)
    VxxN = np.zeros((5, 5))
    _cost_terms(0, zs[N, 0], zs[N, 1], zs[N, 2], WN, W1, r, C, d, lam, rho, 1, t)
    VxN[0], VxN[1], VxN[2] = t[0], t[1], t[2]
    VxxN[0, 0], VxxN[0, 1], VxxN[0, 2] = t[3], t[4], t[5]
    VxxN[1, 0], VxxN[1, 1], VxxN[1, 2] = t[4], t[6], t[7]
    VxxN[2, 0], VxxN[2, 1], VxxN[2, 2] = t[5], t[7], t[8]
    _rows_terms(N, zs[N], C, d, lam, rho, first, VxN, VxxN)
    return backward_dense(
        fe, fu, lx, lu, lxx, luu, lux, VxN, VxxN, second, fee, fue, mu, boxed, lo, hi, dus
    )


def warm_up() -> float:
    """Load (or, the first time on a machine, compile and cache) every kernel with a one-step
    problem, so that a node's first control step does not pay for it. Returns the seconds it
    took (0 without numba)."""
    if not AVAILABLE:
        return 0.0
    import time

    t0 = time.perf_counter()
    e0, us = np.array([0.1, -0.1, 0.2]), np.array([[0.5, 0.1]])
    C, d, lam = np.array([[1.0, 0.0, 0.0]]), np.array([1.0]), np.zeros((2, 1))
    p = (0.15, 1.0, 0.0, 0.35, np.ones(3), np.ones(2), 0.01, 1e-3, 2.0, C, d, lam, 1.0, 1)
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    es, _, _ = rollout_cost(e0, us, *p)
    k, K, *_ = backward(es, us, 0.0, True, lo, hi, True, *p)
    forward(e0, es, us, k, K, 1.0, True, lo, hi, *p)
    line_search(e0, es, us, k, K, np.array([1.0, 0.5]), 1.0, -1.0, 0.5, 0.1, True, lo, hi, *p)
    iterate(e0, es, us, 1.0, 0.0, 1.0, 2, 1e-6, 1e-9, 1e-6, 1e10, 1.6, np.array([1.0, 0.5]),
            0.1, True, lo, hi, True, *p)  # fmt: skip
    z0, K5 = np.array([0.1, -0.1, 0.2, 0.3, 0.0]), np.zeros((1, 2, 5))
    forward_rate(z0, np.vstack((z0, z0)), us, k, K5, 1.0, True, lo, hi, *p[:4])
    # the rate model's passes (acceleration limits, core/rate_plan.py): rows on 5 states
    C5, lam5 = np.array([[1.0, 0.0, 0.0, 0.0, 0.0]]), np.zeros((2, 1))
    rp = (*p[4:9], 1e-3, C5, d, lam5, 1.0, 1)
    zs, _, _ = rollout_rate(z0, us, *p[:4], *rp)
    rate_value(zs, us, *rp)
    k5 = np.zeros((1, 2))
    line_search_rate(z0, zs, us, k5, K5, np.array([1.0]), 1.0, -1.0, 0.5, 0.1, True, lo, hi,
                     *p[:4], *rp)  # fmt: skip
    backward_rate(zs, us, 0.0, True, lo, hi, True, *p[:4], *rp)
    # the general recursion as ilqg.py calls it for costs without a packed form (3 states)
    eye, none = np.eye(3)[None], np.zeros((1, 1, 1, 1))
    d3 = (eye, np.ones((1, 3, 2)), np.ones((1, 3)), np.ones((1, 2)), eye, np.eye(2)[None])
    backward_dense(*d3, np.zeros((1, 2, 3)), np.ones(3), eye[0], False, none, none, 0.0, True,
                   lo, hi, us)  # fmt: skip
    condensed_kernels.warm_up()  # the polish's (constrained.py)
    return time.perf_counter() - t0

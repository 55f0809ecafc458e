"""The performance indices of docs/spec.md §3: quadratic (eq 10) and the Lorentzian rho-function
cost.

A cost is an object with ``stage(e, u)`` / ``terminal(e)`` returning value, gradients and exact
Hessians, vectorised over the horizon (row k of ``e`` (N, 3), ``u`` (N, 2) is step k), and the
cheaper ``stage_value`` / ``terminal_value`` for line-search trials. Extra terms (the dual
variables of eqs 11-15, the visibility constraints of ``visibility.py``) are added with
:class:`SumCost` without touching the solver. Weights are diagonal (docs/spec.md §6). No rclpy
import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

# ``(C, d, lam, rho, first)`` of a cost with no state rows, in the packed form of ``packed()``
NO_ROWS = (np.zeros((0, 3)), np.zeros(0), np.zeros((1, 0)), 0.0, 0)


@dataclass
class StageDerivatives:
    """Stage cost and derivatives over the horizon: shapes (N,), (N,3), (N,2), (N,3,3), ..."""

    value: np.ndarray
    le: np.ndarray
    lu: np.ndarray
    lee: np.ndarray
    luu: np.ndarray
    lue: np.ndarray


@dataclass
class TerminalDerivatives:
    """Terminal cost, gradient (3,) and Hessian (3, 3)."""

    value: float
    le: np.ndarray
    lee: np.ndarray


class Cost(Protocol):
    """What the iLQG solver needs from a cost (see module docstring)."""

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray: ...

    def terminal_value(self, e: np.ndarray) -> float: ...

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives: ...

    def terminal(self, e: np.ndarray) -> TerminalDerivatives: ...


def _diag(values: ArrayLike, size: int, name: str, strict: bool) -> np.ndarray:
    d = np.asarray(values, dtype=float).reshape(-1)
    bad = d.shape != (size,) or not np.all(np.isfinite(d))
    bad = bad or (np.any(d <= 0.0) if strict else np.any(d < 0.0))
    if bad:
        sign = '> 0' if strict else '>= 0'
        raise ValueError(f'{name} must be {size} finite numbers {sign}, got {values!r}')
    return d


def _input_terms(Rw: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """u' Rw u, its gradient 2 Rw u and Hessian 2 Rw, over the horizon."""
    n = u.shape[0]
    luu = np.zeros((n, 2, 2))
    luu[:, 0, 0] = 2.0 * Rw[0]
    luu[:, 1, 1] = 2.0 * Rw[1]
    return (u * u) @ Rw, 2.0 * Rw * u, luu


class QuadraticCost:
    """Eq (10): ``l_k = e' Qw e + u' Rw u``, ``l_N = e' Pw e`` (diagonal weights)."""

    def __init__(self, Qw: ArrayLike, Rw: ArrayLike, Pw: ArrayLike) -> None:
        self.Qw = _diag(Qw, 3, 'Qw', strict=False)
        self.Rw = _diag(Rw, 2, 'Rw', strict=True)
        self.Pw = _diag(Pw, 3, 'Pw', strict=False)

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return (e * e) @ self.Qw + (u * u) @ self.Rw

    def terminal_value(self, e: np.ndarray) -> float:
        return float(e * e @ self.Pw)

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives:
        n = e.shape[0]
        lu_val, lu, luu = _input_terms(self.Rw, u)
        lee = np.zeros((n, 3, 3))
        lee[:, [0, 1, 2], [0, 1, 2]] = 2.0 * self.Qw
        return StageDerivatives(
            (e * e) @ self.Qw + lu_val, 2.0 * self.Qw * e, lu, lee, luu, np.zeros((n, 2, 3))
        )

    def terminal(self, e: np.ndarray) -> TerminalDerivatives:
        return TerminalDerivatives(
            self.terminal_value(e), 2.0 * self.Pw * e, np.diag(2.0 * self.Pw)
        )


class LorentzianCost:
    """docs/spec.md §3: ``l_k = q + u'Rw u + W2 log(q + r)``, ``l_N = q + WN log(q + r)``, ``q =
    e'W1 e``.

    With ``g = 2 W1 e`` the exact Hessian of ``q + c log(q + r)`` is
    ``(1 + c/(q+r)) 2 W1 - c/(q+r)^2 g g'``: indefinite for part of the range, hence the
    solver's regularisation of ``Q_uu``.
    """

    def __init__(self, W1: ArrayLike, Rw: ArrayLike, W2: float, r: float, WN: float) -> None:
        self.W1 = _diag(W1, 3, 'W1', strict=False)
        self.Rw = _diag(Rw, 2, 'Rw', strict=True)
        if not (np.isfinite(W2) and W2 >= 0.0):
            raise ValueError(f'W2 = {W2} must be a finite number >= 0')
        if not (np.isfinite(r) and r > 0.0):
            raise ValueError(f'r = {r} must be a finite number > 0')
        if not (np.isfinite(WN) and WN >= 0.0):
            raise ValueError(f'WN = {WN} must be a finite number >= 0')
        self.W2, self.r, self.WN = float(W2), float(r), float(WN)

    def packed(self) -> tuple:
        """The cost as the compiled passes take it (``ibvs_kernels.py``): ``(W1, Rw, W2, r, WN,
        C, d, lam, rho, first)``, here without state rows (``C`` has none)."""
        return (self.W1, self.Rw, self.W2, self.r, self.WN, *NO_ROWS)

    def _rho(self, e: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, gradient and Hessian of ``q + c log(q + r)`` for rows of e (n, 3)."""
        W1 = self.W1
        q = (e * e) @ W1
        qr = q + self.r
        a = 1.0 + c / qr
        g = 2.0 * W1 * e
        val = q + c * np.log(qr)
        grad = a[:, None] * g
        hess = (-(c / (qr * qr)))[:, None, None] * (g[:, :, None] * g[:, None, :])
        hess[:, [0, 1, 2], [0, 1, 2]] += (2.0 * a)[:, None] * W1
        return val, grad, hess

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        q = (e * e) @ self.W1
        return q + self.W2 * np.log(q + self.r) + (u * u) @ self.Rw

    def terminal_value(self, e: np.ndarray) -> float:
        q = float(e * e @ self.W1)
        return q + self.WN * math.log(q + self.r) if math.isfinite(q) else math.inf

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives:
        val, le, lee = self._rho(e, self.W2)
        lu_val, lu, luu = _input_terms(self.Rw, u)
        return StageDerivatives(val + lu_val, le, lu, lee, luu, np.zeros((e.shape[0], 2, 3)))

    def terminal(self, e: np.ndarray) -> TerminalDerivatives:
        # one state: plain floats beat the vectorised _rho by about 3x
        w0, w1, w2 = (float(w) for w in self.W1)
        e0, e1, e2 = (float(x) for x in e)
        g0, g1, g2 = 2.0 * w0 * e0, 2.0 * w1 * e1, 2.0 * w2 * e2
        q = w0 * e0 * e0 + w1 * e1 * e1 + w2 * e2 * e2
        qr = q + self.r
        a = 1.0 + self.WN / qr
        b = -self.WN / (qr * qr)
        hess = np.array(
            [
                [2.0 * a * w0 + b * g0 * g0, b * g0 * g1, b * g0 * g2],
                [b * g1 * g0, 2.0 * a * w1 + b * g1 * g1, b * g1 * g2],
                [b * g2 * g0, b * g2 * g1, 2.0 * a * w2 + b * g2 * g2],
            ]
        )
        return TerminalDerivatives(
            q + self.WN * math.log(qr), np.array([a * g0, a * g1, a * g2]), hess
        )


class InputDualTerm:
    """The dual term of eqs (11)-(15): ``lambda'(u_min - u) + eta'(u - u_max)``, stage only.

    ``lam`` and ``eta`` (N, 2) are updated in place by the dual scheme between inner solves.
    """

    def __init__(self, lam: np.ndarray, eta: np.ndarray, u_min: ArrayLike, u_max: ArrayLike):
        self.lam = lam
        self.eta = eta
        self.u_min = np.asarray(u_min, dtype=float)
        self.u_max = np.asarray(u_max, dtype=float)

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.sum(self.lam * (self.u_min - u) + self.eta * (u - self.u_max), axis=1)

    def terminal_value(self, e: np.ndarray) -> float:
        return 0.0

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives:
        n = e.shape[0]
        return StageDerivatives(
            self.stage_value(e, u),
            np.zeros((n, 3)),
            self.eta - self.lam,
            np.zeros((n, 3, 3)),
            np.zeros((n, 2, 2)),
            np.zeros((n, 2, 3)),
        )

    def terminal(self, e: np.ndarray) -> TerminalDerivatives:
        return TerminalDerivatives(0.0, np.zeros(3), np.zeros((3, 3)))


class SumCost:
    """The sum of cost terms: how constraints and penalties join the base cost."""

    def __init__(self, *terms: Cost) -> None:
        if not terms:
            raise ValueError('SumCost needs at least one term')
        self.terms = terms

    def stage_value(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        return sum(t.stage_value(e, u) for t in self.terms[1:]) + self.terms[0].stage_value(e, u)

    def terminal_value(self, e: np.ndarray) -> float:
        return float(sum(t.terminal_value(e) for t in self.terms))

    def stage(self, e: np.ndarray, u: np.ndarray) -> StageDerivatives:
        parts = [t.stage(e, u) for t in self.terms]
        out = parts[0]
        acc = StageDerivatives(
            out.value.copy(),
            out.le.copy(),
            out.lu.copy(),
            out.lee.copy(),
            out.luu.copy(),
            out.lue.copy(),
        )
        for p in parts[1:]:
            acc.value += p.value
            acc.le += p.le
            acc.lu += p.lu
            acc.lee += p.lee
            acc.luu += p.luu
            acc.lue += p.lue
        return acc

    def terminal(self, e: np.ndarray) -> TerminalDerivatives:
        parts = [t.terminal(e) for t in self.terms]
        return TerminalDerivatives(
            float(sum(p.value for p in parts)),
            sum(p.le for p in parts[1:]) + parts[0].le,
            sum(p.lee for p in parts[1:]) + parts[0].lee,
        )


def trajectory_cost(cost: Cost, e: np.ndarray, u: np.ndarray) -> float:
    """``J = sum_k l_k(e_k, u_k) + l_N(e_N)`` for states (N+1, 3) and inputs (N, 2)."""
    return float(np.sum(cost.stage_value(e[:-1], u))) + cost.terminal_value(e[-1])

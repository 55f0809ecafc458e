"""The IBVS error model of docs/spec.md §2 (paper eqs 6-9) and its analytic derivatives.

State ``X = (x, y, theta)``: the feature's normalised image coordinates and the heading;
input ``u = (v, w)``. With the feature on the plane ``h`` below the camera, the depth is
``zc = h / y`` so ``x / zc = x y / h`` and ``y / zc = y^2 / h``: the model is polynomial, and
``y <= 0`` (feature at or above the horizon) is refused where a state enters the model.
Everything that is not sequential is vectorised over the horizon (leading axis). No rclpy.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def check_state(state: ArrayLike, name: str = 'state') -> np.ndarray:
    """A paper state ``(x, y, theta)`` as a float array; ValueError if not finite or ``y <= 0``."""
    s = np.asarray(state, dtype=float)
    if s.shape != (3,):
        raise ValueError(f'{name} must have 3 entries (x, y, theta), got shape {s.shape}')
    if not np.all(np.isfinite(s)):
        raise ValueError(f'{name} must be finite, got {tuple(s.tolist())}')
    if not s[1] > 0.0:
        raise ValueError(
            f'{name} y = {s[1]} must be > 0: the feature is at or above the horizon '
            '(depth h / y undefined)'
        )
    return s


def interaction(state: ArrayLike, h: float) -> np.ndarray:
    """Lcob(x, y) of eqs (6)-(8), shape (..., 3, 2), with zc = h / y."""
    s = np.asarray(state, dtype=float)
    x, y = s[..., 0], s[..., 1]
    L = np.zeros(s.shape[:-1] + (3, 2))
    L[..., 0, 0] = x * y / h
    L[..., 0, 1] = -(1.0 + x * x)
    L[..., 1, 0] = y * y / h
    L[..., 1, 1] = -x * y
    L[..., 2, 1] = 1.0
    return L


def continuous(state: ArrayLike, u: ArrayLike, h: float) -> np.ndarray:
    """X_dot = Lcob(x, y) u, eqs (6)-(8); vectorised over leading axes."""
    s = np.asarray(state, dtype=float)
    uu = np.asarray(u, dtype=float)
    return np.einsum('...ij,...j->...i', interaction(s, h), uu)


class ErrorModel:
    """Discrete error model eq (9): ``e(k+1) = e(k) + T Lcob(e + X*) u(k)``.

    ``e = X - X*``; the Jacobians are ``f_e = I + T dLcob/de u`` and ``f_u = T Lcob``.
    """

    nx = 3
    nu = 2

    def __init__(self, T: float, h: float, target: ArrayLike) -> None:
        tgt = np.asarray(target, dtype=float)
        if not (T > 0.0 and math.isfinite(T)):
            raise ValueError(f'T = {T} must be a finite number > 0')
        if not (h > 0.0 and math.isfinite(h)):
            raise ValueError(f'h = {h} must be a finite number > 0')
        if tgt.shape != (3,) or not np.all(np.isfinite(tgt)) or not tgt[1] > 0.0:
            raise ValueError(f'target must be 3 finite numbers with y* > 0, got {target!r}')
        self.T = float(T)
        self.h = float(h)
        self.target = tgt
        self._xs, self._ys = float(tgt[0]), float(tgt[1])

    def packed(self) -> tuple[float, float, float, float]:
        """``(T, h, x*, y*)``: the model as the compiled passes take it (``ibvs_kernels.py``)."""
        return self.T, self.h, self._xs, self._ys

    def step(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Eq (9) for arrays ``e`` (..., 3) and ``u`` (..., 2)."""
        x = e[..., 0] + self._xs
        y = e[..., 1] + self._ys
        v, w = u[..., 0], u[..., 1]
        T, ih = self.T, 1.0 / self.h
        out = np.array(e, dtype=float, copy=True)
        out[..., 0] += T * (x * y * ih * v - (1.0 + x * x) * w)
        out[..., 1] += T * (y * y * ih * v - x * y * w)
        out[..., 2] += T * w
        return out

    def step_scalar(
        self, e0: float, e1: float, e2: float, v: float, w: float
    ) -> tuple[float, float, float]:
        """Eq (9) on plain floats: ``ilqg.rollout`` calls this N times per rollout."""
        x = e0 + self._xs
        y = e1 + self._ys
        T = self.T
        yv = y * v / self.h
        return (
            e0 + T * (x * yv - (1.0 + x * x) * w),
            e1 + T * (y * yv - x * y * w),
            e2 + T * w,
        )

    def valid(self, e: np.ndarray) -> bool:
        """True when every state of ``e`` (..., 3) is finite and has y > 0."""
        return bool(np.all(np.isfinite(e)) and np.all(e[..., 1] + self._ys > 0.0))

    def jacobians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``f_e`` (n, 3, 3) and ``f_u`` (n, 3, 2) at each row of ``e`` (n, 3), ``u`` (n, 2)."""
        n = e.shape[0]
        x = e[:, 0] + self._xs
        y = e[:, 1] + self._ys
        v, w = u[:, 0], u[:, 1]
        T, ih = self.T, 1.0 / self.h
        fe = np.zeros((n, 3, 3))
        fe[:, 0, 0] = 1.0 + T * (y * v * ih - 2.0 * x * w)
        fe[:, 0, 1] = T * (x * v * ih)
        fe[:, 1, 0] = -T * (y * w)
        fe[:, 1, 1] = 1.0 + T * (2.0 * y * v * ih - x * w)
        fe[:, 2, 2] = 1.0
        fu = np.zeros((n, 3, 2))
        fu[:, 0, 0] = T * x * y * ih
        fu[:, 0, 1] = -T * (1.0 + x * x)
        fu[:, 1, 0] = T * y * y * ih
        fu[:, 1, 1] = -T * x * y
        fu[:, 2, 1] = T
        return fe, fu

    def hessians(self, e: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Second derivatives ``f_ee`` (n, 3, 3, 3) and ``f_ue`` (n, 3, 2, 3), index [k, i, a, b].

        ``f_uu = 0`` (the model is linear in u). Used by the full iLQG variant (docs/spec.md §4).
        """
        n = e.shape[0]
        x = e[:, 0] + self._xs
        y = e[:, 1] + self._ys
        v, w = u[:, 0], u[:, 1]
        T, ih = self.T, 1.0 / self.h
        fee = np.zeros((n, 3, 3, 3))
        fee[:, 0, 0, 0] = -2.0 * T * w
        fee[:, 0, 0, 1] = fee[:, 0, 1, 0] = T * v * ih
        fee[:, 1, 0, 1] = fee[:, 1, 1, 0] = -T * w
        fee[:, 1, 1, 1] = 2.0 * T * v * ih
        fue = np.zeros((n, 3, 2, 3))
        fue[:, 0, 0, 0] = T * y * ih
        fue[:, 0, 0, 1] = T * x * ih
        fue[:, 0, 1, 0] = -2.0 * T * x
        fue[:, 1, 0, 1] = 2.0 * T * y * ih
        fue[:, 1, 1, 0] = -T * y
        fue[:, 1, 1, 1] = -T * x
        return fee, fue

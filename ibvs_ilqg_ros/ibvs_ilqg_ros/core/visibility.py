"""Keeping the feature in the image: pixel-bound state constraints for the iLQG.

The paper (docs/spec.md §6) lets the feature leave the 640 x 480 image during its manoeuvre; a real
camera then loses it. Here every predicted state must see the feature inside the image with a
margin, through eq (1) with the intrinsics the node gets from CameraInfo::

    margin <= px <= width - margin,   margin <= py <= height - margin,   y >= y_min

written as ``c(X) <= 0`` in pixels (the last row scaled by ``|fy|``). ``y_min > 0`` keeps the
depth ``zc = h / y`` finite, which the pixel bounds alone do not: with either sign of the focal
length they allow ``y <= 0``. The constraints
are linear in the state ``(x, y, theta)``, so the Jacobian is constant and the Gauss-Newton
Hessians below are exact. Everything is vectorised over the horizon: states ``(M, 3)``.

A feature with an extent (a marker flat on the ground): ``feature_radius = r > 0`` keeps every
ground point within ``r`` of the feature point inside the margins, not the centre alone. A
ground offset ``(dX, dZ)`` (camera axes, ``dX^2 + dZ^2 <= r^2``) is seen at
``x' = (x + u) / (1 + w)``, ``y' = y / (1 + w)`` with ``(u, w) = (dX, dZ) y / h``, a disc of
radius ``rho = r y / h``. For ``1 + w > 0`` the column bound ``x' <= E`` is
``x + u - E w <= E``, for every point of the disc exactly when ``x + rho sqrt(1 + E^2) <= E``
(the disc's support in the direction ``(1, -E)``); a row bound ``y' <= E`` likewise needs
``y + rho |E| <= E`` (and alike for ``>=``). With ``rho = (r / h) y`` each is linear in the
state: pixel row ``i`` gains ``|f| (r / h) n_i y``, ``n_i = sqrt(1 + E_i^2)`` for a column
edge and ``|E_i|`` for a row edge, ``E_i`` the normalised coordinate of the edge
(:func:`extent_coefficients`). The rows are exact for the disc (necessary and sufficient, a
square marker of half-diagonal ``r`` in any orientation inside it), and they imply
``rho < 1`` (the upper row bound ``y (1 + (r / h) E) <= E`` does), so ``1 + w > 0`` holds
wherever they do: every point of the disc is in front of the camera.

The controller solves with them through ``constrained.py`` (:func:`pixel_constraints` gives the
rows ``C e <= d``). Two penalty forms are kept here with their derivatives, as measured in
docs/robust_mode.md:

- augmented Lagrangian as in ALTRO (Howell, Jackson, Manchester, IROS 2019):
  ``lam' c + 1/2 c' I_mu c`` with ``I_mu = mu`` on active rows (``c > 0`` or ``lam > 0``),
  multiplier update ``lam <- max(0, lam + mu c)``, penalty update ``mu <- phi mu``;
- relaxed log barrier (Hauser and Saccon 2006; Feller and Ebenbauer 2017): ``-log(-c)`` for
  ``-c > delta``, a quadratic extension below, so infeasible warm starts stay finite.

No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.conventions import camera_matrix, normalized_to_pixel
from ibvs_ilqg_ros.core.constrained import LinearStateConstraints

N_CONSTRAINTS = 5


@dataclass(frozen=True)
class ImageBounds:
    """Intrinsics (eq 1, focal lengths of either sign), image size and margin, all in pixels.

    ``y_min`` (normalised) bounds the depth ``zc = h / y <= h / y_min``. ``feature_radius``
    (m): the ground disc around the feature point kept inside the margins, ``h`` (m) the
    camera's height above it (0: a point feature; the rows are then as without them).
    """

    fx: float = paper_scenario.CAMERA.fx  # defaults: the paper's camera
    fy: float = paper_scenario.CAMERA.fy
    cx: float = paper_scenario.CAMERA.cx
    cy: float = paper_scenario.CAMERA.cy
    width: float = float(paper_scenario.CAMERA.width)
    height: float = float(paper_scenario.CAMERA.height)
    margin: float = 10.0
    y_min: float = 0.02
    feature_radius: float = 0.0
    h: float = 1.0

    def __post_init__(self) -> None:
        names = (
            'fx',
            'fy',
            'cx',
            'cy',
            'width',
            'height',
            'margin',
            'y_min',
            'feature_radius',
            'h',
        )
        for name in names:
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'ImageBounds.{name} must be finite, got {getattr(self, name)}')
        for name in ('fx', 'fy'):
            if abs(getattr(self, name)) < 1e-9:
                raise ValueError(f'ImageBounds.{name} must be non-zero, got {getattr(self, name)}')
        if self.width <= 0 or self.height <= 0:
            raise ValueError(
                f'ImageBounds width, height must be > 0, got {self.width}, {self.height}'
            )
        if not 0.0 <= self.margin < 0.5 * min(self.width, self.height):
            raise ValueError(
                f'ImageBounds.margin must be in [0, {0.5 * min(self.width, self.height)}) px, '
                f'got {self.margin}'
            )
        if self.y_min <= 0.0:
            raise ValueError(f'ImageBounds.y_min must be > 0 (finite depth), got {self.y_min}')
        if self.feature_radius < 0.0 or self.h <= 0.0:
            raise ValueError(
                f'ImageBounds feature_radius must be >= 0 and h > 0 (m), got '
                f'{self.feature_radius}, {self.h}'
            )

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return camera_matrix(self.fx, self.fy, self.cx, self.cy)


def pixels(states: np.ndarray, bounds: ImageBounds) -> np.ndarray:
    """Pixel coordinates ``(M, 2)`` of paper states ``(M, 3)``, eq (1) (one state: ``(2,)``)."""
    s = np.asarray(states, dtype=float)
    px, py = normalized_to_pixel(s[..., 0], s[..., 1], bounds.K)
    return np.stack((px, py), axis=-1)


def pixel_distance(state: np.ndarray, target: np.ndarray, bounds: ImageBounds) -> float:
    """Distance (px) between the feature's pixel in ``state`` and in ``target`` (eq 1)."""
    return float(np.linalg.norm(pixels(state, bounds) - pixels(target, bounds)))


def extent_coefficients(bounds: ImageBounds) -> np.ndarray:
    """How far (px per unit of normalised ``y``) each pixel row tightens for the feature's
    extent, ``(4,)`` in row order: ``|f| (r / h) n_i`` (module docstring); zeros for ``r = 0``."""
    k = bounds.feature_radius / bounds.h
    m = bounds.margin
    xa, xb = (m - bounds.cx) / bounds.fx, (bounds.width - m - bounds.cx) / bounds.fx
    ya, yb = (m - bounds.cy) / bounds.fy, (bounds.height - m - bounds.cy) / bounds.fy
    ax, ay = abs(bounds.fx) * k, abs(bounds.fy) * k
    return np.array(
        [ax * math.hypot(1.0, xa), ax * math.hypot(1.0, xb), ay * abs(ya), ay * abs(yb)]
    )


def constraints(states: np.ndarray, bounds: ImageBounds) -> np.ndarray:
    """``c(X)`` in px, shape ``(M, 5)`` (one state: ``(5,)``); feasible where all entries <= 0.

    With ``feature_radius > 0`` the pixel rows are those of the extent's edges (module
    docstring); with 0 nothing is added."""
    s = np.asarray(states, dtype=float)
    p = pixels(s, bounds)
    m = bounds.margin
    c = np.stack(
        (
            m - p[..., 0],
            p[..., 0] - (bounds.width - m),
            m - p[..., 1],
            p[..., 1] - (bounds.height - m),
            abs(bounds.fy) * (bounds.y_min - s[..., 1]),
        ),
        axis=-1,
    )
    if bounds.feature_radius > 0.0:
        c[..., :4] += s[..., 1, None] * extent_coefficients(bounds)
    return c


def jacobian(bounds: ImageBounds) -> np.ndarray:
    """``dc/dX`` ``(5, 3)``, the same at every state (the constraints are linear in X)."""
    fx, fy = bounds.fx, bounds.fy
    J = np.array(
        [[-fx, 0.0, 0.0], [fx, 0.0, 0.0], [0.0, -fy, 0.0], [0.0, fy, 0.0], [0.0, -abs(fy), 0.0]]
    )
    if bounds.feature_radius > 0.0:
        J[:4, 1] += extent_coefficients(bounds)
    return J


def tube_offsets(bounds: ImageBounds, origin: ArrayLike, growth: float) -> np.ndarray:
    """How far (px) each pixel row tightens so the margin grows with the predicted sweep.

    A plan's pixel error is about proportional to how far it moves the feature: a focal length
    5 % off predicts a 200 px sweep 10 px short, a camera height 10 % off errs on the
    translational part alike. Asking ``margin + growth |p - p0|`` between the feature and the
    border, with ``p0`` the pixel of ``origin`` (the current state), keeps that error inside
    the image. On the side the feature moves towards, the row stays linear:
    ``p <= (hi + growth p0) / (1 + growth)`` (and alike for the low side); the other side's
    row cannot bind beyond ``p0``. Returns the offsets ``(5,)`` to add to ``c(X)`` (>= 0 where
    ``p0`` lies inside the margin; the depth row is untouched). A feature with an extent
    (``feature_radius > 0``): ``p0`` of each row is its extent's edge at the origin.
    """
    g = float(growth)
    if g <= 0.0:
        return np.zeros(N_CONSTRAINTS)
    s0 = np.asarray(origin, dtype=float)[:3]
    p0 = pixels(s0, bounds)
    p0_lo = p0_hi = p0
    if bounds.feature_radius > 0.0:
        ext = s0[1] * extent_coefficients(bounds)
        p0_lo, p0_hi = p0 - ext[[0, 2]], p0 + ext[[1, 3]]
    m = bounds.margin
    lo = np.array([m, m])
    hi = np.array([bounds.width - m, bounds.height - m])
    lo_t = (lo + g * p0_lo) / (1.0 + g)
    hi_t = (hi + g * p0_hi) / (1.0 + g)
    return np.array([lo_t[0] - lo[0], hi[0] - hi_t[0], lo_t[1] - lo[1], hi[1] - hi_t[1], 0.0])


def pixel_constraints(
    bounds: ImageBounds,
    target: ArrayLike,
    n: int = 3,
    first: int = 1,
    origin: ArrayLike | None = None,
    growth: float = 0.0,
) -> LinearStateConstraints:
    """The pixel and depth bounds as rows ``C e <= d`` on the error ``e = X - X*`` (px).

    ``n > 3``: a model whose state starts with ``(x, y, theta)`` and carries more rows (the last
    applied input, ...); those columns of ``C`` are zero. ``origin`` (a state) and ``growth``:
    the margin grows with the distance from the origin's pixel (:func:`tube_offsets`).
    """
    if n < 3:
        raise ValueError(f'pixel_constraints: the state must start with (x, y, theta), n = {n}')
    C3 = jacobian(bounds)
    tgt = np.asarray(target, dtype=float)
    c0 = constraints(np.zeros(3), bounds)  # c(X) = C X + c0
    if origin is not None:
        c0 = c0 + tube_offsets(bounds, origin, growth)
    C = np.zeros((N_CONSTRAINTS, n))
    C[:, :3] = C3
    return LinearStateConstraints(C, -(c0 + C3 @ tgt), first)


def pixel_bound_excess(states: np.ndarray, bounds: ImageBounds) -> float:
    """Largest pixel-bound excess (px) over the states; <= 0 when all are inside the margin."""
    return float(np.max(constraints(np.atleast_2d(states), bounds)))


def in_view(state: np.ndarray, bounds: ImageBounds, margin: float = 0.0) -> bool:
    """True when the feature of one state is inside the image (with ``margin`` px) in front."""
    s = np.asarray(state, dtype=float)
    if not (np.all(np.isfinite(s)) and s[1] > 0.0):
        return False
    px, py = pixels(s, bounds)
    return bool(margin <= px <= bounds.width - margin and margin <= py <= bounds.height - margin)


# --- augmented Lagrangian (ALTRO) -----------------------------------------------------------


def al_penalty(
    states: np.ndarray, lam: np.ndarray, mu: float | np.ndarray, bounds: ImageBounds
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Augmented-Lagrangian term per state: value ``(M,)``, gradient ``(M, 3)``, Hessian.

    ``lam' c + 1/2 mu sum_active c_i^2`` (Howell et al. 2019, eq 14), active rows being
    ``c_i > 0`` or ``lam_i > 0``; ``lam`` is ``(M, 5)`` and ``>= 0``, ``mu > 0`` a scalar or
    ``(M, 5)``. The Hessian ``C' I_mu C`` is exact here (linear constraints) and PSD.
    """
    c = constraints(np.atleast_2d(states), bounds)
    lam = np.broadcast_to(np.asarray(lam, dtype=float), c.shape)
    imu = np.where((c > 0.0) | (lam > 0.0), 1.0, 0.0) * np.broadcast_to(mu, c.shape)
    C = jacobian(bounds)
    value = np.sum(lam * c + 0.5 * imu * c * c, axis=1)
    grad = (lam + imu * c) @ C
    hess = np.einsum('mi,ij,ik->mjk', imu, C, C)
    return value, grad, hess


def al_value(
    states: np.ndarray, lam: np.ndarray, mu: float | np.ndarray, bounds: ImageBounds
) -> np.ndarray:
    """The value of :func:`al_penalty` alone ``(M,)``: what a line-search trial needs."""
    c = constraints(np.atleast_2d(states), bounds)
    active = (c > 0.0) | (lam > 0.0)
    return np.sum(lam * c + np.where(active, 0.5 * mu * c * c, 0.0), axis=1)


def al_update(
    states: np.ndarray, lam: np.ndarray, mu: float | np.ndarray, bounds: ImageBounds
) -> np.ndarray:
    """Dual ascent of ALTRO: ``lam <- max(0, lam + mu c(X))`` (the new multipliers, ``(M, 5)``)."""
    c = constraints(np.atleast_2d(states), bounds)
    return np.maximum(0.0, np.asarray(lam, dtype=float) + np.asarray(mu) * c)


# --- relaxed log barrier --------------------------------------------------------------------


def _relaxed_log(z: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``-log z`` for ``z > delta``, its C2 quadratic extension below; value, B', B''."""
    safe = np.maximum(z, delta)
    quad = z <= delta
    ext = 0.5 * (((z - 2.0 * delta) / delta) ** 2 - 1.0) - math.log(delta)
    b = np.where(quad, ext, -np.log(safe))
    db = np.where(quad, (z - 2.0 * delta) / delta**2, -1.0 / safe)
    ddb = np.where(quad, 1.0 / delta**2, 1.0 / safe**2)
    return b, db, ddb


def barrier_penalty(
    states: np.ndarray, weight: float, delta: float, bounds: ImageBounds
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relaxed log barrier ``weight * sum_i B(-c_i)``: value ``(M,)``, gradient, exact Hessian.

    ``delta`` (px) is the slack below which the log is replaced by a quadratic, so the term is
    finite and convex for infeasible states too.
    """
    if weight < 0.0 or delta <= 0.0:
        raise ValueError(f'barrier weight must be >= 0 and delta > 0, got {weight}, {delta}')
    c = constraints(np.atleast_2d(states), bounds)
    b, db, ddb = _relaxed_log(-c, delta)
    C = jacobian(bounds)
    value = weight * np.sum(b, axis=1)
    grad = -weight * db @ C
    hess = weight * np.einsum('mi,ij,ik->mjk', ddb, C, C)
    return value, grad, hess

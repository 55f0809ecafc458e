"""The classic IBVS law a ViSP user would put on this robot: the baseline of docs/benchmarks.md.

ViSP's Pioneer tutorial (``tutorial-simu-pioneer.cpp``, ``vpServo::EYEINHAND_L_cVe_eJe`` with
``vpServo::DESIRED``) servoes ``s = (x, log(Z / Z*))`` to ``s* = (x*, 0)`` with the proportional
law ``u = -lambda L^+ (s - s*)`` on the unicycle's two inputs ``u = (v, w)`` (docs/spec.md §2: ``v``
along the camera z axis, ``w`` about the camera y axis, camera at the rotation centre). From
eqs (6)-(8) with ``zc = Z = h / y``:

    d x / dt          = (x / Z) v - (1 + x^2) w
    d log(Z/Z*) / dt  = -v / Z + x w

so ``L = [[x/Z, -(1 + x^2)], [-1/Z, x]]``, evaluated at the desired features (ViSP's default
here) or at the current ones. Two features for two inputs: ``theta`` is not controlled, which is
the point of the comparison (the NMPC also reaches the target heading). The output is saturated
like ViSP's ``vpRobot::saturateVelocities`` (the whole vector scaled so every component is within
its bound, direction kept), then clamped to ``[u_min, u_max]``. No rclpy import.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.core.model import check_state

INTERACTIONS = ('desired', 'current')


@dataclass(frozen=True)
class ClassicIbvsConfig:
    """Gain, geometry, target and bounds of the proportional law (defaults: the paper's)."""

    gain: float = 0.6  # lambda (1/s)
    h: float = 1.0  # camera height above the feature plane (m)
    target: tuple[float, float, float] = paper_scenario.TARGET  # (x*, y*, theta*)
    u_min: tuple[float, float] = (-1.0, -1.0)
    u_max: tuple[float, float] = (1.0, 1.0)
    interaction: str = 'desired'  # L at s* (ViSP's tutorial) or at the current s

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain) and self.gain > 0.0):
            raise ValueError(f'gain = {self.gain!r} is invalid: allowed a finite number > 0')
        if not (math.isfinite(self.h) and self.h > 0.0):
            raise ValueError(f'h = {self.h!r} is invalid: allowed a finite number > 0')
        tgt = tuple(float(v) for v in self.target)
        if len(tgt) != 3 or not all(math.isfinite(v) for v in tgt) or not tgt[1] > 0.0:
            raise ValueError(
                f'target = {self.target!r} is invalid: allowed 3 finite numbers with y* > 0'
            )
        lo = tuple(float(v) for v in self.u_min)
        hi = tuple(float(v) for v in self.u_max)
        if len(lo) != 2 or len(hi) != 2 or not all(map(math.isfinite, lo + hi)):
            raise ValueError('u_min and u_max must be 2 finite numbers each')
        for i in range(2):
            if not lo[i] <= 0.0 <= hi[i]:
                raise ValueError(
                    f'u_min[{i}] = {lo[i]}, u_max[{i}] = {hi[i]}: need u_min <= 0 <= u_max '
                    '(the law saturates by scaling towards zero)'
                )
        if self.interaction not in INTERACTIONS:
            raise ValueError(
                f'interaction = {self.interaction!r} is invalid: allowed one of '
                + ', '.join(repr(c) for c in INTERACTIONS)
            )
        object.__setattr__(self, 'target', tgt)
        object.__setattr__(self, 'u_min', lo)
        object.__setattr__(self, 'u_max', hi)


@dataclass
class ClassicIbvsResult:
    """One control step: the input to apply and what it came from."""

    u: np.ndarray  # (2,) saturated (v, w), within [u_min, u_max], finite
    u_unclamped: np.ndarray  # (2,) the proportional law before saturation
    feature_error: np.ndarray  # (2,) s - s* = (x - x*, log(Z / Z*))
    solve_time_s: float
    success: bool
    message: str
    # what a plan would carry: a law has none (the policy and the loop read these as they
    # read an MpcResult's)
    inputs: np.ndarray | None = None
    cost: float = math.nan
    iterations: int = 0
    pixel_bound_excess: float = math.nan


def interaction_matrix(x: float, y: float, h: float) -> np.ndarray:
    """``L`` of ``s = (x, log Z)`` for the unicycle's ``(v, w)``, with ``Z = h / y``."""
    Z = h / y
    return np.array([[x / Z, -(1.0 + x * x)], [-1.0 / Z, x]])


def saturate(u: np.ndarray, u_min: ArrayLike, u_max: ArrayLike) -> np.ndarray:
    """Scale ``u`` towards 0 until every component is within its bound (ViSP's way)."""
    lo, hi = np.asarray(u_min, dtype=float), np.asarray(u_max, dtype=float)
    scale = 1.0
    for i in range(len(u)):
        bound = hi[i] if u[i] > 0.0 else lo[i]
        if u[i] != 0.0:
            if bound == 0.0:
                scale = 0.0
            else:
                scale = min(scale, bound / u[i])
    return np.clip(u * scale, lo, hi)


class ClassicIbvs:
    """``u = -lambda L^+ (s - s*)``, ``s = (x, log(Z/Z*))``, saturated (module docstring)."""

    def __init__(self, config: ClassicIbvsConfig | None = None) -> None:
        self._config = config or ClassicIbvsConfig()

    @property
    def config(self) -> ClassicIbvsConfig:
        return self._config

    def set_config(self, config: ClassicIbvsConfig) -> None:
        self._config = config

    def reset(self) -> None:
        """Nothing to forget: the law is static (kept so it can stand in for the MPC)."""

    def solve(self, state: ArrayLike, u_prev: ArrayLike | None = None) -> ClassicIbvsResult:
        """The input for paper state ``(x, y, theta)``; ValueError if ``y <= 0`` or not finite.
        ``u_prev`` (the base's velocity) is not used: the law has no model of the base."""
        t0 = time.perf_counter()
        cfg = self._config
        x, y, _ = check_state(state)
        xs, ys, _ = cfg.target
        err = np.array([x - xs, math.log(ys / y)])  # log(Z / Z*) with Z = h / y
        L = (
            interaction_matrix(xs, ys, cfg.h)
            if cfg.interaction == 'desired'
            else (interaction_matrix(x, y, cfg.h))
        )
        u_raw = -cfg.gain * (np.linalg.pinv(L) @ err)
        if not np.all(np.isfinite(u_raw)):
            zero = np.clip(np.zeros(2), cfg.u_min, cfg.u_max)
            return ClassicIbvsResult(
                zero, u_raw, err, time.perf_counter() - t0, False, 'non-finite control law: stopped'
            )
        u = saturate(u_raw, cfg.u_min, cfg.u_max)
        return ClassicIbvsResult(u, u_raw, err, time.perf_counter() - t0, True, 'ok')

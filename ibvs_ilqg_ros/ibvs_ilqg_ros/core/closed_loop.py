"""A closed-loop run without ROS: the exact unicycle observed through the camera, a controller.

Shared by ``scripts/evaluate_controller.py`` and ``scripts/reproduce_paper.py``.
The plant is the world of ``ibvs_ilqg_ros.common.geometry`` (exact arcs, not the Euler model
eq 9 the controller predicts with); the measurement is the feature's pixel (eq 1) with optional
Gaussian noise and the heading with optional noise; the controller node's feature filter
(``feature_filter.FeatureFilter``) and goal hysteresis (``supervisor.GoalLatch``) sit between
them, as in the node. Every step is recorded (:class:`StepRecord`). No rclpy import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ibvs_ilqg_ros.common.conventions import pixel_to_normalized, wrap_angle
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.feature_filter import FEATURE, FeatureFilter
from ibvs_ilqg_ros.core.supervisor import GoalLatch, GoalTolerance
from ibvs_ilqg_ros.core.visibility import ImageBounds, in_view, pixel_distance, pixels

PAPER_START = (0.5, 0.1, 0.0)
PAPER_TARGET = (0.0, 0.35, math.pi / 4)


class Controller(Protocol):
    """What the loop needs of a controller: ``MpcController`` has it."""

    def solve(self, state: np.ndarray) -> Any:  # result with .u (2,), optional .success, ...
        ...

    def reset(self) -> None: ...


def heading_error_deg(state: np.ndarray, target: np.ndarray) -> float:
    """|theta - theta*| in degrees, wrapped."""
    return abs(math.degrees(wrap_angle(float(state[2]) - float(target[2]))))


@dataclass(frozen=True)
class LoopConfig:
    """One closed-loop run; defaults: the paper's scenario, its camera, T = 0.15 s, 60 s."""

    T: float = 0.15
    h: float = 1.0
    target: tuple[float, float, float] = PAPER_TARGET
    bounds: ImageBounds = field(default_factory=ImageBounds)
    time_limit_s: float = 60.0
    pixel_noise_px: float = 0.0  # sigma of the Gaussian noise on each measured pixel coordinate
    theta_noise_deg: float = 0.0  # sigma of the noise on the measured heading
    filter_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    filter_predict: bool = True
    goal: GoalTolerance | None = None  # stop / resume hysteresis; None: always solve
    success_px: float = 1.0
    success_deg: float = 0.3
    settle_steps: int = 10  # success needs this many consecutive steps inside the tolerance
    extra_steps: int = 0  # steps to keep running after settling (to measure the jitter)
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ('T', 'h', 'time_limit_s'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'LoopConfig.{name} must be > 0, got {getattr(self, name)}')
        for name in ('pixel_noise_px', 'theta_noise_deg', 'success_px', 'success_deg'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'LoopConfig.{name} must be >= 0, got {getattr(self, name)}')
        if self.settle_steps < 1 or self.extra_steps < 0:
            raise ValueError('LoopConfig.settle_steps must be >= 1 and extra_steps >= 0')


@dataclass
class StepRecord:
    """One control step: the true state, what the controller saw, what it did."""

    k: int
    state: np.ndarray  # true paper state before the step
    measured: np.ndarray  # noisy measurement
    estimate: np.ndarray  # filtered state given to the controller
    u: np.ndarray  # applied input (clamped, zero when holding or after a failed solve)
    in_view: bool  # true feature inside the image (no margin)
    error_px: float  # true pixel error
    error_deg: float  # true heading error
    holding: bool  # goal hysteresis: at goal, no solve
    solve_ms: float  # 0 when no solve
    solved: bool  # a solve ran and succeeded
    iterations: int
    cost: float
    pixel_bound_excess: float  # the plan's largest pixel-bound excess (px), nan when unknown


@dataclass
class RunResult:
    """A whole run; ``success`` = settled inside the tolerance in time and in view throughout."""

    records: list[StepRecord]
    success: bool
    settled_step: int | None  # first step of the final stretch inside the tolerance
    lost: bool  # the feature went behind the camera or above the horizon: run stopped
    final_state: np.ndarray
    final_error_px: float
    final_error_deg: float
    in_view_all: bool
    in_view_fraction: float
    failed_solves: int
    wall_s: float

    @property
    def solve_ms(self) -> np.ndarray:
        return np.array([r.solve_ms for r in self.records if r.solve_ms > 0.0])

    @property
    def max_abs_u(self) -> np.ndarray:
        u = np.array([r.u for r in self.records]) if self.records else np.zeros((1, 2))
        return np.max(np.abs(u), axis=0)

    def states(self) -> np.ndarray:
        return np.array([r.state for r in self.records] + [self.final_state])


def measure(state: np.ndarray, cfg: LoopConfig, rng: np.random.Generator) -> np.ndarray:
    """The measurement: pixel (eq 1) plus noise back to normalised, heading plus noise."""
    z = np.array(state, dtype=float)
    if cfg.pixel_noise_px > 0.0:
        px, py = pixels(state, cfg.bounds) + rng.normal(0.0, cfg.pixel_noise_px, 2)
        z[0], z[1] = pixel_to_normalized(px, py, cfg.bounds.K)
    if cfg.theta_noise_deg > 0.0:
        z[2] += math.radians(rng.normal(0.0, cfg.theta_noise_deg))
    return z


def run(
    controller: Controller,
    start: tuple[float, float, float] | np.ndarray,
    cfg: LoopConfig = LoopConfig(),
    u_bounds: tuple[tuple[float, float], tuple[float, float]] = ((-1.0, -1.0), (1.0, 1.0)),
    progress: Callable[[int, StepRecord], None] | None = None,
) -> RunResult:
    """Run from ``start`` (paper state) until settled (+ ``extra_steps``), lost, or the time limit.

    A failed solve (``success`` False or a non-finite ``u``) applies zero and resets the warm
    start: the safe action of the node.
    """
    target = np.asarray(cfg.target, dtype=float)
    lo, hi = np.asarray(u_bounds[0], dtype=float), np.asarray(u_bounds[1], dtype=float)
    rng = np.random.default_rng(cfg.seed)
    pose = pose_from_paper_state(np.asarray(start, dtype=float), FEATURE, cfg.h)
    state = np.asarray(paper_state(pose, FEATURE, cfg.h), dtype=float)
    filt = FeatureFilter(cfg.filter_gain, cfg.T, cfg.h, cfg.filter_predict)
    latch = GoalLatch(cfg.goal) if cfg.goal is not None else None
    controller.reset()
    records: list[StepRecord] = []
    n_steps = int(round(cfg.time_limit_s / cfg.T))
    inside_run = 0
    settled: int | None = None
    failed = 0
    lost = False
    u_prev: np.ndarray | None = None
    t0 = time.perf_counter()
    for k in range(n_steps):
        z = measure(state, cfg, rng)
        est = filt.update(z, u_prev)
        epx, edeg = pixel_distance(state, target, cfg.bounds), heading_error_deg(state, target)
        holding = False
        if latch is not None:
            holding = latch.update(
                pixel_distance(est, target, cfg.bounds), heading_error_deg(est, target)
            )
        solve_ms, solved, iters, cost, viol = 0.0, False, 0, math.nan, math.nan
        u = np.zeros(2)
        if not holding:
            try:
                res = controller.solve(est)
                ok = bool(getattr(res, 'success', True))
                u_res = np.asarray(res.u, dtype=float)
                solve_ms = 1e3 * float(getattr(res, 'solve_time_s', 0.0))
                iters = int(getattr(res, 'iterations', 0))
                cost = float(getattr(res, 'cost', math.nan))
                viol = float(getattr(res, 'pixel_bound_excess', math.nan))
            except ValueError:  # a state the model refuses (y <= 0 estimate)
                ok, u_res = False, np.zeros(2)
            if ok and u_res.shape == (2,) and np.all(np.isfinite(u_res)):
                u, solved = np.clip(u_res, lo, hi), True
            else:
                failed += 1
                controller.reset()
        rec = StepRecord(
            k,
            state.copy(),
            z,
            est,
            u,
            in_view(state, cfg.bounds),
            epx,
            edeg,
            holding,
            solve_ms,
            solved,
            iters,
            cost,
            viol,
        )
        records.append(rec)
        if progress is not None:
            progress(k, rec)
        inside = epx < cfg.success_px and edeg < cfg.success_deg
        inside_run = inside_run + 1 if inside else 0
        if inside_run == cfg.settle_steps and settled is None:
            settled = k - cfg.settle_steps + 1
        if not inside:
            settled = None
        if settled is not None and k - settled + 1 >= cfg.settle_steps + cfg.extra_steps:
            break
        pose = integrate_unicycle(pose, float(u[0]), float(u[1]), cfg.T)
        nxt = paper_state(pose, FEATURE, cfg.h)
        u_prev = u
        if nxt is None or not nxt[1] > 0.0:
            lost = True
            break
        state = np.asarray(nxt, dtype=float)
    views = [r.in_view for r in records]
    in_view_all = all(views) and not lost
    final_px = pixel_distance(state, target, cfg.bounds)
    final_deg = heading_error_deg(state, target)
    return RunResult(
        records=records,
        success=bool(settled is not None and in_view_all),
        settled_step=settled,
        lost=lost,
        final_state=state,
        final_error_px=final_px,
        final_error_deg=final_deg,
        in_view_all=in_view_all,
        in_view_fraction=float(np.mean(views)) if views else 0.0,
        failed_solves=failed,
        wall_s=time.perf_counter() - t0,
    )


def pixel_jitter(result: RunResult, bounds: ImageBounds, last: int) -> tuple[float, float]:
    """Peak-to-peak (px, deg) of the true feature pixel and heading over the last ``last`` steps."""
    recs = result.records[-last:]
    if not recs:
        return math.nan, math.nan
    states = np.array([r.state for r in recs])
    p = pixels(states, bounds)
    return float(np.max(np.ptp(p, axis=0))), float(np.degrees(np.ptp(states[:, 2])))

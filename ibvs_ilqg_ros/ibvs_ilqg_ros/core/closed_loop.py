"""A closed-loop run without ROS: the exact unicycle observed through the camera, a controller.

Shared by ``scripts/evaluate_controller.py`` and ``scripts/reproduce_paper.py``.
The plant is the world of ``ibvs_ilqg_ros.common.geometry`` (exact arcs, not the Euler model
eq 9 the controller predicts with), with the base's delay and acceleration limits
(``actuation.Actuation``); the measurement is the feature's pixel (eq 1, the plant's camera) with
optional Gaussian noise, read with the controller's camera (which may differ: a calibration
error), and the heading with optional noise. The controller is the deployed policy
(``policy.ControlPolicy``), the very step the node runs. Every step is recorded
(:class:`StepRecord`). No rclpy import.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ibvs_ilqg_ros.common import frame_loss, paper_scenario
from ibvs_ilqg_ros.common.conventions import pixel_to_normalized, wrap_angle
from ibvs_ilqg_ros.common.geometry import paper_state, pitched_from_level, pose_from_paper_state
from ibvs_ilqg_ros.core.actuation import Actuation
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.feature_filter import FEATURE
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.policy import (
    AT_GOAL,
    DIVERGED,
    FALLBACK_PLAN,
    FALLBACK_ZERO,
    ControlPolicy,
    PolicySettings,
)
from ibvs_ilqg_ros.core.rate_plan import RateMpc
from ibvs_ilqg_ros.core.supervisor import GoalTolerance
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixel_distance, pixels

PAPER_START = paper_scenario.START  # common/paper_scenario.py
PAPER_TARGET = paper_scenario.TARGET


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
    # effects of the plant (the controller is told of them through its ControllerConfig)
    delay_steps: int = 0  # each command acts this many periods late
    latency_s: float = 0.0  # s between the image and its command
    a_max: float = 0.0  # m/s^2, acceleration limits of the base (0: unlimited)
    alpha_max: float = 0.0  # rad/s^2
    success_px: float = 1.0
    success_deg: float = 0.3
    settle_steps: int = 10  # success needs this many consecutive steps inside the tolerance
    extra_steps: int = 0  # steps to keep running after settling (to measure the jitter)
    seed: int = 0
    # effects the controller is not told of: the base executes these times the commanded
    # (v, w) (a wheel radius or wheel base off); the camera drops frames (no image that
    # period, the policy steps without a measurement); the period jitters; the camera is
    # pitched down and its principal point is off (the controller assumes neither)
    linear_gain: float = 1.0
    angular_gain: float = 1.0
    drop_rate: float = 0.0  # probability that a frame is missing
    # a missing frame's command is sent this share of T after the frame's time (the node's
    # frame_late: it waits that long before stepping without it)
    frame_late: float = 0.5
    drop_burst: int = 0  # K > 0: K consecutive frames missing once, from a drawn step
    period_jitter_s: float = 0.0  # each period T + uniform(-A, A) s
    camera_pitch_deg: float = 0.0  # the true camera pitched down by this (deg)
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # true (cx, cy) - told (cx, cy)

    def __post_init__(self) -> None:
        for name in ('T', 'h', 'time_limit_s'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'LoopConfig.{name} must be > 0, got {getattr(self, name)}')
        names = ('pixel_noise_px', 'theta_noise_deg', 'success_px', 'success_deg', 'latency_s')
        for name in (*names, 'a_max', 'alpha_max', 'linear_gain', 'angular_gain'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'LoopConfig.{name} must be >= 0, got {getattr(self, name)}')
        if self.settle_steps < 1 or self.extra_steps < 0 or self.delay_steps < 0:
            raise ValueError(
                'LoopConfig.settle_steps must be >= 1, extra_steps and delay_steps >= 0'
            )
        if not 0.0 <= self.drop_rate < 1.0 or self.drop_burst < 0:
            raise ValueError('LoopConfig.drop_rate must be in [0, 1), drop_burst >= 0')
        if not 0.0 <= self.period_jitter_s < self.T:
            raise ValueError('LoopConfig.period_jitter_s must be in [0, T)')
        if not abs(self.camera_pitch_deg) < 45.0:
            raise ValueError('LoopConfig.camera_pitch_deg must be within (-45, 45) deg')


def camera_pixels(state: np.ndarray, cfg: LoopConfig) -> tuple[float, float] | None:
    """The true camera's pixel of the feature at paper state ``state`` (eq 1 with the camera
    pitched down by ``camera_pitch_deg`` about its x axis and its principal point moved by
    ``principal_offset_px``); None when the feature is behind that camera."""
    b = cfg.bounds
    x, y = float(state[0]), float(state[1])
    if cfg.camera_pitch_deg == 0.0:
        xn, yn = x, y
    else:  # the level camera's ray (x, y, 1), seen from axes pitched down
        px, py = pitched_from_level(x, y, math.radians(cfg.camera_pitch_deg))
        if not (math.isfinite(px) and math.isfinite(py)):
            return None  # behind the pitched camera
        xn, yn = float(px), float(py)
    dx, dy = cfg.principal_offset_px
    return b.cx + dx + b.fx * xn, b.cy + dy + b.fy * yn


def camera_sees(state: np.ndarray, cfg: LoopConfig) -> bool:
    """The feature in front of the true camera and inside its image (no margin)."""
    p = camera_pixels(state, cfg) if state[1] > 0.0 else None
    b = cfg.bounds
    return p is not None and 0.0 <= p[0] <= b.width and 0.0 <= p[1] <= b.height


def frame_drops(cfg: LoopConfig, n_steps: int) -> np.ndarray:
    """Which frames are missing (bool per step), drawn from their own stream of ``seed`` so
    the noise of a run with and without drops is the same: each with ``drop_rate``, and with
    ``drop_burst`` K, K in a row from a step drawn in 5..60 (the manoeuvre). The draws are
    sim_node's for the same seed (``common/frame_loss.py``)."""
    drops = frame_loss.frame_draws(cfg.seed, n_steps) < cfg.drop_rate
    drops[0] = False  # the first image starts the approach
    if cfg.drop_burst > 0:
        k0 = frame_loss.burst_first_step(cfg.seed, n_steps)
        drops[k0 : k0 + cfg.drop_burst] = True
    return drops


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
    status: str = ''  # what the policy did (policy.CONTROL, AT_GOAL, ...)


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
    start_depth: float = math.nan  # true feature depth at the start (m)
    max_depth: float = math.nan  # largest true feature depth of the run (m; inf when lost)
    diverged: bool = False  # the policy's divergence guard stopped the robot

    @property
    def runaway(self) -> bool:
        """The depth ever exceeded the larger of twice its start and its start plus 5 m."""
        return self.max_depth > max(2.0 * self.start_depth, self.start_depth + 5.0)

    @property
    def solve_ms(self) -> np.ndarray:
        return np.array([r.solve_ms for r in self.records if r.solve_ms > 0.0])

    @property
    def max_abs_u(self) -> np.ndarray:
        u = np.array([r.u for r in self.records]) if self.records else np.zeros((1, 2))
        return np.max(np.abs(u), axis=0)

    def states(self) -> np.ndarray:
        return np.array([r.state for r in self.records] + [self.final_state])


def measure(
    state: np.ndarray, cfg: LoopConfig, rng: np.random.Generator, K: np.ndarray | None = None
) -> np.ndarray:
    """The measurement: the true pixel (eq 1, the plant's camera) plus noise, back to
    normalised coordinates with the controller's camera ``K`` (default: the plant's), and the
    heading plus noise."""
    z = np.array(state, dtype=float)
    K = cfg.bounds.K if K is None else K
    seen = camera_pixels(state, cfg)
    px, py = seen if seen is not None else pixels(state, cfg.bounds)
    if cfg.pixel_noise_px > 0.0:
        px, py = np.array([px, py]) + rng.normal(0.0, cfg.pixel_noise_px, 2)
    z[0], z[1] = pixel_to_normalized(px, py, K)
    if cfg.theta_noise_deg > 0.0:
        z[2] += math.radians(rng.normal(0.0, cfg.theta_noise_deg))
    return z


def make_policy(
    controller: Controller | ControlPolicy,
    cfg: LoopConfig,
    u_bounds: tuple[tuple[float, float], tuple[float, float]],
) -> ControlPolicy:
    """The deployed policy around ``controller`` (a policy is used as it is).

    An MPC brings its own configuration; another law (the classic IBVS) gets the loop's
    sampling period, height, target and input bounds.
    """
    if isinstance(controller, ControlPolicy):
        return controller
    settings = PolicySettings(cfg.filter_gain, cfg.filter_predict, cfg.goal)
    if isinstance(controller, MpcController | RateMpc):
        config = controller.config
    else:  # a control law: the loop's period, height, target and bounds
        config = ControllerConfig(
            T=cfg.T, h=cfg.h, target=tuple(cfg.target), u_min=u_bounds[0], u_max=u_bounds[1]
        )
    return ControlPolicy(config, settings, controller)


def run(
    controller: Controller | ControlPolicy,
    start: tuple[float, float, float] | np.ndarray,
    cfg: LoopConfig = LoopConfig(),
    u_bounds: tuple[tuple[float, float], tuple[float, float]] = ((-1.0, -1.0), (1.0, 1.0)),
    progress: Callable[[int, StepRecord], None] | None = None,
) -> RunResult:
    """Run from ``start`` (paper state) until settled (+ ``extra_steps``), lost, diverged or
    the time limit.

    The controller is the deployed policy (``policy.ControlPolicy``, built around
    ``controller`` unless it is one): the same filter, goal latch, prediction and fallback as
    the node. The plant executes each command ``latency_s`` after its image plus
    ``delay_steps`` periods, under the acceleration limits (``actuation.Actuation``).
    """
    target = np.asarray(cfg.target, dtype=float)
    policy = make_policy(controller, cfg, u_bounds)
    policy.reset()
    ctrl_K = policy.config.image_bounds().K
    rng = np.random.default_rng(cfg.seed)
    pose = pose_from_paper_state(np.asarray(start, dtype=float), FEATURE, cfg.h)
    state = np.asarray(paper_state(pose, FEATURE, cfg.h), dtype=float)
    plant = Actuation(cfg.delay_steps * cfg.T, cfg.a_max, cfg.alpha_max)
    gains = np.array([cfg.linear_gain, cfg.angular_gain])
    target_px = np.asarray(pixels(target, cfg.bounds), dtype=float)
    jitter = np.random.default_rng([cfg.seed, 104729])
    applied = np.zeros(2)
    records: list[StepRecord] = []
    n_steps = int(round(cfg.time_limit_s / cfg.T))
    inside_run = 0
    settled: int | None = None
    failed = 0
    lost = False
    diverged = False
    start_depth = cfg.h / state[1]
    max_depth = start_depth
    drops = frame_drops(cfg, n_steps)
    t0 = time.perf_counter()
    stamp = 0.0
    for k in range(n_steps):
        z = measure(state, cfg, rng, ctrl_K)
        sent = stamp + cfg.latency_s
        if drops[k]:  # no image this period: the node finds the frame late and steps on its
            sent += cfg.frame_late * cfg.T  # estimate (controller_node's frame_late)
            out = policy.step(None, stamp, sent)
        else:
            out = policy.step(z, stamp, sent)
        plant.send(sent, gains * out.u)  # the base executes gain x command
        epx, edeg = image_error_px(state, target_px, cfg), heading_error_deg(state, target)
        res = out.result
        solved = out.solved
        failed += out.status in (FALLBACK_PLAN, FALLBACK_ZERO)
        rec = StepRecord(
            k,
            state.copy(),
            z,
            out.estimate if out.estimate is not None else z,
            out.u.copy(),
            camera_sees(state, cfg),
            epx,
            edeg,
            out.status == AT_GOAL,
            out.solve_ms if res is not None else 0.0,
            solved,
            res.iterations if res is not None else 0,
            float(res.cost) if res is not None else math.nan,
            float(res.pixel_bound_excess) if res is not None else math.nan,
            out.status,
        )
        records.append(rec)
        if progress is not None:
            progress(k, rec)
        if out.status == DIVERGED:
            diverged = True
            break
        inside = epx < cfg.success_px and edeg < cfg.success_deg
        inside_run = inside_run + 1 if inside else 0
        if inside_run == cfg.settle_steps and settled is None:
            settled = k - cfg.settle_steps + 1
        if not inside:
            settled = None
        if settled is not None and k - settled + 1 >= cfg.settle_steps + cfg.extra_steps:
            break
        period = cfg.T
        if cfg.period_jitter_s > 0.0:
            period += float(jitter.uniform(-cfg.period_jitter_s, cfg.period_jitter_s))
        pose, applied = plant.move(pose, applied, stamp, stamp + period, cfg.T)
        stamp += period
        plant.prune(stamp)
        nxt = paper_state(pose, FEATURE, cfg.h)
        if nxt is None or not nxt[1] > 0.0:
            lost = True
            break
        state = np.asarray(nxt, dtype=float)
        max_depth = max(max_depth, cfg.h / state[1])
    views = [r.in_view for r in records]
    in_view_all = all(views) and not lost
    final_px = image_error_px(state, target_px, cfg)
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
        start_depth=float(start_depth),
        max_depth=float(max_depth if not lost else math.inf),
        diverged=diverged,
    )


def image_error_px(state: np.ndarray, target_px: np.ndarray, cfg: LoopConfig) -> float:
    """Pixel distance of the feature in the true camera's image from the target pixel (the
    level camera's error with neither pitch nor principal point offset)."""
    if cfg.camera_pitch_deg == 0.0 and cfg.principal_offset_px == (0.0, 0.0):
        return pixel_distance(state, np.asarray(cfg.target, dtype=float), cfg.bounds)
    p = camera_pixels(state, cfg)
    return math.inf if p is None else float(np.hypot(p[0] - target_px[0], p[1] - target_px[1]))


def pixel_jitter(result: RunResult, bounds: ImageBounds, last: int) -> tuple[float, float]:
    """Peak-to-peak (px, deg) of the true feature pixel and heading over the last ``last`` steps."""
    recs = result.records[-last:]
    if not recs:
        return math.nan, math.nan
    states = np.array([r.state for r in recs])
    p = pixels(states, bounds)
    return float(np.max(np.ptp(p, axis=0))), float(np.degrees(np.ptp(states[:, 2])))

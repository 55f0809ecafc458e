"""The deployed control policy, written once: measurement and time in, command and report out.

``ControlPolicy.step`` is what ``nodes/controller_node.py`` runs for every feature and what
``closed_loop.run`` (and so ``scripts/evaluate_controller.py``) runs for every simulated image,
so the evaluation measures the controller the robot runs. One step:

1. a measurement already answered (same stamp) gets the same command again: one solve per
   measurement, so the answer never depends on how often it was asked (timer ticks, a
   republished image);
2. the feature filter (``feature_filter.FeatureFilter``) fuses the measurement with the
   previous estimate moved by the commands the base actually executed meanwhile
   (``actuation.Actuation``: the delay and the acceleration limits of the base);
3. a depth beyond the divergence bound stops the robot for good (``DIVERGED``: the caller
   reports it as an error) until :meth:`ControlPolicy.reset`;
4. the goal latch (``supervisor.GoalLatch``) holds the robot still inside the goal tolerance;
5. the plan starts where the robot will be when the new command acts: the estimate moved over
   the image's age and ``actuation_delay`` with the commands already sent;
6. the MPC solves; its first input is limited to what the base can reach in one period;
7. a failed solve, or a plan whose feature leaves the image (not only the margin), replays
   the previous plan (``supervisor.PlanFallback``) while it lasts, else zero (a plan that
   leaves the image is applied only when there is no other).

Why replay and not zero on a failed solve: the previous plan kept the feature in the image and
respected the base's limits over its whole horizon, while a zero is an unplanned stop that a
base with acceleration limits cannot make at once and that, under lag, lets the feature drift.
The plan is indexed by measurement stamps, so the node and the ROS-free loop pick the same
input. No rclpy import.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Protocol

import numpy as np

from ibvs_ilqg_ros.common.conventions import wrap_angle
from ibvs_ilqg_ros.common.geometry import level_from_pitched, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.actuation import Actuation
from ibvs_ilqg_ros.core.base_estimate import BaseEstimate, BaseEstimateSettings, BaseEstimator
from ibvs_ilqg_ros.core.camera_pitch import PitchEstimate, PitchEstimator, PitchSettings
from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvsResult
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.feature_filter import FEATURE, FeatureFilter
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.planner import MpcResult, Shaping
from ibvs_ilqg_ros.core.rate_plan import RateMpc
from ibvs_ilqg_ros.core.supervisor import GoalLatch, GoalTolerance, PlanFallback, safe_command

Result = MpcResult | ClassicIbvsResult  # a controller's answer, read by attribute
# rad: the levelling pitch follows the identified one in steps of at least this
PITCH_STEP = math.radians(0.5)


def level_camera(config: ControllerConfig, pitch: float) -> dict[str, float]:
    """The intrinsics of a level camera whose image rows span what the camera pitched down by
    ``pitch`` (rad) sees between its margins: the planner's pixel bounds for levelled
    measurements. The rows map exactly at both margins (``y`` levelled depends on the row
    only); the columns take the narrower of the two ends, so the plan never counts on more."""
    if pitch == 0.0:
        return {}
    c, s = math.cos(pitch), math.sin(pitch)
    m, H = config.margin, config.height
    ya, yb = ((r - config.cy) / config.fy for r in (m, H - m))
    la, lb = (float(level_from_pitched(0.0, y, pitch)[1]) for y in (ya, yb))
    fy = (H - 2.0 * m) / (lb - la)
    return {'fy': fy, 'cy': m - fy * la, 'fx': config.fx * max(c - s * ya, c - s * yb)}


class StepStatus(StrEnum):
    """What a step did (``PolicyStep.status``); the value is what reports and JSON show."""

    CONTROL = 'control'  # solved, the plan's first input sent
    AT_GOAL = 'at goal'  # inside the goal tolerance: zero sent
    FALLBACK_PLAN = 'fallback: previous plan'  # solve failed: the previous plan's input sent
    FALLBACK_ZERO = 'fallback: zero'  # solve failed and no valid plan: zero sent
    BAD_MEASUREMENT = 'bad measurement'  # not finite or above the horizon: zero sent
    DIVERGED = 'diverged'  # the depth passed the divergence bound: stopped until reset
    DEAD_RECKONING = 'dead reckoning'  # no new measurement: planned from the estimate moved on
    NO_MEASUREMENT = 'no measurement: zero'  # none for longer than dead_reckoning_time: zero


CONTROL = StepStatus.CONTROL
AT_GOAL = StepStatus.AT_GOAL
FALLBACK_PLAN = StepStatus.FALLBACK_PLAN
FALLBACK_ZERO = StepStatus.FALLBACK_ZERO
BAD_MEASUREMENT = StepStatus.BAD_MEASUREMENT
DIVERGED = StepStatus.DIVERGED
DEAD_RECKONING = StepStatus.DEAD_RECKONING
NO_MEASUREMENT = StepStatus.NO_MEASUREMENT


def plans_rates(config: ControllerConfig) -> bool:
    """Whether a configuration plans on the rate model: acceleration limits in robust mode."""
    return config.mode == 'robust' and (config.a_max > 0.0 or config.alpha_max > 0.0)


def make_controller(config: ControllerConfig) -> Controller:
    """The MPC a configuration needs: with acceleration limits in robust mode, the rate model
    (``rate_plan.RateMpc``: the limits are constraints of the plan), else ``MpcController``."""
    return RateMpc(config) if plans_rates(config) else MpcController(config)


class Controller(Protocol):
    """What the policy needs of a controller: ``MpcController``, ``rate_plan.RateMpc`` and
    ``ClassicIbvs`` have it. ``u_prev``: the base's velocity when the new input acts."""

    def solve(self, state: np.ndarray, u_prev: np.ndarray | None = None) -> Result: ...

    def reset(self) -> None: ...


@dataclass(frozen=True)
class PolicySettings:
    """The policy's settings beyond the plan's (``ControllerConfig``)."""

    filter_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    filter_predict: bool = True
    goal: GoalTolerance | None = None  # None: never hold at the goal
    stop_at_goal: bool = True  # False: keep regulating inside the tolerance
    # the estimate stays within this of the measurement (px in the image, deg; 0: no bound)
    filter_track_px: float = 0.0
    filter_track_deg: float = 0.0
    # s: without a new measurement the policy plans from its estimate moved by the commands
    # sent for at most this long after the last measurement, then sends zero
    dead_reckoning_time: float = 1.0
    # identify the base's gains and delay online (base_estimate.py) and use them once confident
    identify_base: bool = True
    base: BaseEstimateSettings = BaseEstimateSettings()
    # identify the camera's pitch online too (camera_pitch.py; needs identify_base): the
    # measurements and the target are then taken as the level camera would see them
    identify_pitch: bool = True
    pitch: PitchSettings = PitchSettings()
    # a feature measured up to this far (normalised y) above y_min, the horizon included, is
    # taken at y_min, the plan's farthest depth: a camera pitched down sees a far feature at
    # or above its principal row, where the level model has no depth; approaching brings it
    # down, and once the pitch is identified it is levelled below y_min (0: refused as a bad
    # measurement, docs/spec.md §1; the node's default is 0.1, core/controller_params.py)
    horizon_band: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.horizon_band) and 0.0 <= self.horizon_band <= 1.0):
            raise ValueError(f'horizon_band = {self.horizon_band!r}: must be in [0, 1]')
        if not (math.isfinite(self.dead_reckoning_time) and self.dead_reckoning_time >= 0.0):
            raise ValueError(
                f'dead_reckoning_time = {self.dead_reckoning_time!r}: must be finite and >= 0 s'
            )


@dataclass
class PolicyStep:
    """One step's command and what led to it."""

    u: np.ndarray  # the command sent (clamped, finite)
    status: StepStatus
    stamp: float
    measured: np.ndarray | None  # measured state (theta within pi of theta*)
    estimate: np.ndarray | None  # filtered state at the image time
    plan_start: np.ndarray | None  # estimate moved to when the command acts (the plan's state 0)
    error: np.ndarray | None  # estimate - target
    error_px: float
    error_deg: float
    at_goal: bool
    result: Result | None = None  # the controller's answer when it solved
    solve_ms: float = 0.0
    failure: str | None = None
    repeated: bool = False  # the same measurement again: nothing solved, same command
    depth: float = math.nan  # estimated feature depth h / y (m)
    depth_bound: float = math.nan  # the plan's depth bound (m)
    base: BaseEstimate | None = None  # the base as identified (gains, delay, uncertainty)
    pitch: PitchEstimate | None = None  # the camera's pitch as identified

    @property
    def solved(self) -> bool:
        return self.status == CONTROL and not self.repeated


class ControlPolicy:
    """Filter, divergence guard, goal latch, delay prediction, MPC and fallback in one step."""

    def __init__(
        self,
        config: ControllerConfig,
        settings: PolicySettings | None = None,
        controller: Controller | None = None,
    ) -> None:
        self._built = controller is None  # the policy chose the MPC and may replace it
        self.controller = make_controller(config) if controller is None else controller
        # an MPC takes the depth bound and new configurations; another law (ClassicIbvs) not
        self._own_mpc = isinstance(self.controller, MpcController | RateMpc)
        self._configure(config, PolicySettings() if settings is None else settings)
        self.reset()

    # --- configuration ---
    def _configure(self, config: ControllerConfig, settings: PolicySettings) -> None:
        self.config, self.settings = config, settings
        px, deg = settings.filter_track_px, settings.filter_track_deg
        track = (px / abs(config.fx), px / abs(config.fy), math.radians(deg))
        self.filter = FeatureFilter(
            settings.filter_gain, config.T, config.h, settings.filter_predict, track
        )
        self.goal = GoalLatch(settings.goal) if settings.goal is not None else None
        self.actuation = Actuation(config.actuation_delay, config.a_max, config.alpha_max)
        self.base = None
        if settings.identify_base:
            self.base = BaseEstimator(
                settings.base, config.actuation_delay, config.T, config.h, config.fy,
                config.a_max, config.alpha_max,
            )  # fmt: skip
        self.pitch = None
        if settings.identify_base and settings.identify_pitch:
            self.pitch = PitchEstimator(settings.pitch, config.h, config.fy)
        self._pitch_used = 0.0  # rad: the pitch the measurements are levelled with
        self._target = np.asarray(config.target, dtype=float)
        self._u_min, self._u_max = np.array(config.u_min), np.array(config.u_max)
        self._plan_bounds = (self._u_min, self._u_max)  # in the base's executed units
        self._plan_key: tuple | None = None  # what the planner's configuration was made for

    def set_config(self, config: ControllerConfig, settings: PolicySettings | None = None) -> None:
        """New parameters: the filter and the command record start afresh, the warm start
        survives in the MPC when N is unchanged (``MpcController.set_config``)."""
        self._configure(config, self.settings if settings is None else settings)
        if self._built and isinstance(self.controller, RateMpc) != plans_rates(config):
            self.controller = make_controller(config)  # acceleration limits switched on or off
            self.controller.reset()
        elif self._own_mpc:
            self.controller.set_config(config)
        self.forget_estimate()
        self._applied = np.zeros(2)
        self._depth0 = None
        self.diverged = False

    def reset(self, keep_divergence: bool = False) -> None:
        """A new approach: forget the estimate, the plan, the commands (the base is taken to
        be at rest), the goal latch and, unless ``keep_divergence``, a divergence stop."""
        self.controller.reset()
        self.actuation.reset()
        if self.base is not None:
            self.base.reset()
        if self.pitch is not None:
            self.pitch.reset()
            self._level(0.0)
        if self.goal is not None:  # else the last approach's goal would hold the next one
            self.goal.reset()
        self.fallback = PlanFallback()
        self.forget_estimate()
        self._applied = np.zeros(2)  # velocity the base executes at _est_stamp (estimated)
        self._depth0: float | None = None  # depth at the approach's first measurement
        if not keep_divergence:
            self.diverged = False

    def forget_estimate(self) -> None:
        """Input went stale or bad: the next measurement starts the estimate afresh."""
        self.filter.reset()
        self._last: PolicyStep | None = None
        self._est_stamp: float | None = None
        self._measured_stamp: float | None = None  # stamp of the last measurement fused

    # --- geometry helpers ---
    def _move(self, state: np.ndarray, applied: np.ndarray, t0: float, t1: float):
        """The paper state and base velocity at ``t1`` under the commands sent (None: lost)."""
        h = self.config.h
        pose = pose_from_paper_state(state, FEATURE, h)
        pose, applied = self.actuation.move(pose, applied, t0, t1, self.config.T)
        s = paper_state(pose, FEATURE, h)
        if s is None or not (np.all(np.isfinite(s)) and s[1] > 0.0):
            return None, applied
        return s, applied

    def depth_bound(self) -> float:
        """The plan's largest feature depth (m): the larger of ``depth_ratio`` times and
        ``depth_slack`` beyond the approach's start depth (never below the target's), at most
        ``max_depth`` when that is set (0: no absolute cap); infinite with both at 0."""
        c = self.config
        target_depth = c.h / self._target[1]
        start = target_depth if self._depth0 is None else max(self._depth0, target_depth)
        bound = math.inf
        if c.depth_slack > 0.0 or c.depth_ratio > 0.0:
            bound = max(start + c.depth_slack, start * max(c.depth_ratio, 1.0))
        if c.max_depth > 0.0:
            bound = min(bound, max(c.max_depth, target_depth + 1e-3))
        return bound

    def divergence_depth(self) -> float:
        """Depth (m) beyond which the run counts as diverged and the robot stops: half the
        plan bound's allowance beyond the start again (a plan that kept its bound never gets
        there)."""
        c = self.config
        target_depth = c.h / self._target[1]
        start = target_depth if self._depth0 is None else max(self._depth0, target_depth)
        bound = self.depth_bound()
        return bound + 0.5 * (bound - start) if math.isfinite(bound) else math.inf

    def _errors(self, est: np.ndarray) -> tuple[np.ndarray, float, float]:
        e = est - self._target
        e[2] = wrap_angle(float(e[2]))
        c = self.config
        e_px = math.hypot(c.fx * e[0], c.fy * e[1])  # eq (1) is affine: dpx = fx dx
        return e, e_px, math.degrees(abs(e[2]))

    # --- the step ---
    def base_estimate(self) -> BaseEstimate | None:
        """The base as identified so far (None: identification off)."""
        return None if self.base is None else self.base.estimate()

    def pitch_estimate(self) -> PitchEstimate | None:
        """The camera's pitch as identified so far (None: identification off)."""
        return None if self.pitch is None else self.pitch.estimate()

    def diagnostics(self) -> dict[str, str]:
        """Key-value pairs of the identified base and camera pitch for a diagnostic status."""
        est, pitch = self.base_estimate(), self.pitch_estimate()
        out = {} if est is None else est.diagnostics()
        return out if pitch is None else {**out, **pitch.diagnostics()}

    def _level(self, pitch: float) -> None:
        """Take measurements and the target as a level camera sees them, the camera being
        pitched down by ``pitch`` (rad): the target is the pixel the camera itself should see."""
        self._pitch_used = float(pitch)
        tx, ty = level_from_pitched(self.config.target[0], self.config.target[1], pitch)
        self._target = np.array([float(tx), float(ty), self.config.target[2]])
        self.filter.reset()  # its estimate was levelled with the previous pitch

    def _levelled(self, z: np.ndarray) -> np.ndarray:
        if self._pitch_used == 0.0 or z.shape != (3,):
            return z.copy()  # the caller edits it (horizon_band), the pitch estimator not
        x, y = level_from_pitched(z[0], z[1], self._pitch_used)
        return np.array([float(x), float(y), z[2]])

    def _prepared(self, raw: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """The measurement levelled, at the farthest depth the plan knows when it is in the
        horizon band (``far``), its heading within pi of the target's; None when impossible."""
        z = self._levelled(raw)
        far = False
        y_min, band = self.config.y_min, self.settings.horizon_band
        if z.shape == (3,) and band > 0.0 and y_min - band < z[1] < y_min:
            z[1], far = y_min, True  # beyond the farthest depth the plan knows: at it
        if z.shape != (3,) or not (np.all(np.isfinite(z)) and z[1] > 0.0):
            return None, far
        z[2] = self._target[2] + wrap_angle(float(z[2]) - self._target[2])
        return z, far

    def _refuse(self, raw: np.ndarray, stamp: float, now: float) -> PolicyStep:
        """An impossible measurement: zero, and the next one starts the estimate afresh."""
        self.forget_estimate()
        z = self._levelled(raw)
        return self._finish(
            PolicyStep(
                np.zeros(2), BAD_MEASUREMENT, stamp, None, None, None, None,
                math.nan, math.nan, False,
                failure=f'measurement {z.tolist()}: needs 3 finite numbers with y > 0',
            ),
            now,
        )  # fmt: skip

    def _identify_pitch(self, raw: np.ndarray) -> PitchEstimate | None:
        """Feed the pitch estimator the camera's own measurement and the base's travel; a new
        pitch is taken (for this measurement on) once it moved by PITCH_STEP."""
        if self.pitch is None or self.base is None:
            return None
        est = self.pitch.update(float(raw[0]), float(raw[1]), float(raw[2]), self.base.travel)
        if abs(est.used - self._pitch_used) >= PITCH_STEP or est.used == 0.0 != self._pitch_used:
            self._level(est.used)
        return est

    def _identify(self, z: np.ndarray, stamp: float) -> BaseEstimate | None:
        """Feed the estimator the measurement; the prediction takes what it is confident of."""
        if self.base is None:
            return None
        self.base.update(stamp, z)
        est = self.base.estimate()
        self.actuation.gains = np.array([est.linear_used, est.angular_used])
        if abs(est.delay_used - self.actuation.delay) > 1e-12:
            self.actuation.set_delay(est.delay_used)
        return est

    def _no_identify(self, stamp: float, theta: float) -> BaseEstimate | None:
        """A measurement whose depth is unknown (taken at y_min): no evidence of the motion."""
        if self.base is None:
            return None
        self.base.break_interval(stamp, theta)
        return self.base.estimate()

    def step(self, z: np.ndarray | None, stamp: float, now: float | None = None) -> PolicyStep:
        """The command for measurement ``z = (x, y, theta)`` of the image taken at ``stamp``.

        ``now`` (s, same clock) is when the command is sent; the image's age ``now - stamp``
        and ``actuation_delay`` are predicted over. Default: ``now = stamp``. ``z = None``: no
        new measurement (a missing frame): the plan from the estimate moved to ``stamp`` by
        the commands sent, for ``dead_reckoning_time`` after the last measurement, then zero.
        """
        stamp = float(stamp)
        now = stamp if now is None else max(float(now), stamp)
        last = self._last
        # the same stamp again is answered as before, unless a measurement comes for a stamp
        # that was only dead-reckoned (a frame that came after the node stepped without it)
        if last is not None and stamp == last.stamp and (z is None or last.measured is not None):
            out = PolicyStep(**{**last.__dict__, 'repeated': True, 'solve_ms': 0.0})
            return out
        if z is None:
            return self._dead_reckon(stamp, now)
        raw = np.array(z, dtype=float)
        z, far = self._prepared(raw)
        if z is None:
            return self._refuse(raw, stamp, now)
        base = self._identify(z, stamp) if not far else self._no_identify(stamp, z[2])
        levelled_with = self._pitch_used
        pitch = self._identify_pitch(raw)
        if self._pitch_used != levelled_with:  # this measurement too, as the plan now sees
            if self.base is not None:
                self.base.relevelled(stamp, float(raw[2]))
            z, _ = self._prepared(raw)  # the base has read this step already
            if z is None:
                return self._refuse(raw, stamp, now)
        est = self._estimate(z, stamp)
        self._measured_stamp = stamp
        return self._control(est, stamp, now, z, base, measured=True, pitch=pitch)

    def _dead_reckon(self, stamp: float, now: float) -> PolicyStep:
        """A step without a measurement: the estimate moved by the commands sent, planned
        from as from a measurement, while the last measurement is recent enough."""
        prior, last = self.filter.estimate, self._est_stamp
        measured = self._measured_stamp
        base = self.base_estimate()
        age = math.inf if measured is None else stamp - measured
        if prior is None or last is None or not age <= self.settings.dead_reckoning_time:
            fail = 'no measurement' + (f' for {age:.2f} s' if math.isfinite(age) else '')
            step = PolicyStep(np.zeros(2), NO_MEASUREMENT, stamp, None, None, None, None,
                              math.nan, math.nan, False, failure=fail, base=base)  # fmt: skip
            return self._finish(step, now)
        est = prior.copy()
        if stamp > last:
            moved, self._applied = self._move(prior, self._applied, last, stamp)
            if moved is None:
                self.forget_estimate()
                fail = 'no measurement and the feature predicted lost'
                step = PolicyStep(np.zeros(2), NO_MEASUREMENT, stamp, None, None, None, None,
                                  math.nan, math.nan, False, failure=fail, base=base)  # fmt: skip
                return self._finish(step, now)
            est = moved
            est[2] = prior[2] + wrap_angle(float(moved[2]) - float(prior[2]))
            self.filter.estimate = est.copy()
            self._est_stamp = stamp
            self.actuation.prune(stamp)
        return self._control(est, stamp, now, None, base, measured=False)

    def _control(
        self,
        est: np.ndarray,
        stamp: float,
        now: float,
        z: np.ndarray | None,
        base: BaseEstimate | None,
        measured: bool,
        pitch: PitchEstimate | None = None,
    ) -> PolicyStep:
        """Divergence guard, goal latch, prediction, MPC and fallback from the estimate."""
        e, e_px, e_deg = self._errors(est)
        depth = self.config.h / est[1]
        if self._depth0 is None:
            self._depth0 = depth
        report = dict(measured=z, estimate=est, error=e, error_px=e_px, error_deg=e_deg)
        pitch = self.pitch_estimate() if pitch is None else pitch
        report.update(depth=depth, depth_bound=self.depth_bound(), base=base, pitch=pitch)
        if self.diverged or depth > self.divergence_depth():
            self.diverged = True
            fail = f'feature depth {depth:.1f} m beyond {self.divergence_depth():.1f} m: stopped'
            step = PolicyStep(np.zeros(2), DIVERGED, stamp, plan_start=None, at_goal=False,
                              failure=fail, **report)  # fmt: skip
            return self._finish(step, now)
        if self.goal is None:
            at_goal = False
        elif measured:
            at_goal = self.goal.update(e_px, e_deg)
        else:  # no new evidence: the latch keeps its state
            at_goal = self.goal.at_goal
        if at_goal and self.settings.stop_at_goal:
            step = PolicyStep(np.zeros(2), AT_GOAL, stamp, plan_start=None, at_goal=True, **report)
            return self._finish(step, now)
        start, applied = self._plan_start(est, stamp, now)
        self._sync_plan()
        self._shape_plan(start)
        t0 = time.perf_counter()
        result, failure = None, None
        try:
            result = self.controller.solve(start, applied)
            failure = None if result.success else f'solve failed: {result.message}'
        except Exception as exc:  # the core refuses a state or breaks: the fallback path
            failure = f'solve raised {type(exc).__name__}: {exc}'
        solve_ms = 1e3 * (time.perf_counter() - t0)
        u = safe_command(result.u, *self._plan_bounds) if failure is None else None
        if failure is None and u is None:
            failure = f'solve returned a non-finite input {result.u}'
        if u is None:
            u = self.fallback.next_input(stamp, *self._plan_bounds)
            status = FALLBACK_PLAN if u is not None else FALLBACK_ZERO
            u = np.zeros(2) if u is None else u
        else:
            status = CONTROL
            inputs, excess = result.inputs, result.pixel_bound_excess
            if (
                excess > self.config.margin
            ):  # (nan: no pixel bounds, as in paper mode)  # the plan itself leaves the image
                replay = self.fallback.next_input(stamp, *self._plan_bounds)
                if replay is not None:  # the previous plan kept it inside: keep to that one
                    status, u = FALLBACK_PLAN, replay
                    failure = f'plan leaves the image by {excess - self.config.margin:.1f} px'
            elif inputs is not None:
                self.fallback.store(inputs, stamp, self.config.T)
        u = self._command(self._reachable(u, applied))
        if not measured and status == CONTROL:
            status = DEAD_RECKONING
        step = PolicyStep(u, status, stamp, plan_start=start, at_goal=at_goal, result=result,
                          solve_ms=solve_ms, failure=failure, **report)  # fmt: skip
        return self._finish(step, now)

    def _estimate(self, z: np.ndarray, stamp: float) -> np.ndarray:
        """The filtered state at ``stamp``: the previous estimate moved by what the base did."""
        prior, last = self.filter.estimate, self._est_stamp
        if prior is not None and last is not None:
            if stamp > last:
                moved, self._applied = self._move(prior, self._applied, last, stamp)
                prior = moved if self.settings.filter_predict else prior
            elif stamp < last:
                prior = None  # out of order: the prediction would be a guess
            # (stamp == last: the estimate was dead-reckoned to this stamp already)
        est = self.filter.fuse(z, prior)
        if not (np.all(np.isfinite(est)) and est[1] > 0.0):  # never hand the solver less
            self.filter.reset()
            est = self.filter.fuse(z, None)
        est[2] = z[2] + wrap_angle(float(est[2]) - float(z[2]))
        self._est_stamp = stamp
        self.actuation.prune(stamp)
        return est

    def _plan_start(self, est: np.ndarray, stamp: float, now: float):
        """The estimate moved to when the new command acts (``now + actuation_delay``)."""
        t_act = now + self.actuation.delay  # the identified delay once confident
        if t_act <= stamp:
            return est, self._applied
        moved, applied = self._move(est, self._applied, stamp, t_act)
        if moved is None:
            return est, applied
        moved[2] = est[2] + wrap_angle(float(moved[2]) - float(est[2]))
        return moved, applied

    def heading_weight(self, state: np.ndarray) -> float:
        """The share of the heading weight in effect at ``state`` (robust mode): 1 within
        ``heading_fade`` times the target's depth, ``(heading_fade Z* / Z)^2`` beyond (0: always 1;
        paper mode: always 1).

        Turning the heading by ``d`` while the feature stays in view means driving about
        ``Z d`` around it: far away the heading is cheapest fixed later, close. A full weight
        there makes a far start reverse and turn on the spot of its horizon (a stall)."""
        fade = self.config.heading_fade
        if fade <= 0.0 or self.config.mode != 'robust' or not state[1] > 0.0:
            return 1.0
        ratio = fade * float(state[1]) / self._target[1]  # fade Z* / Z, with Z = h / y
        return round(min(1.0, ratio * ratio), 2) or 0.01

    def _shape_plan(self, start: np.ndarray) -> None:
        """The plan's depth bound as the MPC's y_min (a linear state constraint y >= h / Z),
        and its heading weight (:meth:`heading_weight`), set on the live problem."""
        if not self._own_mpc:
            return
        c, bound = self.config, self.depth_bound()
        y_min = max(c.y_min, c.h / bound) if math.isfinite(bound) else c.y_min
        self.controller.shape(Shaping(y_min, self.heading_weight(start)))

    def _sync_plan(self) -> None:
        """The plan in the base's executed velocities: its input bounds are the command bounds
        times the identified gains (to 1 %), so a base that drives at 0.85 x is planned at
        0.85 x its top speed, not commanded beyond the bound and clipped; the planner takes a
        new configuration only when that changes (``Planner.set_config`` keeps the warm start)."""
        g = np.round(self.actuation.gains, 2)
        key = (*g.tolist(), self._pitch_used)
        if key == self._plan_key:
            return
        self._plan_key = key
        lo, hi = self._u_min * g, self._u_max * g
        self._plan_bounds = (lo, hi)
        if self._own_mpc:
            c, target = self.config, tuple(float(v) for v in self._target)
            camera = level_camera(c, self._pitch_used)
            self.controller.set_config(
                replace(c, u_min=tuple(lo), u_max=tuple(hi), target=target, **camera)
            )

    def _reachable(self, u: np.ndarray, applied: np.ndarray) -> np.ndarray:
        """``u`` limited to what the base reaches in one period from ``applied``."""
        c = self.config
        out = np.array(u, dtype=float)
        for i, lim in enumerate((c.a_max, c.alpha_max)):
            if lim > 0.0:
                out[i] = min(max(out[i], applied[i] - lim * c.T), applied[i] + lim * c.T)
        return np.clip(out, *self._plan_bounds)

    def _command(self, u: np.ndarray) -> np.ndarray:
        """The command that makes the base execute the planned velocity ``u``: divided by the
        identified gains, within the bounds."""
        g = self.actuation.gains
        if np.all(g == 1.0):
            return u
        return np.clip(np.asarray(u, dtype=float) / g, self._u_min, self._u_max)

    def _finish(self, step: PolicyStep, now: float) -> PolicyStep:
        self.actuation.send(now, step.u)
        if self.base is not None:
            self.base.record(now, step.u)
        self._last = step
        return step

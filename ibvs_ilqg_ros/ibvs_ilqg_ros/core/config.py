"""The controller's configuration: every parameter of docs/spec.md §2-6 with its documented default.

One frozen dataclass, validated on construction, so a bad value is refused where it is made
(``ValueError`` naming the field and the allowed range) and a running solver never sees it.
The defaults are the paper's values (section 4 of the paper) and the choices of docs/spec.md:
``T = 0.15 s`` (docs/spec.md §6: shorter periods leave no path to the target within N T seconds).
No rclpy import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from ibvs_ilqg_ros.core.visibility import ImageBounds

COSTS = ('lorentzian', 'quadratic')
# Longest horizon: a robust step at N = 100 still fits T = 0.15 s on 2 cores (docs/benchmarks.md).
N_MAX = 100
CONSTRAINTS = ('box', 'dual')
MODES = ('paper', 'robust')


@dataclass(frozen=True)
class ControllerConfig:
    """Parameters of the iLQG-NMPC (docs/spec.md §2-6); see docs/controller.md for each choice."""

    N: int = 20  # prediction steps
    T: float = 0.15  # sampling period (s), docs/spec.md §6 choice
    h: float = 1.0  # camera height above the feature plane (m)
    cost: str = 'lorentzian'  # or 'quadratic' (eq 10)
    W1: tuple[float, float, float] = (1.0, 3.0, 0.5)  # diagonal of W1 (Lorentzian)
    Rw: tuple[float, float] = (0.05, 0.05)  # diagonal of Rw (both costs)
    W2: float = 0.01  # weight of the stage log term
    r: float = 0.001  # offset inside the log
    WN: float = 2.0  # weight of the terminal log term
    Qw: tuple[float, float, float] = (2.0, 2.0, 2.0)  # quadratic cost, diagonal
    Pw: tuple[float, float, float] = (1.0, 1.0, 1.0)  # quadratic terminal, diagonal
    constraints: str = 'box'  # 'box' (projected Newton) or 'dual' (the paper's eqs 11-15)
    L1: int = 2  # dual: iLQG iterations per dual update
    L2: int = 5  # dual: dual updates per control step
    dual_rate: float = 0.1  # 'a' of the dual update (docs/spec.md §5 choice)
    u_min: tuple[float, float] = (-1.0, -1.0)  # (v, w) lower bounds (m/s, rad/s)
    u_max: tuple[float, float] = (1.0, 1.0)  # (v, w) upper bounds
    target: tuple[float, float, float] = (0.0, 0.35, math.pi / 4)  # (x*, y*, theta*)
    # Solver settings (docs/spec.md §4: what the paper leaves out).
    max_iterations: int = 100  # box: iLQG iterations per control step (upper bound: converged
    # warm steps stop after 1-2; a cold start needs ~16, docs/controller.md)
    tol_cost: float = 1e-9  # stop when the relative cost reduction falls below this
    tol_grad: float = 1e-6  # stop when max |k| / (1 + max |u|) falls below this
    mu_init: float = 0.0  # Levenberg-Marquardt regularisation of Q_uu at a cold start
    mu_min: float = 1e-6  # below this mu is set to 0 (Tassa's schedule)
    mu_max: float = 1e10  # above this the solve fails
    mu_factor: float = 1.6  # growth factor of the regularisation step
    line_search_factor: float = 0.5  # step shrink factor of the backtracking line search
    line_search_steps: int = 10  # number of trial steps (1, f, f^2, ...)
    accept_ratio: float = 0.1  # accept a step when actual / expected reduction exceeds this
    second_order: bool = (
        True  # iLQG with the model's second derivatives (docs/spec.md §4); False: iLQR
    )
    warm_start: bool = True  # start from the previous solution shifted by one step
    # Robust mode (docs/robust_mode.md): 'robust' keeps the feature in the image (pixel bounds as
    # state constraints, augmented Lagrangian) and retries from a second initial guess.
    mode: str = 'paper'  # 'paper' | 'robust'; ControllerConfig.for_mode gives each preset
    # The camera and pixel bounds; defaults: the paper's camera, one source (ImageBounds).
    fx: float = ImageBounds.fx  # intrinsics of eq (1) (px); the node takes them from CameraInfo
    fy: float = ImageBounds.fy
    cx: float = ImageBounds.cx
    cy: float = ImageBounds.cy
    width: float = ImageBounds.width  # image size (px)
    height: float = ImageBounds.height
    # robust: px kept between the feature and the border; wider than ImageBounds' 10 px: the
    # plan's Euler model (eq 9) errs by up to ~10 px per fast step near the border
    margin: float = 25.0
    # robust: the margin grows by this share of the plan's pixel distance from the current
    # feature (visibility.tube_offsets): calibration error scales with the sweep
    margin_growth: float = 0.1
    y_min: float = ImageBounds.y_min  # robust: smallest normalised y (depth at most h / y_min)
    al_mu: float = 0.1  # robust: augmented-Lagrangian penalty at the first outer iteration
    al_phi: float = 10.0  # robust: penalty growth per outer iteration
    al_iterations: int = 150  # robust: outer (multiplier) iterations per control step (a cap)
    al_tol_px: float = 0.5  # robust: excess (px) below which the exact projection takes over
    al_inner_iterations: int = 10  # robust: iLQG iterations of each outer iteration after the 1st
    second_guess: bool = False  # robust: also solve from the IBVS law's rollout on a stall
    stall_px: float = 5.0  # robust: a plan ending this far from the target (px) has stalled
    guess_iterations: int = 10  # robust: iLQG iterations per inner solve of the second guess
    step_iterations: int = 0  # robust: cap on all iLQG iterations of one control step (0: none)
    step_time_budget: float = 0.0  # robust: wall-time budget of one control step (s, 0: none)
    feasibility_tol_px: float = 1e-6  # robust: a plan beyond the pixel bounds by more is infeasible
    stall_progress: float = 0.0  # robust: a stalled plan removes less than this pixel-error share
    # (0: it ends no closer to the target's pixel than the feature is now)
    # What the base does (policy.py, actuation.py; docs/robust_mode.md).
    actuation_delay: float = 0.0  # s from sending a command to its effect, besides image age
    a_max: float = 0.0  # m/s^2, the base's linear acceleration limit (0: unlimited)
    alpha_max: float = 0.0  # rad/s^2, the base's angular acceleration limit (0: unlimited)
    depth_slack: float = 3.0  # m: the plan keeps the feature's depth within the larger of the
    depth_ratio: float = 1.5  # approach's start depth plus depth_slack and times depth_ratio
    # (a tighter y_min); half that allowance again stops the robot (diverged, policy.py)
    max_depth: float = 0.0  # m: absolute cap on the plan's depth (0: none but depth_slack)
    # robust: the heading weight fades beyond heading_fade times the target's depth (policy.py;
    # 0: off)
    heading_fade: float = 2.0
    # robust: a heading error past 180 deg stays on the branch of the previous solve up to this
    # many degrees beyond 180 (mpc.heading_branch; 0: always wrapped to [-180, 180))
    heading_hysteresis_deg: float = 30.0

    def __post_init__(self) -> None:
        _check_int(self, 'N', 1, N_MAX)
        _check_float(self, 'T', 0.0, math.inf, open_low=True)
        _check_float(self, 'h', 0.0, math.inf, open_low=True)
        _check_choice(self, 'cost', COSTS)
        _check_choice(self, 'constraints', CONSTRAINTS)
        _check_vector(self, 'W1', 3, 0.0, open_low=False)  # positive semidefinite
        _check_vector(self, 'Rw', 2, 0.0, open_low=True)  # positive definite: Q_uu needs it
        _check_float(self, 'W2', 0.0, math.inf)
        _check_float(self, 'r', 0.0, math.inf, open_low=True)
        _check_float(self, 'WN', 0.0, math.inf)
        _check_vector(self, 'Qw', 3, 0.0, open_low=False)
        _check_vector(self, 'Pw', 3, 0.0, open_low=False)
        _check_int(self, 'L1', 1, 1000)
        _check_int(self, 'L2', 1, 1000)
        _check_float(self, 'dual_rate', 0.0, math.inf, open_low=True)
        _check_vector(self, 'u_min', 2, -math.inf, open_low=True)
        _check_vector(self, 'u_max', 2, -math.inf, open_low=True)
        for i, (lo, hi) in enumerate(zip(self.u_min, self.u_max, strict=True)):
            if lo > hi:
                raise ValueError(
                    f'u_min[{i}] = {lo} exceeds u_max[{i}] = {hi}: need u_min <= u_max'
                )
        _check_vector(self, 'target', 3, -math.inf, open_low=True)
        if not self.target[1] > 0.0:
            raise ValueError(
                f'target[1] (y*) = {self.target[1]} must be > 0 (feature below the horizon)'
            )
        _check_int(self, 'max_iterations', 1, 100_000)
        _check_float(self, 'tol_cost', 0.0, math.inf)
        _check_float(self, 'tol_grad', 0.0, math.inf)
        _check_float(self, 'mu_init', 0.0, math.inf)
        _check_float(self, 'mu_min', 0.0, math.inf, open_low=True)
        _check_float(self, 'mu_max', self.mu_min, math.inf, open_low=True)
        if self.mu_init > self.mu_max:
            raise ValueError(f'mu_init = {self.mu_init} must be <= mu_max = {self.mu_max}')
        _check_float(self, 'mu_factor', 1.0, math.inf, open_low=True)
        _check_float(self, 'line_search_factor', 0.0, 1.0, open_low=True, open_high=True)
        _check_int(self, 'line_search_steps', 1, 100)
        _check_float(self, 'accept_ratio', 0.0, 1.0, open_high=True)
        for name in ('second_order', 'warm_start'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name} must be a bool, got {getattr(self, name)!r}')
        _check_robust(self)

    @classmethod
    def for_mode(cls, mode: str, /, **changes: object) -> ControllerConfig:
        """The preset of a mode, with ``changes`` on top.

        ``paper``: the paper's cost, weights and dual scheme (docs/spec.md §3-6), no visibility.
        ``robust``: box inputs, pixel bounds, terminal weight and second guess as measured in
        docs/robust_mode.md.
        """
        if mode not in MODES:
            raise _value_error('mode', mode, 'one of ' + ', '.join(repr(m) for m in MODES))
        preset = dict(MODE_PRESETS[mode])
        preset.update(changes)
        return cls(**preset)

    def image_bounds(self) -> ImageBounds:
        """The pixel bounds of the visibility constraints (visibility.py)."""
        return ImageBounds(
            self.fx, self.fy, self.cx, self.cy, self.width, self.height, self.margin, self.y_min
        )

    def replace(self, **changes: object) -> ControllerConfig:
        """A validated copy with some fields changed (unknown names raise ValueError)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValueError(f'unknown ControllerConfig field(s): {", ".join(unknown)}')
        return replace(self, **changes)


# The mode presets (measurements: docs/robust_mode.md). Each preset writes the same fields, so a
# mode switch leaves nothing of the other mode behind: paper's are the paper's values (the
# field defaults above) with its dual scheme; robust's are box inputs, a heavy terminal weight
# and the second guess. controller_node declares these fields with the preset of its ``mode``.
_DEFAULTS = {f.name: f.default for f in fields(ControllerConfig)}
PRESET_FIELDS = (
    'constraints',
    'WN',
    'max_iterations',
    'second_guess',
    'step_iterations',
    'step_time_budget',
)
MODE_PRESETS: dict[str, dict[str, object]] = {
    'paper': {
        'mode': 'paper',
        **{name: _DEFAULTS[name] for name in PRESET_FIELDS},
        'constraints': 'dual',
    },
    'robust': {
        'mode': 'robust',
        'constraints': 'box',
        'WN': 2000.0,
        'max_iterations': 30,
        'second_guess': True,
        'step_iterations': 1000,
        # no wall-time budget by default: it makes the result depend on the machine's load
        # (a robot sets one, e.g. 0.1 s)
        'step_time_budget': 0.0,
    },
}


def _value_error(name: str, value: object, allowed: str) -> ValueError:
    return ValueError(f'{name} = {value!r} is invalid: allowed {allowed}')


def _range_text(low: float, high: float, open_low: bool, open_high: bool) -> str:
    return f'{"(" if open_low else "["}{low}, {high}{")" if open_high else "]"}'


def _in_range(v: float, low: float, high: float, open_low: bool, open_high: bool) -> bool:
    above = v > low if open_low else v >= low
    below = v < high if open_high else v <= high
    return math.isfinite(v) and above and below


def _check_float(
    cfg: ControllerConfig,
    name: str,
    low: float,
    high: float,
    open_low: bool = False,
    open_high: bool = False,
) -> None:
    v = getattr(cfg, name)
    ok = isinstance(v, int | float) and not isinstance(v, bool)
    if not ok or not _in_range(float(v), low, high, open_low, open_high):
        raise _value_error(
            name, v, 'a finite number in ' + _range_text(low, high, open_low, open_high)
        )
    object.__setattr__(cfg, name, float(v))


def _check_int(cfg: ControllerConfig, name: str, low: int, high: int) -> None:
    v = getattr(cfg, name)
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        raise _value_error(name, v, f'an integer in [{low}, {high}]')


def _check_choice(cfg: ControllerConfig, name: str, choices: tuple[str, ...]) -> None:
    v = getattr(cfg, name)
    if v not in choices:
        raise _value_error(name, v, 'one of ' + ', '.join(repr(c) for c in choices))


def _check_vector(cfg: ControllerConfig, name: str, size: int, low: float, open_low: bool) -> None:
    v = getattr(cfg, name)
    allowed = (
        f'{size} finite numbers, each ' + ('>' if open_low else '>=') + f' {low}'
        if math.isfinite(low)
        else f'{size} finite numbers'
    )
    try:
        values = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise _value_error(name, v, allowed) from None
    if len(values) != size or any(isinstance(x, bool) for x in v):
        raise _value_error(name, v, allowed)
    for x in values:
        if not _in_range(x, low, math.inf, open_low, True):
            raise _value_error(name, v, allowed)
    object.__setattr__(cfg, name, values)


def _check_robust(cfg: ControllerConfig) -> None:
    """The fields of mode, camera, visibility and augmented-Lagrangian settings."""
    _check_choice(cfg, 'mode', MODES)
    for name in ('fx', 'fy', 'cx', 'cy'):
        _check_float(cfg, name, -math.inf, math.inf, open_low=True, open_high=True)
    for name in ('fx', 'fy'):
        if abs(getattr(cfg, name)) < 1e-9:
            raise _value_error(name, getattr(cfg, name), 'a non-zero focal length (px)')
    _check_float(cfg, 'width', 0.0, math.inf, open_low=True)
    _check_float(cfg, 'height', 0.0, math.inf, open_low=True)
    _check_float(cfg, 'margin', 0.0, 0.5 * min(cfg.width, cfg.height), open_high=True)
    _check_float(cfg, 'margin_growth', 0.0, 1.0)
    _check_float(cfg, 'y_min', 0.0, math.inf, open_low=True)
    _check_float(cfg, 'al_mu', 0.0, math.inf, open_low=True)
    _check_float(cfg, 'al_phi', 1.0, math.inf)
    _check_int(cfg, 'al_iterations', 1, 1000)
    _check_float(cfg, 'al_tol_px', 0.0, math.inf)
    if not isinstance(cfg.second_guess, bool):
        raise _value_error('second_guess', cfg.second_guess, 'a bool')
    _check_float(cfg, 'stall_px', 0.0, math.inf)
    _check_int(cfg, 'guess_iterations', 1, 100_000)
    _check_int(cfg, 'al_inner_iterations', 1, 100_000)
    _check_int(cfg, 'step_iterations', 0, 100_000)
    _check_float(cfg, 'step_time_budget', 0.0, 10.0)
    _check_float(cfg, 'feasibility_tol_px', 1e-12, 10.0)
    _check_float(cfg, 'stall_progress', 0.0, 1.0)
    _check_float(cfg, 'actuation_delay', 0.0, 10.0)
    _check_float(cfg, 'a_max', 0.0, math.inf)
    _check_float(cfg, 'alpha_max', 0.0, math.inf)
    _check_float(cfg, 'depth_slack', 0.0, math.inf)
    _check_float(cfg, 'depth_ratio', 0.0, math.inf)
    _check_float(cfg, 'max_depth', 0.0, math.inf)
    _check_float(cfg, 'heading_fade', 0.0, 100.0)
    _check_float(cfg, 'heading_hysteresis_deg', 0.0, 180.0)
    if cfg.mode == 'robust' and cfg.constraints != 'box':
        raise _value_error(
            'constraints',
            cfg.constraints,
            "'box' in mode 'robust' (the pixel bounds join box-constrained iLQG)",
        )

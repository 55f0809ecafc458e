"""The controller's configuration: every parameter of docs/spec.md §2-6 with its documented default.

One frozen dataclass, validated on construction, so a bad value is refused where it is made
(``ValueError`` naming the field and the allowed range) and a running solver never sees it.
The defaults are the paper's values (section 4 of the paper) and the choices of docs/spec.md:
``T = 0.15 s`` (docs/spec.md §6: shorter periods leave no path to the target within N T seconds).
No rclpy import.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.parameters import Param
from ibvs_ilqg_ros.core.visibility import ImageBounds

COSTS = ('lorentzian', 'quadratic')
# Longest horizon: a robust step at N = 100 still fits T = 0.15 s on 2 cores (docs/benchmarks.md).
N_MAX = 100
CONSTRAINTS = ('box', 'dual')
MODES = ('paper', 'robust')


def _p(
    default: Any,
    description: str,
    min: float | None = None,
    max: float | None = None,
    *,
    unit: str = '',
    choices: tuple[str, ...] | None = None,
    open_min: bool = False,
    open_max: bool = False,
    node: bool = True,
) -> Any:
    """A field with its parameter (``common/parameters.py``): default, range, unit, meaning.
    ``node=False``: not a node parameter (the camera comes from CameraInfo, the target from
    ``target_*``)."""
    param = Param('', description, min, max, choices, False, default, unit, open_min, open_max)
    return field(default=default, metadata={'param': param, 'node': node})


BIG = 1e6  # the upper end of weights and tolerances that have no natural one


@dataclass(frozen=True)
class ControllerConfig:
    """Parameters of the iLQG-NMPC (docs/spec.md §2-6); see docs/controller.md for each choice.

    Each field is the controller node's parameter of the same name (``core/controller_params.py``
    declares them), with its default, range, unit and description written here only."""

    N: int = _p(20, 'prediction steps (a robust step at N = 100 fits T on 2 cores)', 1, N_MAX)
    T: float = _p(
        0.15, 'sampling period (docs/spec.md §6 choice)', 0.0, 10.0, unit='s', open_min=True
    )
    h: float = _p(1.0, 'camera height above the feature plane', 0.0, 1e3, unit='m', open_min=True)
    cost: str = _p('lorentzian', 'stage and terminal cost (eq 10)', choices=COSTS)
    W1: tuple[float, float, float] = _p(
        (1.0, 3.0, 0.5), 'diagonal of W1 (Lorentzian cost)', 0.0, BIG
    )
    Rw: tuple[float, float] = _p(
        (0.05, 0.05), 'diagonal of Rw (both costs; > 0: Q_uu needs it)', 0.0, BIG, open_min=True
    )
    W2: float = _p(0.01, 'weight of the stage log term', 0.0, BIG)
    r: float = _p(0.001, 'offset inside the log', 0.0, BIG, open_min=True)
    WN: float = _p(2.0, 'weight of the terminal log term', 0.0, BIG)
    Qw: tuple[float, float, float] = _p((2.0, 2.0, 2.0), 'quadratic cost: diagonal of Qw', 0.0, BIG)
    Pw: tuple[float, float, float] = _p(
        (1.0, 1.0, 1.0), 'quadratic cost: terminal diagonal Pw', 0.0, BIG
    )
    constraints: str = _p(
        'box',
        "input constraints: 'box' (projected Newton) or 'dual' (the paper's eqs 11-15)",
        choices=CONSTRAINTS,
    )
    L1: int = _p(2, 'dual: iLQG iterations per dual update', 1, 1000)
    L2: int = _p(5, 'dual: dual updates per control step', 1, 1000)
    dual_rate: float = _p(
        0.1, "'a' of the dual update (docs/spec.md §5 choice)", 0.0, BIG, open_min=True
    )
    u_min: tuple[float, float] = _p(
        (-1.0, -1.0), 'lower bounds of (v, w): -(v_limit, w_limit) <= u_min <= 0', unit='m/s, rad/s'
    )
    u_max: tuple[float, float] = _p(
        (1.0, 1.0), 'upper bounds of (v, w): 0 <= u_max <= (v_limit, w_limit)', unit='m/s, rad/s'
    )
    target: tuple[float, float, float] = _p(paper_scenario.TARGET, '(x*, y*, theta*)', node=False)
    # Solver settings (docs/spec.md §4: what the paper leaves out).
    max_iterations: int = _p(
        100, 'iLQG iterations per control step (warm steps stop after 1-2)', 1, 100_000
    )
    tol_cost: float = _p(1e-9, 'stop on a relative cost reduction below this', 0.0, BIG)
    tol_grad: float = _p(1e-6, 'stop when max |k| / (1 + max |u|) falls below this', 0.0, BIG)
    mu_init: float = _p(0.0, 'Levenberg-Marquardt regularisation of Q_uu at a cold start', 0.0)
    mu_min: float = _p(
        1e-6, "regularisation below this is set to 0 (Tassa's schedule)", 0.0, open_min=True
    )
    mu_max: float = _p(1e10, 'regularisation above this fails the solve', 0.0, open_min=True)
    mu_factor: float = _p(1.6, 'growth factor of the regularisation step', 1.0, BIG, open_min=True)
    line_search_factor: float = _p(
        0.5, 'shrink factor of the backtracking line search', 0.0, 1.0, open_min=True, open_max=True
    )
    line_search_steps: int = _p(10, 'trial steps of the line search (1, f, f^2, ...)', 1, 100)
    accept_ratio: float = _p(
        0.1, 'accept a step when actual / expected reduction exceeds this', 0.0, 1.0, open_max=True
    )
    second_order: bool = _p(True, "iLQG with the model's second derivatives (false: iLQR)")
    warm_start: bool = _p(True, 'start each solve from the previous plan shifted by one step')
    # Robust mode (docs/robust_mode.md): 'robust' keeps the feature in the image (pixel bounds as
    # state constraints, augmented Lagrangian) and retries from a second initial guess.
    mode: str = _p(
        'paper',
        "paper: the paper's cost and dual scheme; robust: feature kept in "
        'view. Setting it writes its preset (core/config.py MODE_PRESETS) into '
        'constraints, WN, max_iterations, second_guess, step_iterations and '
        'step_time_budget (set them after it to differ)',
        choices=MODES,
    )
    # The camera and pixel bounds: the node takes them from CameraInfo (ImageBounds: the paper's).
    fx: float = _p(ImageBounds.fx, 'focal length of eq (1)', unit='px', node=False)
    fy: float = _p(ImageBounds.fy, 'focal length of eq (1)', unit='px', node=False)
    cx: float = _p(ImageBounds.cx, 'principal point', unit='px', node=False)
    cy: float = _p(ImageBounds.cy, 'principal point', unit='px', node=False)
    width: float = _p(ImageBounds.width, 'image width', 0.0, unit='px', open_min=True, node=False)
    height: float = _p(
        ImageBounds.height, 'image height', 0.0, unit='px', open_min=True, node=False
    )
    # wider than ImageBounds' 10 px: the plan's Euler model (eq 9) errs by up to ~10 px per fast
    # step near the border
    margin: float = _p(
        25.0, 'robust: kept between the feature and the image border', 0.0, 1e4, unit='px'
    )
    margin_growth: float = _p(
        0.1,
        "robust: the margin grows by this share of the plan's pixel "
        'distance from the current feature (calibration error scales '
        'with the sweep)',
        0.0,
        1.0,
    )
    feature_radius: float = _p(
        0.0,
        'robust: radius of the ground disc around the feature point kept inside the margins '
        "(a marker flat on the ground: its black square's half-diagonal; 0: a point)",
        0.0,
        2.0,
        unit='m',
    )
    y_min: float = _p(
        ImageBounds.y_min,
        'robust: smallest normalised y of a predicted state (depth at most h / y_min)',
        0.0,
        100.0,
        open_min=True,
    )
    al_mu: float = _p(
        0.1,
        'robust: augmented-Lagrangian penalty at the first outer iteration',
        0.0,
        BIG,
        open_min=True,
    )
    al_phi: float = _p(10.0, 'robust: penalty growth per outer iteration', 1.0, BIG)
    al_iterations: int = _p(
        150, 'robust: outer (multiplier) iterations per control step (a cap)', 1, 1000
    )
    al_tol_px: float = _p(
        0.5, 'robust: excess below which the exact projection takes over', 0.0, BIG, unit='px'
    )
    al_inner_iterations: int = _p(
        10, 'robust: iLQG iterations of each outer iteration after the first', 1, 100_000
    )
    second_guess: bool = _p(False, "robust: on a stall also solve from the IBVS law's rollout")
    stall_px: float = _p(
        5.0, 'robust: a plan ending this far from the target has stalled', 0.0, BIG, unit='px'
    )
    guess_iterations: int = _p(
        10, 'robust: iLQG iterations per inner solve of the second guess', 1, 100_000
    )
    step_iterations: int = _p(
        0, 'robust: cap on all iLQG iterations of one control step (0: none)', 0, 100_000
    )
    step_time_budget: float = _p(
        0.0, 'robust: wall-time budget of one control step (0: none)', 0.0, 10.0, unit='s'
    )
    feasibility_tol_px: float = _p(
        1e-6, 'robust: a plan beyond the pixel bounds by more is infeasible', 1e-12, 10.0, unit='px'
    )
    stall_progress: float = _p(
        0.0,
        'robust: a stalled plan removes less than this pixel-error '
        "share (0: it ends no closer to the target's pixel)",
        0.0,
        1.0,
    )
    # What the base does (policy.py, actuation.py; docs/robust_mode.md).
    actuation_delay: float = _p(
        0.0,
        'from sending cmd_vel to its effect on the base, besides the image age',
        0.0,
        10.0,
        unit='s',
    )
    a_max: float = _p(
        0.0, "the base's linear acceleration limit (0: unlimited)", 0.0, BIG, unit='m/s^2'
    )
    alpha_max: float = _p(
        0.0, "the base's angular acceleration limit (0: unlimited)", 0.0, BIG, unit='rad/s^2'
    )
    depth_slack: float = _p(
        3.0,
        "the plan keeps the feature's depth within the larger of the "
        "approach's start depth plus depth_slack and times depth_ratio; half "
        'that allowance again stops the robot (diverged)',
        0.0,
        BIG,
        unit='m',
    )
    depth_ratio: float = _p(1.5, 'see depth_slack (both 0: no depth bound)', 0.0, BIG)
    max_depth: float = _p(
        0.0, "absolute cap on the plan's feature depth (0: none)", 0.0, BIG, unit='m'
    )
    heading_fade: float = _p(
        2.0,
        'robust: beyond this many times the target depth the heading '
        'weight fades as (k Z* / Z)^2 (0: full weight everywhere)',
        0.0,
        100.0,
    )
    heading_hysteresis_deg: float = _p(
        30.0,
        'robust: a heading error past 180 deg keeps the '
        'branch of the previous solve up to this beyond 180 (0: '
        'always wrapped)',
        0.0,
        180.0,
        unit='deg',
    )

    def __post_init__(self) -> None:
        for name, param in CONFIG_PARAMS.items():
            object.__setattr__(self, name, param.check(getattr(self, name)))
        for i, (lo, hi) in enumerate(zip(self.u_min, self.u_max, strict=True)):
            if lo > hi:
                raise ValueError(
                    f'u_min[{i}] = {lo} exceeds u_max[{i}] = {hi}: need u_min <= u_max'
                )
        if not self.target[1] > 0.0:
            raise ValueError(
                f'target[1] (y*) = {self.target[1]} must be > 0 (feature below the horizon)'
            )
        if self.mu_max < self.mu_min:
            raise ValueError(f'mu_max = {self.mu_max} must be >= mu_min = {self.mu_min}')
        if self.mu_init > self.mu_max:
            raise ValueError(f'mu_init = {self.mu_init} must be <= mu_max = {self.mu_max}')
        for name in ('fx', 'fy'):
            if abs(getattr(self, name)) < 1e-9:
                raise _value_error(name, getattr(self, name), 'a non-zero focal length (px)')
        if self.margin >= 0.5 * min(self.width, self.height):
            raise _value_error('margin', self.margin, 'less than half the image size (px)')
        if self.mode == 'robust' and self.constraints != 'box':
            raise _value_error(
                'constraints',
                self.constraints,
                "'box' in mode 'robust' (the pixel bounds join box-constrained iLQG)",
            )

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
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.width,
            self.height,
            self.margin,
            self.y_min,
            self.feature_radius,
            self.h,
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


# Each field's parameter, named: the one table of the core's parameters.
CONFIG_PARAMS: dict[str, Param] = {
    f.name: replace(f.metadata['param'], name=f.name) for f in fields(ControllerConfig)
}
# the fields that are controller_node parameters (not the camera's, not the target)
NODE_FIELDS = tuple(f.name for f in fields(ControllerConfig) if f.metadata['node'])

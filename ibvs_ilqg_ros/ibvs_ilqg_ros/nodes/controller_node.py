"""controller_node: the iLQG-NMPC as a ROS 2 node.

Feature (pixels or normalised) + odometry heading -> paper state (docs/spec.md §7) ->
``policy.ControlPolicy.step`` (feature filter, goal latch, the plan's start predicted over the
image's age and ``actuation_delay``, ``MpcController`` or ``rate_plan.RateMpc``, fallback) ->
clamped ``cmd_vel``; the ROS-free loop (``closed_loop.run``) runs the same policy.
The solve runs on a worker thread that always takes the latest input, so a slow solve never
backs up the subscriptions, with any executor (a SingleThreadedExecutor in-process included).
What to do on stale input, at the goal or on a failed solve is decided
by :mod:`ibvs_ilqg_ros.core.supervisor`; the node only moves data between ROS and the core.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.text import plain
from ibvs_ilqg_ros.core import ibvs_kernels
from ibvs_ilqg_ros.core.config import (
    CONSTRAINTS,
    COSTS,
    MODE_PRESETS,
    MODES,
    PRESET_FIELDS,
    ControllerConfig,
)
from ibvs_ilqg_ros.core.feature_filter import FeatureFilter
from ibvs_ilqg_ros.core.input_checks import (
    camera_info_problem,
    feature_problem,
    input_bounds_problem,
    planar_odometry_problem,
    stamp_problem,
)
from ibvs_ilqg_ros.core.plan_path import plan_poses
from ibvs_ilqg_ros.core.policy import (
    AT_GOAL,
    BAD_MEASUREMENT,
    DIVERGED,
    FALLBACK_PLAN,
    FALLBACK_ZERO,
    ControlPolicy,
    PolicySettings,
)
from ibvs_ilqg_ros.core.supervisor import (
    STALE_FEATURE,
    WALL_STALE_FEATURE,
    GoalTolerance,
    HoldLatch,
    input_problem,
    safe_command,
    wall_input_problem,
)
from ibvs_ilqg_ros.node_support.log_throttle import WarnThrottle
from ibvs_ilqg_ros.node_support.node_main import diagnostic_array, run_executable
from ibvs_ilqg_ros.node_support.ros_params import (
    Param,
    Switch,
    declare,
    load_defaults,
    watch_parameters,
)

NODE_NAME = 'controller_node'
WARN_PERIOD_S = 2.0  # s, the throttle of each kind of warning (node_support/log_throttle.py)
BIG = 1e6

# Parameters named like a ControllerConfig field are passed to the core as they are (a new core
# field needs one line here and one in config/controller.yaml). ``mode`` is a switch: the fields
# of its preset (core/config.py MODE_PRESETS) are declared with the preset's values, and setting
# ``mode`` at run time writes the new preset into them; what the server shows is what runs.
CORE_PARAMS = [
    Param(
        'mode',
        "paper: the paper's cost and dual scheme; robust: feature kept in view. Setting it "
        'writes its preset into ' + ', '.join(PRESET_FIELDS) + ' (set them after it to differ)',
        choices=MODES,
    ),
    Param(
        'N', 'prediction steps (up to 100: a step fits T on 2 cores, docs/benchmarks.md)', 1, 100
    ),
    Param('T', 'sampling period (s)', 1e-4, 10.0),
    Param('h', 'camera height above the feature plane (m)', 1e-6, 1e3),
    Param('cost', 'stage and terminal cost (docs/spec.md §3)', choices=COSTS),
    Param('W1', 'diagonal of W1, Lorentzian cost, 3 values', 0.0, BIG),
    Param('Rw', 'diagonal of Rw, 2 values > 0', 1e-12, BIG),
    Param('W2', 'weight of the stage log term', 0.0, BIG),
    Param('r', 'offset inside the log', 1e-12, BIG),
    Param('WN', 'weight of the terminal log term', 0.0, BIG),
    Param('Qw', 'quadratic cost: diagonal of Qw, 3 values', 0.0, BIG),
    Param('Pw', 'quadratic cost: diagonal of Pw, 3 values', 0.0, BIG),
    Param('constraints', 'input constraint method (docs/spec.md §5)', choices=CONSTRAINTS),
    Param('L1', 'dual: iLQG iterations per dual update', 1, 1000),
    Param('L2', 'dual: dual updates per control step', 1, 1000),
    Param('dual_rate', "'a' of the dual update", 1e-12, BIG),
    Param(
        'u_min',
        'lower bounds of (v, w) (m/s, rad/s): -(v_limit, w_limit) <= u_min <= 0',
        -BIG,
        BIG,
    ),
    Param(
        'u_max',
        'upper bounds of (v, w) (m/s, rad/s): 0 <= u_max <= (v_limit, w_limit)',
        -BIG,
        BIG,
    ),
    Param('max_iterations', 'iLQG iterations per control step', 1, 100_000),
    Param('tol_cost', 'stop on a relative cost reduction below this', 0.0, BIG),
    Param('tol_grad', 'stop on a feedforward step below this', 0.0, BIG),
    Param('mu_init', 'LM regularisation at a cold start', 0.0, 1e300),
    Param('mu_min', 'LM regularisation floor', 1e-300, 1e300),
    Param('mu_max', 'LM regularisation ceiling: above it the solve fails', 1e-300, 1e300),
    Param('mu_factor', 'LM growth factor, > 1', 1.0 + 1e-12, BIG),
    Param('line_search_factor', 'line search shrink factor, in (0, 1)', 1e-12, 1.0 - 1e-12),
    Param('line_search_steps', 'line search trial steps', 1, 100),
    Param('accept_ratio', 'accept a step above this actual / expected reduction', 0.0, 1.0),
    Param('second_order', 'iLQG with the second derivatives of the model'),
    Param('warm_start', 'start from the previous plan shifted by one step'),
    Param('margin', 'robust: px kept between the feature and the image border', 0.0, 1e4),
    Param(
        'margin_growth',
        'robust: the margin grows by this share of the planned pixel distance from the '
        'current feature (model and calibration error scale with the sweep)',
        0.0,
        1.0,
    ),
    Param('y_min', 'robust: smallest normalised y of a predicted state', 1e-9, 100.0),
    Param('al_mu', 'robust: augmented-Lagrangian penalty at the first outer iteration', 1e-12, BIG),
    Param('al_phi', 'robust: penalty growth per outer iteration, >= 1', 1.0, BIG),
    Param('al_iterations', 'robust: outer (multiplier) iterations per control step', 1, 1000),
    Param('al_tol_px', 'robust: excess (px) below which the exact projection takes over', 0.0, BIG),
    Param(
        'al_inner_iterations',
        'robust: iLQG iterations of each outer iteration after the first',
        1,
        100_000,
    ),
    Param('second_guess', 'robust: on a stall also solve from the classic IBVS rollout'),
    Param('stall_px', 'robust: a plan ending this far from the target (px) has stalled', 0.0, BIG),
    Param(
        'guess_iterations',
        'robust: iLQG iterations per inner solve of the second guess',
        1,
        100_000,
    ),
    Param(
        'step_iterations',
        'robust: cap on all iLQG iterations of a control step (0: none)',
        0,
        100_000,
    ),
    Param('step_time_budget', 'robust: wall-time budget of a control step (s, 0: none)', 0.0, 10.0),
    Param(
        'feasibility_tol_px',
        'robust: a plan beyond the pixel bounds by more is infeasible (px)',
        1e-12,
        10.0,
    ),
    Param(
        'stall_progress',
        'robust: a stalled plan removes less than this pixel-error share',
        0.0,
        1.0,
    ),
    Param(
        'actuation_delay',
        'seconds from sending cmd_vel to its effect on the base, besides the image age',
        0.0,
        10.0,
    ),
    Param('a_max', "the base's linear acceleration limit (m/s^2), 0 = unlimited", 0.0, BIG),
    Param('alpha_max', "the base's angular acceleration limit (rad/s^2), 0 = unlimited", 0.0, BIG),
    Param(
        'depth_slack',
        "plan keeps the feature's depth within the approach's start depth plus this (m) "
        'or times depth_ratio, the larger; half that allowance again: diverged, stop',
        0.0,
        BIG,
    ),
    Param('depth_ratio', 'see depth_slack (both 0: no depth bound)', 0.0, BIG),
    Param('max_depth', "absolute cap on the plan's feature depth (m), 0 = none", 0.0, BIG),
    Param(
        'heading_fade',
        'robust: beyond this many times the target depth the heading weight fades as '
        '(k Z* / Z)^2 (0 = full weight everywhere)',
        0.0,
        100.0,
    ),
    Param(
        'heading_hysteresis_deg',
        'robust: a heading error past 180 deg keeps the branch of the previous solve up to '
        'this many degrees beyond 180 (0 = always wrapped)',
        0.0,
        180.0,
    ),
]
# this many control steps in a row longer than the period T make /diagnostics an ERROR
OVERRUNS_ERROR = 3
NODE_PARAMS = [
    Param('target_type', 'how the target is given', choices=('normalized', 'pixel')),
    Param('target_x', 'target normalised x* (target_type normalized)', -100.0, 100.0),
    Param('target_y', 'target normalised y* > 0 (target_type normalized)', 1e-9, 100.0),
    Param('target_px', 'target pixel column (target_type pixel)', -1e5, 1e5),
    Param('target_py', 'target pixel row (target_type pixel)', -1e5, 1e5),
    Param('target_theta', 'target heading theta* (rad, paper convention)', -math.pi, math.pi),
    Param('yaw0', 'odometry yaw of the paper theta = 0 (rad)', -math.pi, math.pi),
    Param('input', 'feature topic to use', choices=('pixels', 'normalized'), read_only=True),
    Param('trigger', 'when to solve', choices=('on_feature', 'timer'), read_only=True),
    Param('rate', 'solve rate with trigger timer (Hz)', 0.01, 1000.0, read_only=True),
    Param(
        'cmd_vel_stamped',
        'publish cmd_vel as TwistStamped (stamp: the answered image, frame base_link); '
        'false: Twist',
        read_only=True,
    ),
    Param('feature_timeout', 'feature age that counts as lost (s)', 1e-3, 3600.0),
    Param('odom_timeout', 'odometry age that counts as stale (s)', 1e-3, 3600.0),
    Param('sync_timeout', 'wait for the odometry and camera_info of a feature (s)', 0.0, 1.0),
    Param('stop_at_goal', 'hold still inside the goal tolerance'),
    Param('goal_tolerance_px', 'goal pixel error (px)', 0.0, 1e4),
    Param('goal_tolerance_deg', 'goal heading error (deg)', 0.0, 180.0),
    Param('resume_tolerance_px', 'pixel error that ends a goal hold (px)', 0.0, 1e4),
    Param('resume_tolerance_deg', 'heading error that ends a goal hold (deg)', 0.0, 180.0),
    Param('settle_tolerance_px', 'goal also reached after settle_steps inside this (px)', 0.0, 1e4),
    Param(
        'settle_tolerance_deg', 'goal also reached after settle_steps inside this (deg)', 0.0, 180.0
    ),
    Param(
        'settle_steps', 'steps inside the settle tolerance that reach the goal (0: off)', 0, 10_000
    ),
    Param('resume_steps', 'steps in a row beyond the resume tolerance that end a hold', 1, 10_000),
    Param('diagnostics_period', 'seconds between unchanged /diagnostics', 0.01, 60.0),
    Param(
        'filter_gain',
        'feature filter gain per (x, y, theta), 3 values in (0, 1]; 1 = raw measurement',
        1e-6,
        1.0,
    ),
    Param('filter_predict', 'feature filter predicts with the last cmd_vel along the exact arc'),
    Param(
        'filter_track_px',
        'feature filter: the estimate stays within this many px of the measured feature '
        '(0: no bound)',
        0.0,
        1e4,
    ),
    Param(
        'filter_track_deg',
        'feature filter: the estimate stays within this many deg of the measured heading '
        '(0: no bound)',
        0.0,
        360.0,
    ),
    Param(
        'v_limit',
        "the base's hardware limit |v| (m/s): u_min and u_max stay within it",
        1e-6,
        100.0,
        read_only=True,
    ),
    Param(
        'w_limit',
        "the base's hardware limit |w| (rad/s): u_min and u_max stay within it",
        1e-6,
        100.0,
        read_only=True,
    ),
    Param(
        'feature_tolerance_px',
        'px beyond the camera_info image a feature may lie; farther: refused, zero cmd_vel',
        0.0,
        1e4,
    ),
    Param(
        'stamp_tolerance',
        's between a feature or odometry stamp and the node clock; farther: refused',
        1e-3,
        1e6,
    ),
]
PARAMS = CORE_PARAMS + NODE_PARAMS
_SPECS = {p.name: p for p in PARAMS}
_CORE_FIELDS = {f.name for f in fields(ControllerConfig)}
# the mode switch: each mode's preset, less the mode itself, as parameter values
MODE_SWITCH = Switch(
    'mode',
    {m: {k: v for k, v in p.items() if k != 'mode'} for m, p in MODE_PRESETS.items()},
)


def _plain(v: Any) -> Any:
    return tuple(v) if not isinstance(v, (str, bool, int, float)) else v


def build_config(
    values: dict[str, Any],
    camera: PinholeCamera | None = None,
) -> ControllerConfig:
    """ControllerConfig from parameter values and CameraInfo; ValueError names the bad field.

    The values are used as they are (the mode's preset is already in them: MODE_SWITCH). The
    camera (from CameraInfo) gives the intrinsics and image size; a pixel target needs it, and
    before CameraInfo arrives the normalised target stands in (the node does not solve without
    a camera anyway).
    """
    changes = {name: _plain(v) for name, v in values.items() if name in _CORE_FIELDS}
    if camera is not None:
        changes.update(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy)
        if camera.size is not None:
            changes.update(width=float(camera.width), height=float(camera.height))
    x, y = values['target_x'], values['target_y']
    if values['target_type'] == 'pixel' and camera is not None:
        x, y = camera.normalize(values['target_px'], values['target_py'])
    changes['target'] = (float(x), float(y), float(values['target_theta']))
    try:
        return ControllerConfig(**changes)
    except ValueError as exc:
        if values['target_type'] == 'pixel' and 'target' in str(exc):
            raise ValueError(
                f'target pixel ({values["target_px"]}, {values["target_py"]}) gives {exc}'
            ) from None
        raise


def parameter_values(
    defaults: dict[str, Any], overrides: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The values the node declares: the config file's, the preset of the mode in effect, then
    ``overrides`` (as ``-p`` or a params file give them)."""
    overrides = overrides or {}
    mode = overrides.get('mode', defaults['mode'])
    return {**defaults, **MODE_SWITCH.presets[mode], **overrides}


def feature_filter(values: dict[str, Any], config: ControllerConfig) -> FeatureFilter:
    """The node's feature filter from parameter values; ValueError on a bad gain."""
    gain = tuple(float(g) for g in values['filter_gain'])
    if len(gain) != 3:
        raise ValueError(f'filter_gain = {plain(gain)}: must be 3 numbers in (0, 1]')
    return FeatureFilter(gain, config.T, config.h, bool(values['filter_predict']))


def policy_settings(values: dict[str, Any]) -> PolicySettings:
    """The control policy's settings from parameter values; ValueError on a bad set."""
    gain = tuple(float(g) for g in values['filter_gain'])
    if len(gain) != 3 or not all(0.0 < g <= 1.0 for g in gain):
        raise ValueError(f'filter_gain = {list(gain)}: must be 3 numbers in (0, 1]')
    return PolicySettings(
        filter_gain=gain,  # type: ignore[arg-type]
        filter_predict=bool(values['filter_predict']),
        filter_track_px=float(values['filter_track_px']),
        filter_track_deg=float(values['filter_track_deg']),
        goal=goal_tolerance(values),
        stop_at_goal=bool(values['stop_at_goal']),
    )


def goal_tolerance(values: dict[str, Any]) -> GoalTolerance:
    """The goal test's tolerances from parameter values; ValueError on an inconsistent set."""
    return GoalTolerance(
        values['goal_tolerance_px'],
        values['goal_tolerance_deg'],
        values['resume_tolerance_px'],
        values['resume_tolerance_deg'],
        values['settle_tolerance_px'],
        values['settle_tolerance_deg'],
        values['settle_steps'],
        values['resume_steps'],
    )


def check_input_bounds(values: dict[str, Any]) -> None:
    """ValueError with the reason when u_min / u_max could not stop the robot or exceed the
    base's hardware limits (v_limit, w_limit)."""
    problem = input_bounds_problem(
        values['u_min'], values['u_max'], (values['v_limit'], values['w_limit'])
    )
    if problem is not None:
        raise ValueError(problem)


@dataclass(frozen=True)
class _Feature:
    stamp: Time
    arrival: float
    a: float  # px or normalised x, as received
    b: float
    wall: float = 0.0  # time.monotonic() at arrival: timeouts also run on wall time


@dataclass(frozen=True)
class _Odom:
    stamp: Time
    arrival: float
    x: float
    y: float
    yaw: float
    frame: str  # the odometry's frame, odom by convention: the predicted path is drawn in it
    wall: float = 0.0  # time.monotonic() at arrival


class ControllerNode(Node):
    """Subscribes feature, camera_info and odom; publishes cmd_vel, the plan, error, diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        # the compiled solver passes load (compile, the first time after an install) before
        # the node joins the graph: whoever waits for the node to appear (run_demo, a launch
        # file's event) then finds its subscriptions there at once, and no first control
        # step pays for the compilation
        took = ibvs_kernels.warm_up()
        super().__init__(NODE_NAME, **kwargs)
        if took > 1.0:
            self.get_logger().info(f'compiled the solver passes in {took:.1f} s (cached now)')
        defaults = load_defaults('ibvs_ilqg_ros', 'controller.yaml', NODE_NAME)
        declare(self, PARAMS, defaults, MODE_SWITCH)
        self._values = {p.name: self.get_parameter(p.name).value for p in PARAMS}
        check_input_bounds(self._values)
        config = build_config(self._values)
        self._policy = ControlPolicy(config, policy_settings(self._values))
        self._hold = HoldLatch()
        self._lock = threading.Condition()
        self._feature: _Feature | None = None
        self._odom: _Odom | None = None
        self._camera: PinholeCamera | None = None  # intrinsics and image size (CameraInfo)
        self._warnings = WarnThrottle(lambda: self.get_logger(), WARN_PERIOD_S)
        self._config_dirty = False  # parameters or K changed: rebuild the config before solving
        self._config_error: str | None = None
        self._want_solve = False
        self._want_check = False
        # set by destroy_node under _pub_lock: the worker ends and nothing is published after
        self._stopped = threading.Event()
        self._pub_lock = threading.Lock()
        self._diag_last = (-math.inf, None)
        self.sync_misses = 0  # features answered without the odometry of their step
        # features replaced by a newer one before their solve began: one answer for both
        self.superseded_features = 0
        # the same feature again (same stamp and value) in on_feature mode: answered with the
        # last answer, not solved again (a lock-step simulator repeats an unanswered step)
        self.repeated_features = 0
        self._last_answer: tuple[_Feature, np.ndarray] | None = None  # feature, command sent
        self._sent: np.ndarray | None = None  # the command published in this cycle
        self.infeasible_plans = 0  # applied plans that break the visibility bounds (robust)
        # impossible input (input_checks), by input: the node holds (zero) while any is set
        self._faults: dict[str, str] = {}
        self.refused_inputs = 0
        self._fault_warned: dict[str, float] = {}
        self._answer_wall = -math.inf  # time.monotonic() of the last answer to a feature
        self._hold_key_sent: str | None = None  # the hold whose zero was sent last

        latest = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
        topic = (
            conventions.FEATURE
            if self._values['input'] == 'pixels'
            else conventions.FEATURE_NORMALIZED
        )
        # odometry and camera_info first: an executor serves ready subscriptions in creation
        # order, so a step's odometry is usually in before its feature wakes the worker
        self.create_subscription(Odometry, conventions.ODOM, self._on_odom, latest)
        self.create_subscription(CameraInfo, conventions.CAMERA_INFO, self._on_camera_info, latest)
        self.create_subscription(PointStamped, topic, self._on_feature, latest)
        self._stamped = bool(self._values['cmd_vel_stamped'])
        self._answering: Time | None = None  # stamp of the feature the worker answers
        cmd_type = TwistStamped if self._stamped else Twist
        self._cmd_pub = self.create_publisher(cmd_type, conventions.CMD_VEL, 10)
        self._path_pub = self.create_publisher(Path, conventions.PREDICTED_PATH, 10)
        self._error_pub = self.create_publisher(Float64MultiArray, conventions.ERROR, 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, conventions.DIAGNOSTICS, 10)
        if self._values['trigger'] == 'timer':
            self.create_timer(1.0 / self._values['rate'], self._on_tick)
        # notices when the inputs stop coming; on the steady clock, so that it also runs when a
        # simulated /clock stops (use_sim_time): a stopped clock is itself a lost input
        timeout = min(self._values['feature_timeout'], self._values['odom_timeout'])
        self.create_timer(
            min(max(timeout / 4.0, 0.01), 0.25),
            self._on_watchdog,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        watch_parameters(self, _SPECS, self._current_values, self._check_change, self._take_change)
        self._worker = threading.Thread(target=self._run, name='controller_solve', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'controller ready: input {topic}, trigger {self._values["trigger"]}, '
            f'mode {config.mode}, N={config.N}, T={config.T}, cost {config.cost}'
            + ''.join(f', {k} {getattr(config, k)}' for k in PRESET_FIELDS)
        )

    # --- ROS callbacks: store the latest input and wake the worker, nothing slow ---
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _on_feature(self, msg: PointStamped) -> None:
        f = _Feature(
            Time.from_msg(msg.header.stamp),
            self._now(),
            msg.point.x,
            msg.point.y,
            time.monotonic(),
        )
        superseded = False
        with self._lock:
            problem = self._feature_fault(f)
            self._set_fault('feature', problem)
            self._feature = f
            if self._values['trigger'] == 'on_feature':
                # a pending feature is answered by this newer one's solve (never a queue of
                # solves): in lock-step two features in flight only follow a timeout whose
                # late answer the simulator already took for the newer image
                superseded = self._want_solve
                self.superseded_features += superseded
                self._want_solve = True
            self._lock.notify_all()
        if superseded:
            self._warn(
                f'feature replaced by a newer one before its solve ({self.superseded_features} '
                'so far): one cmd_vel answers both'
            )

    def _on_odom(self, msg: Odometry) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        yaw = conventions.yaw_from_quaternion(q.x, q.y, q.z, q.w)
        frame = msg.header.frame_id or conventions.ODOM_FRAME
        now = self._now()
        o = _Odom(Time.from_msg(msg.header.stamp), now, p.x, p.y, yaw, frame, time.monotonic())
        problem = (
            planar_odometry_problem(q.x, q.y, q.z, q.w)
            or stamp_problem(
                'odometry', o.stamp.nanoseconds * 1e-9, now, self._values['stamp_tolerance']
            )
            or (
                None
                if all(math.isfinite(v) for v in (o.x, o.y))
                else f'odometry position ({plain(o.x)}, {plain(o.y)}) is not finite'
            )
        )
        with self._lock:
            self._set_fault('odometry', problem)
            if problem is None:  # a refused message never replaces the last good one
                self._odom = o
            self._lock.notify_all()

    def _on_camera_info(self, msg: CameraInfo) -> None:
        problem = camera_info_problem(list(msg.k), int(msg.width), int(msg.height))
        with self._lock:
            self._set_fault('camera_info', problem)
            if problem is not None:  # the last plausible camera stays; the node holds meanwhile
                self._lock.notify_all()
                return
        camera = PinholeCamera.from_camera_info(msg.k, msg.width, msg.height)
        with self._lock:
            if camera != self._camera:
                self._camera = camera
                self._config_dirty = True
            self._lock.notify_all()

    # --- impossible input (core/input_checks.py): refused, zero, a warning per input ---
    def _feature_fault(self, f: _Feature) -> str | None:
        """Why a feature cannot be true (outside the camera_info image, stamp far from the
        clock), or None. Called with the lock held."""
        problem = stamp_problem(
            'feature', f.stamp.nanoseconds * 1e-9, f.arrival, self._values['stamp_tolerance']
        )
        camera = self._camera
        if problem is not None or camera is None or camera.size is None:
            return problem  # before camera_info the node holds anyway (no camera_info yet)
        if self._values['input'] == 'pixels':
            px, py = f.a, f.b
        else:  # normalised input: back to pixels through the camera to compare with the image
            px, py = camera.project(f.a, f.b)
        return feature_problem(
            float(px), float(py), *camera.size, self._values['feature_tolerance_px']
        )

    def _set_fault(self, kind: str, problem: str | None) -> None:
        """Record (or clear) the refusal of one input; warns at most every 2 s per input."""
        if problem is None:
            if self._faults.pop(kind, None) is not None:
                self.get_logger().info(f'{kind}: plausible again')
            return
        self._faults[kind] = problem
        self.refused_inputs += 1
        now = time.monotonic()
        if now - self._fault_warned.get(kind, -math.inf) >= 2.0:
            self._fault_warned[kind] = now
            self.get_logger().warning(f'refused {kind}: {problem}; sending zero cmd_vel')
        self._want_check = True  # the worker holds at once, even between solves

    def _fault(self) -> tuple[str, str] | None:
        """(input, reason) of the first refused input, in a fixed order; lock held."""
        for kind in ('camera_info', 'feature', 'odometry'):
            if kind in self._faults:
                return kind, self._faults[kind]
        return None

    def _on_tick(self) -> None:
        with self._lock:
            self._want_solve = True
            self._lock.notify_all()

    def _on_watchdog(self) -> None:
        with self._lock:
            self._want_check = True
            self._lock.notify_all()

    # --- runtime parameter changes (ros_params.watch_parameters) ---
    def _current_values(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._values)

    def _check_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """A change as a whole: the core config, the filter and the policy settings it builds."""
        with self._lock:
            camera = self._camera
        check_input_bounds(values)
        feature_filter(values, build_config(values, camera))
        policy_settings(values)

    def _take_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """The worker rebuilds the config before its next solve."""
        with self._lock:
            self._values = values
            self._config_dirty = True
            self._last_answer = None  # an answer under other parameters is not repeated

    # --- the worker: one cycle per wake-up, always on the latest input ---
    def _run(self) -> None:
        while True:
            with self._lock:
                while not (self._want_solve or self._want_check or self._stopped.is_set()):
                    self._lock.wait()
                if self._stopped.is_set():
                    return
                solve, self._want_solve, self._want_check = self._want_solve, False, False
            try:
                self._cycle(solve)
            except Exception as exc:  # a message must never kill the controller
                self._warn(f'controller cycle failed: {type(exc).__name__}: {exc}')
                self._publish_cmd(np.zeros(2))
                self._diagnose(DiagnosticStatus.ERROR, f'internal error, sent zero: {exc}', {})

    def _cycle(self, solve: bool) -> None:
        if solve:
            self._await_step_inputs()
        with self._lock:
            feature, odom, camera = self._feature, self._odom, self._camera
            # a stamped cmd_vel of this cycle carries the stamp of the image it answers
            self._answering = feature.stamp if solve and feature is not None else None
            values = self._values
            dirty, self._config_dirty = self._config_dirty, False
            fault = self._fault()
        if dirty:
            self._apply_config(values, camera)
        self._sent = None
        try:
            self._decide(solve, feature, odom, camera, values, fault)
        finally:
            if solve:  # answered (a command or a hold's zero): wall timeouts count from here
                self._answer_wall = time.monotonic()
                if feature is not None and self._sent is not None:
                    self._last_answer = (feature, self._sent)

    def _decide(
        self,
        solve: bool,
        feature: _Feature | None,
        odom: _Odom | None,
        camera: PinholeCamera | None,
        values: dict[str, Any],
        fault: tuple[str, str] | None,
    ) -> None:
        now = self._now()
        if fault is not None:  # impossible input: zero and ERROR until plausible input returns
            self._enter_hold(
                f'refused {fault[0]}: {fault[1]}',
                answer=solve,
                values=values,
                level=DiagnosticStatus.ERROR,
                message=f'holding: refused {fault[0]}',
            )
            return
        # Odometry stamped no earlier than the feature is that image's (or a later) pose, as
        # fresh as the image: a lock-step simulator that publishes an unanswered first step
        # again sends the same stamps, and the odometry that came with the first copy is not
        # stale. Odometry that stopped falls behind the stamps of the images that still come.
        with_image = feature is not None and odom is not None and odom.stamp >= feature.stamp
        # an arrival at time 0 came before the first /clock (use_sim_time): it is fresh now
        f_arrival = None if feature is None else feature.arrival or now
        o_arrival = None if odom is None else odom.arrival or now
        if with_image:
            o_arrival = max(o_arrival, f_arrival)
        problem = self._config_error or input_problem(
            now,
            f_arrival,
            o_arrival,
            camera is not None,
            values['feature_timeout'],
            values['odom_timeout'],
        )
        if problem is None and solve and self._repeat_answer(feature, values):
            return
        if problem is None and feature is not None and odom is not None:
            # the same timeouts on wall time: with use_sim_time a /clock that stops (a killed
            # simulator) freezes the ages above; the age counts from the last answer, since
            # in lock-step the next input only comes after it
            problem = wall_input_problem(
                time.monotonic(),
                feature.wall,
                max(odom.wall, feature.wall) if with_image else odom.wall,
                self._answer_wall,
                values['feature_timeout'],
                values['odom_timeout'],
            )
        if problem is not None:
            if solve or problem in (STALE_FEATURE, WALL_STALE_FEATURE):
                self._enter_hold(problem, answer=solve, values=values)
            else:  # watchdog: nothing was commanded yet, or each feature gets its own answer
                self._diagnose(DiagnosticStatus.WARN, f'waiting: {problem}', {'mode': self._mode()})
            return
        if not solve:
            return
        if self._hold.release():  # fresh input after a hold: the old plan is for another state
            self._hold_key_sent = None
            self._policy.reset(keep_divergence=True)
            self.get_logger().info('input fresh again, controlling')
        self._control(feature, odom, camera, values, now)

    def _repeat_answer(self, feature: _Feature | None, values: dict[str, Any]) -> bool:
        """The feature last answered, again (on_feature mode): send the same answer again.

        A lock-step simulator publishes an unanswered step again after ``lockstep_timeout``, and
        a camera driver may repeat a frame. The same measurement gets the same command, without
        a second solve: a re-solve would start from its own plan and advance the policy's
        records (filter, command history) as if a new image had come.
        """
        last = self._last_answer
        if (
            values['trigger'] != 'on_feature'
            or feature is None
            or last is None
            or (feature.stamp, feature.a, feature.b) != (last[0].stamp, last[0].a, last[0].b)
        ):
            return False
        self.repeated_features += 1
        self._publish_cmd(last[1])
        self._warn(
            f'feature of the image stamped {feature.stamp.nanoseconds * 1e-9:.3f} s received '
            f'again ({self.repeated_features} so far): its last answer sent again'
        )
        return True

    def _apply_config(self, values: dict[str, Any], camera: PinholeCamera | None) -> None:
        try:
            config = build_config(values, camera)
            # a new T, h or gain: the filter starts afresh; a diverged run may start again
            self._policy.set_config(config, policy_settings(values))
            self._config_error = None
        except ValueError as exc:  # only a pixel target that K maps above the horizon
            self._config_error = f'invalid configuration: {exc}'

    def _await_step_inputs(self) -> None:
        """Wait briefly for the camera_info and odometry of the feature's step.

        The executor may run their callbacks after the feature's, and the worker must not solve
        with the previous step's heading (lock-step runs are then reproducible).
        """
        deadline = time.monotonic() + self._values['sync_timeout']
        with self._lock:
            feature = self._feature
            while feature is not None and not self._stopped.is_set():
                odom = self._odom
                if self._camera is not None and odom is not None and odom.stamp >= feature.stamp:
                    return
                left = deadline - time.monotonic()
                if left <= 0.0:
                    self.sync_misses += 1
                    return
                self._lock.wait(left)

    def _enter_hold(
        self,
        reason: str,
        answer: bool,
        values: dict[str, Any],
        level: bytes = DiagnosticStatus.WARN,
        message: str | None = None,
    ) -> None:
        """Zero once when a hold starts; in on_feature mode answer every feature (lock-step).

        A new reason (another input refused, a timeout after a refusal) sends zero again.
        """
        first = self._hold.enter(reason)
        # a feature answered before the hold is not repeated after it: the watchdog's zero
        # came after that answer, and the repeat counts as fresh input like any other (a hold
        # that answers a feature records its zero as that feature's answer, in _cycle)
        self._last_answer = None
        key = message or reason
        self._policy.forget_estimate()  # stale or lost input: it no longer describes the robot
        if first or key != self._hold_key_sent or (answer and values['trigger'] == 'on_feature'):
            self._hold_key_sent = key
            self._publish_cmd(np.zeros(2))
        if first:
            self._warn(f'holding (zero cmd_vel): {reason}')
        info = {'mode': self._mode(), 'reason': reason, 'refused_inputs': str(self.refused_inputs)}
        self._diagnose(level, message or f'holding: {reason}', info)

    def _control(
        self, f: _Feature, odom: _Odom, camera: PinholeCamera, values: dict[str, Any], now: float
    ) -> None:
        """One policy step (``core.policy.ControlPolicy.step``) and its messages."""
        cfg = self._mpc.config
        if values['input'] == 'pixels':
            x, y = camera.normalize(f.a, f.b)
        else:
            x, y = f.a, f.b
        theta = conventions.theta_from_yaw(odom.yaw, values['yaw0'])
        stamp = f.stamp.nanoseconds * 1e-9
        # the image's age: the command is sent now (node clock); a stamp from another clock
        # (ahead, or more than a second behind) carries no age
        sent = now if 0.0 <= now - stamp <= 1.0 else stamp
        step = self._policy.step(np.array([x, y, theta], dtype=float), stamp, sent)
        if step.status == BAD_MEASUREMENT:
            reason = (
                f'bad feature ({plain(f.a)}, {plain(f.b)}) -> (x, y) = ({plain(x)}, {plain(y)}): '
                'needs finite y > 0'
            )
            self._warn(reason + ', sent zero')
            self._publish_cmd(step.u)
            self._diagnose(DiagnosticStatus.WARN, reason, {'mode': self._mode()})
            return
        e = step.error
        e_px = np.array(camera.pixel_offset(e[0], e[1]))
        info = {
            'error': f'({e[0]:.6f}, {e[1]:.6f}, {e[2]:.6f})',
            'error_px': f'{step.error_px:.3f}',
            'error_deg': f'{step.error_deg:.4f}',
            'mode': self._mode(),
            'sync_misses': str(self.sync_misses),
            'superseded_features': str(self.superseded_features),
            'repeated_features': str(self.repeated_features),
            'depth_m': f'{step.depth:.3f}',
            'depth_bound_m': f'{step.depth_bound:.3f}',
        }
        self._publish_cmd(step.u)
        if step.status == DIVERGED:
            self._warn(f'{step.failure} (set a parameter or restart to resume)')
            self._publish_error(f.stamp, e, e_px, 0.0, -1.0, 0)
            self._diagnose(DiagnosticStatus.ERROR, f'diverged, stopped: {step.failure}', info)
            return
        if step.status == AT_GOAL:
            self._publish_error(f.stamp, e, e_px, 0.0, -1.0, 0)
            self._diagnose(DiagnosticStatus.OK, 'goal reached, holding', info)
            return
        if step.status in (FALLBACK_PLAN, FALLBACK_ZERO):
            used = 'the previous plan' if step.status == FALLBACK_PLAN else 'zero'
            if not step.repeated:
                self._warn(f'{step.failure}; applying {used}')
            info.update(fallback=f'{step.failure}; applied {used}', solve_ms=f'{step.solve_ms:.3f}')
            self._publish_error(f.stamp, e, e_px, step.solve_ms, -1.0, 0)
            self._diagnose(DiagnosticStatus.WARN, f'fallback to {used}', info)
            return
        result, u = step.result, step.u
        inputs = getattr(result, 'inputs', None)
        if inputs is not None and not step.repeated:
            self._publish_path(f.stamp, odom, inputs, cfg.T)
        cost = float(getattr(result, 'cost', -1.0))
        cost = cost if math.isfinite(cost) else -1.0
        iterations = int(getattr(result, 'iterations', 0))
        self._publish_error(f.stamp, e, e_px, step.solve_ms, cost, iterations)
        info.update(
            cost=f'{cost:.6g}',
            iterations=str(iterations),
            solve_ms=f'{step.solve_ms:.3f}',
            converged=str(getattr(result, 'converged', True)),
            u=f'({u[0]:.4f}, {u[1]:.4f})',
        )
        # a plan that leaves the image is applied (it is the best there is) but never
        # silently: WARN with its excess, and a count for the run's statistics
        excess = float(getattr(result, 'pixel_bound_excess', math.nan))
        if math.isfinite(excess):
            info['pixel_bound_excess_px'] = f'{excess:.3f}'
        # the real-time budget: a step longer than the period is a WARN, several in a row an
        # ERROR (the robot acts on stale commands); a budget cut is reported with the count
        overruns_in_a_row = int(getattr(result, 'overruns_in_a_row', 0))
        info.update(
            overruns=str(getattr(result, 'overruns', 0)),
            overruns_in_a_row=str(overruns_in_a_row),
            budget_exhausted=str(getattr(result, 'budget_exhausted', False)),
        )
        if not getattr(result, 'feasible', True):
            if not step.repeated:
                self.infeasible_plans += 1
            info['infeasible_plans'] = str(self.infeasible_plans)
            margin = cfg.margin
            self._warn(
                f'plan leaves the image by {excess - margin:.2f} px'
                if excess > margin
                else f'plan breaks its pixel bounds: {excess:.2f} px into the {margin:g} px margin'
            )
        if overruns_in_a_row >= OVERRUNS_ERROR:
            self._warn(f'{overruns_in_a_row} control steps in a row overran T = {cfg.T} s')
            self._diagnose(DiagnosticStatus.ERROR, 'controlling, steps overrun the period', info)
        elif getattr(result, 'overrun', False):
            self._diagnose(DiagnosticStatus.WARN, 'controlling, step overran the period', info)
        elif not getattr(result, 'feasible', True):
            self._diagnose(DiagnosticStatus.WARN, 'controlling, plan infeasible', info)
        elif step.at_goal:
            self._diagnose(DiagnosticStatus.OK, 'goal reached, regulating', info)
        else:
            self._diagnose(DiagnosticStatus.OK, 'controlling', info)

    @property
    def _mpc(self):  # the policy's MPC (MpcController, or RateMpc with acceleration limits)
        return self._policy.controller

    @property
    def policy(self) -> ControlPolicy:
        """The control policy the node runs (the ROS-free loop runs the same)."""
        return self._policy

    @property
    def _goal(self):  # the goal latch, for tests and tools that inspect the node
        return self._policy.goal

    # --- output ---
    def _mode(self) -> str:
        cfg = self._mpc.config
        return f'{cfg.mode} ({cfg.cost}, {cfg.constraints})'

    def _warn(self, text: str, kind: object = None) -> None:
        """A warning throttled to one per WARN_PERIOD_S for each call site (or ``kind``)."""
        self._warnings.warn(text, kind, depth=2)

    def _publish_cmd(self, u: np.ndarray) -> None:
        cfg = self._mpc.config
        limit = np.array([self._values['v_limit'], self._values['w_limit']])
        lo = np.maximum(np.array(cfg.u_min), -limit)
        hi = np.minimum(np.array(cfg.u_max), limit)
        u = safe_command(u, lo, hi)
        if u is None:  # unreachable by construction; never let NaN out
            u = np.zeros(2)
        self._sent = u
        twist = Twist()
        twist.linear.x, twist.angular.z = conventions.twist_from_u(u[0], u[1])
        if not self._stamped:
            self._send(self._cmd_pub, twist)
            return
        msg = TwistStamped(twist=twist)
        stamp = self._answering or self.get_clock().now()  # the watchdog's zero: now
        msg.header.stamp = stamp.to_msg()
        msg.header.frame_id = conventions.BASE_FRAME
        self._send(self._cmd_pub, msg)

    def _publish_path(self, stamp: Time, odom: _Odom, inputs: np.ndarray, T: float) -> None:
        poses = plan_poses(odom.x, odom.y, odom.yaw, inputs, T)
        if not np.all(np.isfinite(poses)):
            return
        msg = Path()
        msg.header.stamp = stamp.to_msg()
        msg.header.frame_id = odom.frame
        for k, (x, y, yaw) in enumerate(poses):
            p = PoseStamped()
            p.header.stamp = Time(nanoseconds=stamp.nanoseconds + round(k * T * 1e9)).to_msg()
            p.header.frame_id = odom.frame
            p.pose.position.x, p.pose.position.y = float(x), float(y)
            qx, qy, qz, qw = conventions.quaternion_from_yaw(float(yaw))
            o = p.pose.orientation
            o.x, o.y, o.z, o.w = qx, qy, qz, qw
            msg.poses.append(p)
        self._send(self._path_pub, msg)

    def _publish_error(
        self,
        stamp: Time,
        e: np.ndarray,
        e_px: np.ndarray,
        solve_ms: float,
        cost: float,
        iterations: int,
    ) -> None:
        data = [stamp.nanoseconds * 1e-9, *e, *e_px, solve_ms, cost, float(iterations)]
        if not all(math.isfinite(v) for v in data):
            return
        msg = Float64MultiArray()
        n = len(conventions.ERROR_FIELDS)
        msg.layout.dim = [
            MultiArrayDimension(label=','.join(conventions.ERROR_FIELDS), size=n, stride=n)
        ]
        msg.data = [float(v) for v in data]
        self._send(self._error_pub, msg)

    def _diagnose(self, level: bytes, message: str, values: dict[str, str]) -> None:
        """Publish on a change of level, message or mode, else at most every diagnostics_period."""
        now = time.monotonic()
        last_time, last_key = self._diag_last
        key = (level, message, values.get('mode'))
        if key == last_key and now - last_time < self._values['diagnostics_period']:
            return
        self._diag_last = (now, key)
        self._send(self._diag_pub, diagnostic_array(self, level, 'control', message, values))

    def _send(self, publisher: Any, msg: Any) -> None:
        """Publish unless the node is stopping (the worker may still be finishing a solve)."""
        with self._pub_lock:
            if self._stopped.is_set() or not self.context.ok():
                return
            try:
                publisher.publish(msg)
            except Exception:
                if self.context.ok():  # else the context was shut down under us: drop it
                    raise

    def destroy_node(self) -> None:
        """Stop the worker (event, then join) before the publishers go away.

        Once the event is set under the publish lock, no message leaves the node, even when the
        join times out in a long solve: the worker drops its outputs and ends.
        """
        with self._pub_lock:
            self._stopped.set()
        with self._lock:
            self._lock.notify_all()
        if self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)
            if self._worker.is_alive():
                self.get_logger().warning('solver still busy at shutdown: it publishes nothing')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run controller_node until SIGINT or SIGTERM (0); a bad parameter: fatal log, exit 2."""
    return run_executable(ControllerNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())

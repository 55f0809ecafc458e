"""controller_node: the iLQG-NMPC as a ROS 2 node.

Feature (pixels or normalised) + odometry heading -> paper state (docs/spec.md §7) ->
``policy.ControlPolicy.step`` (feature filter, goal latch, the plan's start predicted over the
image's age and ``actuation_delay``, ``MpcController`` or ``rate_plan.RateMpc``, fallback) ->
clamped ``cmd_vel``; the ROS-free loop (``closed_loop.run``) runs the same policy.
The solve runs on a worker thread that always takes the latest input, so a slow solve never
backs up the subscriptions, with any executor (a SingleThreadedExecutor in-process included).
The node holds ROS I/O only: its parameters and what they build are
``core/controller_params.py``, what a cycle does with its inputs ``core/input_decision.py``,
what a step reports ``core/step_report.py``, the messages ``node_support/controller_messages.py``.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.time import Time
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.core import input_decision as inputs
from ibvs_ilqg_ros.core import kernel_warmup
from ibvs_ilqg_ros.core.config import PRESET_FIELDS
from ibvs_ilqg_ros.core.controller_params import (
    DEFAULTS,
    MODE_SWITCH,
    NODE_NAME,
    PARAMS,
    SPECS,
    build_config,
    check_input_bounds,
    check_values,
    command_bounds,
    parameter_values,
    policy_settings,
)
from ibvs_ilqg_ros.core.input_checks import camera_info_problem
from ibvs_ilqg_ros.core.policy import ControlPolicy
from ibvs_ilqg_ros.core.step_report import Level, StepReporter
from ibvs_ilqg_ros.core.supervisor import WallAges, safe_command
from ibvs_ilqg_ros.node_support import controller_messages as messages
from ibvs_ilqg_ros.node_support.log_throttle import ChangeThrottle, WarnThrottle
from ibvs_ilqg_ros.node_support.node_main import diagnostic_array, run_executable
from ibvs_ilqg_ros.node_support.ros_params import declare, parameter_help, watch_parameters
from ibvs_ilqg_ros.node_support.topic_types import TypeWatch, type_name

WARN_PERIOD_S = 2.0  # s, the throttle of each kind of warning (node_support/log_throttle.py)
# re-exported for the tools and tests that build what the node builds
__all__ = ['NODE_NAME', 'PARAMS', 'ControllerNode', 'build_config', 'main']
__all__ += ['parameter_values', 'policy_settings']


class ControllerNode(Node):
    """Subscribes feature, camera_info and odom; publishes cmd_vel, the plan, error, diagnostics."""

    def __init__(self, **kwargs: Any) -> None:
        # the compiled solver passes: from a current cache before the node joins the graph (a
        # few seconds); else (the first start after an install) compiled in the background,
        # the node controlling at once with the numpy passes until they are ready
        loaded = kernel_warmup.load_cached()
        super().__init__(NODE_NAME, **kwargs)
        self._warm_up = kernel_warmup.begin(loaded, self._log_warm_up)
        declare(self, PARAMS, DEFAULTS, MODE_SWITCH)
        self._values = {p.name: self.get_parameter(p.name).value for p in PARAMS}
        check_input_bounds(self._values)
        config = build_config(self._values)
        self._policy = ControlPolicy(config, policy_settings(self._values))
        self._hold = inputs.HoldState()
        self._faults = inputs.InputFaults()
        self._reporter = StepReporter()
        self._lock = threading.Condition()
        self._feature: inputs.FeatureSample | None = None
        self._odom: inputs.OdomSample | None = None
        self._camera: PinholeCamera | None = None  # intrinsics and image size (CameraInfo)
        self._warnings = WarnThrottle(lambda: self.get_logger(), WARN_PERIOD_S)
        self._config_dirty = False  # parameters or K changed: rebuild the config before solving
        self._config_error: str | None = None
        self._want_solve = False
        self._want_check = False
        self._want_late: float | None = None  # stamp of a late frame to step without (> 0)
        self._late = inputs.LateFrames()
        # set by destroy_node under _pub_lock: the worker ends and nothing is published after
        self._stopped = threading.Event()
        self._pub_lock = threading.Lock()
        self._diag_due = ChangeThrottle(lambda: self._values['diagnostics_period'])
        # features answered without their step's odometry; replaced by a newer one before
        # their solve (one answer for both); received again (answered as before, not solved)
        self.sync_misses = self.superseded_features = self.repeated_features = 0
        self._last_answer: inputs.Answer | None = None
        self._sent: np.ndarray | None = None  # the command published in this cycle
        self._answer_wall = -math.inf  # time.monotonic() of the last answer to a feature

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
        # a base subscribing cmd_vel with the other type hears nothing: say so, and whom
        own = type_name(cmd_type)
        TypeWatch(self, conventions.CMD_VEL, lambda: own, 'subscriptions', self._diag_pub)
        if self._values['trigger'] == 'timer':
            self.create_timer(1.0 / self._values['rate'], self._on_tick)
        else:  # a frame that does not come in time is a step of its own (node clock)
            self.create_timer(config.T / 5.0, self._on_late_check)
        # notices when the inputs stop coming; on the steady clock, so that it also runs when a
        # simulated /clock stops (use_sim_time): a stopped clock is itself a lost input
        timeout = min(self._values['feature_timeout'], self._values['odom_timeout'])
        period = min(max(timeout / 4.0, 0.01), 0.25)
        self._wall_ages = WallAges(gap_s=4.0 * period + 0.25)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(period, self._on_watchdog, clock=steady)
        watch_parameters(self, SPECS, self._current_values, self._check_change, self._take_change)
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
        stamp = Time.from_msg(msg.header.stamp).nanoseconds
        f = inputs.FeatureSample(stamp, self._now(), msg.point.x, msg.point.y, time.monotonic())
        superseded = False
        with self._lock:
            problem = inputs.feature_fault(f, self._camera, self._values)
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
        stamp = Time.from_msg(msg.header.stamp).nanoseconds
        o = inputs.OdomSample(stamp, now, p.x, p.y, yaw, frame, time.monotonic())
        problem = inputs.odometry_fault(o, (q.x, q.y, q.z, q.w), self._values)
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
    def _set_fault(self, kind: str, problem: str | None) -> None:
        """Record (or clear) the refusal of one input; warns at most every 2 s per input."""
        if self._faults.set(kind, problem):
            self.get_logger().info(f'{kind}: plausible again')
        if problem is not None:
            text = f'refused {kind}: {problem}; sending zero cmd_vel'
            self._warnings.warn(text, ('refused', kind))
            self._want_check = True  # the worker holds at once, even between solves

    def _on_tick(self) -> None:
        self._wake(solve=True)

    def _on_watchdog(self) -> None:
        self._wake(solve=False)

    def _on_late_check(self) -> None:
        with self._lock:
            f, values = self._feature, self._values
            if f is None or self._answer_wall == -math.inf or self._want_solve:
                return  # nothing answered yet, or a frame is in
            T, late = self._policy.config.T, values['frame_late']
            self._want_late = self._late.check(f.stamp, self._now(), T, late) or self._want_late
            self._lock.notify_all()

    def _wake(self, solve: bool) -> None:
        with self._lock:
            self._want_solve |= solve
            self._want_check |= not solve
            self._lock.notify_all()

    def _log_warm_up(self, text: str, warning: bool) -> None:
        """What the warm-up did (nothing once the node is stopping)."""
        stopped = getattr(self, '_stopped', None)  # set up after the warm-up starts
        if stopped is None or not stopped.is_set():
            (self.get_logger().warning if warning else self.get_logger().info)(text)

    # --- runtime parameter changes (ros_params.watch_parameters) ---
    def _current_values(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._values)

    def _check_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """A change as a whole: the core config and the policy settings it builds."""
        with self._lock:
            camera = self._camera
        check_values(values, camera)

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
                while not (self._want_solve or self._want_check or self._want_late):
                    if self._stopped.is_set():
                        return
                    self._lock.wait()
                if self._stopped.is_set():
                    return
                solve, self._want_solve, self._want_check = self._want_solve, False, False
                late, self._want_late = (None, None) if solve else (self._want_late, None)
            try:
                self._cycle(solve, late)
            except Exception as exc:  # a message must never kill the controller
                self._warn(f'controller cycle failed: {type(exc).__name__}: {exc}')
                self._publish_cmd(np.zeros(2))
                self._diagnose(Level.ERROR, f'internal error, sent zero: {exc}', {})

    def _cycle(self, solve: bool, late: float | None = None) -> None:
        """One cycle: a feature's (or tick's) solve, a late frame's step or the watchdog."""
        if solve:
            self._await_step_inputs()
        with self._lock:
            feature, odom, camera = self._feature, self._odom, self._camera
            # a stamped cmd_vel of this cycle carries the stamp of the image it answers
            answering = solve and feature is not None
            self._answering = Time(nanoseconds=feature.stamp_ns) if answering else None
            values = self._values
            dirty, self._config_dirty = self._config_dirty, False
            fault = self._faults.first()
        if dirty:
            self._apply_config(values, camera)
        self._sent = None
        ask = solve or late is not None  # a late frame asks for a command as a feature does
        repeat = self._last_answer if late is None else None
        wall = time.monotonic()
        since = self._wall_ages.update(self.get_clock().now().nanoseconds, wall)
        decision = inputs.decide(
            ask, feature, odom, camera is not None, values, self._now(), wall,
            self._answer_wall, fault, self._config_error, repeat, since,
        )  # fmt: skip
        try:
            if late is not None and decision.verdict == inputs.Verdict.FRESH:
                self._control(None, odom, camera, values, late)
            else:
                self._act(decision, ask, feature, odom, camera, values)
        finally:
            if ask:  # answered (a command or a hold's zero): wall timeouts count from here
                self._answer_wall = time.monotonic()
            if solve and feature is not None and self._sent is not None:
                self._last_answer = inputs.Answer(feature, self._sent)

    def _act(self, decision, solve, feature, odom, camera, values) -> None:
        """Carry out a cycle's verdict (``core/input_decision.py``)."""
        verdict = decision.verdict
        if verdict == inputs.Verdict.REFUSED:  # impossible input: zero and ERROR until plausible
            kind = decision.reason.split(':', 1)[0]
            self._enter_hold(decision.reason, solve, values, Level.ERROR, f'holding: {kind}')
        elif verdict == inputs.Verdict.STALE:
            self._enter_hold(decision.reason, solve, values)
        elif verdict == inputs.Verdict.WAITING:
            self._diagnose(Level.WARN, f'waiting: {decision.reason}', {'mode': self._mode()})
        elif verdict == inputs.Verdict.REPEATED:
            self.repeated_features += 1
            self._publish_cmd(self._last_answer.u)
            self._warn(
                f'feature of the image stamped {feature.stamp:.3f} s received again '
                f'({self.repeated_features} so far): its last answer sent again'
            )
        elif verdict == inputs.Verdict.FRESH:
            if self._hold.release():  # fresh input after a hold: the old plan is for another state
                self._policy.reset(keep_divergence=True)
                self.get_logger().info('input fresh again, controlling')
            self._control(feature, odom, camera, values)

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
                if inputs.step_inputs_in(feature, self._odom, self._camera):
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
        level: Level = Level.WARN,
        message: str | None = None,
    ) -> None:
        """Zero once when a hold starts; in on_feature mode answer every feature (lock-step).

        A new reason (another input refused, a timeout after a refusal) sends zero again.
        """
        key = message or reason
        first, send = self._hold.enter(reason, key, answer and values['trigger'] == 'on_feature')
        # a feature answered before the hold is not repeated after it: the watchdog's zero
        # came after that answer, and the repeat counts as fresh input like any other (a hold
        # that answers a feature records its zero as that feature's answer, in _cycle)
        self._last_answer = None
        self._policy.forget_estimate()  # stale or lost input: it no longer describes the robot
        if send:
            self._publish_cmd(np.zeros(2))
        if first:
            self._warn(f'holding (zero cmd_vel): {reason}')
        info = {'mode': self._mode(), 'reason': reason, 'refused_inputs': str(self._faults.refused)}
        self._diagnose(level, message or f'holding: {reason}', info)

    def _control(
        self,
        f: inputs.FeatureSample | None,
        odom: inputs.OdomSample,
        camera: PinholeCamera,
        values: dict[str, Any],
        late: float | None = None,
    ) -> None:
        """One policy step (``core.policy.ControlPolicy.step``) and its messages: of the
        feature ``f``, or without a measurement for the late frame stamped ``late``."""
        stamp = f.stamp if f is not None else late
        z = None if f is None else inputs.measurement(f, odom, camera, values)
        step = self._policy.step(z, stamp, inputs.command_time(self._now(), stamp))
        counters = {
            'sync_misses': self.sync_misses,
            'superseded_features': self.superseded_features,
            'repeated_features': self.repeated_features,
        }
        config = self._policy.config
        measured = (math.nan, math.nan) if f is None else (f.a, f.b)
        xy = (math.nan, math.nan) if z is None else (z[0], z[1])
        report = self._reporter.report(step, config, camera, measured, xy, self._mode(), counters)
        self._publish_cmd(step.u)
        for kind, text in report.warnings:
            self._warnings.warn(text, kind)
        if report.path is not None:  # drawn from the odometry pose of the step
            o, ns = odom, round(stamp * 1e9)
            path = messages.plan_path(ns, o.x, o.y, o.yaw, o.frame, report.path, config.T)
            self._send(self._path_pub, path)
        if report.error is not None:
            row = messages.error_array(stamp, step.error, report.error_px, *report.error)
            self._send(self._error_pub, row)
        self._diagnose(report.level, report.message, report.info)

    @property
    def _diag_last(self) -> tuple[float, object]:
        """(time, (level, message, mode)) of the last /diagnostics status sent."""
        return self._diag_due.last

    @property
    def policy(self) -> ControlPolicy:
        """The control policy the node runs (the ROS-free loop runs the same)."""
        return self._policy

    # --- output ---
    def _mode(self) -> str:
        cfg = self._policy.config
        return f'{cfg.mode} ({cfg.cost}, {cfg.constraints})'

    def _warn(self, text: str, kind: object = None) -> None:
        """A warning throttled to one per WARN_PERIOD_S for each call site (or ``kind``)."""
        self._warnings.warn(text, kind, depth=2)

    def _publish_cmd(self, u: np.ndarray) -> None:
        lo, hi = command_bounds(self._values, self._policy.config)
        u = safe_command(u, lo, hi)
        self._sent = u = np.zeros(2) if u is None else u  # None: unreachable; never NaN out
        if not self._stamped:
            self._send(self._cmd_pub, messages.twist(u))
            return
        stamp = self._answering or self.get_clock().now()  # the watchdog's zero: now
        self._send(self._cmd_pub, messages.twist_stamped(u, stamp))

    def _diagnose(self, level: Level, message: str, values: dict[str, str]) -> None:
        """Publish on a change of level, message or mode, else at most every diagnostics_period."""
        if self._diag_due.due((level, message, values.get('mode'))):
            msg = diagnostic_array(self, int(level), 'control', message, values)
            self._send(self._diag_pub, msg)

    def _send(self, publisher: Any, msg: Any) -> None:
        """Publish unless the node is stopping (the worker may still be finishing a solve) or
        there is nothing to publish (a message with a value not finite: None)."""
        with self._pub_lock:
            if msg is None or self._stopped.is_set() or not self.context.ok():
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
    return run_executable(
        ControllerNode,
        NODE_NAME,
        args,
        lambda: parameter_help(NODE_NAME, PARAMS, DEFAULTS, MODE_SWITCH),
    )


if __name__ == '__main__':
    sys.exit(main())

"""sim_node: the simulated robot and camera, publishing what real hardware would.

A thin ROS wrapper around :class:`ibvs_sim_ros.core.simulator.Simulator`: ``cmd_vel`` in
(docs/spec.md §7 signs via ``conventions``), camera image, camera info, odometry, ground truth and,
in simulated time, ``/clock`` out. Modes: ``realtime`` steps on a wall timer at ``rate`` Hz;
``simtime`` publishes ``/clock`` and steps on a steady timer at ``rate * speed`` (``speed`` 0:
as fast as possible); ``lockstep`` steps once per answered image (or after
``lockstep_timeout`` wall seconds with the last command; with ``speed`` > 0 at most
``rate * speed`` steps per wall second), after the image publisher and the
``cmd_vel`` subscription have both found a peer. Every message of one step has the same stamp.
Lock-step start gate: until the first command arrives, step 0 is published again every
``lockstep_timeout`` instead of stepping, so a pipeline whose links are still being matched
(separate processes) misses no simulated time and the run is the same as in one process.
A dropped frame (``frame_drop_rate``, ``frame_drop_burst``) is a step without its image; in
lock-step the simulator steps on at once with the last command (no answer can come).
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.markers import ARUCO_DICTIONARIES
from ibvs_ilqg_ros.node_support.node_main import diagnostic_array, diagnostic_status, run_executable
from ibvs_ilqg_ros.node_support.ros_params import (
    Param,
    declare,
    load_defaults,
    parameter_help,
    watch_parameters,
)
from ibvs_ilqg_ros.node_support.topic_types import TypeWatch, type_name
from ibvs_sim_ros.core.render import FEATURE_TYPES, MARKER_ORIENTATIONS, SCENES
from ibvs_sim_ros.core.robot import CommandFilter, Verdict
from ibvs_sim_ros.core.sim_config import (
    LENS_MODELS,
    apply_base_settings,
    apply_camera_settings,
    build_simulator,
    frame_drops_from,
    limits_from,
    step_timing_from,
)

NODE_NAME = 'sim_node'
MODES = ('realtime', 'simtime', 'lockstep')
# Sim time of the first step (ns): 0 reads as "no clock yet" to a node with use_sim_time.
SIM_START_NS = 1_000_000_000
WARN_PERIOD_S = 1.0
DIAG_PERIOD_S = 1.0
CONNECT_POLL_S = 0.05
CMD_VEL_TYPES = ('auto', 'twist', 'stamped')
_CMD_MSG = {'twist': Twist, 'stamped': TwistStamped}
_CMD_TYPE_NAME = {'geometry_msgs/msg/Twist': 'twist', 'geometry_msgs/msg/TwistStamped': 'stamped'}
# /diagnostics hardware_id of the simulated base and camera (status names carry the node's
# fully qualified name, so simulated robots in namespaces are told apart)
HARDWARE_ID = 'ibvs_sim'

PARAMS = [
    Param(
        'mode',
        'stepping: realtime (wall timer), simtime (/clock), lockstep (one step per answered image)',
        choices=MODES,
        read_only=True,
    ),
    Param('rate', 'step rate 1/T (Hz) of simulated time', 0.01, 1000.0, read_only=True),
    Param(
        'frame_prefix',
        "prefix of every frame id (e.g. 'r1/' for a robot of a fleet: r1/odom, r1/base_link)",
        read_only=True,
    ),
    Param(
        'cmd_vel_type',
        'auto: subscribe with the type of the first cmd_vel publisher; twist | stamped',
        choices=CMD_VEL_TYPES,
        read_only=True,
    ),
    Param(
        'speed',
        'simtime: multiple of real time, 0 = as fast as possible; lockstep: at most this '
        'multiple of real time, 0 = as fast as the answers come',
        0.0,
        1000.0,
    ),
    Param(
        'lockstep_timeout',
        'lockstep: wall seconds to wait for the answer to an image',
        0.001,
        3600.0,
    ),
    Param(
        'lockstep_late_answer',
        'lockstep: after a dropped frame simulated time advances this share of the period with '
        "the last command and waits for a cmd_vel (a controller's step for a late frame), then "
        'completes the period (0 = step on at once)',
        0.0,
        0.95,
    ),
    Param(
        'cmd_timeout',
        'seconds without a command after which the robot stops (on the stepping clock and on '
        'wall time: a controller that died stops the robot in every mode)',
        0.001,
        3600.0,
    ),
    Param(
        'initial_state_source',
        'which start to use: paper (initial_state) or pose (initial_pose)',
        choices=('paper', 'pose'),
        read_only=True,
    ),
    Param(
        'initial_state',
        'paper state (x, y, theta) of the first feature at the start, y > 0',
        -100.0,
        100.0,
        read_only=True,
    ),
    Param(
        'initial_pose',
        'world pose (X, Z, theta) at the start (m, m, rad)',
        -1e6,
        1e6,
        read_only=True,
    ),
    Param(
        'features',
        "ground feature points X, Z (m) as flattened pairs; the first is the ground truth's",
        -1e6,
        1e6,
        read_only=True,
    ),
    Param(
        'camera_height', 'camera height h above the feature plane (m)', 1e-3, 100.0, read_only=True
    ),
    Param('fx', 'focal length x (px), non-zero; negative in the paper', -1e5, 1e5, read_only=True),
    Param('fy', 'focal length y (px), non-zero; negative in the paper', -1e5, 1e5, read_only=True),
    Param('cx', 'principal point x (px)', -1e5, 1e5, read_only=True),
    Param('cy', 'principal point y (px)', -1e5, 1e5, read_only=True),
    Param('width', 'image width (px)', 1, 8192, read_only=True),
    Param('height', 'image height (px)', 1, 8192, read_only=True),
    Param('encoding', 'image encoding', choices=('mono8', 'bgr8', 'rgb8'), read_only=True),
    Param('disc_radius_px', 'feature disc radius (px) when disc_radius_m is 0', 0.1, 1000.0),
    Param(
        'disc_radius_m',
        'radius (m) of a ground disc drawn in perspective; 0 = fixed px disc',
        0.0,
        100.0,
    ),
    Param('background', 'background grey level', 0, 255),
    Param('foreground', 'feature grey level', 0, 255),
    Param('noise_sigma', 'Gaussian pixel noise (grey levels)', 0.0, 255.0),
    Param(
        'seed',
        'seed of the image noise and the frame drops; -1 = unseeded',
        -1,
        2**31 - 1,
        read_only=True,
    ),
    Param('v_max', 'hardware limit |v| (m/s)', 0.0, 100.0),
    Param('w_max', 'hardware limit |w| (rad/s)', 0.0, 100.0),
    Param('a_max', 'linear acceleration limit (m/s^2), 0 = unlimited', 0.0, 1000.0),
    Param('alpha_max', 'angular acceleration limit (rad/s^2), 0 = unlimited', 0.0, 1000.0),
    Param(
        'cmd_delay',
        'seconds from the arrival of a cmd_vel to its effect (sim time in simtime/lockstep)',
        0.0,
        10.0,
    ),
    Param(
        'camera_info_focal_scale',
        'CameraInfo reports fx, fy times this; images use the true ones (calibration error)',
        0.01,
        100.0,
    ),
    Param(
        'linear_gain',
        'the base moves at this times the commanded linear speed (wheel radius off)',
        0.1,
        10.0,
    ),
    Param(
        'angular_gain',
        'the base turns at this times the commanded turn rate (wheel base off)',
        0.1,
        10.0,
    ),
    Param(
        'frame_drop_rate',
        'probability that a frame is not published (the image; seeded by seed)',
        0.0,
        0.99,
    ),
    Param('frame_drop_burst', 'frames not published in a row, once (0 = none)', 0, 100000),
    Param(
        'frame_drop_burst_start',
        's of simulated time from the first frame: the burst starts at the first step from here',
        0.0,
        1e6,
    ),
    Param(
        'camera_pitch',
        'the camera pitched down by this (deg) about its x axis; ground truth stays the level '
        "camera's (the plain scene, no lens; point discs or the marker: disc_radius_m 0)",
        -44.0,
        44.0,
    ),
    Param(
        'period_jitter',
        'simtime/lockstep: each step lasts 1/rate + uniform(-A, A) s (seeded by seed); '
        'below 1/rate; realtime: 0 only',
        0.0,
        10.0,
        read_only=True,
    ),
    Param(
        'camera_info_principal_offset',
        'CameraInfo reports cx, cy plus this (dx, dy px); images use the true ones',
        -1e4,
        1e4,
    ),
    Param(
        'distortion_model',
        'lens model the images are rendered through and CameraInfo names',
        choices=LENS_MODELS,
        read_only=True,
    ),
    Param(
        'distortion_coeffs',
        'lens coefficients in OpenCV order (plumb_bob k1 k2 p1 p2 k3; rational_polynomial 8; '
        'equidistant k1..k4); all zero = an ideal lens',
        -1e3,
        1e3,
        read_only=True,
    ),
    Param(
        'scene',
        'plain: the feature on background; cluttered: textured floor, light gradient, read and '
        'shot noise, motion blur, distractors',
        choices=SCENES,
        read_only=True,
    ),
    Param(
        'distractors',
        'cluttered: ground blobs like the feature (its size and brightness), placed from seed',
        0,
        100,
        read_only=True,
    ),
    Param(
        'occlusion',
        "fraction of the feature's image width covered by a bar (0 = none)",
        0.0,
        0.9,
        read_only=True,
    ),
    Param(
        'exposure_s',
        "cluttered: exposure (s): the image is blurred by the robot's motion over it",
        0.0,
        0.1,
        read_only=True,
    ),
    Param(
        'feature_type',
        'disc (disc_radius_px / disc_radius_m) or aruco (a marker, see marker_orientation)',
        choices=FEATURE_TYPES,
        read_only=True,
    ),
    Param('aruco_id', 'id of the marker drawn (feature_type aruco)', 0, 999, read_only=True),
    Param(
        'aruco_dictionary',
        'OpenCV predefined dictionary of the marker (DICT_<name>)',
        choices=ARUCO_DICTIONARIES,
        read_only=True,
    ),
    Param(
        'marker_size_m',
        "side (m) of the marker's black square, centred on the first feature",
        0.01,
        100.0,
        read_only=True,
    ),
    Param(
        'marker_orientation',
        'flat: the marker on the ground; upright: standing on the floor, vertical, its centre '
        'on the first feature, facing a camera at marker_heading',
        choices=MARKER_ORIENTATIONS,
        read_only=True,
    ),
    Param(
        'marker_heading',
        'upright: the paper heading (rad) of a camera that sees the marker face-on (its '
        "normal along that camera's optical axis); the paper's theta* = pi/4",
        -math.pi,
        math.pi,
        read_only=True,
    ),
]
BY_NAME = {p.name: p for p in PARAMS}


def to_time_msg(ns: int) -> Time:
    """builtin_interfaces/Time of a nanosecond count."""
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class SimNode(Node):
    """Publishes camera, odometry and ground truth of the simulated robot; obeys cmd_vel."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            declare(self, PARAMS, load_defaults('ibvs_sim_ros', 'sim.yaml', NODE_NAME))
            self.cfg = {p.name: self.get_parameter(p.name).value for p in PARAMS}
            self.sim = build_simulator(self.cfg)
            self.drops = frame_drops_from(self.cfg)
            self.timing = step_timing_from(self.cfg)
            if self.cfg['mode'] == 'realtime' and self.cfg['period_jitter'] > 0.0:
                raise ValueError(
                    f"parameter 'period_jitter' = {self.cfg['period_jitter']}: mode 'realtime' "
                    "steps on a wall timer (use mode 'simtime' or 'lockstep')"
                )
            if self.cfg['mode'] == 'realtime' and self.get_parameter('use_sim_time').value:
                raise ValueError(
                    "parameter 'use_sim_time' = True: mode 'realtime' steps on the wall clock "
                    "(use mode 'simtime' or 'lockstep', which publish /clock)"
                )
        except Exception:
            self.destroy_node()  # a half-made node must not linger in the context
            raise
        self.mode: str = self.cfg['mode']
        prefix = self.cfg['frame_prefix']
        self.frames = {
            'camera': prefix + conventions.CAMERA_FRAME,
            'odom': prefix + conventions.ODOM_FRAME,
            'base': prefix + conventions.BASE_FRAME,
        }
        self.period_ns = round(1e9 / self.cfg['rate'])
        self.dt = self.period_ns * 1e-9
        self.t_ns = SIM_START_NS
        self.filter = CommandFilter(self.sim.limits, self.cfg['cmd_timeout'], self.cfg['cmd_delay'])
        self.cmd_wall: float | None = None  # time.monotonic() of the last valid command
        self.started = False
        self.next_step_wall = 0.0  # lock-step pacing: time.monotonic() of the earliest next step
        self.pace_timer = None
        self.drop_timer = None  # lock-step: the step after a dropped frame, pending
        self.rest_ns: int | None = None  # lock-step: the rest of a step split at a dropped frame
        self.counts = {
            'steps': 0,
            'rejected': 0,
            'clamped': 0,
            'lockstep_timeouts': 0,
            'start_repeats': 0,
            'late_answers': 0,  # stamped answers to an earlier image (lock-step)
            'dropped_frames': 0,  # images not published (frame_drop_rate, frame_drop_burst)
        }
        self.events: dict[str, tuple[int, str]] = {}
        self.last_diag = -math.inf
        self.last_diag_key: tuple = ()
        self.reported_timeouts = 0
        self.steady = Clock(clock_type=ClockType.STEADY_TIME)

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.pub_image = self.create_publisher(Image, conventions.IMAGE, QoSProfile(depth=5))
        self.pub_info = self.create_publisher(CameraInfo, conventions.CAMERA_INFO, latched)
        self.pub_odom = self.create_publisher(Odometry, conventions.ODOM, reliable)
        self.pub_truth = self.create_publisher(PointStamped, conventions.GROUND_TRUTH, reliable)
        self.pub_diag = self.create_publisher(DiagnosticArray, conventions.DIAGNOSTICS, reliable)
        self.pub_clock = (
            self.create_publisher(ClockMsg, conventions.CLOCK, reliable)
            if self.mode != 'realtime'
            else None
        )
        self.sub_cmd = None
        self.cmd_type = self.cfg['cmd_vel_type']
        # a controller publishing cmd_vel with the other type is never heard: say so, and whom
        TypeWatch(
            self,
            conventions.CMD_VEL,
            lambda: type_name(_CMD_MSG[self.cmd_type]) if self.cmd_type in _CMD_MSG else None,
            'publishers',
            self.pub_diag,
        )
        if self.cmd_type != 'auto':
            self.subscribe_cmd(self.cmd_type)
        else:  # the graph tells the type: a topic has one type, a subscription of another
            # would never match (nor could both share one process's DDS participant)
            self.type_timer = self.create_timer(
                CONNECT_POLL_S, self.poll_cmd_type, clock=self.steady
            )
        self.info_msg = self.camera_info()

        self.step_timer = None
        self.timeout_timer = None
        self.connect_timer = None
        if self.mode == 'realtime':
            self.step_timer = self.create_timer(self.dt, self.tick)
        elif self.mode == 'simtime':
            self.make_simtime_timer()
        else:
            self.make_timeout_timer()
            self.connect_timer = self.create_timer(
                CONNECT_POLL_S, self.poll_connect, clock=self.steady
            )
            self.get_logger().info(
                'lockstep: waiting for an image subscriber and a cmd_vel publisher'
            )
        watch_parameters(
            self,
            BY_NAME,
            lambda: {**self.cfg, 'use_sim_time': self.get_parameter('use_sim_time').value},
            self.check_change,
            self.take_change,
        )
        x, z, th = self.sim.pose.X, self.sim.pose.Z, self.sim.pose.theta
        self.get_logger().info(
            f'{self.mode} at {self.cfg["rate"]:.4g} Hz, start pose (X, Z, theta) = '
            f'({x:.4f}, {z:.4f}, {th:.4f}), ground truth {self.sim.ground_truth()}'
        )

    def subscribe_cmd(self, kind: str) -> None:
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.cmd_type = kind
        self.sub_cmd = self.create_subscription(
            _CMD_MSG[kind], conventions.CMD_VEL, self.on_cmd, reliable
        )

    def poll_cmd_type(self) -> None:
        """cmd_vel_type auto: subscribe once a publisher shows the topic's type."""
        topic = self.resolve_topic_name(conventions.CMD_VEL)
        kinds = {_CMD_TYPE_NAME.get(i.topic_type) for i in self.get_publishers_info_by_topic(topic)}
        kinds.discard(None)
        if not kinds:
            return
        kind = 'stamped' if 'stamped' in kinds else 'twist'
        if len(kinds) > 1:
            self.get_logger().warning(f'cmd_vel published as both types: taking {kind}')
        self.destroy_timer(self.type_timer)
        self.subscribe_cmd(kind)
        self.get_logger().info(f'cmd_vel: subscribed as {_CMD_MSG[kind].__name__}')

    # --- time ---------------------------------------------------------------------------
    def now_ns(self) -> int:
        """The stamp of the current step: sim time, or the node clock in realtime."""
        return self.get_clock().now().nanoseconds if self.mode == 'realtime' else self.t_ns

    def make_simtime_timer(self) -> None:
        """(Re)create the steady timer that steps simulated time at rate * speed."""
        if self.step_timer is not None:
            self.destroy_timer(self.step_timer)
        speed = self.cfg['speed']
        period = self.dt / speed if speed > 0.0 else 0.0
        self.step_timer = self.create_timer(period, self.tick, clock=self.steady)

    def make_timeout_timer(self) -> None:
        """(Re)create the lock-step timeout timer, started only once stepping has begun."""
        if self.timeout_timer is not None:
            self.destroy_timer(self.timeout_timer)
        self.timeout_timer = self.create_timer(
            self.cfg['lockstep_timeout'],
            self.on_lockstep_timeout,
            clock=self.steady,
            autostart=self.started,
        )

    # --- stepping -----------------------------------------------------------------------
    def tick(self) -> None:
        """Timer step (realtime, simtime): advance by one period, then publish."""
        if self.started:
            self.advance()
        self.started = True
        self.publish_step()

    def poll_connect(self) -> None:
        """Lock-step starts once the image has a subscriber and cmd_vel a publisher."""
        cmd = self.sub_cmd
        if (
            self.pub_image.get_subscription_count()
            and cmd is not None
            and cmd.get_publisher_count()
        ):
            self.destroy_timer(self.connect_timer)
            self.connect_timer = None
            self.started = True
            self.lockstep_step(advance=False)

    def on_lockstep_timeout(self) -> None:
        """No answer within lockstep_timeout: advance with the last command.

        Before the first command (the start gate) nothing was ever answered: the pipeline is
        not connected end to end yet, so step 0 is published again, simulated time unchanged.
        """
        if self.counts['steps'] == 0:
            self.counts['start_repeats'] += 1
            self.get_logger().info(
                f'lockstep: step 0 unanswered for {self.cfg["lockstep_timeout"]} s, publishing '
                'it again (simulated time waits for the first cmd_vel)',
                throttle_duration_sec=WARN_PERIOD_S,
            )
            self.lockstep_step(advance=False)
            return
        self.counts['lockstep_timeouts'] += 1
        self.get_logger().warning(
            f'lockstep: no cmd_vel within {self.cfg["lockstep_timeout"]} s, stepping with the '
            'last command',
            throttle_duration_sec=WARN_PERIOD_S,
        )
        self.lockstep_step()

    def lockstep_step(self, advance: bool = True) -> None:
        """Advance (unless told not to), publish, and restart the answer timeout.

        With ``speed`` > 0 a step comes no sooner than ``1 / (rate * speed)`` wall seconds after
        the last publication: an answer that comes earlier waits for its step (one pending step,
        whatever else arrives), so a run can be watched, or faults injected mid-run, at a known
        pace. Simulated time, and so the run, is the same at any pace.
        """
        if advance:
            if self.pace_timer is not None:
                return
            wait = self.next_step_wall - time.monotonic()
            if wait > 0.0:
                self.timeout_timer.cancel()
                self.pace_timer = self.create_timer(wait, self.paced_step, clock=self.steady)
                return
            self.advance()
        published = self.publish_step()
        speed = self.cfg['speed']
        self.next_step_wall = time.monotonic() + (self.dt / speed if speed > 0.0 else 0.0)
        if published:
            self.timeout_timer.reset()
        elif self.cfg['lockstep_late_answer'] > 0.0:  # wait for the late frame's command
            self.advance_to_late_answer()
            self.timeout_timer.reset()
        else:  # nobody can answer an image never sent: step on with the last command
            self.timeout_timer.cancel()
            self.drop_timer = self.create_timer(0.0, self.step_after_drop, clock=self.steady)

    def advance_to_late_answer(self) -> None:
        """Lock-step, a dropped frame: advance ``lockstep_late_answer`` of the step with the
        last command and publish that time on /clock, so that a controller's timer finds the
        frame late and answers it (``ControlPolicy.step`` without a measurement); the answer,
        or a timeout, completes the step (:meth:`advance`)."""
        full = self.timing.step_ns(self.counts['steps'])
        part = min(round(self.cfg['lockstep_late_answer'] * self.dt * 1e9), full - 1)
        self.integrate(part)
        self.t_ns += part
        self.rest_ns = full - part
        if self.pub_clock is not None:
            self.pub_clock.publish(ClockMsg(clock=to_time_msg(self.t_ns)))

    def step_after_drop(self) -> None:
        """Lock-step: the step after a dropped frame, from the executor (not recursively, so
        that what arrived meanwhile is taken first), paced as any step."""
        self.destroy_timer(self.drop_timer)
        self.drop_timer = None
        self.lockstep_step()

    def paced_step(self) -> None:
        """The step an early answer waited for (lock-step with ``speed`` > 0)."""
        self.destroy_timer(self.pace_timer)
        self.pace_timer = None
        self.lockstep_step()

    def advance(self) -> None:
        """Integrate one period with the filtered command (zero after cmd_timeout).

        The timeout runs on the stepping clock and on wall time: in simtime and lock-step a
        controller that died sends nothing while simulated time still advances (lock-step
        timeouts), and the robot must not keep driving on the last command.
        """
        now_s = self.now_ns() * 1e-9
        wall_stale = (
            self.cmd_wall is not None and time.monotonic() - self.cmd_wall > self.filter.timeout
        )
        if self.filter.timed_out(now_s) or wall_stale:
            clock = 'wall' if wall_stale else 'simulated'
            self.event(
                'command',
                DiagnosticStatus.WARN,
                f'no cmd_vel for more than {self.filter.timeout:g} s ({clock} time): stopped',
            )
            self.get_logger().warning(
                f'no cmd_vel for more than {self.filter.timeout:g} s ({clock} time): robot stopped',
                throttle_duration_sec=WARN_PERIOD_S,
            )
        step_ns = self.timing.step_ns(self.counts['steps']) if self.mode != 'realtime' else None
        if self.rest_ns is not None:  # the rest of a step split at a dropped frame
            step_ns, self.rest_ns = self.rest_ns, None
        self.integrate(self.period_ns if step_ns is None else step_ns, wall_stale)
        self.counts['steps'] += 1
        if step_ns is not None:
            self.t_ns += step_ns

    def integrate(self, ns: int, stopped: bool = False) -> None:
        """Move the robot ``ns`` nanoseconds under the commands in effect, each delayed
        command from when it acts (zero when ``stopped``)."""
        if stopped:
            self.sim.step(0.0, 0.0, ns * 1e-9)
            return
        t0 = self.now_ns() * 1e-9
        for dt, v, w in self.filter.segments(t0, t0 + ns * 1e-9):
            self.sim.step(v, w, dt)

    def on_cmd(self, cmd: Twist | TwistStamped) -> None:
        """Take a command; in lock-step it answers the current image and triggers a step.

        A TwistStamped answers the image of its stamp: in lock-step only the answer to the
        current image steps (a late answer to an earlier one is applied, but does not step).
        """
        answers_now = True
        if isinstance(cmd, TwistStamped):
            stamp = cmd.header.stamp
            answers_now = stamp.sec * 1_000_000_000 + stamp.nanosec == self.now_ns()
            if not answers_now:
                self.counts['late_answers'] += 1
            msg = cmd.twist
        else:
            msg = cmd
        v, w = conventions.u_from_twist(msg.linear.x, msg.angular.z)
        verdict = self.filter.receive(v, w, self.now_ns() * 1e-9)
        if verdict is not Verdict.REJECTED:
            self.cmd_wall = time.monotonic()
        lim = self.filter.limits
        if verdict is Verdict.REJECTED:
            self.counts['rejected'] += 1
            self.event(
                'command', DiagnosticStatus.WARN, 'non-finite cmd_vel ignored, last command kept'
            )
            self.get_logger().warning(
                f'cmd_vel with a non-finite field (linear.x={msg.linear.x}, '
                f'angular.z={msg.angular.z}) ignored',
                throttle_duration_sec=WARN_PERIOD_S,
            )
            return
        if verdict is Verdict.CLAMPED:
            self.counts['clamped'] += 1
            self.event(
                'command',
                DiagnosticStatus.WARN,
                f'cmd_vel beyond |v| <= {lim.v_max}, |w| <= {lim.w_max}: clamped',
            )
            self.get_logger().warning(
                f'cmd_vel (v={v:.4g}, w={w:.4g}) beyond the limits |v| <= {lim.v_max}, '
                f'|w| <= {lim.w_max}: clamped',
                throttle_duration_sec=WARN_PERIOD_S,
            )
        else:
            self.event('command', DiagnosticStatus.OK, 'ok')
        if self.mode == 'lockstep' and self.started and answers_now and self.drop_timer is None:
            self.lockstep_step()

    # --- publishing ---------------------------------------------------------------------
    def publish_step(self) -> bool:
        """Clock, image, camera info, odometry and ground truth, all with one stamp (the image
        first after the clock: it is what the pipeline waits for). A dropped frame
        (``frame_drop_rate``, ``frame_drop_burst``) has everything but the image: its
        CameraInfo still tells a consumer that a frame was lost. Returns whether the image
        was published."""
        ns = self.now_ns()
        stamp = to_time_msg(ns)
        if self.pub_clock is not None:
            self.pub_clock.publish(ClockMsg(clock=stamp))
        published = not self.drops.dropped(self.counts['steps'], self.dt)
        if published:
            self.pub_image.publish(self.image_msg(stamp))
        else:
            self.counts['dropped_frames'] += 1
        self.info_msg.header.stamp = stamp
        self.pub_info.publish(self.info_msg)
        self.pub_odom.publish(self.odom_msg(stamp))
        truth = self.sim.ground_truth()
        if truth is None:
            self.event('feature', DiagnosticStatus.WARN, 'feature behind the camera')
        else:
            msg = PointStamped()
            msg.header.stamp = stamp
            msg.header.frame_id = self.frames['camera']
            msg.point.x, msg.point.y, msg.point.z = (float(c) for c in truth)
            self.pub_truth.publish(msg)
            if self.sim.feature_in_image():
                self.event('feature', DiagnosticStatus.OK, 'feature in the image')
            else:
                self.event('feature', DiagnosticStatus.WARN, 'feature outside the image')
        self.publish_diagnostics()
        return published

    def camera_info(self) -> CameraInfo:
        """CameraInfo of the simulated camera: K (focal lengths times camera_info_focal_scale),
        the lens's distortion_model and d (the images are rendered through them), P = [K | 0]."""
        c = self.sim.camera
        K = c.reported_K
        msg = CameraInfo()
        msg.header.frame_id = self.frames['camera']
        msg.width, msg.height = c.width, c.height
        msg.distortion_model = self.cfg['distortion_model']
        msg.d = [float(v) for v in self.cfg['distortion_coeffs']]
        msg.k = [float(v) for v in K.ravel()]
        msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        msg.p = [K[0, 0], 0.0, K[0, 2], 0.0, 0.0, K[1, 1], K[1, 2], 0.0, 0.0, 0.0, 1.0, 0.0]
        return msg

    def image_msg(self, stamp: Time) -> Image:
        """The current camera image as sensor_msgs/Image."""
        img = self.sim.image()
        c = self.sim.camera
        msg = Image()
        msg.header.stamp = stamp
        msg.header.frame_id = self.frames['camera']
        msg.height, msg.width = c.height, c.width
        msg.encoding = c.encoding
        msg.is_bigendian = 0
        msg.step = c.width * c.channels
        msg.data = img.tobytes()
        return msg

    def odom_msg(self, stamp: Time) -> Odometry:
        """Odometry in odom (fixed at the start pose), twist in base_link (docs/spec.md §7)."""
        x, y, yaw = self.sim.odometry()
        msg = Odometry()
        msg.header.stamp = stamp
        msg.header.frame_id = self.frames['odom']
        msg.child_frame_id = self.frames['base']
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
        q = conventions.quaternion_from_yaw(yaw)
        o = msg.pose.pose.orientation
        o.x, o.y, o.z, o.w = q
        msg.twist.twist.linear.x, msg.twist.twist.angular.z = conventions.twist_from_u(
            self.sim.v, self.sim.w
        )
        return msg

    # --- diagnostics --------------------------------------------------------------------
    def event(self, concern: str, level: int, message: str) -> None:
        """Record the current state of one concern for /diagnostics."""
        self.events[concern] = (level, message)

    def publish_diagnostics(self) -> None:
        """One DiagnosticStatus per concern, on a change or every DIAG_PERIOD_S wall seconds.

        ``stepping`` is WARN when a lock-step timeout happened since the last report.
        """
        timeouts = self.counts['lockstep_timeouts']
        warn = timeouts > self.reported_timeouts
        stepping = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        key = (tuple(sorted(self.events.items())), stepping)
        wall = time.monotonic()
        if key == self.last_diag_key and wall - self.last_diag < DIAG_PERIOD_S:
            return
        self.last_diag, self.last_diag_key = wall, key
        self.reported_timeouts = timeouts
        values = {k: str(v) for k, v in self.counts.items()}
        values['sim_time_s'] = f'{self.now_ns() * 1e-9:.6f}'
        concerns = [
            diagnostic_status(self, level, f'{concern}', message, hardware_id=HARDWARE_ID)
            for concern, (level, message) in sorted(self.events.items())
        ]
        arr = diagnostic_array(
            self,
            stepping,
            'stepping',
            f'{self.mode}, step {self.counts["steps"]}',
            values,
            HARDWARE_ID,
            more=concerns,
            stamp=to_time_msg(self.now_ns()),
        )
        self.pub_diag.publish(arr)

    # --- parameters ---------------------------------------------------------------------
    # --- runtime parameter changes (ros_params.watch_parameters) ---
    def check_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """Each value was checked (range, read-only); here what only the node knows."""
        if values['use_sim_time'] and self.mode == 'realtime':
            raise ValueError("mode 'realtime' steps on the wall clock: use_sim_time must be false")
        if values['camera_pitch'] != 0.0 and values['disc_radius_m'] > 0.0:
            raise ValueError('camera_pitch != 0 needs disc_radius_m 0 (a ground disc is level)')

    def take_change(self, values: dict[str, Any], changed: set[str]) -> None:
        """Apply accepted runtime changes."""
        self.cfg.update({k: v for k, v in values.items() if k in BY_NAME})
        self.sim.limits = self.filter.limits = limits_from(self.cfg)
        apply_base_settings(self.sim, self.cfg)
        if changed & {'frame_drop_rate', 'frame_drop_burst', 'frame_drop_burst_start'}:
            self.drops = frame_drops_from(self.cfg)
        self.filter.timeout = self.cfg['cmd_timeout']
        self.filter.delay = float(self.cfg['cmd_delay'])
        apply_camera_settings(self.sim.camera, self.cfg)
        self.info_msg = self.camera_info()
        if 'speed' in changed and self.mode == 'simtime':
            self.make_simtime_timer()
        if 'lockstep_timeout' in changed and self.mode == 'lockstep':
            self.make_timeout_timer()


def main(args: list[str] | None = None) -> int:
    """Run sim_node until SIGINT or SIGTERM (0); a bad parameter: fatal log, exit 2."""

    def usage() -> str:
        defaults = load_defaults('ibvs_sim_ros', 'sim.yaml', NODE_NAME)
        return parameter_help(NODE_NAME, PARAMS, defaults)

    return run_executable(SimNode, NODE_NAME, args, usage)


if __name__ == '__main__':
    sys.exit(main())

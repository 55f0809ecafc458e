"""controller_node in-process with test publishers: outputs, safety, fallback, parameters, signs."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest
import rclpy
import ros_harness
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped, Twist
from nav_msgs.msg import Odometry, Path
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.core.config import MODE_PRESETS, PRESET_FIELDS, ControllerConfig
from ibvs_ilqg_ros.core.planner import MpcResult
from ibvs_ilqg_ros.node_support.ros_params import load_defaults
from ibvs_ilqg_ros.nodes.controller_node import (
    PARAMS,
    ControllerNode,
    build_config,
    parameter_values,
)

PAPER_K = tuple(getattr(paper_scenario.CAMERA, k) for k in ('fx', 'fy', 'cx', 'cy'))
TARGET = paper_scenario.TARGET
START = paper_scenario.START


class Rig(ros_harness.Rig):
    """The node under test plus a test node that plays camera, perception and robot base."""

    def __init__(self, ctx, overrides: dict | None = None, K=PAPER_K):
        # the test publisher sets states at will, which no cmd_vel moved the robot to: the
        # feature filter (tested on its own below) is off unless a test turns it on; so is
        # the step for a late frame (test_a_late_frame_is_a_step_of_its_own), the features
        # coming when the test sends them, not at a camera's rate
        overrides = {'filter_gain': [1.0, 1.0, 1.0], 'frame_late': 0.0, **(overrides or {})}
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.node = ControllerNode(context=ctx, parameter_overrides=params)
        self.io = rclpy.create_node('controller_test_io', context=ctx)
        self.K = conventions.camera_matrix(*K)
        self.info_pub = self.io.create_publisher(CameraInfo, conventions.CAMERA_INFO, 10)
        self.odom_pub = self.io.create_publisher(Odometry, conventions.ODOM, 10)
        self.feature_pub = self.io.create_publisher(PointStamped, conventions.FEATURE, 10)
        self.norm_pub = self.io.create_publisher(PointStamped, conventions.FEATURE_NORMALIZED, 10)
        self.cmds: list[Twist] = []
        self.paths: list[Path] = []
        self.errors: list[Float64MultiArray] = []
        self.diags: list[DiagnosticArray] = []
        self.io.create_subscription(Twist, conventions.CMD_VEL, self.cmds.append, 100)
        self.io.create_subscription(Path, conventions.PREDICTED_PATH, self.paths.append, 100)
        self.io.create_subscription(Float64MultiArray, conventions.ERROR, self.errors.append, 100)
        self.io.create_subscription(
            DiagnosticArray, conventions.DIAGNOSTICS, self.diags.append, 100
        )
        super().__init__(ctx, self.node, self.io)
        self._count_outputs()
        self.stamp_ns = 1_000_000_000

    def camera_info(self) -> None:
        msg = CameraInfo()
        msg.width, msg.height = 640, 480
        msg.k = [float(v) for v in self.K.ravel()]
        self.info_pub.publish(msg)
        assert self.spin_until(lambda: self.node._camera is not None)

    def stamp(self):
        """The io node's clock: arrival ages are measured against it, stamps only ordered."""
        return self.io.get_clock().now().to_msg()

    def odom(self, yaw: float, stamp=None, x: float = 0.0, y: float = 0.0) -> None:
        msg = Odometry()
        msg.header.stamp = stamp or self.stamp()
        msg.header.frame_id = conventions.ODOM_FRAME
        msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
        q = msg.pose.pose.orientation
        q.x, q.y, q.z, q.w = conventions.quaternion_from_yaw(yaw)
        self.odom_pub.publish(msg)

    def feature(self, x: float, y: float, stamp=None, normalized: bool = False) -> None:
        msg = PointStamped()
        msg.header.stamp = stamp or self.stamp()
        msg.header.frame_id = conventions.CAMERA_FRAME
        if normalized:
            msg.point.x, msg.point.y = x, y
            self.norm_pub.publish(msg)
        else:
            msg.point.x, msg.point.y = conventions.normalized_to_pixel(x, y, self.K)
            self.feature_pub.publish(msg)

    def step(self, state, normalized: bool = False, with_odom: bool = True) -> Twist:
        """Odometry and feature for a paper state, one stamp; returns the answering cmd_vel."""
        n, cycles = len(self.cmds), self.solve_cycles
        stamp = self.stamp()
        if with_odom:
            self.odom(conventions.yaw_from_theta(state[2]), stamp)
        self.feature(state[0], state[1], stamp, normalized)
        assert self.spin_until(lambda: len(self.cmds) > n), 'no cmd_vel answered the feature'
        self.wait_outputs(cycles)
        assert len(self.cmds) == n + 1, 'exactly one cmd_vel per feature'
        return self.cmds[-1]

    def _count_outputs(self) -> None:
        """Count what the node publishes, per topic, and the control cycles it completes."""
        node = self.node
        self.sent = {'cmd': 0, 'path': 0, 'error': 0, 'diag': 0}
        self.solve_cycles = 0  # control cycles completed (a feature or tick answered)
        self.busy = False  # the worker is in a cycle
        topics = {
            id(node._cmd_pub): 'cmd',
            id(node._path_pub): 'path',
            id(node._error_pub): 'error',
            id(node._diag_pub): 'diag',
        }
        send, cycle = node._send, node._cycle

        def counted_send(publisher, msg) -> None:
            send(publisher, msg)
            kind = topics.get(id(publisher))
            if kind is not None:
                self.sent[kind] += 1

        def counted_cycle(solve: bool, *more) -> None:
            self.busy = True
            try:
                cycle(solve, *more)
            finally:
                self.solve_cycles += bool(solve or any(m is not None for m in more))
                self.busy = False

        node._send, node._cycle = counted_send, counted_cycle

    def wait_outputs(self, after: int, timeout: float = 10.0) -> None:
        """Until the node has completed a control cycle since ``after`` of them, is not in
        another, and every cmd_vel, path, error and diagnostics message it published has
        arrived here (what the tests read after a step)."""

        def arrived() -> bool:
            got = {
                'cmd': len(self.cmds),
                'path': len(self.paths),
                'error': len(self.errors),
                'diag': len(self.diags),
            }
            done = self.solve_cycles > after and not self.busy
            return done and all(got[k] >= v for k, v in self.sent.items())

        assert self.spin_until(arrived, timeout), ('outputs missing', self.sent)

    def last_status(self):
        return self.diags[-1].status[0]


@pytest.fixture
def rig(rclpy_context, request):
    overrides = getattr(request, 'param', None)
    r = Rig(rclpy_context, overrides)
    yield r
    r.close()


def u_of(cmd: Twist) -> np.ndarray:
    return np.array(conventions.u_from_twist(cmd.linear.x, cmd.angular.z))


def assert_safe(cmd: Twist) -> None:
    for v in (
        cmd.linear.x,
        cmd.linear.y,
        cmd.linear.z,
        cmd.angular.x,
        cmd.angular.y,
        cmd.angular.z,
    ):
        assert math.isfinite(v)
    assert abs(cmd.linear.x) <= 1.0 and abs(cmd.angular.z) <= 1.0
    assert cmd.linear.y == cmd.linear.z == cmd.angular.x == cmd.angular.y == 0.0


# ControllerConfig fields that only robust mode's solve reads (mpc._solve_box, _second_guess)
ROBUST_ONLY = {
    'al_mu',
    'al_phi',
    'al_iterations',
    'al_inner_iterations',
    'second_guess',
    'stall_px',
    'guess_iterations',
    'step_iterations',
}


def test_defaults_are_the_papers():
    defaults = load_defaults('ibvs_ilqg_ros', 'controller.yaml', 'controller_node')
    preset = set(PRESET_FIELDS)
    assert {p.name for p in PARAMS} == set(defaults) | preset, 'config file and declarations'
    assert not preset & set(defaults), 'the mode presets its fields: the file leaves them out'
    assert all(set(p) == {'mode', *PRESET_FIELDS} for p in MODE_PRESETS.values())
    assert defaults['mode'] == 'robust', 'robust is the node default'
    core = ControllerConfig.for_mode('paper')
    robust_core = ControllerConfig.for_mode('robust')
    for name, value in defaults.items():  # one default per fact: the file equals the core's
        if hasattr(core, name) and name != 'mode':  # the paper's values, written once ...
            ref = robust_core if name in ROBUST_ONLY else core  # ... robust's where only it reads
            value = tuple(value) if isinstance(value, list) else value
            assert value == getattr(ref, name), f'{name}: {value!r} != {getattr(ref, name)!r}'
    # the default mode runs the robust preset over those values
    robust = build_config(parameter_values(defaults))
    assert robust == ControllerConfig.for_mode('robust', target=robust.target)
    assert (robust.mode, robust.constraints, robust.WN, robust.max_iterations) == (
        'robust',
        'box',
        2000.0,
        30,
    )
    assert robust.second_guess is True
    assert (robust.N, robust.T, robust.W1, robust.Rw) == (20, 0.15, (1.0, 3.0, 0.5), (0.05, 0.05))
    # paper mode, one parameter away, is exactly the paper's
    cfg = build_config(parameter_values(defaults, {'mode': 'paper'}))
    assert cfg.mode == 'paper' and cfg.constraints == 'dual', 'the paper mode is its dual scheme'
    assert cfg == ControllerConfig.for_mode('paper', target=cfg.target)
    # the feature filter, on by default (docs/robust_mode.md: gain 0.1, predicted)
    assert (defaults['filter_gain'], defaults['filter_predict']) == ([0.1, 0.1, 0.1], True)
    assert (cfg.N, cfg.T, cfg.h, cfg.cost, cfg.L1, cfg.L2) == (20, 0.15, 1.0, 'lorentzian', 2, 5)
    assert cfg.W1 == (1.0, 3.0, 0.5) and cfg.Rw == (0.05, 0.05)
    assert (cfg.W2, cfg.r, cfg.WN) == (0.01, 0.001, 2.0)
    assert cfg.Qw == (2.0, 2.0, 2.0) and cfg.Pw == (1.0, 1.0, 1.0)
    assert cfg.u_min == (-1.0, -1.0) and cfg.u_max == (1.0, 1.0)
    assert cfg.target == pytest.approx(TARGET)
    # the pixel target of the config file is the normalised one through the paper's K
    pixel = build_config(
        parameter_values(defaults, {'target_type': 'pixel'}), PinholeCamera(*PAPER_K, 640, 480)
    )
    assert pixel.target == pytest.approx(TARGET, abs=1e-12)


def test_mode_presets_and_camera_info_reach_the_core_config():
    defaults = load_defaults('ibvs_ilqg_ros', 'controller.yaml', 'controller_node')
    camera = PinholeCamera(600.0, 610.0, 330.0, 250.0, 800, 600)
    robust = build_config(parameter_values(defaults, {'mode': 'robust'}), camera)
    preset = ControllerConfig.for_mode('robust')
    assert robust.mode == 'robust' and robust.constraints == 'box'
    assert (robust.WN, robust.max_iterations) == (preset.WN, preset.max_iterations)
    assert (robust.fx, robust.fy, robust.cx, robust.cy) == (600.0, 610.0, 330.0, 250.0)
    assert (robust.width, robust.height) == (800.0, 600.0)
    # an explicit value overrides the preset, whatever it is (the paper's 2.0 included)
    for wn in (50.0, 2.0):
        assert build_config(parameter_values(defaults, {'WN': wn})).WN == wn
    paper_box = build_config(parameter_values(defaults, {'mode': 'paper', 'constraints': 'box'}))
    assert (paper_box.mode, paper_box.constraints, paper_box.WN) == ('paper', 'box', 2.0)
    # the robust knobs reach the core, both ways
    knobs = {
        'second_guess': False,
        'stall_px': 12.0,
        'guess_iterations': 7,
        'al_inner_iterations': 4,
        'step_iterations': 60,
    }
    tuned = build_config(parameter_values(defaults, knobs))
    assert {k: getattr(tuned, k) for k in knobs} == knobs and tuned.mode == 'robust'
    with pytest.raises(ValueError, match='margin'):  # the core validates the whole config
        build_config(
            parameter_values(defaults, {'margin': 300.0}), replace(camera, width=400, height=300)
        )


def test_startup_refuses_bad_parameters(rclpy_context):
    with pytest.raises(ParameterException, match='T out of range'):  # the descriptor's range
        ControllerNode(context=rclpy_context, parameter_overrides=[Parameter('T', value=-0.1)])
    with pytest.raises(ValueError, match='trigger'):  # choices, by Param.check
        ControllerNode(
            context=rclpy_context, parameter_overrides=[Parameter('trigger', value='sometimes')]
        )
    with pytest.raises(ValueError, match='u_min'):  # each in range, inconsistent together
        ControllerNode(
            context=rclpy_context,
            parameter_overrides=[
                Parameter('u_min', value=[0.5, -1.0]),
                Parameter('u_max', value=[0.2, 1.0]),
            ],
        )


def test_paper_start_gives_bounded_command_path_error_and_diagnostics(rig):
    rig.camera_info()
    for _ in range(3):
        cmd = rig.step(START)
        assert_safe(cmd)
    assert cmd.linear.x > 0.1, 'the paper start needs the robot to move towards the feature'
    path = rig.paths[-1]
    assert path.header.frame_id == conventions.ODOM_FRAME and len(path.poses) == 21
    p0 = path.poses[0].pose.position
    assert (p0.x, p0.y) == (0.0, 0.0)
    assert path.poses[1].pose.position.x > 0.0  # moving forward first
    err = rig.errors[-1]
    assert err.layout.dim[0].label == ','.join(conventions.ERROR_FIELDS)
    assert len(err.data) == len(conventions.ERROR_FIELDS) and all(map(math.isfinite, err.data))
    np.testing.assert_allclose(err.data[1:4], np.subtract(START, TARGET), atol=1e-9)
    np.testing.assert_allclose(err.data[4:6], [-542.5 * 0.5, -542.5 * -0.25], atol=1e-6)
    assert err.data[0] == pytest.approx(
        path.header.stamp.sec + path.header.stamp.nanosec * 1e-9, abs=1e-6
    )
    assert err.data[8] >= 1 and err.data[6] > 0.0
    status = rig.last_status()
    assert status.level == DiagnosticStatus.OK and status.message == 'controlling'
    keys = {kv.key for kv in status.values}
    assert {'error', 'cost', 'iterations', 'solve_ms', 'mode'} <= keys


@pytest.mark.parametrize(
    'state',
    [
        (-1.5, 0.9, -3.0),
        (1.5, 0.01, 3.1),
        (0.0, 5.0, 0.0),
        (0.59, 0.44, 2.0),
        (-0.6, 0.001, -2.5),
        (0.0, 0.35, math.pi / 4 + math.pi),
    ],
)
def test_extreme_states_still_give_bounded_finite_commands(rclpy_context, state):
    # a robust solve at these states took > 0.5 s on a loaded 2-core machine, so the watchdog
    # held with an extra zero before the answer: the timeouts are not under test here
    rig = Rig(rclpy_context, {'feature_timeout': 5.0, 'odom_timeout': 5.0})
    try:
        rig.camera_info()
        for _ in range(2):
            assert_safe(rig.step(state))
    finally:
        rig.close()


def test_bad_features_give_zero_without_crashing(rig):
    rig.camera_info()
    rig.step(START)
    for state in [
        (0.1, -0.2, 0.0),
        (float('nan'), 0.2, 0.0),
        (0.1, float('inf'), 0.0),
        (0.1, -0.5, 0.0),  # above the horizon beyond horizon_band: no depth at all
    ]:
        cmd = rig.step(state)
        assert_safe(cmd)
        assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
        message = rig.last_status().message  # y <= 0: bad feature; not finite: refused
        assert 'bad feature' in message or 'refused feature' in message
    assert_safe(rig.step(START))
    assert rig.cmds[-1].linear.x > 0.0, 'recovers on a good feature'


@pytest.mark.parametrize('mode', ['paper', 'robust'])
@pytest.mark.parametrize('K', [PAPER_K, (542.5, 542.5, 320.0, 240.0)])
def test_feature_to_the_right_turns_the_robot_right(rclpy_context, K, mode):
    """Camera x > 0 is to the robot's right; turning right is paper w > 0, angular.z < 0.

    The heading is not weighted here (W1[2] = 0), so only the feature decides the turn.
    """
    rig = Rig(rclpy_context, {'mode': mode, 'W1': [1.0, 3.0, 0.0]}, K=K)
    try:
        rig.camera_info()
        right = rig.step((0.15, TARGET[1], TARGET[2]))
        rig.node.policy.controller.reset()
        left = rig.step((-0.15, TARGET[1], TARGET[2]))
        assert right.angular.z < -0.05 and left.angular.z > 0.05
        if K[0] > 0:  # the usual camera: the feature right of the centre column
            assert conventions.normalized_to_pixel(0.15, 0.35, rig.K)[0] > K[2]
    finally:
        rig.close()


def test_normalized_input(rclpy_context):
    rig = Rig(rclpy_context, {'input': 'normalized'})
    try:
        rig.camera_info()
        cmd = rig.step(START, normalized=True)
        assert_safe(cmd)
        assert cmd.linear.x > 0.1
        np.testing.assert_allclose(rig.errors[-1].data[1:4], np.subtract(START, TARGET), atol=1e-12)
    finally:
        rig.close()


def test_zero_without_camera_info_or_odometry(rig):
    cmd = rig.step(START, with_odom=False)  # neither camera_info nor odometry yet
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    assert 'camera_info' in rig.last_status().message
    rig.camera_info()
    cmd = rig.step(START, with_odom=False)
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    assert 'odometry' in rig.last_status().message
    assert rig.step(START).linear.x > 0.0


@pytest.mark.parametrize('rig', [{'odom_timeout': 0.2, 'sync_timeout': 0.0}], indirect=True)
def test_stale_odometry_gives_zero_and_recovers(rig):
    rig.camera_info()
    assert rig.step(START).linear.x > 0.0
    rig.spin_for(0.3)  # odometry ages past its timeout; features keep coming
    for _ in range(2):
        n = len(rig.cmds)
        rig.feature(*START[:2])
        assert rig.spin_until(lambda n=n: len(rig.cmds) > n)
        cmd = rig.cmds[-1]
        assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    status = rig.last_status()
    assert status.level == DiagnosticStatus.WARN and 'odometry stale' in status.message
    assert rig.step(START).linear.x > 0.0, 'fresh odometry: controlling again'
    assert rig.last_status().message == 'controlling'


@pytest.mark.parametrize('rig', [{'feature_timeout': 0.2}], indirect=True)
def test_feature_loss_sends_one_zero_then_holds_until_it_returns(rig):
    rig.camera_info()
    rig.step(START)
    assert rig.cmds[-1].linear.x > 0.0
    n = len(rig.cmds)
    rig.spin_for(0.6)  # no feature: lost after 0.2 s
    assert len(rig.cmds) == n + 1, 'one zero command when the feature is lost, then silence'
    assert (rig.cmds[-1].linear.x, rig.cmds[-1].angular.z) == (0.0, 0.0)
    assert 'feature stale' in rig.last_status().message
    cmd = rig.step(START)
    assert cmd.linear.x > 0.0, 'controls again when the feature returns'


def failing_result(N: int = 20) -> MpcResult:
    nan = np.full(2, np.nan)
    return MpcResult(
        u=np.zeros(2),
        u_unclamped=nan,
        states=np.full((N + 1, 3), np.nan),
        inputs=np.full((N, 2), np.nan),
        cost=math.inf,
        iterations=3,
        regularization=1e10,
        input_bound_excess=0.0,
        converged=False,
        success=False,
        solve_time_s=0.001,
        message='forced failure (test)',
    )


def test_failed_solve_falls_back_to_the_previous_plan_then_zero(rig):
    rig.camera_info()
    rig.step(START)
    plan = rig.node.policy.fallback._inputs.copy()
    assert np.all(np.isfinite(plan))
    rig.node.policy.controller.solve = lambda *args: failing_result()
    cmd = rig.step(START)
    # the plan's velocity over the gains identified so far (the rig's robot stands still)
    gains = rig.node.policy.actuation.gains
    np.testing.assert_allclose(u_of(cmd), np.clip(plan[1] / gains, -1.0, 1.0), atol=1e-12)
    status = rig.last_status()
    assert status.level == DiagnosticStatus.WARN and 'previous plan' in status.message
    assert 'forced failure' in {kv.key: kv.value for kv in status.values}['fallback']
    assert all(map(math.isfinite, rig.errors[-1].data))

    def boom(*args):
        raise RuntimeError('solver exploded')

    rig.node.policy.controller.solve = boom
    rig.node.policy.fallback.clear()  # no valid plan left: zero
    cmd = rig.step(START)
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    assert 'zero' in rig.last_status().message
    assert 'solver exploded' in {kv.key: kv.value for kv in rig.last_status().values}['fallback']


def test_non_finite_success_is_treated_as_failure(rig):
    rig.camera_info()
    bad = failing_result()
    bad.success, bad.u = True, np.array([np.nan, 0.3])
    rig.node.policy.controller.solve = lambda *args: bad
    cmd = rig.step(START)
    assert_safe(cmd)
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    assert 'non-finite' in {kv.key: kv.value for kv in rig.last_status().values}['fallback']


def test_infeasible_plan_is_applied_but_reported(rig):
    rig.camera_info()
    real_solve = rig.node.policy.controller.solve

    def infeasible(*args):
        res = real_solve(*args)
        res.feasible, res.pixel_bound_excess = False, 42.0
        return res

    rig.node.policy.controller.solve = infeasible
    cmd = rig.step(START)
    assert_safe(cmd)
    assert cmd.linear.x > 0.0, 'the plan is still the best there is: applied'
    status = rig.last_status()
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == DiagnosticStatus.WARN and 'infeasible' in status.message
    assert values['pixel_bound_excess_px'] == '42.000' and values['infeasible_plans'] == '1'


def test_runtime_parameter_changes(rig):
    rig.camera_info()
    rig.step(START)
    # accepted: the target moves at the next solve
    res = rig.node.set_parameters(
        [Parameter('target_theta', value=0.3), Parameter('target_x', value=0.1)]
    )
    assert all(r.successful for r in res)
    rig.step(START)
    assert rig.node.policy.controller.config.target == pytest.approx((0.1, 0.35, 0.3))
    np.testing.assert_allclose(
        rig.errors[-1].data[1:4], np.subtract(START, (0.1, 0.35, 0.3)), atol=1e-12
    )
    # rejected with a reason, nothing changes
    for name, value, why in [
        ('N', 0, 'N'),
        ('target_y', -0.2, 'target_y'),
        ('u_max', [-2.0, 1.0], 'u_min'),
        ('Rw', [0.05], 'Rw'),
        ('cost', 'cubic', 'cost'),
        ('resume_tolerance_px', 0.1, 'resume'),
    ]:
        res = rig.node.set_parameters([Parameter(name, value=value)])
        assert not res[0].successful and why in res[0].reason, (name, res[0].reason)
    res = rig.node.set_parameters([Parameter('input', value='normalized')])
    assert not res[0].successful  # read-only
    rig.step(START)
    cfg = rig.node.policy.controller.config
    assert (cfg.N, cfg.u_max, cfg.Rw, cfg.cost) == (20, (1.0, 1.0), (0.05, 0.05), 'lorentzian')
    assert rig.node.get_parameter('N').value == 20
    # a horizon change is valid and shows in the plan's length
    assert rig.node.set_parameters([Parameter('N', value=8)])[0].successful
    rig.step(START)
    assert len(rig.paths[-1].poses) == 9
    # the mode switch: one parameter, the core's preset follows (robust by default)
    cfg = rig.node.policy.controller.config
    assert (cfg.mode, cfg.constraints) == ('robust', 'box')
    assert rig.node.set_parameters([Parameter('mode', value='paper')])[0].successful
    assert_safe(rig.step(START))
    cfg = rig.node.policy.controller.config
    assert (cfg.mode, cfg.constraints, cfg.WN, cfg.N) == ('paper', 'dual', 2.0, 8)
    assert 'paper' in {kv.key: kv.value for kv in rig.last_status().values}['mode']
    assert rig.node.set_parameters([Parameter('mode', value='robust')])[0].successful
    assert_safe(rig.step(START))
    cfg = rig.node.policy.controller.config
    assert (cfg.mode, cfg.constraints, cfg.WN, cfg.N) == ('robust', 'box', 2000.0, 8)
    assert 'robust' in {kv.key: kv.value for kv in rig.last_status().values}['mode']


@pytest.mark.parametrize(
    'rig', [{'target_type': 'pixel', 'target_px': 300.0, 'target_py': 100.0}], indirect=True
)
def test_pixel_target_through_camera_info(rig):
    rig.camera_info()
    rig.step(START)
    x, y = conventions.pixel_to_normalized(300.0, 100.0, rig.K)
    assert rig.node.policy.controller.config.target == pytest.approx((x, y, math.pi / 4))
    assert rig.errors[-1].data[4] == pytest.approx(
        conventions.normalized_to_pixel(*START[:2], rig.K)[0] - 300.0
    )
    # a pixel target above the horizon is refused with the reason
    res = rig.node.set_parameters([Parameter('target_py', value=400.0)])
    assert not res[0].successful and 'target' in res[0].reason


def test_goal_reached_holds_and_reports(rig):
    rig.camera_info()
    cmd = rig.step(TARGET)
    assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
    status = rig.last_status()
    assert status.level == DiagnosticStatus.OK and 'goal reached' in status.message
    near = (TARGET[0] + 0.7 / 542.5, TARGET[1], TARGET[2])  # 0.7 px: inside the resume band
    assert (rig.step(near).linear.x, rig.cmds[-1].angular.z) == (0.0, 0.0)
    far = (TARGET[0] + 10.0 / 542.5, TARGET[1], TARGET[2])  # 10 px: resumes once it lasts
    for _ in range(4):  # resume_steps = 5 (config/controller.yaml): a lasting error
        assert (rig.step(far).linear.x, rig.cmds[-1].angular.z) == (0.0, 0.0)
    assert rig.step(far).angular.z != 0.0
    # 'controlling' (or, on a loaded machine, 'controlling, step overran the period')
    assert rig.last_status().message.startswith('controlling')


@pytest.mark.parametrize('rig', [{'stop_at_goal': False}], indirect=True)
def test_keep_regulating_at_the_goal(rig):
    rig.camera_info()
    rig.step(TARGET)
    assert 'goal reached, regulating' in rig.last_status().message
    assert rig.errors[-1].data[8] >= 1  # it solved


@pytest.mark.parametrize('rig', [{'trigger': 'timer', 'rate': 20.0}], indirect=True)
def test_timer_trigger(rig):
    rig.camera_info()
    stamp = rig.stamp()
    rig.odom(conventions.yaw_from_theta(START[2]), stamp)
    rig.feature(*START[:2], stamp)
    rig.spin_for(0.4)  # inside the 0.5 s feature timeout
    moving = [c for c in rig.cmds if c.linear.x > 0.0]
    assert 4 <= len(moving) <= 10, f'{len(moving)} commands in 0.4 s at 20 Hz'
    assert all(math.isfinite(c.linear.x) and abs(c.linear.x) <= 1.0 for c in rig.cmds)
    rig.spin_for(0.3)  # past the feature timeout: one zero, then the ticks stay silent
    n = len(rig.cmds)
    assert (rig.cmds[-1].linear.x, rig.cmds[-1].angular.z) == (0.0, 0.0)
    rig.spin_for(0.3)
    assert len(rig.cmds) == n, 'a hold sends one zero, not one per tick'
    assert 'feature stale' in rig.last_status().message


@pytest.mark.parametrize('rig', [{'feature_timeout': 5.0}], indirect=True)
def test_slow_solve_takes_the_latest_feature_and_never_queues(rig):
    """Features at 100 Hz, a 0.2 s solve: callbacks keep running and the next solve answers the
    newest feature, not the backlog."""
    rig.camera_info()
    rig.step(START)
    real_solve = rig.node.policy.controller.solve

    def slow(*args):
        time.sleep(0.2)
        return real_solve(*args)

    rig.node.policy.controller.solve = slow
    n_cmds, n_errors = len(rig.cmds), len(rig.errors)
    stamps = []
    for _ in range(50):  # 0.5 s of features, each with its odometry
        stamp = rig.stamp()
        stamps.append(stamp.sec + stamp.nanosec * 1e-9)
        rig.odom(conventions.yaw_from_theta(START[2]), stamp)
        rig.feature(*START[:2], stamp)
        rig.spin_for(0.01)
    # callbacks run during solves: the last feature reaches the node while it still solves
    # (0.2 s a solve), not after a backlog (waited for, not slept: a loaded machine)
    assert rig.spin_until(lambda: abs(rig.node._feature.stamp - stamps[-1]) < 1e-6, 0.15), (
        'callbacks ran during solves'
    )
    rig.node.policy.controller.solve = real_solve
    rig.spin_for(0.5)
    answered = len(rig.cmds) - n_cmds
    assert 1 <= answered <= 5, f'{answered} commands for 50 features: it queued'
    assert rig.errors[-1].data[0] == pytest.approx(stamps[-1], abs=1e-6), 'the newest answered'
    assert len(rig.errors) - n_errors == answered


def test_works_on_a_multithreaded_executor(rclpy_context):
    from rclpy.executors import MultiThreadedExecutor

    # Under this executor an answer here once took > 0.5 s on a loaded 2-core machine (about
    # 1 run in 12), so the watchdog held with an extra zero: the timeouts are not under test
    rig = Rig(rclpy_context, {'feature_timeout': 5.0, 'odom_timeout': 5.0})
    try:
        rig.executor.remove_node(rig.node)
        rig.executor.remove_node(rig.io)
        rig.executor.shutdown()
        rig.executor = MultiThreadedExecutor(num_threads=2, context=rclpy_context)
        rig.executor.add_node(rig.node)
        rig.executor.add_node(rig.io)
        rig.camera_info()
        for _ in range(3):
            cmd = rig.step(START)
            assert_safe(cmd)
        assert cmd.linear.x > 0.0
    finally:
        rig.close()


@pytest.mark.parametrize('gain', [0.1, 1.0])
def test_feature_filter_averages_noisy_features(rclpy_context, gain):
    """Noisy features of a robot standing at the target: the state the node uses (ibvs/error)
    varies far less than the measurement with the default gain 0.1, and is it with gain 1."""
    wide = {
        'goal_tolerance_px': 20.0,
        'goal_tolerance_deg': 5.0,  # always at the goal: u = 0
        'resume_tolerance_px': 50.0,
        'resume_tolerance_deg': 10.0,
    }
    rig = Rig(rclpy_context, {**wide, 'filter_gain': [gain] * 3})
    try:
        assert rig.node.get_parameter('filter_predict').value is True  # the default
        rig.camera_info()
        rng = np.random.default_rng(4)
        raw, used = [], []
        for _ in range(80):
            state = np.array(TARGET) + rng.normal(0.0, [2.0 / 542.5, 2.0 / 542.5, 0.01])
            cmd = rig.step(state)
            assert (cmd.linear.x, cmd.angular.z) == (0.0, 0.0)
            raw.append(state - TARGET)
            used.append(rig.errors[-1].data[1:4])
        raw, used = np.array(raw)[20:], np.array(used)[20:]
        if gain == 1.0:
            np.testing.assert_allclose(used, raw, atol=1e-9)
        else:  # a first-order filter of gain g keeps g / (2 - g) of the variance: ~0.05
            ratio = np.var(used, axis=0) / np.var(raw, axis=0)
            assert np.all(ratio < 0.2), ratio
        # a feature loss resets it: the first state after the loss is the raw one
        n = len(rig.cmds)  # past feature_timeout: the hold's one zero, then the next feature
        assert rig.spin_until(lambda: len(rig.cmds) > n, 3.0)
        assert rig.spin_until(lambda: 'feature stale' in rig.last_status().message)
        state = np.array(TARGET) + np.array([3.0 / 542.5, 0.0, 0.0])
        rig.step(state)
        np.testing.assert_allclose(rig.errors[-1].data[1:4], state - TARGET, atol=1e-9)
    finally:
        rig.close()


def test_feature_filter_parameters_are_validated(rig):
    for value in ([0.0, 0.1, 0.1], [0.1, 0.1], [0.1, 0.1, 1.5]):
        res = rig.node.set_parameters([Parameter('filter_gain', value=value)])
        assert not res[0].successful and 'filter_gain' in res[0].reason, (value, res[0].reason)
    assert rig.node.set_parameters([Parameter('filter_gain', value=[0.2, 0.3, 1.0])])[0].successful
    assert rig.node.set_parameters([Parameter('filter_predict', value=False)])[0].successful
    rig.camera_info()
    rig.step(START)
    filt = rig.node.policy.filter
    assert tuple(filt.gain) == (0.2, 0.3, 1.0) and not filt.predict


def test_a_late_frame_is_a_step_of_its_own(rclpy_context):
    """A frame that does not come half a period after its time: the node steps without it
    (the policy's dead reckoning, a WARN), once per missing frame, until the feature counts as
    lost (feature_timeout): then it holds with zero."""
    T = 0.15
    rig = Rig(rclpy_context, {'frame_late': 0.5, 'feature_timeout': 0.5, 'odom_timeout': 60.0})
    try:
        rig.camera_info()
        rig.step(START)
        n = len(rig.cmds)
        t0 = time.monotonic()
        assert rig.spin_until(lambda: len(rig.cmds) > n, 2.0)
        first = time.monotonic() - t0
        assert first >= 1.5 * T - 0.05, f'a late step {first:.3f} s after the frame'
        assert np.any(u_of(rig.cmds[n]) != 0.0), 'the plan for now, not a stop'

        def reckoned() -> bool:
            return any('dead reckoning' in d.status[0].message for d in rig.diags)

        assert rig.spin_until(reckoned, 1.0), [d.status[0].message for d in rig.diags][-3:]
        # until the feature is lost: zero, and the hold says why
        assert rig.spin_until(lambda: 'feature stale' in rig.last_status().message, 3.0)
        late_steps = len(rig.cmds) - n
        assert 1 <= late_steps <= 4, late_steps  # one per missing frame up to 0.5 s
        assert np.all(u_of(rig.cmds[-1]) == 0.0)
        assert_safe(rig.cmds[-1])
    finally:
        rig.close()

"""The simulator's effects of a real base and camera: command delay, speed gains, frames that go
missing, CameraInfo calibration errors; sim_node's parameters as documented."""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml
from conftest import REPO

from ibvs_ilqg_ros.common import conventions, frame_loss
from ibvs_ilqg_ros.common.geometry import Pose
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_sim_ros.core.frame_drops import FrameDrops
from ibvs_sim_ros.core.robot import CommandFilter, Limits
from ibvs_sim_ros.core.simulator import Camera, Simulator

K_PAPER = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)


def test_a_delayed_command_acts_after_the_delay_and_zero_before():
    f = CommandFilter(Limits(), timeout=10.0, delay=0.3)
    f.receive(0.5, 0.2, now=1.0)
    assert f.command(1.0) == (0.0, 0.0)
    assert f.command(1.29) == (0.0, 0.0)
    f.receive(-0.4, 0.1, now=1.2)
    assert f.command(1.3) == (0.5, 0.2)
    assert f.command(1.45) == (0.5, 0.2)
    assert f.command(1.5) == (-0.4, 0.1)
    assert f.command(2.0) == (-0.4, 0.1)


def test_no_delay_is_the_last_command_and_the_watchdog_still_counts_arrivals():
    f = CommandFilter(Limits(), timeout=0.5, delay=0.0)
    f.receive(2.0, -0.3, now=0.0)  # clamped to v_max
    assert f.command(0.0) == (1.0, -0.3)
    assert f.command(0.6) == (0.0, 0.0), 'timed out'
    with pytest.raises(ValueError, match='cmd_delay'):
        CommandFilter(Limits(), timeout=0.5, delay=-1.0)


def test_camera_info_reports_scaled_focal_lengths_while_images_use_the_true_ones():
    K = conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)
    cam = Camera(K=K, info_focal_scale=0.95)
    np.testing.assert_allclose(cam.reported_K[[0, 1], [0, 1]], [-515.375, -515.375])
    np.testing.assert_allclose(cam.reported_K[:, 2], K[:, 2])
    np.testing.assert_array_equal(cam.K, K)
    with pytest.raises(ValueError, match='camera_info_focal_scale'):
        Camera(K=K, info_focal_scale=0.0)


def test_sim_node_publishes_the_scaled_camera_info_and_delays_commands(rclpy_context):
    from rclpy.parameter import Parameter

    from ibvs_sim_ros.nodes.sim_node import SimNode

    node = SimNode(
        context=rclpy_context,
        parameter_overrides=[
            Parameter('mode', value='simtime'),
            Parameter('camera_info_focal_scale', value=1.05),
            Parameter('cmd_delay', value=0.15),
        ],
    )
    try:
        k = node.camera_info().k
        assert k[0] == pytest.approx(-542.5 * 1.05) and k[4] == pytest.approx(-542.5 * 1.05)
        assert node.sim.camera.K[0, 0] == -542.5
        assert node.filter.delay == 0.15
        res = node.set_parameters([Parameter('camera_info_focal_scale', value=0.9)])
        assert res[0].successful
        assert node.info_msg.k[0] == pytest.approx(-542.5 * 0.9)
    finally:
        node.destroy_node()


def test_the_base_moves_at_gain_times_the_command_then_under_the_acceleration_limit():
    sim = Simulator(
        Pose(0.0, 0.0, 0.0),
        [[0.0, 5.0]],
        1.0,
        Camera(K=K_PAPER),
        Limits(a_max=1.0),
        linear_gain=1.1,
        angular_gain=0.85,
    )
    applied = [sim.step(0.5, 0.4, 0.15) for _ in range(6)]
    v = [a[0] for a in applied]
    # the gain scales the command, the limit bounds the change of the real velocity
    np.testing.assert_allclose(v, [0.15, 0.30, 0.45, 0.55, 0.55, 0.55])
    np.testing.assert_allclose([a[1] for a in applied], 0.85 * 0.4)  # alpha unlimited
    with pytest.raises(ValueError, match='angular_gain'):
        sim.set_gains(1.0, 0.0)


def test_frame_drops_follow_the_seed_and_the_step_not_the_call_order():
    d = FrameDrops(rate=0.2, seed=7)
    first = [d.dropped(k, 0.15) for k in range(400)]
    again = [FrameDrops(rate=0.2, seed=7).dropped(k, 0.15) for k in reversed(range(400))][::-1]
    other = [FrameDrops(rate=0.2, seed=8).dropped(k, 0.15) for k in range(400)]
    assert first == again and first != other
    assert not first[0], 'frame 0 is never dropped (the lock-step start gate answers it)'
    assert 0.14 < np.mean(first) < 0.26
    assert not any(FrameDrops().dropped(k, 0.15) for k in range(100))


def test_the_simulator_loses_the_frames_the_ros_free_loop_loses():
    """With one seed sim_node and closed_loop.run drop the same frames, so a run through the
    nodes compares with the ROS-free run start by start (before, the simulator drew its own)."""
    for seed in (3, 23004):
        expected = cl.frame_drops(cl.LoopConfig(drop_rate=0.2, drop_burst=5, seed=seed), 400)
        start = frame_loss.burst_first_step(seed, 400) * 0.15  # as evaluate_pipeline.py sets it
        sim = FrameDrops(rate=0.2, burst=5, burst_start=start, seed=seed)
        assert [sim.dropped(k, 0.15) for k in range(400)] == expected.tolist()
        assert 60 < expected.sum() < 100
    late = FrameDrops(rate=0.2, seed=3)  # asked first for a late frame: the same draws
    assert [late.dropped(k, 0.15) for k in (900, *range(400))][1:] == list(
        cl.frame_drops(cl.LoopConfig(drop_rate=0.2, seed=3), 400)
    )


def test_a_delayed_command_sent_between_two_steps_acts_from_its_time():
    f = CommandFilter(Limits(), timeout=10.0, delay=0.15)
    f.receive(0.4, 0.0, now=1.0)
    f.receive(0.9, 0.1, now=1.075)  # a late frame's answer, half a period on
    assert f.segments(1.0, 1.15) == [pytest.approx((0.15, 0.0, 0.0))]
    pieces = f.segments(1.15, 1.3)
    assert pieces == [pytest.approx((0.075, 0.4, 0.0)), pytest.approx((0.075, 0.9, 0.1))]
    assert f.segments(1.3, 1.45) == [pytest.approx((0.15, 0.9, 0.1))]


def test_a_burst_drops_k_frames_in_a_row_once_from_its_start():
    d = FrameDrops(burst=5, burst_start=1.5)
    drops = [k for k in range(100) if d.dropped(k, 0.15)]
    assert drops == [10, 11, 12, 13, 14]
    assert [k for k in range(20) if FrameDrops(burst=2).dropped(k, 0.15)] == [1, 2]
    with pytest.raises(ValueError, match='frame_drop_rate'):
        FrameDrops(rate=1.0)


def test_camera_info_reports_a_moved_principal_point():
    cam = Camera(K=K_PAPER, info_principal_offset=(10.0, -8.0))
    np.testing.assert_allclose(cam.reported_K[:2, 2], [330.0, 232.0])
    np.testing.assert_array_equal(cam.K, K_PAPER)


def _lockstep_with_drops(ctx, steps, late_answers=None, **overrides):
    """Lock-step answered on every image (and, with a list ``late_answers``, on every /clock
    that comes without an image: its stamps are appended); returns (image stamps, odometry,
    sim counts)."""
    from geometry_msgs.msg import Twist
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from ros_harness import Rig
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image

    from ibvs_sim_ros.nodes.sim_node import SIM_START_NS, SimNode

    late = 0.5 if late_answers is not None else 0.0  # 0: nobody answers a dropped frame
    kw = {'mode': 'lockstep', 'lockstep_timeout': 30.0, 'lockstep_late_answer': late}
    kw.update(overrides)
    sim = SimNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in kw.items()])
    node = Node('answers', context=ctx)
    pub = node.create_publisher(Twist, conventions.CMD_VEL, 10)
    images: list[int] = []
    odom: list[Odometry] = []

    def on_image(msg: Image) -> None:
        images.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        t = Twist()
        t.linear.x, t.angular.z = conventions.twist_from_u(0.1 * len(images), 0.0)
        pub.publish(t)

    def on_clock(msg: Clock) -> None:
        ns = msg.clock.sec * 10**9 + msg.clock.nanosec
        if late_answers is not None and (ns - SIM_START_NS) % 150_000_000:  # between frames
            late_answers.append(ns)
            t = Twist()
            t.linear.x, t.angular.z = conventions.twist_from_u(0.9, 0.0)
            pub.publish(t)

    node.create_subscription(Image, conventions.IMAGE, on_image, 10)
    node.create_subscription(Odometry, conventions.ODOM, odom.append, 10)
    node.create_subscription(Clock, conventions.CLOCK, on_clock, 10)
    rig = Rig(ctx, sim, node)
    try:
        rig.spin_until(lambda: sim.counts['steps'] >= steps, 15.0, period=0.01)
        counts = dict(sim.counts)
    finally:
        rig.close()
    return images, odom, counts


def test_lockstep_steps_on_over_dropped_frames_with_the_last_command(rclpy_context):
    """A dropped frame is never answered: lock-step steps on at once (no timeout: it is 30 s
    here), the base keeping the last command; odometry comes for every step."""
    from ibvs_sim_ros.nodes.sim_node import SIM_START_NS

    images, odom, counts = _lockstep_with_drops(
        rclpy_context, 12, frame_drop_burst=3, frame_drop_burst_start=0.6
    )
    period = 150_000_000
    steps_seen = [(s - SIM_START_NS) // period for s in images]
    assert steps_seen[:9] == [0, 1, 2, 3, 7, 8, 9, 10, 11][: len(steps_seen[:9])]
    assert 4 not in steps_seen and 5 not in steps_seen and 6 not in steps_seen
    assert counts['lockstep_timeouts'] == 0 and counts['dropped_frames'] == 3
    v = [conventions.u_from_twist(m.twist.twist.linear.x, m.twist.twist.angular.z)[0] for m in odom]
    # the answer to image 3 (the 4th: 0.4 m/s) acts over steps 3..6, the dropped ones included
    np.testing.assert_allclose(v[4:8], [0.4, 0.4, 0.4, 0.4])
    assert v[8] == pytest.approx(0.5)


def test_lockstep_waits_half_a_period_into_a_dropped_frame_for_its_late_answer(rclpy_context):
    """With ``lockstep_late_answer`` 0.5 a dropped frame's step stops half a period in, on
    /clock, for the command a controller sends for a late frame; that command acts for the
    rest of the period, without a timeout."""
    from ibvs_sim_ros.nodes.sim_node import SIM_START_NS

    late: list[int] = []
    images, odom, counts = _lockstep_with_drops(
        rclpy_context, 8, late, frame_drop_burst=1, frame_drop_burst_start=0.6
    )
    period = 150_000_000
    assert counts['lockstep_timeouts'] == 0 and counts['dropped_frames'] == 1
    assert [(t - SIM_START_NS) / period for t in late] == [4.5]  # frame 4's, half a period on
    steps_seen = [(s - SIM_START_NS) // period for s in images]
    assert 4 not in steps_seen and 5 in steps_seen  # the next frame on the grid again
    v = [conventions.u_from_twist(m.twist.twist.linear.x, m.twist.twist.angular.z)[0] for m in odom]
    assert v[5] == pytest.approx(0.9)  # the late answer acts until frame 5 answers


def test_a_late_answer_under_a_delay_acts_within_the_next_step(rclpy_context):
    """With ``cmd_delay`` one period, the answer to a dropped frame (sent half a period in)
    acts half a period into the next step, as in the ROS-free plant (before, the simulator
    held each step's first command and the answer never acted: the next one replaced it)."""
    late: list[int] = []
    _, odom, counts = _lockstep_with_drops(
        rclpy_context, 8, late, frame_drop_burst=1, frame_drop_burst_start=0.6, cmd_delay=0.15
    )
    assert counts['lockstep_timeouts'] == 0 and len(late) == 1
    v = [conventions.u_from_twist(m.twist.twist.linear.x, m.twist.twist.angular.z)[0] for m in odom]
    # image k's answer 0.1 (k + 1) acts from step k + 1; the late one (0.9) from step 5.5
    np.testing.assert_allclose(v[2:8], [0.1, 0.2, 0.3, 0.4, 0.9, 0.5])


def test_random_drops_in_lockstep_neither_stall_nor_time_out(rclpy_context):
    images, _, counts = _lockstep_with_drops(rclpy_context, 40, frame_drop_rate=0.3, seed=3)
    expected = [k for k in range(41) if not FrameDrops(rate=0.3, seed=3).dropped(k, 0.15)]
    assert counts['dropped_frames'] == 41 - len(expected) > 5
    assert counts['lockstep_timeouts'] == 0
    assert len(images) >= len(expected) - 1


def _sim_param_table() -> dict[str, str]:
    """msg_conventions.md's sim_node parameter table: name -> default cell."""
    text = (REPO / 'msg_conventions.md').read_text()
    section = text.split('### sim_node')[1].split('\n### ')[0]
    table = section.split('**Parameters**')[1]
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if len(cells) >= 2 and cells[0].startswith('`'):
            for name in re.findall(r'`([a-z_0-9]+)`', cells[0]):
                rows[name] = cells[1]
    return rows


def test_sim_node_parameters_agree_with_config_and_msg_conventions():
    """Each declared parameter has its default in config/sim.yaml and a row in
    msg_conventions.md, and nothing else is there; the new effects' defaults agree."""
    from ibvs_sim_ros.nodes.sim_node import PARAMS

    cfg = yaml.safe_load((REPO / 'ibvs_sim_ros' / 'config' / 'sim.yaml').read_text())
    defaults = cfg['sim_node']['ros__parameters']
    declared = {p.name for p in PARAMS}
    assert declared == set(defaults)
    table = _sim_param_table()
    assert set(table) == declared
    for name in (
        'linear_gain',
        'angular_gain',
        'frame_drop_rate',
        'frame_drop_burst',
        'frame_drop_burst_start',
        'camera_info_principal_offset',
    ):
        cell = table[name]
        value = yaml.safe_load(cell if cell.startswith('[') else cell.split(',')[0])
        assert value == defaults[name], name


def test_a_pitched_camera_sees_the_feature_higher_and_the_truth_stays_level():
    from ibvs_ilqg_ros.common.geometry import pose_from_paper_state

    state = np.array([0.1, 0.2, 0.0])
    pose = pose_from_paper_state(state, np.array([0.0, 0.0]), 1.0)
    sim = Simulator(pose, [[0.0, 0.0]], 1.0, Camera(K=K_PAPER, pitch_deg=5.0))
    np.testing.assert_allclose(sim.ground_truth(), state, atol=1e-12)
    xc, yc, zc = sim.camera_points()[0]
    phi = np.radians(5.0)  # the level ray (x, y, 1) in axes pitched down by phi
    zp = np.sin(phi) * 0.2 + np.cos(phi)
    np.testing.assert_allclose(
        [xc / zc, yc / zc], [0.1 / zp, (np.cos(phi) * 0.2 - np.sin(phi)) / zp]
    )
    assert yc / zc < 0.2  # pitched down: the ground feature is seen nearer the horizon
    with pytest.raises(ValueError, match='camera_pitch'):
        Camera(K=K_PAPER, pitch_deg=50.0)


def test_step_timing_jitters_within_its_bound_reproducibly():
    from ibvs_sim_ros.core.step_timing import StepTiming

    t = StepTiming(0.15, 0.03, seed=4)
    ns = [t.step_ns(k) for k in range(500)]
    assert ns == [StepTiming(0.15, 0.03, seed=4).step_ns(k) for k in range(500)]
    assert 120_000_000 <= min(ns) < 125_000_000 and 175_000_000 < max(ns) <= 180_000_000
    assert StepTiming(0.15).step_ns(7) == 150_000_000
    with pytest.raises(ValueError, match='period_jitter'):
        StepTiming(0.15, 0.15)


def test_lockstep_period_jitter_moves_the_stamps_and_the_robot_by_each_steps_length(
    rclpy_context,
):
    from ibvs_sim_ros.core.step_timing import StepTiming
    from ibvs_sim_ros.nodes.sim_node import SIM_START_NS

    images, odom, counts = _lockstep_with_drops(rclpy_context, 8, period_jitter=0.03, seed=9)
    timing = StepTiming(0.15, 0.03, seed=9)
    expected = np.cumsum([SIM_START_NS] + [timing.step_ns(k) for k in range(7)])
    assert images[:8] == expected.tolist()
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in odom[:8]]
    assert stamps == expected.tolist()
    # the robot drove straight at 0.1 k m/s over step k (answer k to image k, no delay)
    x = [m.pose.pose.position.x for m in odom[:8]]
    steps = np.diff(expected) * 1e-9
    np.testing.assert_allclose(np.diff(x), 0.1 * np.arange(1, 8) * steps, atol=1e-9)


def test_period_jitter_is_refused_in_realtime(rclpy_context):
    from rclpy.parameter import Parameter

    from ibvs_sim_ros.nodes.sim_node import SimNode

    with pytest.raises(ValueError, match='period_jitter'):
        SimNode(context=rclpy_context, parameter_overrides=[Parameter('period_jitter', value=0.01)])


def test_runtime_changes_of_the_effects_apply_or_are_refused(rclpy_context):
    from rclpy.parameter import Parameter

    from ibvs_sim_ros.nodes.sim_node import SimNode

    sim = SimNode(context=rclpy_context, parameter_overrides=[Parameter('mode', value='simtime')])
    try:
        ok = sim.set_parameters(
            [Parameter('angular_gain', value=0.85), Parameter('frame_drop_rate', value=0.2)]
        )
        assert all(r.successful for r in ok)
        assert sim.sim.angular_gain == 0.85 and sim.drops.rate == 0.2
        (res,) = sim.set_parameters([Parameter('camera_pitch', value=3.0)])
        assert res.successful and sim.sim.camera.pitch_deg == 3.0
        for name, value in [('disc_radius_m', 0.1), ('linear_gain', 0.0), ('period_jitter', 0.01)]:
            (res,) = sim.set_parameters([Parameter(name, value=value)])
            assert not res.successful and res.reason, name
        assert sim.sim.camera.disc_radius_m == 0.0 and sim.sim.linear_gain == 1.0
    finally:
        sim.destroy_node()

"""Identifying a base (tools/base_identification.py) on synthetic plants: the simulator's core
stepped as sim_node steps in simulated time, and a base with its own fast control loop,
noisy odometry and commands at any phase; the excitation's bounds; the params file."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.geometry import Pose
from ibvs_ilqg_ros.tools import base_identification as bi
from ibvs_sim_ros.core.robot import CommandFilter, Limits
from ibvs_sim_ros.core.simulator import Camera, Simulator

CFG = bi.ExcitationConfig()


def sim_plant(delay: float, gains: tuple[float, float], a_max: float, alpha_max: float = 0.0):
    """sim_node in simtime as a plant: one step per 0.15 s; the command is sent on each step
    (the sender's clock is the simulator's) and stamped with that step's time."""
    T = 0.15
    sim = Simulator(
        Pose(0.0, 0.0, 0.0),
        [[0.0, 5.0]],
        1.0,
        Camera(K=conventions.camera_matrix(-542.5, -542.5, 320.0, 240.0)),
        Limits(a_max=a_max, alpha_max=alpha_max),
        linear_gain=gains[0],
        angular_gain=gains[1],
    )
    filt = CommandFilter(sim.limits, timeout=10.0, delay=delay)
    segs = bi.excitation(CFG)
    s = bi.Samples()
    t = 0.0
    s.add_odom(t, *sim.odometry())
    while t < bi.duration(segs) + CFG.rest:
        vx, wz = bi.command_at(segs, t)
        s.add_sent(t, vx, wz)
        filt.receive(*conventions.u_from_twist(vx, wz), now=t)
        sim.step(*filt.command(t), T)
        t = round(t + T, 9)
        s.add_odom(t, *sim.odometry())
    return s


def test_the_simulators_base_is_identified_exactly():
    s = sim_plant(0.15, (1.1, 0.85), a_max=1.0)
    r = bi.identify(s)
    assert r.delay == pytest.approx(0.15, abs=1e-9)
    assert r.delay_best_range[0] < r.delay  # on ticks, shorter delays act alike: said so
    assert r.linear_gain.value == pytest.approx(1.1, rel=1e-6)
    assert r.angular_gain.value == pytest.approx(0.85, rel=1e-6)
    assert r.a_max.value == pytest.approx(1.0, rel=1e-6)
    assert math.isinf(r.alpha_max.value), 'no angular limit in this plant'
    assert r.alpha_bound > 5.0  # the turn reversal happened within one tick
    assert r.span_s < 30.0


@pytest.mark.parametrize('delay', [0.0, 0.3])
def test_the_delay_is_read_in_whole_ticks_on_a_tick_plant(delay):
    s = sim_plant(delay, (1.0, 1.0), a_max=0.5, alpha_max=1.5)
    r = bi.identify(s)
    assert r.delay == pytest.approx(delay, abs=1e-9)
    assert r.a_max.value == pytest.approx(0.5, rel=1e-6)
    assert r.alpha_max.value == pytest.approx(1.5, rel=1e-6)


def fast_base(delay: float, gains, a_max: float, alpha_max: float, noise: float, seed: int = 0):
    """A base with a 100 Hz velocity loop, odometry at 50 Hz with noise (m, rad), and
    commands at 20 Hz sent at a phase of their own."""
    rng = np.random.default_rng(seed)
    segs = bi.excitation(CFG)
    end = bi.duration(segs) + CFG.rest
    sends = np.arange(0.0137, end, 0.05)
    cmds = [bi.command_at(segs, t) for t in sends]
    s = bi.Samples()
    for t, (v, w) in zip(sends, cmds, strict=True):
        s.add_sent(t, v, w)
    x = y = yaw = 0.0
    vel = np.zeros(2)
    dt = 0.01
    for k in range(int(end / dt) + 1):
        t = k * dt
        if k % 2 == 0:
            n = rng.normal(0.0, noise, 3) if noise else np.zeros(3)
            s.add_odom(t, x + n[0], y + n[1], yaw + n[2])
        i = np.searchsorted(sends + delay, t + 1e-9, side='right') - 1
        u = np.array(cmds[i]) if i >= 0 else np.zeros(2)
        target = np.array(gains) * u
        step = np.array([a_max, alpha_max]) * dt
        vel = np.clip(target, vel - step, vel + step)
        x += vel[0] * dt * math.cos(yaw + 0.5 * vel[1] * dt)
        y += vel[0] * dt * math.sin(yaw + 0.5 * vel[1] * dt)
        yaw += vel[1] * dt
    return s


def test_a_base_of_its_own_timing_and_noisy_odometry_is_identified_within_tolerance():
    s = fast_base(0.093, (0.9, 1.15), a_max=0.8, alpha_max=2.0, noise=0.0005)
    r = bi.identify(s)
    assert r.delay == pytest.approx(0.093, abs=0.015)
    assert r.delay_interval[0] <= r.delay <= r.delay_interval[1]
    assert r.linear_gain.value == pytest.approx(0.9, rel=0.03)
    assert r.angular_gain.value == pytest.approx(1.15, rel=0.03)
    assert r.a_max.value == pytest.approx(0.8, rel=0.15)
    assert r.alpha_max.value == pytest.approx(2.0, rel=0.15)
    # the stated 1-sigma is an honest spread: the error within a few sigma
    assert abs(r.linear_gain.value - 0.9) < 5 * r.linear_gain.sigma + 0.01


def test_the_excitation_stays_within_its_bounds():
    segs = bi.excitation(bi.ExcitationConfig(max_speed=0.5, max_turn=0.8, max_distance=0.4))
    assert max(abs(s.v) for s in segs) == 0.5 and max(abs(s.wz) for s in segs) == 0.8
    # forward then back: the planned excursion of the first leg at 2.5 x the commanded speed
    first = [b.start - a.start for a, b in zip(segs, segs[1:], strict=False) if a.v > 0]
    assert 2.5 * 0.5 * first[0] <= 0.4 + 1e-9
    assert bi.command_at(segs, -1.0) == bi.command_at(segs, 1e6) == (0.0, 0.0)
    assert bi.duration(segs) < 30.0
    with pytest.raises(ValueError, match='max_speed'):
        bi.ExcitationConfig(max_speed=0.0)


def test_the_guard_stops_a_robot_that_strays_or_whose_odometry_stops():
    g = bi.Guard(max_distance=1.0, odom_timeout=0.5)
    assert g.check(10.0, None, 0.0, 0.0) == 'no odometry'
    assert g.check(10.0, 9.9, 2.0, 3.0) == ''  # the start
    assert g.check(10.1, 10.0, 2.5, 3.5) == ''
    assert 'from the start' in g.check(10.2, 10.1, 3.0, 3.5)
    assert 'no odometry for' in g.check(11.0, 10.1, 2.0, 3.0)


def test_the_params_file_is_a_controller_params_file_with_the_figures_as_comments():
    r = bi.identify(sim_plant(0.15, (1.1, 0.85), a_max=1.0))
    text = bi.params_file(r)
    values = yaml.safe_load(text)['controller_node']['ros__parameters']
    assert values == {'actuation_delay': 0.15, 'a_max': 1.0, 'alpha_max': 0.0}
    assert '#   angular_gain: 0.8500' in text and 'none seen' in text


def test_too_little_data_is_refused():
    s = bi.Samples()
    s.add_odom(0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match='too few samples'):
        bi.identify(s)

"""How fast the simulator renders and steps: core frames and in-process lock-step.

    bash scripts/env.sh python scripts/bench_sim.py [--steps 300] [--out FILE.json]

Core: ``render.render`` on 640 x 480 with the paper's intrinsics in the cases a run meets (clean
mono8 disc, Gaussian noise sigma 5, bgr8, a 0.2 m ground disc), and one ``Simulator`` step plus
its image. Node: ``sim_node`` in lock-step with a driver node in one process and one executor
that answers every image with a Twist at once, so steps/s is the ceiling the simulator sets on a
lock-step run (image (de)serialising and DDS transport included). Prints a table and saves the
figures as JSON (default docs/sim_benchmark.json) with the load average: the machine is shared,
so the figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import timeit
from pathlib import Path

import numpy as np
import rclpy
from geometry_msgs.msg import Twist
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from ibvs_ilqg_ros.common import conventions, paper_scenario
from ibvs_ilqg_ros.common.geometry import pose_from_paper_state
from ibvs_sim_ros.core.render import render
from ibvs_sim_ros.core.simulator import Camera, Simulator

REPO = Path(__file__).resolve().parents[1]
K = paper_scenario.K  # docs/spec.md §1


def best_ms(fn, number: int = 50, repeat: int = 5) -> float:
    """Best-of-repeat mean wall time of fn in ms (the least disturbed by other load)."""
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e3


def core() -> dict[str, float]:
    """Milliseconds per frame of render() and of one Simulator step + image."""
    p = np.array([[5.0, 1.0, 10.0]])  # the paper's start: feature 10 m ahead, 5 m right
    rng = np.random.default_rng(0)
    out = {
        'render_mono8_ms': best_ms(lambda: render(p, K)),
        'render_noise5_ms': best_ms(lambda: render(p, K, noise_sigma=5.0, rng=rng)),
        'render_bgr8_ms': best_ms(lambda: render(p, K, encoding='bgr8')),
        'render_ground_disc_ms': best_ms(lambda: render(p, K, disc_radius_m=0.2)),
    }
    sim = Simulator(
        pose_from_paper_state([0.5, 0.1, 0.0], [0.0, 0.0], 1.0), [[0.0, 0.0]], 1.0, Camera(K=K)
    )

    def step() -> None:
        sim.step(0.0, 0.0, 0.15)  # stays at the start: the feature stays in view
        sim.image()

    out['simulator_step_and_image_ms'] = best_ms(step)
    return out


def lockstep(steps: int, noise: float) -> dict[str, float]:
    """Steps per wall second of sim_node in lock-step, answered at once by a driver node."""
    from ibvs_sim_ros.nodes.sim_node import SimNode

    ctx = Context()
    rclpy.init(context=ctx)
    sim = SimNode(
        context=ctx,
        parameter_overrides=[
            Parameter('mode', value='lockstep'),
            Parameter('noise_sigma', value=noise),
        ],
    )
    drv = Node('bench_driver', context=ctx)
    pub = drv.create_publisher(Twist, conventions.CMD_VEL, 10)
    stamps: list[float] = []

    def on_image(_msg: Image) -> None:
        stamps.append(time.perf_counter())
        t = Twist()
        t.linear.x, t.angular.z = conventions.twist_from_u(0.2, 0.05)
        pub.publish(t)

    drv.create_subscription(Image, conventions.IMAGE, on_image, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sim)
    ex.add_node(drv)
    end = time.monotonic() + 120.0
    try:
        while len(stamps) < steps + 1 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.1)
        timeouts = sim.counts['lockstep_timeouts']
    finally:
        ex.shutdown()
        sim.destroy_node()
        drv.destroy_node()
        rclpy.shutdown(context=ctx)
    n = len(stamps) - 1
    return {'steps': n, 'steps_per_s': n / (stamps[-1] - stamps[0]), 'lockstep_timeouts': timeouts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--steps', type=int, default=300)
    ap.add_argument('--out', type=Path, default=REPO / 'docs' / 'sim_benchmark.json')
    args = ap.parse_args()
    result = {
        'core': core(),
        'lockstep_clean': lockstep(args.steps, 0.0),
        'lockstep_noise5': lockstep(args.steps, 5.0),
        'load_average': os.getloadavg(),
        'cpus': os.cpu_count(),
        'machine': platform.platform(),
        'python': platform.python_version(),
    }
    for k, v in result['core'].items():
        print(f'{k:32s} {v:8.3f}')
    for k in ('lockstep_clean', 'lockstep_noise5'):
        r = result[k]
        print(
            f'{k + " steps/s":32s} {r["steps_per_s"]:8.1f}   ({r["steps"]} steps, '
            f'{r["lockstep_timeouts"]} timeouts)'
        )
    print(f'load average {result["load_average"]} on {result["cpus"]} CPUs (shared machine)')
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(f'saved {args.out}')


if __name__ == '__main__':
    main()

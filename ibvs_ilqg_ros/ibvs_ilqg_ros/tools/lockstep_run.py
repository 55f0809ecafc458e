"""One run of the real nodes in lock-step, in this process: sim_node, perception_node,
controller_node on one executor, simulated time, until the goal holds, the feature leaves the
image, or the time limit.

Used by ``scripts/evaluate_pipeline.py``: the shipped system measured from the same starts and
with the same effects as the ROS-free loop (``tools/evaluation.py``). Parameters are each node's
``config/*.yaml`` with overrides (``orchestration.node_params``, as ``scripts/run_demo.py``),
and each node is made by ``orchestration.create_in_process`` with the same ``--ros-args`` a
process would get.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped, Twist
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.tools.orchestration import (
    DEMO_NODES,
    create_in_process,
    node_params,
    ros_args,
    write_params,
)

# Repeats of the first frame that are start-up (the nodes connecting, the controller loading
# its solver) before they count towards ``max_timeouts``.
START_GRACE = 3


@dataclass
class LockstepResult:
    """What the run did, from the simulator's ground truth (paper states, one per step)."""

    states: list[np.ndarray] = field(default_factory=list)
    commands: list[tuple[float, float]] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    timeouts: int = 0  # lock-step steps taken without an answer
    start_repeats: int = 0  # times the first frame was published again, never answered
    dropped_frames: int = 0  # steps whose image the simulator did not publish


def run_lockstep(
    params: dict[str, dict[str, Any]],
    done,
    max_steps: int,
    wall_limit_s: float = 600.0,
    max_timeouts: int | None = None,
) -> LockstepResult:
    """Run the three nodes with ``params`` (per node name) until ``done(states)``,
    ``max_steps`` ground-truth states or, with ``max_timeouts``, that many lock-step timeouts
    (the pipeline stopped answering: perception lost the feature, the controller holds) or
    as many repeats of the unanswered first frame beyond the first ``START_GRACE`` (the
    feature is never found: a marker too far to decode); the nodes and the context are
    destroyed afterwards."""
    ctx = Context()
    rclpy.init(context=ctx)
    out = LockstepResult()
    nodes = []
    executor = SingleThreadedExecutor(context=ctx)
    t0 = time.monotonic()
    try:
        with tempfile.TemporaryDirectory(prefix='ibvs_lockstep_') as tmp:
            for spec in DEMO_NODES:
                merged = node_params(spec, sets=params.get(spec.name, {}))
                path = write_params(Path(tmp) / f'{spec.name}.yaml', merged)
                node = create_in_process(spec, ros_args(path, use_sim_time=True), ctx)
                nodes.append(node)
                executor.add_node(node)
        io = rclpy.create_node('lockstep_io', context=ctx)
        nodes.append(io)
        executor.add_node(io)

        def on_truth(m: PointStamped) -> None:
            out.states.append(np.array([m.point.x, m.point.y, m.point.z]))

        def on_cmd(m: Twist) -> None:
            out.commands.append(conventions.u_from_twist(m.linear.x, m.angular.z))

        def on_error(m: Float64MultiArray) -> None:
            i = conventions.ERROR_FIELDS.index('solve_ms')
            if len(m.data) > i and m.data[i] > 0.0:
                out.solve_ms.append(float(m.data[i]))

        io.create_subscription(PointStamped, conventions.GROUND_TRUTH, on_truth, 100)
        io.create_subscription(Twist, conventions.CMD_VEL, on_cmd, 100)
        io.create_subscription(Float64MultiArray, conventions.ERROR, on_error, 100)
        sim = nodes[0]
        while (
            len(out.states) < max_steps
            and not done(out.states)
            and time.monotonic() - t0 < wall_limit_s
            and (
                max_timeouts is None
                or (
                    sim.counts['lockstep_timeouts'] < max_timeouts
                    and sim.counts['start_repeats'] < max_timeouts + START_GRACE
                )
            )
        ):
            executor.spin_once(timeout_sec=0.05)
        out.timeouts = int(nodes[0].counts['lockstep_timeouts'])
        out.dropped_frames = int(nodes[0].counts['dropped_frames'])
        out.start_repeats = int(nodes[0].counts['start_repeats'])
    finally:
        for n in nodes:
            executor.remove_node(n)
            n.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=ctx)
    out.wall_s = time.monotonic() - t0
    return out


def settle_watch(target: np.ndarray, fx: float, fy: float, px: float, deg: float, steps: int):
    """``done(states)``: the last ``steps`` states inside (px, deg) of ``target``."""

    def done(states: list[np.ndarray]) -> bool:
        if len(states) < steps:
            return False
        for s in states[-steps:]:
            e = s - target
            if math.hypot(fx * e[0], fy * e[1]) >= px:
                return False
            if abs(math.degrees(conventions.wrap_angle(float(e[2])))) >= deg:
                return False
        return True

    return done

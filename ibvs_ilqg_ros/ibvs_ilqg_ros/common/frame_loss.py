"""Which camera frames go missing: the draws the ROS-free loop and the simulator share.

Frame k of a run seeded ``seed`` is missing when the k-th number of the stream
``(seed, DROP_STREAM)`` is below the drop rate; a burst's first step is the next number of that
stream after the run's frame draws, in ``BURST_STEPS``. ``core/closed_loop.py`` (``frame_drops``)
and the simulator (``ibvs_sim_ros/ibvs_sim_ros/core/frame_drops.py``) both draw from here, so a
start of the ROS-free loop and of sim_node with the same seed lose the same frames, and a run
through the nodes can be compared with the ROS-free run start by start. No rclpy.
"""

from __future__ import annotations

import numpy as np

DROP_STREAM = 7919  # the stream's second seed word: apart from any other stream of the seed
BURST_STEPS = (5, 61)  # a burst's first step is drawn in 5..60 (the manoeuvre)


def frame_draws(seed: int, n: int) -> np.ndarray:
    """The uniform draws of frames 0..n-1 (a prefix of any longer draw of the same seed)."""
    return np.random.default_rng([int(seed), DROP_STREAM]).random(int(n))


def burst_first_step(seed: int, n_steps: int) -> int:
    """The first step of a burst in a run of ``n_steps`` frames (drawn after their draws)."""
    rng = np.random.default_rng([int(seed), DROP_STREAM])
    rng.random(int(n_steps))
    return int(rng.integers(*BURST_STEPS))

"""The seeded set of random start states the evaluation and the benchmarks share.

``scripts/evaluate_controller.py`` runs its closed loops from them and ``scripts/bench_solver.py``
solves its OCPs at them, so both measure on the same distribution (docs/robust_mode.md).
"""

from __future__ import annotations

import math

import numpy as np

from ibvs_ilqg_ros.core.visibility import ImageBounds, in_view


def random_starts(n: int, seed: int, bounds: ImageBounds) -> np.ndarray:
    """``n`` starts ``(n, 3)`` (``n = 0`` too): x in [-0.5, 0.5], y in [0.08, 0.4], theta in
    [-pi/3, pi/3], in view."""
    rng = np.random.default_rng(seed)
    out: list[np.ndarray] = []
    while len(out) < n:
        s = np.array(
            [rng.uniform(-0.5, 0.5), rng.uniform(0.08, 0.4), rng.uniform(-math.pi / 3, math.pi / 3)]
        )
        if in_view(s, bounds, bounds.margin):
            out.append(s)
    return np.array(out).reshape(-1, 3)

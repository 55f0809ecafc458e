"""PNG plots of a closed-loop run, made from its bag (any bag the recorder or run_demo wrote).

``make_plots(run, out_dir)`` writes ``image_plane.png`` (feature pixels from ``feature``, start,
target, image border), ``world_path.png`` (robot path from ``odom``), ``error.png``
(``ibvs/error`` against time) and ``inputs.png`` (``cmd_vel`` as the paper's (v, w) against
time); a figure whose topic is absent is skipped with a note. Used by ``scripts/plot_bag.py``
and ``scripts/run_demo.py``. Needs matplotlib (an optional extra).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ibvs_ilqg_ros.common.conventions import normalized_to_pixel  # noqa: E402
from ibvs_ilqg_ros.tools.bag_io import Run  # noqa: E402


def sim_time_of(run: Run, recv_s: np.ndarray) -> tuple[np.ndarray, str]:
    """Reception times mapped to simulated time through ``/clock`` (else seconds from start)."""
    if len(run.clock) >= 2:
        return np.interp(recv_s, run.clock[:, 0], run.clock[:, 1]), 'simulated time (s)'
    return recv_s - run.start_recv_s, 'wall time since start (s)'


def target_pixel(run: Run) -> np.ndarray | None:
    """The target in pixels, p* = p - e_px, from the error rows whose stamp matches a feature."""
    if not len(run.error) or not len(run.feature):
        return None
    by_stamp = {round(s, 6): (px, py) for _, s, px, py in run.feature}
    t = [
        (by_stamp[k][0] - ex, by_stamp[k][1] - ey)
        for k, ex, ey in zip(
            np.round(run.column('stamp_s'), 6),
            run.column('ex_px'),
            run.column('ey_px'),
            strict=True,
        )
        if k in by_stamp
    ]
    return np.median(np.asarray(t), axis=0) if t else None


def plot_image_plane(run: Run, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 5.5))
    px, py = run.feature[:, 2], run.feature[:, 3]
    if run.image_size is not None:
        w, h = run.image_size
        ax.add_patch(
            plt.Rectangle(
                (0, 0), w, h, fill=False, color='0.3', lw=1.5, label=f'image border {w} x {h}'
            )
        )
    if len(run.truth) and run.K is not None:
        # The true feature through K (eq 1), also where the camera cannot see it.
        tx, ty = normalized_to_pixel(run.truth[:, 2], run.truth[:, 3], run.K)
        ax.plot(tx, ty, '--', color='tab:orange', lw=1.0, label='true feature (sim)')
    ax.plot(px, py, '-', color='tab:blue', lw=1.2, label='feature (perception)')
    ax.plot(px[0], py[0], 'o', color='tab:green', ms=8, label='start')
    ax.plot(px[-1], py[-1], 's', color='tab:blue', ms=6, label='end')
    tgt = target_pixel(run)
    if tgt is not None:
        ax.plot(*tgt, 'x', color='tab:red', ms=12, mew=2.5, label='target')
    ax.set_xlabel('px')
    ax.set_ylabel('py')
    ax.invert_yaxis()  # image rows grow downwards
    ax.set_aspect('equal')
    ax.legend(loc='best', fontsize=8)
    ax.set_title('Image-plane trajectory of the feature')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_world_path(run: Run, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 6))
    x, y, yaw = run.odom[:, 2], run.odom[:, 3], run.odom[:, 4]
    ax.plot(x, y, '-', color='tab:blue', lw=1.2, label='robot (odom)')
    step = max(1, len(x) // 25)
    ax.quiver(
        x[::step],
        y[::step],
        np.cos(yaw[::step]),
        np.sin(yaw[::step]),
        angles='xy',
        scale=30,
        width=0.003,
        color='tab:blue',
        alpha=0.6,
    )
    ax.plot(x[0], y[0], 'o', color='tab:green', ms=8, label='start')
    ax.plot(x[-1], y[-1], 's', color='tab:red', ms=7, label='end')
    ax.set_xlabel('x (m, odom: forward at the start)')
    ax.set_ylabel('y (m, odom: left at the start)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    ax.set_title('Robot path on the ground plane')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_error(run: Run, path: Path) -> None:
    t = run.column('stamp_s')
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for ax, name, label in ((axes[0], 'ex_px', 'e_x (px)'), (axes[1], 'ey_px', 'e_y (px)')):
        ax.plot(t, run.column(name), lw=1.2)
        ax.axhline(0.0, color='0.5', lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[2].plot(t, np.degrees(run.column('etheta')), lw=1.2, color='tab:purple')
    axes[2].axhline(0.0, color='0.5', lw=0.8)
    axes[2].set_ylabel('e_theta (deg)')
    axes[2].set_xlabel('feature stamp (s)')
    axes[2].grid(alpha=0.3)
    axes[0].set_title('Error e = X - X* (ibvs/error)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_inputs(run: Run, path: Path) -> None:
    t, xlabel = sim_time_of(run, run.cmd[:, 0])
    fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for ax, col, label in ((axes[0], 1, 'v (m/s)'), (axes[1], 2, 'w (rad/s, paper sign)')):
        ax.step(t, run.cmd[:, col], where='post', lw=1.2)
        ax.axhline(0.0, color='0.5', lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel(xlabel)
    axes[0].set_title('Inputs u = (v, w) from cmd_vel')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_plots(run: Run, out_dir: str | Path) -> list[Path]:
    """Every figure the bag has data for; returns the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = (
        ('image_plane.png', run.feature, plot_image_plane),
        ('world_path.png', run.odom, plot_world_path),
        ('error.png', run.error, plot_error),
        ('inputs.png', run.cmd, plot_inputs),
    )
    written = []
    for name, data, plot in figures:
        if not len(data):
            print(f'bag_plots: no data for {name}, skipped', file=sys.stderr)
            continue
        plot(run, out / name)
        written.append(out / name)
    return written

"""PNG figures of a closed-loop run from its bag, each with the limits it is judged against.

``image_plane.png``: the feature's pixels from ``feature`` (true feature dashed where the sim
recorded it), start, end, target, image border, and a zoom on the target. ``world_path.png``:
the robot's path from ``odom`` with start, end, the target pose and the feature (placed from
``sim/ground_truth``). ``error.png``: ``ibvs/error`` against time with the goal tolerance.
``inputs.png``: ``cmd_vel`` as the paper's (v, w) with ``u_min``/``u_max``, and the
accelerations with their limits where any are set. Used by scripts/run_demo.py and
scripts/plot_bag.py; needs matplotlib (a development dependency). No rclpy import.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.geometry import Pose, pose_from_paper_state
from ibvs_ilqg_ros.tools.bag_io import Run
from ibvs_ilqg_ros.tools.run_summary import Goal


@dataclass(frozen=True)
class PlotContext:
    """The limits and targets the figures draw (from the run's parameters)."""

    u_min: tuple[float, float] = (-1.0, -1.0)
    u_max: tuple[float, float] = (1.0, 1.0)
    accel_max: tuple[float, float] = (0.0, 0.0)  # (a, alpha) limits, 0 = none
    target: tuple[float, float, float] | None = None  # normalised (x*, y*) and theta*
    target_px: tuple[float, float] | None = None  # pixel target (target_type pixel)
    h: float = 1.0
    goal: Goal = Goal()
    source: str = 'defaults'


def plot_context(
    params: Mapping[str, Mapping[str, Any]], goal: Goal, source: str = ''
) -> PlotContext:
    """The context from the nodes' parameters ({node name: {parameter: value}})."""
    ctl = params.get('controller_node', {})
    sim = params.get('sim_node', {})

    def pair(d: Mapping[str, Any], name: str, default: tuple[float, float]) -> tuple[float, float]:
        v = d.get(name)
        return (float(v[0]), float(v[1])) if v is not None else default

    # the tighter of the controller's and the simulator's acceleration limits (0 = none)
    limits = []
    for a, b in (('a_max', 'alpha_max'),):
        for d in (ctl, sim):
            if a in d or b in d:
                limits.append((float(d.get(a, 0.0) or 0.0), float(d.get(b, 0.0) or 0.0)))
    accel = tuple(min((lim[i] for lim in limits if lim[i] > 0), default=0.0) for i in range(2))
    target = target_px = None
    if 'target_theta' in ctl:
        target = (float(ctl['target_x']), float(ctl['target_y']), float(ctl['target_theta']))
        if ctl.get('target_type') == 'pixel':
            target_px = (float(ctl['target_px']), float(ctl['target_py']))
    return PlotContext(
        u_min=pair(ctl, 'u_min', (-1.0, -1.0)),
        u_max=pair(ctl, 'u_max', (1.0, 1.0)),
        accel_max=accel,
        target=target,
        target_px=target_px,
        h=float(ctl.get('h', sim.get('camera_height', 1.0))),
        goal=goal,
        source=source or 'the run',
    )


def _plt():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def sim_time_of(run: Run, recv_s: np.ndarray) -> tuple[np.ndarray, str]:
    """Reception times mapped to simulated time through ``/clock`` (else seconds from start)."""
    if len(run.clock) >= 2:
        return np.interp(recv_s, run.clock[:, 0], run.clock[:, 1]), 'simulated time (s)'
    return recv_s - run.start_recv_s, 'wall time since start (s)'


def target_pixel(run: Run, ctx: PlotContext | None = None) -> np.ndarray | None:
    """The target in pixels: from the parameters through K, else p* = p - e_px from the error
    rows whose stamp matches a feature."""
    if ctx is not None and run.K is not None:
        if ctx.target_px is not None:
            return np.array(ctx.target_px)
        if ctx.target is not None:
            return np.array(conventions.normalized_to_pixel(*ctx.target[:2], run.K))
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


def plot_image_plane(run: Run, path: Path, ctx: PlotContext) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 6))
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
        tx, ty = conventions.normalized_to_pixel(run.truth[:, 2], run.truth[:, 3], run.K)
        ax.plot(tx, ty, '--', color='tab:orange', lw=1.0, label='true feature (sim)')
    ax.plot(px, py, '-', color='tab:blue', lw=1.2, label='feature (perception)')
    tgt = target_pixel(run, ctx)
    if tgt is not None:
        ax.plot(*tgt, 'x', color='tab:red', ms=12, mew=2.0, zorder=3, label='target')
    ax.plot(px[0], py[0], 'o', color='tab:green', ms=9, zorder=4, label='start')
    end = dict(marker='o', mfc='none', mec='k', mew=1.6, ms=13, ls='none', zorder=5)
    ax.plot(px[-1], py[-1], label=f'end ({px[-1]:.1f}, {py[-1]:.1f})', **end)
    ax.set_xlabel('px')
    ax.set_ylabel('py')
    ax.invert_yaxis()  # image rows grow downwards
    ax.set_aspect('equal')
    ax.legend(loc='upper right', fontsize=8)
    ax.set_title('Image-plane trajectory of the feature')
    if tgt is not None:  # the end against the target, which share a pixel at this scale
        r = max(5.0 * ctx.goal.px_tol, 2.0 * float(np.hypot(px[-1] - tgt[0], py[-1] - tgt[1])))
        zoom = ax.inset_axes(_emptiest_corner(ax, px, py))
        zoom.plot(px, py, '-', color='tab:blue', lw=1.0)
        zoom.add_patch(
            plt.Circle(tgt, ctx.goal.px_tol, fill=False, color='tab:red', ls=':', lw=1.0)
        )
        zoom.plot(*tgt, 'x', color='tab:red', ms=10, mew=2.0, zorder=3)
        zoom.plot(px[-1], py[-1], **end)
        zoom.set_xlim(tgt[0] - r, tgt[0] + r)
        zoom.set_ylim(tgt[1] + r, tgt[1] - r)
        zoom.set_aspect('equal')
        zoom.tick_params(labelsize=6)
        zoom.set_title(f'target, goal {ctx.goal.px_tol:g} px (dotted)', fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _emptiest_corner(ax: Any, px: np.ndarray, py: np.ndarray) -> list[float]:
    """An inset's [x0, y0, w, h] (axes fraction) in the corner with fewest trajectory points
    (the legend holds the upper right)."""
    fig = ax.get_figure()
    fig.canvas.draw()  # settle the limits of the equal aspect
    frac = ax.transAxes.inverted().transform(ax.transData.transform(np.column_stack((px, py))))
    size = 0.3
    corners = ([0.03, 0.05], [0.67, 0.05], [0.03, 0.62])  # lower left, lower right, upper left
    counts = [
        np.sum(
            (frac[:, 0] > x0 - 0.02)
            & (frac[:, 0] < x0 + size + 0.02)
            & (frac[:, 1] > y0 - 0.02)
            & (frac[:, 1] < y0 + size + 0.06)
        )
        for x0, y0 in corners
    ]
    x0, y0 = corners[int(np.argmin(counts))]
    return [x0, y0, size, size]


def _odom_origin(run: Run, h: float) -> tuple[float, float] | None:
    """World (X, Z) of the odom origin, with the feature at the world origin: from the first
    ground-truth state whose stamp has an odometry sample (geometry.odom_pose inverted)."""
    if not len(run.truth) or not len(run.odom):
        return None
    odom = {round(s, 6): (x, y) for _, s, x, y, _ in run.odom}
    for _, stamp, x, y, theta in run.truth:
        o = odom.get(round(stamp, 6))
        if o is not None and y > 0:
            w = pose_from_paper_state(np.array([x, y, theta]), np.zeros(2), h)
            return w.X + o[1], w.Z - o[0]
    return None


def _in_odom(pose: Pose, origin: tuple[float, float]) -> tuple[float, float, float]:
    return pose.Z - origin[1], -(pose.X - origin[0]), -pose.theta


def plot_world_path(run: Run, path: Path, ctx: PlotContext) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 6.5))
    x, y, yaw = run.odom[:, 2], run.odom[:, 3], run.odom[:, 4]
    ax.plot(x, y, '-', color='tab:blue', lw=1.2, label='robot (odom)')
    step = max(1, len(x) // 25)
    arrows = dict(angles='xy', scale=30, width=0.003)
    ax.quiver(
        x[::step], y[::step], np.cos(yaw[::step]), np.sin(yaw[::step]),
        color='tab:blue', alpha=0.6, **arrows,
    )  # fmt: skip
    origin = _odom_origin(run, ctx.h)
    if origin is not None:
        fx, fy, _ = _in_odom(Pose(0.0, 0.0, 0.0), origin)
        ax.plot(fx, fy, '^', color='k', ms=10, label='feature (ground point)')
        if ctx.target is not None and ctx.target[1] > 0:
            t = pose_from_paper_state(np.array(ctx.target), np.zeros(2), ctx.h)
            tx, ty, tyaw = _in_odom(t, origin)
            ax.plot(tx, ty, '*', color='tab:red', ms=16, zorder=3, label='target pose')
            ax.quiver(tx, ty, math.cos(tyaw), math.sin(tyaw), color='tab:red', **arrows)
    ax.plot(x[0], y[0], 'o', color='tab:green', ms=9, zorder=4, label='start')
    ax.plot(
        x[-1], y[-1], 'o', mfc='none', mec='k', mew=1.6, ms=13, zorder=5,
        label=f'end ({x[-1]:.3f}, {y[-1]:.3f}) m',
    )  # fmt: skip
    ax.set_xlabel('x (m, odom: forward at the start)')
    ax.set_ylabel('y (m, odom: left at the start)')
    ax.set_aspect('equal', adjustable='datalim')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    ax.set_title('Robot path on the ground plane')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_error(run: Run, path: Path, ctx: PlotContext) -> None:
    plt = _plt()
    t = run.column('stamp_s')
    t = t - t[0]
    ex, ey, eth = run.column('ex_px'), run.column('ey_px'), np.degrees(run.column('etheta'))
    g = ctx.goal
    fig, axes = plt.subplots(4, 1, figsize=(8, 8.5), sharex=True)
    band = dict(color='tab:green', alpha=0.15, lw=0)
    for ax, data, label, tol in (
        (axes[0], ex, 'e_x (px)', g.px_tol),
        (axes[1], ey, 'e_y (px)', g.px_tol),
        (axes[2], eth, 'e_theta (deg)', g.deg_tol),
    ):
        ax.plot(t, data, lw=1.2, color='tab:purple' if ax is axes[2] else 'tab:blue')
        ax.axhspan(-tol, tol, label=f'goal band +-{tol:g}', **band)
        ax.axhline(0.0, color='0.5', lw=0.8)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc='upper right', fontsize=7)
    norm = np.hypot(ex, ey)
    axes[3].semilogy(t, np.maximum(norm, 1e-6), lw=1.2, label='|e_px|')
    axes[3].semilogy(
        t, np.maximum(np.abs(eth), 1e-6), lw=1.0, color='tab:purple', label='|e_theta| (deg)'
    )
    axes[3].axhline(g.px_tol, color='tab:blue', ls='--', lw=1.0, label=f'goal {g.px_tol:g} px')
    axes[3].axhline(g.deg_tol, color='tab:purple', ls=':', lw=1.0, label=f'goal {g.deg_tol:g} deg')
    axes[3].set_ylabel('magnitude (log)')
    axes[3].grid(alpha=0.3, which='both')
    axes[3].legend(loc='upper right', fontsize=7)
    axes[3].set_xlabel('feature stamp since the first (s)')
    axes[0].set_title(f'Error e = X - X* (ibvs/error); goal held {g.hold_s:g} s inside both bands')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_inputs(run: Run, path: Path, ctx: PlotContext) -> None:
    plt = _plt()
    t, xlabel = sim_time_of(run, run.cmd[:, 0])
    rows = 4 if len(t) > 1 else 2
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.2 * rows + 0.6), sharex=True)
    names = (('v (m/s)', 'u_min/u_max'), ('w (rad/s, paper sign: -cmd_vel.angular.z)', ''))
    for i, (label, _) in enumerate(names):
        ax = axes[i]
        ax.step(t, run.cmd[:, i + 1], where='post', lw=1.2)
        lo, hi = ctx.u_min[i], ctx.u_max[i]
        ax.axhline(hi, color='tab:red', ls='--', lw=1.0, label=f'u_max {hi:g}')
        ax.axhline(lo, color='tab:red', ls=':', lw=1.0, label=f'u_min {lo:g}')
        ax.axhline(0.0, color='0.5', lw=0.8)
        ax.set_ylim(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo))
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(loc='upper right', fontsize=7)
    if rows == 4:  # accelerations between consecutive commands
        dt = np.diff(t)
        ok = dt > 1e-9
        tm = t[1:][ok]
        for i, (label, unit) in enumerate((('dv/dt', 'm/s^2'), ('dw/dt', 'rad/s^2'))):
            ax = axes[2 + i]
            acc = np.diff(run.cmd[:, i + 1])[ok] / dt[ok]
            ax.step(tm, acc, where='pre', lw=1.0, color='tab:gray')
            lim = ctx.accel_max[i]
            if lim > 0:
                ax.axhspan(-lim, lim, color='tab:green', alpha=0.12, lw=0, label=f'limit +-{lim:g}')
            else:
                ax.plot([], [], ' ', label='no acceleration limit set')
            ax.axhline(0.0, color='0.5', lw=0.8)
            ax.set_ylabel(f'{label} ({unit})', fontsize=8)
            ax.grid(alpha=0.3)
            ax.legend(loc='upper right', fontsize=7)
    axes[-1].set_xlabel(xlabel)
    axes[0].set_title('Inputs u = (v, w) from cmd_vel, with their bounds')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_plots(run: Run, out_dir: str | Path, ctx: PlotContext | None = None) -> list[Path]:
    """Every figure the bag has data for; returns the files written."""
    ctx = ctx or PlotContext()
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
            print(f'plots: no data for {name}, skipped', file=sys.stderr)
            continue
        plot(run, out / name, ctx)
        written.append(out / name)
    return written

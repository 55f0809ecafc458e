#!/usr/bin/env python3
"""Reproduce the paper's simulation (section 4: Table 1, Fig. 5, Fig. 6) with the ROS-free core.

Closed loop: ``MpcController`` plans with the Euler model of eq (9); the plant is the exact
unicycle in the world (``ibvs_ilqg_ros.common.geometry``), observed through the camera, feature at
the world origin, camera height h. Runs the paper's cost comparison at N = 20 and the horizon
comparison N = 1, 10, 20, 30, each with the box-constrained iLQG and the paper's dual scheme.
Prints a table like Table 1 (with per-step solve time statistics, the speed benchmark),
``--json FILE`` writes the numbers, ``--plots DIR`` the figures (matplotlib, optional extra).

    bash scripts/env.sh python scripts/reproduce_paper.py --json /tmp/paper.json --plots /tmp/figs
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.geometry import integrate_unicycle, paper_state, pose_from_paper_state
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixels

START = paper_scenario.START  # paper section 4: (x, y, theta), initial velocity 0
FEATURE = np.zeros(2)  # the feature at the world origin, on the ground


@dataclass
class Run:
    """One closed-loop run and its trajectory."""

    name: str
    config: ControllerConfig
    states: list[np.ndarray] = field(default_factory=list)
    poses: list[tuple[float, float]] = field(default_factory=list)
    inputs: list[np.ndarray] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)  # wall clock (MpcResult.solve_time_s)
    solve_cpu_s: list[float] = field(default_factory=list)  # this thread's CPU time
    iterations: list[int] = field(default_factory=list)
    input_excess: list[float] = field(default_factory=list)
    failures: int = 0
    total_s: float = 0.0
    lost: bool = False  # the feature went behind the camera: the run had to stop


def scenarios() -> list[tuple[str, dict]]:
    """The paper's runs: costs at N = 20 (Fig. 5), horizons with W2 = 0.01 (Table 1, Fig. 6)."""
    runs = [
        ('lorentzian W2=0.01 N=20', {'cost': 'lorentzian', 'W2': 0.01, 'N': 20}),
        ('lorentzian W2=0.1 N=20', {'cost': 'lorentzian', 'W2': 0.1, 'N': 20}),
        ('quadratic N=20', {'cost': 'quadratic', 'N': 20}),
    ]
    runs += [
        (f'lorentzian W2=0.01 N={n}', {'cost': 'lorentzian', 'W2': 0.01, 'N': n})
        for n in (1, 10, 30)
    ]
    return runs


def simulate(name: str, config: ControllerConfig, steps: int, start_dx: float = 0.0) -> Run:
    """Closed loop from START (x shifted by start_dx); the plant moves in exact arcs over T."""
    run = Run(name, config)
    ctl = MpcController(config)
    state = np.array(START, dtype=float) + np.array([start_dx, 0.0, 0.0])
    pose = pose_from_paper_state(state, FEATURE, config.h)
    t0 = time.perf_counter()
    for _ in range(steps):
        run.states.append(state)
        run.poses.append((pose.X, pose.Z))
        c0 = time.thread_time()
        r = ctl.solve(state)
        run.solve_cpu_s.append(time.thread_time() - c0)
        run.solve_s.append(r.solve_time_s)
        run.iterations.append(r.iterations)
        run.input_excess.append(r.input_bound_excess)
        run.failures += not r.success
        run.inputs.append(r.u.copy())
        pose = integrate_unicycle(pose, float(r.u[0]), float(r.u[1]), config.T)
        nxt = paper_state(pose, FEATURE, config.h)
        if nxt is None:
            run.lost = True
            break
        state = nxt
    else:
        run.states.append(state)
        run.poses.append((pose.X, pose.Z))
    run.total_s = time.perf_counter() - t0
    return run


def summarise(run: Run, bounds: ImageBounds, settle_px: float, settle_deg: float) -> dict:
    """The JSON record of one run (reproduction schema plus extra fields)."""
    c = run.config
    S = np.array(run.states)
    target = np.array(c.target)
    err = S - target
    px = pixels(S, bounds)
    px_t = pixels(target, bounds)
    err_px = px - px_t
    err_deg = np.degrees(err[:, 2])
    inside = (
        (px[:, 0] >= 0) & (px[:, 0] < bounds.width) & (px[:, 1] >= 0) & (px[:, 1] < bounds.height)
    )
    ok = (np.max(np.abs(err_px), axis=1) <= settle_px) & (np.abs(err_deg) <= settle_deg)
    settle = None
    if ok[-1]:
        bad = np.nonzero(~ok)[0]
        settle = int(bad[-1] + 1) if bad.size else 0
    U = np.array(run.inputs)
    dtheta = np.diff(S[:, 2])
    signs = np.sign(dtheta[np.abs(dtheta) > 1e-6])
    solve_ms = np.array(run.solve_s) * 1e3
    cpu_ms = np.array(run.solve_cpu_s) * 1e3
    err_norm = np.hypot(err_px[:, 0], err_px[:, 1])
    return {
        'name': run.name,
        'cost': c.cost,
        'W2': c.W2 if c.cost == 'lorentzian' else None,
        'N': c.N,
        'constraints': c.constraints,
        'steps': len(run.inputs),
        'final_error': err[-1].tolist(),
        'final_error_px': err_px[-1].tolist(),
        'final_error_deg': float(err_deg[-1]),
        'max_abs_u': np.max(np.abs(U), axis=0).tolist(),
        'max_input_excess_before_clamp': float(max(run.input_excess)),
        'max_input_excess_step': int(np.argmax(run.input_excess)),
        'steps_exceeding_input_bounds': int(np.sum(np.array(run.input_excess) > 1e-3)),
        'solve_ms': {
            'median': float(np.median(solve_ms)),
            'p95': float(np.percentile(solve_ms, 95)),
            'max': float(np.max(solve_ms)),
        },
        'solve_cpu_ms': {
            'median': float(np.median(cpu_ms)),
            'p95': float(np.percentile(cpu_ms, 95)),
            'max': float(np.max(cpu_ms)),
        },
        'total_s': run.total_s,
        'feature_in_view': bool(np.all(inside)),
        # extra fields
        'steps_out_of_view': int(np.sum(~inside)),
        'max_px': np.max(px, axis=0).tolist(),
        'min_px': np.min(px, axis=0).tolist(),
        'settle_step': settle,
        'theta_reversals': int(np.sum(signs[1:] != signs[:-1])) if signs.size > 1 else 0,
        'min_error_px': float(np.min(err_norm)),
        'min_error_step': int(np.argmin(err_norm)),
        'iterations_median': float(np.median(run.iterations)),
        'iterations_max': int(np.max(run.iterations)),
        'failed_solves': run.failures,
        'feature_lost_behind_camera': run.lost,
    }


def print_table(records: list[dict], T: float) -> None:
    """A table like the paper's Table 1, one row per run."""
    head = (
        f'{"run":<26} {"cons":<4} {"N":>3} {"total s":>8} {"med ms":>7} {"p95 ms":>7} '
        f'{"cpu med":>7} {"cpu p95":>7} '
        f'{"it":>4} {"ex":>8} {"ey":>8} {"e deg":>7} {"ex px":>7} {"ey px":>7} '
        f'{"settle":>6} {"viol":>6} {"fail":>4} {"in view":>7} {"out":>4}'
    )
    print(
        f'\nT = {T} s; final errors at the last step; settle = first step after which the '
        'error stays within the tolerances; ms = solve time per control step (wall, CPU); '
        'it = median iterations; viol = largest bound excess of a plan before clamping; '
        'fail = failed solves; out = steps with the feature outside the image'
    )
    print(head)
    print('-' * len(head))
    for r in records:
        e, p = r['final_error'], r['final_error_px']
        settle = '-' if r['settle_step'] is None else str(r['settle_step'])
        print(
            f'{r["name"]:<26} {r["constraints"]:<4} {r["N"]:>3} {r["total_s"]:>8.3f} '
            f'{r["solve_ms"]["median"]:>7.3f} {r["solve_ms"]["p95"]:>7.3f} '
            f'{r["solve_cpu_ms"]["median"]:>7.3f} {r["solve_cpu_ms"]["p95"]:>7.3f} '
            f'{r["iterations_median"]:>4.0f} {e[0]:>8.4f} {e[1]:>8.4f} '
            f'{r["final_error_deg"]:>7.2f} {p[0]:>7.1f} {p[1]:>7.1f} {settle:>6} '
            f'{r["max_input_excess_before_clamp"]:>6.3f} {r["failed_solves"]:>4} '
            f'{str(r["feature_in_view"]):>7} {r["steps_out_of_view"]:>4}'
        )


def plot(runs: list[Run], bounds: ImageBounds, out: Path) -> list[Path]:
    """Fig. 5 (one curve per cost, N = 20) and Fig. 6 (one curve per N), per constraint mode."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for cons in ('box', 'dual'):
        mine = [r for r in runs if r.config.constraints == cons]
        groups = {
            'fig5': [r for r in mine if r.config.N == 20],
            'fig6': [r for r in mine if r.config.cost == 'lorentzian' and r.config.W2 == 0.01],
        }
        for fig_name, group in groups.items():
            group = sorted(group, key=lambda r: (r.config.N, r.name))
            fig, ax = plt.subplots(1, 3, figsize=(16, 5))
            for r in group:
                S = np.array(r.states)
                px = pixels(S, bounds)
                label = r.name
                ax[0].plot(px[:, 0], px[:, 1], label=label)
                P = np.array(r.poses)
                ax[1].plot(P[:, 0], P[:, 1], label=label)
                ax[2].plot(np.degrees(S[:, 2]), label=label)
            c = runs[0].config
            tp = pixels(np.array(c.target), bounds)
            sp = pixels(np.array(START), bounds)
            ax[0].add_patch(
                plt.Rectangle((0, 0), bounds.width, bounds.height, fill=False, color='k', lw=1.5)
            )
            ax[0].plot(*tp, 'k*', ms=12, label='target')
            ax[0].plot(*sp, 'ko', label='start')
            ax[0].invert_yaxis()
            ax[0].set(title='image plane (px), border = image', xlabel='px', ylabel='py')
            ax[0].set_aspect('equal', adjustable='datalim')
            start_pose = pose_from_paper_state(np.array(START), FEATURE, c.h)
            goal_pose = pose_from_paper_state(np.array(c.target), FEATURE, c.h)
            ax[1].plot(0, 0, 'r^', ms=10, label='feature')
            ax[1].plot(start_pose.X, start_pose.Z, 'ko')
            ax[1].plot(goal_pose.X, goal_pose.Z, 'k*', ms=12)
            ax[1].set(title='robot path (world plane)', xlabel='X (m)', ylabel='Z (m)')
            ax[1].set_aspect('equal', adjustable='datalim')
            ax[2].axhline(math.degrees(c.target[2]), color='k', ls='--', lw=1)
            ax[2].set(title='theta', xlabel='step', ylabel='deg')
            for a in ax:
                a.grid(True, alpha=0.3)
            ax[2].legend(fontsize=8)
            what = 'costs, N = 20' if fig_name == 'fig5' else 'horizons, W2 = 0.01'
            fig.suptitle(f'{fig_name}: {what}, constraints = {cons}, T = {c.T} s')
            fig.tight_layout()
            path = out / f'{fig_name}_{cons}.png'
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--steps', type=int, default=200, help='control steps per run')
    p.add_argument('--T', type=float, default=ControllerConfig.T, help='sampling period (s)')
    p.add_argument('--constraints', nargs='+', default=['box', 'dual'], choices=['box', 'dual'])
    cam = paper_scenario.CAMERA
    p.add_argument('--fx', type=float, default=cam.fx, help=f'focal length x (px), paper {cam.fx}')
    p.add_argument('--fy', type=float, default=cam.fy, help=f'focal length y (px), paper {cam.fy}')
    p.add_argument('--cx', type=float, default=cam.cx, help='principal point x (px)')
    p.add_argument('--cy', type=float, default=cam.cy, help='principal point y (px)')
    p.add_argument('--width', type=int, default=cam.width, help='image width (px)')
    p.add_argument('--height', type=int, default=cam.height, help='image height (px)')
    p.add_argument('--settle-px', type=float, default=5.0, help='settling tolerance (px)')
    p.add_argument('--settle-deg', type=float, default=1.0, help='settling tolerance (deg)')
    p.add_argument(
        '--first-order',
        action='store_true',
        help='iLQR: drop the second-order dynamics terms (default: iLQG)',
    )
    p.add_argument('--max-iterations', type=int, default=ControllerConfig.max_iterations)
    p.add_argument(
        '--start-dx',
        type=float,
        default=0.0,
        help='shift the start x by this (e.g. 1e-9: how sensitive the loop is)',
    )
    p.add_argument('--json', type=Path, help='write the results here')
    p.add_argument('--plots', type=Path, help='write Fig. 5 / Fig. 6 like PNGs to this directory')
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error('--steps must be >= 1')
    bounds = ImageBounds(
        fx=args.fx,
        fy=args.fy,
        cx=args.cx,
        cy=args.cy,
        width=args.width,
        height=args.height,
        margin=0.0,
    )  # the whole image, as before
    base = ControllerConfig(
        T=args.T, second_order=not args.first_order, max_iterations=args.max_iterations
    )
    runs: list[Run] = []
    records: list[dict] = []
    todo = [(n, kw, c) for c in args.constraints for n, kw in scenarios()]
    for i, (name, kw, cons) in enumerate(todo, 1):
        cfg = base.replace(constraints=cons, **kw)
        print(f'[{i}/{len(todo)}] {name}, {cons} ...', end=' ', file=sys.stderr, flush=True)
        run = simulate(name, cfg, args.steps, args.start_dx)
        rec = summarise(run, bounds, args.settle_px, args.settle_deg)
        print(
            f'{rec["total_s"]:.2f} s, final {rec["final_error_deg"]:.2f} deg, '
            f'{np.hypot(*rec["final_error_px"]):.1f} px',
            file=sys.stderr,
            flush=True,
        )
        runs.append(run)
        records.append(rec)
    print_table(records, args.T)
    print()
    for cons in args.constraints:
        rec = next(
            r
            for r in records
            if r['constraints'] == cons
            and r['N'] == 20
            and r['cost'] == 'lorentzian'
            and r['W2'] == 0.01
        )
        w, c = rec['solve_ms'], rec['solve_cpu_ms']
        print(
            f'speed, {cons}, N = 20, W2 = 0.01, {rec["steps"]} steps: solve per step wall '
            f'median {w["median"]:.3f} ms, p95 {w["p95"]:.3f}, max {w["max"]:.3f}; '
            f'CPU median {c["median"]:.3f} ms, p95 {c["p95"]:.3f}, max {c["max"]:.3f}'
        )
    print('(wall clock on 2 shared cores: noisy; CPU = thread time of the solve)')
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {'T': args.T, 'steps': args.steps, 'start_dx': args.start_dx, 'runs': records},
                indent=1,
            )
        )
        print(f'wrote {args.json}')
    if args.plots:
        for path in plot(runs, bounds, args.plots):
            print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

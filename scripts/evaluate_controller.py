#!/usr/bin/env python3
"""Evaluate the controller's modes from seeded random starts.

Each start runs closed loop (``ibvs_ilqg_ros.core.closed_loop``: the exact unicycle observed through
the camera, optional pixel / heading noise) to the paper's target; success = within the time
limit, below ``--success-px`` and ``--success-deg`` for 10 consecutive steps, with the feature
inside the image at every step. Prints progress, then a report per mode; ``--plots DIR`` writes
a PNG grid of the image-plane tracks, ``--json FILE`` the figures.

    bash scripts/env.sh python scripts/evaluate_controller.py --n 50 --modes robust,paper \\
        --json /tmp/eval.json --plots /tmp/eval
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core import visibility as vis
from ibvs_ilqg_ros.core.supervisor import GoalTolerance
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixels
from ibvs_ilqg_ros.tools.start_states import random_starts

JITTER_STEPS = 100  # steps run after settling (noise runs) over which the jitter is measured


def make_mode(name: str, args: argparse.Namespace) -> tuple[object, dict, tuple]:
    """Controller, LoopConfig changes and input bounds of one mode."""
    if name == 'ibvs':
        from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvs  # the ViSP law, gain 0.6

        return ClassicIbvs(), {}, ((-1.0, -1.0), (1.0, 1.0))
    from ibvs_ilqg_ros.core.config import ControllerConfig
    from ibvs_ilqg_ros.core.mpc import MpcController

    changes = {}
    for item in args.set:
        key, _, value = item.partition('=')
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):  # YAML 1.1 reads '1e-5' as a string
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        changes[key.strip()] = parsed
    cfg = ControllerConfig.for_mode(name, **changes)
    loop: dict = {}
    if name == 'robust':
        loop['filter_gain'] = (args.filter_gain, args.filter_gain, args.filter_gain)
        loop['goal'] = GoalTolerance() if args.hold else None
    return MpcController(cfg), loop, (cfg.u_min, cfg.u_max)


def summarise(results: list[cl.RunResult], bounds: ImageBounds, noisy: bool) -> dict:
    """The per-mode figures of JSON schema (docs/robust_mode.md), plus a few more."""
    n = len(results)
    fpx = np.array([r.final_error_px for r in results])
    fdeg = np.array([r.final_error_deg for r in results])
    solve = np.concatenate([r.solve_ms for r in results] + [np.zeros(0)])
    settle = [r.settled_step for r in results if r.settled_step is not None]
    iters = np.array([x.iterations for r in results for x in r.records if x.solve_ms > 0.0])
    out = {
        'success_rate': float(np.mean([r.success for r in results])),
        'n': n,
        'successes': int(sum(r.success for r in results)),
        'in_view_rate': float(np.mean([r.in_view_all for r in results])),
        'time_in_view': float(np.mean([r.in_view_fraction for r in results])),
        'lost': int(sum(r.lost for r in results)),
        'final_error_px': {'median': float(np.median(fpx)), 'max': float(np.max(fpx))},
        'final_error_deg': {'median': float(np.median(fdeg)), 'max': float(np.max(fdeg))},
        'settle_steps': {
            'median': float(np.median(settle)) if settle else None,
            'max': int(max(settle)) if settle else None,
        },
        'max_abs_u': np.max([r.max_abs_u for r in results], axis=0).tolist(),
        'solve_ms': {
            'median': float(np.median(solve)) if solve.size else 0.0,
            'p95': float(np.percentile(solve, 95)) if solve.size else 0.0,
        },
        'failed_solves': int(sum(r.failed_solves for r in results)),
        'iterations': {  # iLQG backward passes per solved step: load-independent effort
            'median': float(np.median(iters)) if iters.size else 0.0,
            'p95': float(np.percentile(iters, 95)) if iters.size else 0.0,
        },
        # plans beyond the pixel bounds by more than 0.5 px (al_tol_px), and the worst excess
        'infeasible_plans': int(
            sum(x.pixel_bound_excess > 0.5 for r in results for x in r.records)
        ),
        'worst_plan_excess_px': float(
            np.nanmax([x.pixel_bound_excess for r in results for x in r.records] + [-np.inf])
        ),
        'worst_true_excess_px': float(
            max(vis.pixel_bound_excess(r.states(), bounds) for r in results)
        ),
    }
    if noisy:
        jit = np.array([cl.pixel_jitter(r, bounds, JITTER_STEPS) for r in results if r.success])
        out['jitter_px'] = {
            'median': float(np.median(jit[:, 0])) if len(jit) else None,
            'max': float(np.max(jit[:, 0])) if len(jit) else None,
        }
        out['jitter_deg'] = {
            'median': float(np.median(jit[:, 1])) if len(jit) else None,
            'max': float(np.max(jit[:, 1])) if len(jit) else None,
        }
    return out


def print_report(name: str, s: dict) -> None:
    print(
        f'\n== {name}: {s["successes"]}/{s["n"]} succeed ({100 * s["success_rate"]:.0f} %), '
        f'in view throughout {100 * s["in_view_rate"]:.0f} % of runs '
        f'({100 * s["time_in_view"]:.1f} % of steps), lost {s["lost"]}'
    )
    print(
        f'   final error px  median {s["final_error_px"]["median"]:.3g}  '
        f'worst {s["final_error_px"]["max"]:.3g}'
    )
    print(
        f'   final error deg median {s["final_error_deg"]["median"]:.3g}  '
        f'worst {s["final_error_deg"]["max"]:.3g}'
    )
    st = s['settle_steps']
    print(f'   settle steps    median {st["median"]}  max {st["max"]}')
    print(f'   max |u|         v {s["max_abs_u"][0]:.3f}  w {s["max_abs_u"][1]:.3f}')
    print(
        f'   solve ms        median {s["solve_ms"]["median"]:.2f}  '
        f'p95 {s["solve_ms"]["p95"]:.2f}   failed solves {s["failed_solves"]}   '
        f'iterations median {s["iterations"]["median"]:.0f} p95 {s["iterations"]["p95"]:.0f}'
    )
    print(
        f'   pixel bounds    plans beyond them {s["infeasible_plans"]} steps (worst '
        f'{s["worst_plan_excess_px"]:.1f} px); true feature beyond the margin by up to '
        f'{s["worst_true_excess_px"]:.1f} px'
    )
    if 'jitter_px' in s:
        print(
            f'   jitter (p-p, last {JITTER_STEPS} steps of successful runs) '
            f'px median {s["jitter_px"]["median"]}  max {s["jitter_px"]["max"]}; '
            f'deg median {s["jitter_deg"]["median"]}  max {s["jitter_deg"]["max"]}'
        )


def plot_tracks(path: Path, starts: np.ndarray, runs: dict, bounds: ImageBounds) -> None:
    """A grid with one panel per start: the feature's image-plane track of every mode."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    n = len(starts)
    cols = min(10, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.0 * cols, 1.6 * rows), squeeze=False)
    target = pixels(np.asarray(cl.PAPER_TARGET), bounds)
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.axis('off')
            continue
        ax.add_patch(
            plt.Rectangle((0, 0), bounds.width, bounds.height, fill=False, color='k', lw=0.6)
        )
        for j, (name, results) in enumerate(runs.items()):
            p = pixels(results[i].states(), bounds)
            ok = results[i].success
            ax.plot(
                p[:, 0],
                p[:, 1],
                color=f'C{j}',
                lw=0.7,
                ls='-' if ok else ':',
                label=name if i == 0 else None,
            )
        ax.plot(*target, 'k+', ms=5)
        ax.set_xlim(-200, bounds.width + 200)
        ax.set_ylim(bounds.height + 150, -150)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f'{i}', fontsize=6, pad=1)
    fig.legend(loc='upper right', fontsize=7)
    fig.suptitle('image-plane tracks (px; box = image; dotted = failed run)', fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--n', type=int, default=50, help='number of random starts')
    ap.add_argument('--seed', type=int, default=0, help='seed of the starts and of the noise')
    ap.add_argument('--modes', default='robust,paper', help='comma list: robust, paper, ibvs')
    ap.add_argument('--paper-start', action='store_true', help='only the paper start')
    ap.add_argument('--time-limit', type=float, default=60.0, help='seconds per run')
    ap.add_argument('--pixel-noise', type=float, default=0.0, help='sigma (px)')
    ap.add_argument('--theta-noise', type=float, default=0.0, help='sigma (deg)')
    ap.add_argument('--success-px', type=float, default=1.0)
    ap.add_argument('--success-deg', type=float, default=0.3)
    ap.add_argument(
        '--filter-gain',
        type=float,
        default=None,
        help='robust: feature filter gain (default 1 without noise, 0.1 with)',
    )
    ap.add_argument(
        '--no-hold',
        dest='hold',
        action='store_false',
        help='robust: no stop / resume hysteresis at the goal',
    )
    ap.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='FIELD=VALUE',
        help='change a ControllerConfig field of the MPC modes (repeatable), '
        'e.g. --set N=40 --set WN=200.0',
    )
    ap.add_argument('--json', type=Path, default=None, help='write the figures here')
    ap.add_argument('--plots', type=Path, default=None, help='write tracks.png here')
    args = ap.parse_args(argv)
    noisy = args.pixel_noise > 0.0 or args.theta_noise > 0.0
    if args.filter_gain is None:
        args.filter_gain = 0.1 if noisy else 1.0
    bounds = ImageBounds()
    starts = (
        np.array([cl.PAPER_START]) if args.paper_start else random_starts(args.n, args.seed, bounds)
    )
    base = cl.LoopConfig(
        time_limit_s=args.time_limit,
        pixel_noise_px=args.pixel_noise,
        theta_noise_deg=args.theta_noise,
        success_px=args.success_px,
        success_deg=args.success_deg,
        extra_steps=JITTER_STEPS if noisy else 0,
    )
    modes = [m.strip() for m in args.modes.split(',') if m.strip()]
    runs: dict[str, list[cl.RunResult]] = {}
    report: dict = {
        'modes': {},
        'seed': args.seed,
        'set': args.set,
        'pixel_noise_px': args.pixel_noise,
        'theta_noise_deg': args.theta_noise,
        'time_limit_s': args.time_limit,
        'starts': starts.tolist(),
    }
    for name in modes:
        ctl, loop, u_bounds = make_mode(name, args)
        results: list[cl.RunResult] = []
        t0 = time.perf_counter()
        for i, s in enumerate(starts):
            cfg = replace(base, seed=args.seed * 1000 + i, **loop)
            r = cl.run(ctl, s, cfg, u_bounds)
            results.append(r)
            ok = sum(x.success for x in results)
            print(
                f'[{name}] {i + 1}/{len(starts)}  {"ok  " if r.success else "FAIL"} '
                f'end {r.final_error_px:8.3f} px {r.final_error_deg:7.3f} deg '
                f'steps {len(r.records):4d} in view {r.in_view_all!s:5}  '
                f'success so far {ok}/{i + 1} ({100 * ok / (i + 1):.0f} %)  '
                f'{time.perf_counter() - t0:6.1f} s',
                file=sys.stderr,
                flush=True,
            )
        runs[name] = results
        summary = summarise(results, bounds, noisy)
        summary['wall_s'] = time.perf_counter() - t0
        report['modes'][name] = summary
        print_report(name, summary)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
        print(f'wrote {args.json}')
    if args.plots is not None:
        args.plots.mkdir(parents=True, exist_ok=True)
        plot_tracks(args.plots / 'tracks.png', starts, runs, bounds)
        print(f'wrote {args.plots / "tracks.png"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

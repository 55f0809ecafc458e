#!/usr/bin/env python3
"""Closed loop: the classic IBVS law against the NMPC modes, from the paper's start and seeded
starts, plant = the exact unicycle (``core/closed_loop.run``).

Controllers: ``classic_ibvs`` (``core/classic_ibvs.py``), the quadratic NMPC, the Lorentzian
NMPC and the ``robust`` mode. Prints a table, writes ``--json FILE`` and regenerates the
``closed_loop`` section of ``docs/benchmarks.md`` with the machine it ran on::

    bash scripts/env.sh python scripts/bench_closed_loop.py --json out/bench_closed_loop.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvs, ClassicIbvsConfig
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixels
from ibvs_ilqg_ros.tools.bench_report import (
    finite_or_null,
    log,
    machine_info,
    section_head,
    stats,
    write_section,
)
from ibvs_ilqg_ros.tools.start_states import random_starts

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / 'docs' / 'benchmarks.md'


def closed_loop_controllers(include_robust: bool) -> dict[str, Callable[[], object]]:
    """Factories: a fresh controller per run."""
    base = ControllerConfig()
    out: dict[str, Callable[[], object]] = {
        'classic_ibvs': lambda: ClassicIbvs(
            ClassicIbvsConfig(
                gain=0.6, h=base.h, target=base.target, u_min=base.u_min, u_max=base.u_max
            )
        ),
        'nmpc_quadratic': lambda: MpcController(base.replace(cost='quadratic')),
        'nmpc_lorentzian': lambda: MpcController(base),
    }
    if include_robust:
        out['nmpc_robust'] = lambda: MpcController(ControllerConfig.for_mode('robust'))
    return out


def run_closed_loop(args: argparse.Namespace) -> dict:
    machine = machine_info(ROOT)
    bounds = ImageBounds()
    include_robust = not args.no_robust
    starts = np.vstack((np.array([cl.PAPER_START]), random_starts(args.starts, args.seed, bounds)))
    loop = cl.LoopConfig(
        time_limit_s=args.time_limit, success_px=args.success_px, success_deg=args.success_deg
    )
    out: dict = {
        'machine': machine,
        'time_limit_s': args.time_limit,
        'success': {
            'px': args.success_px,
            'deg': args.success_deg,
            'settle_steps': loop.settle_steps,
            'in_view_required': False,
        },
        'starts': starts.tolist(),
        'seed': args.seed,
        'controllers': {},
    }
    t0 = time.perf_counter()
    for name, factory in closed_loop_controllers(include_robust).items():
        runs = []
        for i, s in enumerate(starts):
            ctl = factory()
            r = cl.run(ctl, s, loop)  # type: ignore[arg-type]
            u = np.array([rec.u for rec in r.records]) if r.records else np.zeros((1, 2))
            runs.append(
                {
                    'start': s.tolist(),
                    'success': bool(r.settled_step is not None),
                    'settled_s': None if r.settled_step is None else r.settled_step * loop.T,
                    'final_error_px': r.final_error_px,
                    'final_error_deg': r.final_error_deg,
                    'path_length_m': float(np.sum(np.abs(u[:, 0])) * loop.T),
                    'max_abs_u': np.max(np.abs(u), axis=0).tolist(),
                    'in_view_all': r.in_view_all,
                    'in_view_fraction': r.in_view_fraction,
                    'lost': r.lost,
                    'failed_solves': r.failed_solves,
                    'solve_ms': stats(r.solve_ms),
                    'steps': len(r.records),
                }
            )
            if i == 0:  # the paper's start: keep the track for the figure
                st = r.states()
                runs[-1]['track_px'] = pixels(st, bounds).tolist()
                runs[-1]['theta'] = st[:, 2].tolist()
            log(
                f'[closed-loop] {name} start {i + 1}/{len(starts)}: '
                f'{"ok" if runs[-1]["success"] else "--"} {r.final_error_px:.3g} px '
                f'{r.final_error_deg:.3g} deg ({time.perf_counter() - t0:.0f} s)'
            )
        out['controllers'][name] = {
            'paper_start': runs[0],
            'summary': summarise_runs(runs),
            'runs': runs,
        }
    out['elapsed_s'] = time.perf_counter() - t0
    return out


def summarise_runs(runs: list[dict]) -> dict:
    settled = [r['settled_s'] for r in runs if r['settled_s'] is not None]
    solve = [r['solve_ms']['median'] for r in runs]
    return {
        'n': len(runs),
        'success_rate': float(np.mean([r['success'] for r in runs])),
        'success_in_view_rate': float(np.mean([r['success'] and r['in_view_all'] for r in runs])),
        'in_view_rate': float(np.mean([r['in_view_all'] for r in runs])),
        'final_error_px': stats([r['final_error_px'] for r in runs]),
        'final_error_deg': stats([r['final_error_deg'] for r in runs]),
        'time_to_converge_s': stats(settled) if settled else None,
        'path_length_m': stats([r['path_length_m'] for r in runs]),
        'max_abs_u': np.max([r['max_abs_u'] for r in runs], axis=0).tolist(),
        'solve_ms_median': float(np.nanmedian(solve)) if solve else math.nan,
    }


def closed_loop_markdown(res: dict, command: str) -> str:
    s0 = res['success']
    lines = section_head('Closed loop: classic IBVS against the NMPC', command, res)
    lines += [
        f"Plant: the exact unicycle observed through the paper's camera (`closed_loop.run`), "
        f"T = 0.15 s, time limit {res['time_limit_s']:g} s; starts: the paper's "
        f'(0.5, 0.1, 0) + {len(res["starts"]) - 1} seeded random starts (seed {res["seed"]}, '
        'the distribution of scripts/evaluate_controller.py). Success = final pixel error below '
        f'{s0["px"]:g} px and |etheta| below {s0["deg"]:g} deg for {s0["settle_steps"]} steps '
        'within the limit; "in view" = the feature inside the 640 x 480 image at every step '
        '(reported, not required). Errors: median / max over the starts.',
        '',
        '| controller | paper start: px / deg / in view | success | success and in view '
        '| final px median / max | final deg median / max | converge s median | path m median '
        '| max abs v, w | solve ms median |',
        '|---|---|---|---|---|---|---|---|---|---|',
    ]
    for name, c in res['controllers'].items():
        p, s = c['paper_start'], c['summary']
        tc = s['time_to_converge_s']
        lines.append(
            f'| {name} | {p["final_error_px"]:.3g} / {p["final_error_deg"]:.3g} / '
            f'{"yes" if p["in_view_all"] else "no"} | {100 * s["success_rate"]:.0f} % '
            f'| {100 * s["success_in_view_rate"]:.0f} % '
            f'| {s["final_error_px"]["median"]:.3g} / {s["final_error_px"]["max"]:.3g} '
            f'| {s["final_error_deg"]["median"]:.3g} / {s["final_error_deg"]["max"]:.3g} '
            f'| {"-" if tc is None else format(tc["median"], ".3g")} '
            f'| {s["path_length_m"]["median"]:.3g} '
            f'| {s["max_abs_u"][0]:.2f}, {s["max_abs_u"][1]:.2f} | {s["solve_ms_median"]:.3g} |'
        )
    return '\n'.join(lines) + '\n'


def _pyplot():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def plot_closed_loop(res: dict, folder: Path) -> Path:
    """From the paper's start: image-plane track and heading error of every controller."""
    plt = _pyplot()
    b = ImageBounds()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ax1.add_patch(plt.Rectangle((0, 0), b.width, b.height, fill=False, color='k', lw=0.8))
    tgt = pixels(np.asarray(cl.PAPER_TARGET), b)
    for j, (name, c) in enumerate(res['controllers'].items()):
        p = np.asarray(c['paper_start']['track_px'])
        ax1.plot(p[:, 0], p[:, 1], color=f'C{j}', lw=1.0, label=name)
        th = np.degrees(np.asarray(c['paper_start']['theta']) - cl.PAPER_TARGET[2])
        ax2.plot(0.15 * np.arange(len(th)), th, color=f'C{j}', lw=1.0, label=name)
    ax1.plot(*tgt, 'k+', ms=10)
    ax1.invert_yaxis()
    ax1.set_aspect('equal')
    ax1.set_xlabel('px')
    ax1.set_ylabel('py')
    ax1.legend(fontsize=7)
    ax1.set_title('feature in the image (box: 640 x 480)', fontsize=8)
    ax2.axhline(0, color='k', lw=0.6)
    ax2.set_xlabel('t (s)')
    ax2.set_ylabel('theta - theta* (deg)')
    ax2.set_title('heading error', fontsize=8)
    fig.suptitle("closed loop from the paper's start, exact unicycle", fontsize=9)
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / 'bench_closed_loop.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def print_closed_loop_table(res: dict) -> None:
    for name, c in res['controllers'].items():
        s, p = c['summary'], c['paper_start']
        print(
            f'{name:<16} paper start {p["final_error_px"]:8.3g} px {p["final_error_deg"]:7.3g} '
            f'deg  success {100 * s["success_rate"]:3.0f} %  '
            f'in view {100 * s["in_view_rate"]:3.0f} %  '
            f'final px med {s["final_error_px"]["median"]:.3g}  deg med '
            f'{s["final_error_deg"]["median"]:.3g}  max|u| {s["max_abs_u"]}'
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--quick', action='store_true', help='smoke mode: 1 start, 15 s')
    ap.add_argument('--starts', type=int, default=50, help='seeded random starts')
    ap.add_argument('--time-limit', type=float, default=60.0, help='seconds per run')
    ap.add_argument('--success-px', type=float, default=1.0)
    ap.add_argument('--success-deg', type=float, default=1.0)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--no-robust', action='store_true', help='leave the robust mode out')
    ap.add_argument('--json', type=Path, default=None, help='write the figures here')
    ap.add_argument('--plots', type=Path, default=None, help='write a PNG into this folder')
    ap.add_argument(
        '--markdown',
        type=Path,
        default=DOC,
        help='markdown file whose section is regenerated (default docs/benchmarks.md;'
        ' "-" for none)',
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.starts, args.time_limit = 1, 15.0
    command = 'bash scripts/env.sh python scripts/bench_closed_loop.py ' + ' '.join(
        sys.argv[1:] if argv is None else argv
    )
    res = run_closed_loop(args)
    print_closed_loop_table(res)
    if args.plots is not None:
        log(f'[bench] wrote {plot_closed_loop(res, args.plots)}')
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(finite_or_null(res), indent=1, allow_nan=False))
        log(f'[bench] wrote {args.json}')
    if str(args.markdown) != '-':
        write_section(args.markdown, 'closed_loop', closed_loop_markdown(res, command.strip()))
        log(f'[bench] wrote the closed_loop section of {args.markdown}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmark our iLQG against CasADi + IPOPT on the same OCP, and the closed loops.

Solver benchmark (default): the receding-horizon problem of docs/spec.md §2-5 (same model, cost,
input bounds, N and T) solved at the same states by our iLQG (``dual``: the paper's dual-gradient
scheme; ``box``: box-constrained; ``robust``: the visibility-constrained mode (``visibility.py``),
when the core has it) and by IPOPT (``tools/ipopt_reference.py``: multiple shooting, warm started,
tol 1e-10; with the same pixel bounds for ``robust``). States: the paper's closed-loop trajectory
(solved in sequence, every solver warm-started from its own previous step) plus seeded random
valid states (feature in view; every solver cold). Per solver and N: solve time (median, p95,
max), cost, relative gaps to IPOPT polished from our plan (local optimality) and to the best of
several IPOPT starts, largest input-bound excess before clamping, time ratio to IPOPT.

Closed-loop comparison (``--closed-loop``): the classic IBVS law (``classic_ibvs``), the
quadratic NMPC, the Lorentzian NMPC (and ``robust``) from the paper's start and seeded starts,
plant = the exact unicycle (``closed_loop.run``).

Both print a table, write ``--json FILE`` and regenerate their section of ``docs/benchmarks.md``
(``--markdown``), with the machine and versions they ran on::

    bash scripts/env.sh python scripts/bench_solver.py --json out/bench_solver.json
    bash scripts/env.sh python scripts/bench_solver.py --closed-loop \\
        --json out/bench_closed_loop.json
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
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixel_bound_excess, pixels
from ibvs_ilqg_ros.tools.bench_report import (
    finite_or_null,
    machine_info,
    section_head,
    write_section,
)
from ibvs_ilqg_ros.tools.ipopt_reference import IpoptReference, plan_cost, relative_gap
from ibvs_ilqg_ros.tools.start_states import random_starts

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / 'docs' / 'benchmarks.md'
LOCAL_GAP_TOL = 1e-4  # our threshold on the relative improvement IPOPT finds
HORIZONS = (5, 10, 20, 30, 50)
PAPER_ITERATIONS = 10  # the paper's iLQG iterations per control step, L1 L2


def stats(values: list[float] | np.ndarray) -> dict:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {'median': math.nan, 'p95': math.nan, 'max': math.nan}
    return {
        'median': float(np.median(a)),
        'p95': float(np.percentile(a, 95)),
        'max': float(np.max(a)),
    }


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- modes ---------------------------------------------------------------------------------


def problems(include_robust: bool) -> list[dict]:
    """The OCPs benchmarked: the paper's (dual and box iLQG) and, when it exists, robust."""
    base = ControllerConfig()
    out = [
        {
            'name': 'paper',
            'config': base,
            'bounds': None,
            'ipopt': 'ipopt',
            'solvers': {
                'ilqg_dual': {'constraints': 'dual'},
                'ilqg_box': {'constraints': 'box'},
                # the same solver capped at the paper's iterations per control step
                # (L1 L2 = 10): what the cap costs at cold states
                'ilqg_box_10': {'constraints': 'box', 'max_iterations': PAPER_ITERATIONS},
            },
        }
    ]
    if include_robust:
        rob = ControllerConfig.for_mode('robust')
        out.append(
            {
                'name': 'robust',
                'config': rob,
                'bounds': rob.image_bounds(),
                'ipopt': 'ipopt_visibility',
                'solvers': {'ilqg_robust': {}},
            }
        )
    return out


# --- states --------------------------------------------------------------------------------


def random_states(n: int, seed: int, bounds: ImageBounds) -> np.ndarray:
    """The seeded random starts (``tools.start_states.random_starts``) as an ``(n, 3)`` array."""
    return random_starts(n, seed, bounds).reshape(-1, 3)


def trajectory_states(time_limit_s: float, config: ControllerConfig) -> np.ndarray:
    """Every state of the closed loop from the paper's start (exact plant) of ``config``'s
    controller, until it settles or ``time_limit_s``: the states that problem meets in use."""
    res = cl.run(MpcController(config), cl.PAPER_START, cl.LoopConfig(time_limit_s=time_limit_s))
    return res.states()


# --- solver benchmark ----------------------------------------------------------------------


def bench_problem(
    prob: dict, N: int, traj: np.ndarray, n_eval: int, rand: np.ndarray, n_random: int, seed: int
) -> dict:
    """All solvers of one problem at horizon N on the same states; per-state records.

    Every solver solves every trajectory state in sequence (so each warm start is one control
    step old, as in use) and is timed there; the costlier optimality checks (IPOPT polish and
    several starts) run at ``n_eval`` of them, evenly spread, and at every random state.
    """
    cfg = prob['config'].replace(N=N)
    ref = IpoptReference(cfg, prob['bounds'])
    ctls = {name: MpcController(cfg.replace(**chg)) for name, chg in prob['solvers'].items()}
    keys = (
        'solve_ms',
        'internal_ms',
        'cost',
        'gap_local',
        'gap_default_polish',
        'gap_best',
        'input_excess',
        'pixel_excess',
        'iterations',
        'success',
        'kind',
        'evaluated',
    )
    rec: dict[str, dict[str, list]] = {
        name: {k: [] for k in keys} for name in [prob['ipopt'], *ctls]
    }
    chosen = set(np.linspace(0, len(traj) - 1, min(n_eval, len(traj))).round().astype(int))
    seqs = [('trajectory', traj, True), ('random', rand, False)]
    for kind, states, warm in seqs:
        ref.reset()
        for c in ctls.values():
            c.reset()
        for i, s in enumerate(states):
            if not warm:
                ref.reset()
                for c in ctls.values():
                    c.reset()
            evaluate = not warm or i in chosen
            own = ref.solve_warm(s)
            ours = {}
            for name, c in ctls.items():
                r = c.solve(s)
                u = np.clip(r.inputs, cfg.u_min, cfg.u_max)
                pols = (ref.polish(s, u), ref.polish(s, u, local=False)) if evaluate else None
                ours[name] = (r, plan_cost(cfg, s, u), pols)
            j_best = math.nan
            if evaluate:
                cands = [own] + [p for (_, _, pp) in ours.values() for p in pp]
                cands.append(ref.best_of_starts(s, None, n_random=n_random, seed=seed + 7919 * i))
                feasible = [c.cost for c in cands if c.success and ref.feasible(s, c.inputs)]
                j_best = min(feasible, default=math.nan)
            _append(
                rec[prob['ipopt']],
                kind,
                evaluate,
                1e3 * own.solve_time_s,
                own.cost,
                0.0,
                0.0,
                relative_gap(own.cost, j_best),
                own.input_bound_excess,
                _pix(ref, cfg, s, own.errors),
                own.iterations,
                own.success,
                1e3 * own.internal_time_s,
            )
            for name, (r, j, pols) in ours.items():
                gap_local, gap_default = (
                    relative_gap(j, p.cost) if pols is not None and p.success else math.nan
                    for p in (pols or (None, None))
                )
                _append(
                    rec[name],
                    kind,
                    evaluate,
                    1e3 * r.solve_time_s,
                    j,
                    gap_local,
                    gap_default,
                    relative_gap(j, j_best),
                    r.input_bound_excess,
                    _pix(ref, cfg, s, r.states - np.asarray(cfg.target)),
                    r.iterations,
                    r.success,
                )
    return rec


def _pix(ref: IpoptReference, cfg: ControllerConfig, s: np.ndarray, errors: np.ndarray) -> float:
    """Largest pixel-bound excess (px) of a plan's states 1..N; nan without pixel bounds."""
    if ref.image_bounds is None:
        return math.nan
    return pixel_bound_excess(np.asarray(errors)[1:] + np.asarray(cfg.target), ref.image_bounds)


def _append(
    r: dict,
    kind: str,
    evaluated: bool,
    ms: float,
    cost: float,
    gl: float,
    gd: float,
    gb: float,
    viol: float,
    pix: float,
    it: int,
    ok: bool,
    internal_ms: float = math.nan,
) -> None:
    for key, val in (
        ('kind', kind),
        ('evaluated', evaluated),
        ('solve_ms', ms),
        ('internal_ms', internal_ms),
        ('cost', cost),
        ('gap_local', gl),
        ('gap_default_polish', gd),
        ('gap_best', gb),
        ('input_excess', viol),
        ('pixel_excess', pix),
        ('iterations', it),
        ('success', bool(ok)),
    ):
        r[key].append(val)


def _ok_rate(gaps: np.ndarray) -> float:
    """Fraction below the threshold; a failed polish (nan) counts as not ok."""
    return float(np.mean(np.nan_to_num(gaps, nan=1.0) < LOCAL_GAP_TOL)) if gaps.size else math.nan


def summarise_solver(r: dict, ipopt_median_ms: float, is_ipopt: bool) -> dict:
    ev = np.asarray(r['evaluated'], dtype=bool)
    kinds = np.asarray(r['kind'])
    gl = np.asarray(r['gap_local'], dtype=float)
    gd = np.asarray(r['gap_default_polish'], dtype=float)
    gb = np.asarray(r['gap_best'], dtype=float)
    ms = np.asarray(r['solve_ms'], dtype=float)
    out = {
        'n_states': len(ms),
        'n_evaluated': int(ev.sum()),
        'solve_ms': stats(ms),
        'ratio_to_ipopt': float(np.median(ms) / ipopt_median_ms),
        # IPOPT only: its own time without the CasADi call overhead (for a kinder ratio)
        'internal_solve_ms': stats(r['internal_ms']) if is_ipopt else None,
        'cost': stats(r['cost']) | {'mean': float(np.mean(r['cost']))},
        'gap_local': None if is_ipopt else stats(gl[ev]),
        'local_gap_ok_rate': 1.0 if is_ipopt else _ok_rate(gl[ev]),
        # the same with IPOPT's default start options (inputs pushed off their bounds first)
        'gap_default_polish': None if is_ipopt else stats(gd[ev]),
        'default_polish_gap_ok_rate': None if is_ipopt else _ok_rate(gd[ev]),
        'gap_best': stats(gb[ev]),
        'best_gap_ok_rate': _ok_rate(gb[ev]),
        'max_input_excess_before_clamp': float(np.max(r['input_excess'])),
        'max_pixel_excess_px': (
            None if np.all(np.isnan(r['pixel_excess'])) else float(np.nanmax(r['pixel_excess']))
        ),
        'iterations': {
            'median': float(np.median(r['iterations'])),
            'max': int(np.max(r['iterations'])),
        },
        'success_rate': float(np.mean(r['success'])),
    }
    for kind in ('trajectory', 'random'):
        idx = kinds == kind
        if idx.any():
            out[f'{kind}_solve_ms'] = stats(ms[idx])
            if not is_ipopt:
                out[f'{kind}_local_gap_ok_rate'] = _ok_rate(gl[idx & ev])
                out[f'{kind}_default_polish_gap_ok_rate'] = _ok_rate(gd[idx & ev])
    return out


def run_solver_bench(args: argparse.Namespace) -> dict:
    machine = machine_info(ROOT)
    bounds = ImageBounds()
    include_robust = not args.no_robust
    if not include_robust:
        log('[bench] robust mode not available in the core (or --no-robust): skipped')
    rand = random_states(args.random_states, args.seed, bounds)
    out: dict = {
        'machine': machine,
        'horizons': list(args.horizons),
        'states': {'trajectory': args.traj_states, 'random': len(rand), 'seed': args.seed},
        'traj_time_s': args.traj_time,
        'ipopt_options': {
            'tol': 1e-10,
            'warm_start': 'previous solution shifted',
            'random_starts': args.ipopt_starts,
        },
        'local_gap_tol': LOCAL_GAP_TOL,
        'solvers': {},
        'problems': {},
    }
    t0 = time.perf_counter()
    for prob in problems(include_robust):
        if args.traj_states <= 1:  # smoke mode: the paper's start only, no loop to run
            traj = np.array([cl.PAPER_START], dtype=float)[: args.traj_states]
        else:
            traj = trajectory_states(args.traj_time, prob['config'])
        log(f'[bench] {prob["name"]}: closed-loop trajectory of {len(traj)} states')
        out['problems'][prob['name']] = {
            'trajectory_states': len(traj),
            'ipopt': prob['ipopt'],
            'solvers': list(prob['solvers']),
            'config': {k: getattr(prob['config'], k) for k in ('cost', 'T', 'W2', 'WN', 'r')},
            'pixel_bounds': prob['bounds'] is not None,
        }
        for N in args.horizons:
            log(
                f'[bench] {prob["name"]}: N = {N} ({len(traj) + len(rand)} states, '
                f'{time.perf_counter() - t0:.0f} s so far)'
            )
            rec = bench_problem(prob, N, traj, args.traj_states, rand, args.ipopt_starts, args.seed)
            ip_med = float(np.median(rec[prob['ipopt']]['solve_ms']))
            for name, r in rec.items():
                s = summarise_solver(r, ip_med, name == prob['ipopt'])
                s['problem'] = prob['name']
                out['solvers'].setdefault(name, {'N': {}})['N'][str(N)] = s
                if args.per_state:
                    s['per_state'] = {k: v for k, v in r.items()}
    out['elapsed_s'] = time.perf_counter() - t0
    return out


def solver_markdown(res: dict, command: str) -> str:
    lines = section_head('Solver: our iLQG against CasADi + IPOPT on the same OCP', command, res)
    lines += [
        "States: every state of the closed loop from the paper's start of the problem's own "
        'controller (`paper`: box iLQG, Lorentzian, N = 20; `robust`: the robust mode; until it '
        f'settles or {res["traj_time_s"]:g} s), solved in sequence, each solver warm-started from '
        'its own previous solution and timed at every state, the gaps evaluated at '
        f'{res["states"]["trajectory"]} of them evenly spread; + '
        f'{res["states"]["random"]} seeded random valid states (seed {res["states"]["seed"]}, '
        'each solver cold). Cost = OUR cost of the (clamped) plan, eq (9) rolled out from e0. '
        'Gaps are relative, (J - J_ref) / max(|J_ref|, 1): *local* = to IPOPT polished from our '
        f'plan, started at the plan itself ("ok" = below {LOCAL_GAP_TOL:g}; IPOPT options '
        '`mu_init` 1e-6, `bound_push` = `bound_frac` = 1e-9); *default-start polish ok* = the '
        "same with IPOPT's default start (inputs on a bound pushed 1e-2 inside the box, barrier "
        '0.1 first: it can move to another local minimum); *best* = to the best of IPOPT from '
        f'its warm start, zero, {res["ipopt_options"]["random_starts"]} random starts and '
        'every polish. '
        "Ratio = our median solve time / IPOPT's median on the same states in the same run "
        '(IPOPT: wall time of the CasADi call, tol 1e-10). Input excess = largest input-bound '
        'excess of the plan before clamping.',
        '',
    ]
    for pname, p in res['problems'].items():
        lines += [
            f'### Problem `{pname}` (cost {p["config"]["cost"]}, T = {p["config"]["T"]}, '
            f'W2 = {p["config"]["W2"]}, WN = {p["config"]["WN"]}'
            f'{", pixel bounds" if p["pixel_bounds"] else ""}; '
            f'{p["trajectory_states"]} trajectory states)',
            '',
            '| N | solver | median ms (traj / random) | p95 ms | max ms | ratio to IPOPT '
            '| local gap ok (traj / random) | local gap median / max '
            '| default-start polish ok | best gap median / max | input excess '
            '| iterations median / max | median cost |',
            '|---|---|---|---|---|---|---|---|---|---|---|---|---|',
        ]
        for N in res['horizons']:
            for name in [*p['solvers'], p['ipopt']]:
                s = res['solvers'][name]['N'][str(N)]
                lines.append(_md_row(N, name, s))
        lines.append('')
    lines += solver_targets(res)
    return '\n'.join(lines)


def _fmt(x: float | None, spec: str) -> str:
    return '-' if x is None or not math.isfinite(x) else format(x, spec)


def _rate(s: dict, key: str) -> str:
    """'all % (trajectory / random)' of a rate and its per-kind versions."""
    return (
        f'{100 * s[key]:.0f} % ({100 * s.get("trajectory_" + key, math.nan):.0f} / '
        f'{100 * s.get("random_" + key, math.nan):.0f})'
    )


def _md_row(N: int, name: str, s: dict) -> str:
    gl = s['gap_local']
    gl_txt = '-' if gl is None else f'{_fmt(gl["median"], ".1e")} / {_fmt(gl["max"], ".1e")}'
    if gl is None:
        ok = dok = '-'
    else:
        ok, dok = _rate(s, 'local_gap_ok_rate'), _rate(s, 'default_polish_gap_ok_rate')
    viol = f'{s["max_input_excess_before_clamp"]:.3g}'
    if s['max_pixel_excess_px'] is not None:
        viol += f' (px {s["max_pixel_excess_px"]:.3g})'
    ms = s['solve_ms']
    tr, ra = s.get('trajectory_solve_ms', {}), s.get('random_solve_ms', {})
    return (
        f'| {N} | {name} | {ms["median"]:.2f} ({_fmt(tr.get("median"), ".2f")} / '
        f'{_fmt(ra.get("median"), ".2f")}) | {ms["p95"]:.2f} | {ms["max"]:.2f} '
        f'| {s["ratio_to_ipopt"]:.2f} | {ok} | {gl_txt} | {dok} '
        f'| {_fmt(s["gap_best"]["median"], ".1e")} / {_fmt(s["gap_best"]["max"], ".1e")} '
        f'| {viol} | {s["iterations"]["median"]:.0f} / {s["iterations"]["max"]} '
        f'| {s["cost"]["median"]:.4g} |'
    )


def solver_targets(res: dict) -> list[str]:
    """The two solver targets at N = 20 (local gap ok >= 95 %, time <= 0.33 x IPOPT), stated
    from the figures (whatever they are)."""
    if '20' not in {str(n) for n in res['horizons']}:
        return []
    out = ['### The solver targets at N = 20 (from the table above)', '']
    ipopt_of = {p['ipopt']: p for p in res['problems'].values()}
    ref_of = {name: p['ipopt'] for p in res['problems'].values() for name in p['solvers']}
    for name, solver in res['solvers'].items():
        s = solver['N'].get('20')
        if s is None or name in ipopt_of:
            continue
        ref = res['solvers'][ref_of[name]]['N']['20']
        internal = (ref.get('internal_solve_ms') or {}).get('median')
        kind = (
            (
                f"; against IPOPT's own time without the CasADi call ({internal:.2f} ms) "
                f'{s["solve_ms"]["median"] / internal:.2f}'
            )
            if internal
            else ''
        )
        for k in ('trajectory', 'random'):
            a, b = s.get(f'{k}_solve_ms'), ref.get(f'{k}_solve_ms')
            if a and b and b['median'] > 0:
                kind += (
                    f'; {k} states only {a["median"]:.2f} / {b["median"]:.2f} ms = '
                    f'{a["median"] / b["median"]:.2f}'
                )
        ok_local = s['local_gap_ok_rate'] >= 0.95
        dflt = s.get('default_polish_gap_ok_rate')
        dflt_txt = (
            '' if dflt is None else (f"; with IPOPT's default start options {100 * dflt:.0f} %")
        )
        ok_speed = s['ratio_to_ipopt'] <= 1.0 / 3.0
        out.append(
            f'- `{name}`: IPOPT polishing improves the cost by less than {LOCAL_GAP_TOL:g} '
            f'(relative) at {100 * s["local_gap_ok_rate"]:.0f} % of the states (target >= 95 %: '
            f'{"met" if ok_local else "NOT met"}{dflt_txt}); median solve time '
            f"{s['solve_ms']['median']:.2f} ms = {s['ratio_to_ipopt']:.2f} x IPOPT's "
            f'{ref["solve_ms"]["median"]:.2f} ms (target <= 0.33: '
            f'{"met" if ok_speed else "NOT met"}{kind}).'
        )
    return out + ['']


# --- closed-loop comparison ----------------------------------------------------------------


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
    starts = np.vstack((np.array([cl.PAPER_START]), random_states(args.starts, args.seed, bounds)))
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


# --- entry point ---------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def plot_solver(res: dict, folder: Path) -> Path:
    """Solve time (median, p95) and local-optimality rate against N, one curve per solver."""
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for j, (name, solver) in enumerate(res['solvers'].items()):
        Ns = sorted(int(n) for n in solver['N'])
        med = [solver['N'][str(n)]['solve_ms']['median'] for n in Ns]
        p95 = [solver['N'][str(n)]['solve_ms']['p95'] for n in Ns]
        ax1.plot(Ns, med, 'o-', color=f'C{j}', label=name)
        ax1.plot(Ns, p95, ':', color=f'C{j}')
        if solver['N'][str(Ns[0])]['gap_local'] is not None:
            ok = [100 * solver['N'][str(n)]['local_gap_ok_rate'] for n in Ns]
            ax2.plot(Ns, ok, 'o-', color=f'C{j}', label=name)
    ax1.set_yscale('log')
    ax1.set_xlabel('N (prediction steps)')
    ax1.set_ylabel('solve time per control step (ms): median, p95 dotted')
    ax1.legend(fontsize=7)
    ax2.axhline(95, color='k', lw=0.6, ls='--')
    ax2.set_xlabel('N (prediction steps)')
    ax2.set_ylabel(f'% of states IPOPT improves by < {LOCAL_GAP_TOL:g}')
    ax2.set_ylim(0, 105)
    fig.suptitle(f'our iLQG vs IPOPT, same OCP ({res["machine"]["date_utc"]})', fontsize=9)
    fig.tight_layout()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / 'bench_solver.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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


def print_solver_table(res: dict) -> None:
    print(
        f'{"N":>3} {"solver":<17} {"med ms":>7} {"p95 ms":>7} {"max ms":>7} {"ratio":>6} '
        f'{"loc ok":>6} {"loc gap med":>11} {"best gap med":>12} {"viol":>7} {"cost med":>9}'
    )
    for p in res['problems'].values():
        for N in res['horizons']:
            for name in [*p['solvers'], p['ipopt']]:
                s = res['solvers'][name]['N'][str(N)]
                gl = s['gap_local']
                print(
                    f'{N:>3} {name:<17} {s["solve_ms"]["median"]:7.2f} '
                    f'{s["solve_ms"]["p95"]:7.2f} {s["solve_ms"]["max"]:7.2f} '
                    f'{s["ratio_to_ipopt"]:6.2f} {100 * s["local_gap_ok_rate"]:5.0f}% '
                    f'{"-" if gl is None else format(gl["median"], ".1e"):>11} '
                    f'{s["gap_best"]["median"]:12.1e} '
                    f'{s["max_input_excess_before_clamp"]:7.3g} {s["cost"]["median"]:9.4g}'
                )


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
    ap.add_argument(
        '--closed-loop',
        action='store_true',
        help='run the closed-loop comparison instead of the solver benchmark',
    )
    ap.add_argument(
        '--quick',
        action='store_true',
        help='smoke mode: 2 states, N = 20; closed loop: 2 starts, 15 s',
    )
    ap.add_argument(
        '--horizons',
        type=lambda s: tuple(int(x) for x in s.split(',')),
        default=HORIZONS,
        help='comma list of N (default 5,10,20,30,50)',
    )
    ap.add_argument(
        '--traj-states',
        type=int,
        default=40,
        help='trajectory states where the optimality gaps are evaluated (all are solved and timed)',
    )
    ap.add_argument('--traj-time', type=float, default=45.0, help='length of that run (s)')
    ap.add_argument('--random-states', type=int, default=40, help='seeded random states')
    ap.add_argument(
        '--ipopt-starts',
        type=int,
        default=2,
        help='random IPOPT starts for the best-of-starts reference',
    )
    ap.add_argument('--starts', type=int, default=50, help='closed loop: seeded random starts')
    ap.add_argument('--time-limit', type=float, default=60.0, help='closed loop: seconds per run')
    ap.add_argument('--success-px', type=float, default=1.0)
    ap.add_argument('--success-deg', type=float, default=1.0)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--no-robust', action='store_true', help='leave the robust mode out')
    ap.add_argument('--per-state', action='store_true', help='add per-state records to the JSON')
    ap.add_argument('--json', type=Path, default=None, help='write the figures here')
    ap.add_argument(
        '--plots',
        type=Path,
        default=None,
        help='write a PNG figure into this folder (needs matplotlib)',
    )
    ap.add_argument(
        '--markdown',
        type=Path,
        default=DOC,
        help='markdown file whose section is regenerated (default docs/benchmarks.md;'
        ' "-" for none)',
    )
    args = ap.parse_args(argv)
    if args.quick:
        args.horizons = (20,) if args.horizons == HORIZONS else args.horizons
        args.traj_states, args.random_states, args.ipopt_starts = 1, 1, 1
        args.starts, args.time_limit = 1, 15.0
    command = 'bash scripts/env.sh python scripts/bench_solver.py ' + ' '.join(
        sys.argv[1:] if argv is None else argv
    )
    if args.closed_loop:
        res = run_closed_loop(args)
        print_closed_loop_table(res)
        md, section = closed_loop_markdown(res, command.strip()), 'closed_loop'
        plot = plot_closed_loop if args.plots is not None else None
    else:
        res = run_solver_bench(args)
        print_solver_table(res)
        md, section = solver_markdown(res, command.strip()), 'solver'
        plot = plot_solver if args.plots is not None else None
    if plot is not None:
        log(f'[bench] wrote {plot(res, args.plots)}')
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(finite_or_null(res), indent=1, allow_nan=False))
        log(f'[bench] wrote {args.json}')
    if str(args.markdown) != '-':
        write_section(args.markdown, section, md)
        log(f'[bench] wrote the {section} section of {args.markdown}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

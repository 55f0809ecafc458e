#!/usr/bin/env python3
"""Benchmark our iLQG against CasADi + IPOPT on the same OCP.

Solver benchmark (default): the receding-horizon problem of docs/spec.md §2-5 (same model, cost,
input bounds, N and T) solved at the same states by our iLQG (``dual``: the paper's dual-gradient
scheme; ``box``: box-constrained; ``robust``: the visibility-constrained mode (``visibility.py``),
when the core has it) and by IPOPT (``tools/ipopt_reference.py``: multiple shooting, warm started,
tol 1e-10; with the same pixel bounds for ``robust``). States: the paper's closed-loop trajectory
(solved in sequence, every solver warm-started from its own previous step) plus seeded random
valid states (feature in view; every solver cold). Per solver and N: ``solve_ms`` (warm, the
trajectory states) and ``solve_ms_cold`` (the random states), each median / p95 / max, and their
ratios to IPOPT's on the same states (``ratio_to_ipopt``, ``ratio_to_ipopt_cold``), the share of
converged solves, relative gaps to IPOPT polished from our plan (local optimality) and to the
best of several IPOPT starts, the largest input-bound and pixel-bound excess of the plans.
(The closed-loop comparison is ``scripts/bench_closed_loop.py``.)

Prints a table, writes ``--json FILE`` and regenerates the ``solver`` section of
``docs/benchmarks.md`` (``--markdown``), with the machine and versions it ran on::

    nice -n 10 bash scripts/env.sh python scripts/bench_solver.py --json out/bench_solver.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core import ibvs_kernels
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.mpc import MpcController
from ibvs_ilqg_ros.core.visibility import ImageBounds
from ibvs_ilqg_ros.tools.bench_report import (
    finite_or_null,
    log,
    machine_info,
    section_head,
    stats,
    write_section,
)
from ibvs_ilqg_ros.tools.ipopt_reference import IpoptReference, plan_cost, relative_gap
from ibvs_ilqg_ros.tools.start_states import random_starts

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / 'docs' / 'benchmarks.md'
LOCAL_GAP_TOL = 1e-4  # our threshold on the relative improvement IPOPT finds
HORIZONS = (5, 10, 20, 30, 50)
PAPER_ITERATIONS = 10  # the paper's iLQG iterations per control step, L1 L2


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
                # the default (150 iterations per step) and the same with a 0.1 s wall-time
                # budget per step as well (what a robot would set; it binds on a loaded machine)
                'solvers': {
                    'ilqg_robust': {},
                    'ilqg_robust_time_budget': {'step_time_budget': 0.1},
                },
            }
        )
    return out


# --- states --------------------------------------------------------------------------------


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
        'converged',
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
                own.success,  # IPOPT's converged: its exit status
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
                    r.converged,
                )
    return rec


def _pix(ref: IpoptReference, cfg: ControllerConfig, s: np.ndarray, errors: np.ndarray) -> float:
    """Largest pixel-bound excess (px) of a plan's states 1..N over the rows of the solve at
    ``s`` (the controller's grown margin included); nan without pixel bounds."""
    return ref.pixel_excess(s, errors)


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
    converged: bool,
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
        ('converged', bool(converged)),
    ):
        r[key].append(val)


def _ok_rate(gaps: np.ndarray) -> float:
    """Fraction below the threshold; a failed polish (nan) counts as not ok."""
    return float(np.mean(np.nan_to_num(gaps, nan=1.0) < LOCAL_GAP_TOL)) if gaps.size else math.nan


def summarise_solver(r: dict, ipopt: dict | None) -> dict:
    """One solver at one N: warm (trajectory) and cold (random) times, ratios to IPOPT's
    (``ipopt``: IPOPT's records on the same states; None for IPOPT itself), convergence, gaps."""
    is_ipopt = ipopt is None
    ev = np.asarray(r['evaluated'], dtype=bool)
    kinds = np.asarray(r['kind'])
    warm, cold = kinds == 'trajectory', kinds == 'random'
    gl = np.asarray(r['gap_local'], dtype=float)
    gd = np.asarray(r['gap_default_polish'], dtype=float)
    gb = np.asarray(r['gap_best'], dtype=float)
    ms = np.asarray(r['solve_ms'], dtype=float)
    conv = np.asarray(r['converged'], dtype=bool)

    def ratio(idx: np.ndarray) -> float:
        if is_ipopt:
            return 1.0
        ref = np.asarray(ipopt['solve_ms'], dtype=float)[idx]
        return float(np.median(ms[idx]) / np.median(ref)) if idx.any() else math.nan

    pix = np.asarray(r['pixel_excess'], dtype=float)
    out = {
        'n_states': len(ms),
        'n_warm': int(warm.sum()),
        'n_cold': int(cold.sum()),
        'n_evaluated': int(ev.sum()),
        'solve_ms': stats(ms[warm]),  # warm: the trajectory states, solved in sequence
        'solve_ms_cold': stats(ms[cold]),
        'solve_ms_all': stats(ms),
        'ratio_to_ipopt': ratio(warm),
        'ratio_to_ipopt_cold': ratio(cold),
        'p95_ratio_to_ipopt': (
            1.0
            if is_ipopt
            else float(
                np.percentile(ms[warm], 95) / np.percentile(np.asarray(ipopt['solve_ms'])[warm], 95)
            )
        ),
        # IPOPT only: its own time without the CasADi call overhead (for a kinder ratio)
        'internal_solve_ms': stats(np.asarray(r['internal_ms'])[warm]) if is_ipopt else None,
        'converged_rate': float(np.mean(conv[cold])) if cold.any() else math.nan,
        'converged_rate_warm': float(np.mean(conv[warm])) if warm.any() else math.nan,
        'cost': stats(r['cost']) | {'mean': float(np.mean(r['cost']))},
        'gap_local': None if is_ipopt else stats(gl[ev]),
        'local_gap_ok_rate': 1.0 if is_ipopt else _ok_rate(gl[ev]),
        'local_gap_ok_rate_warm': 1.0 if is_ipopt else _ok_rate(gl[ev & warm]),
        'local_gap_ok_rate_cold': 1.0 if is_ipopt else _ok_rate(gl[ev & cold]),
        # the same with IPOPT's default start options (inputs pushed off their bounds first)
        'gap_default_polish': None if is_ipopt else stats(gd[ev]),
        'default_polish_gap_ok_rate': None if is_ipopt else _ok_rate(gd[ev]),
        'gap_best': stats(gb[ev]),
        'best_gap_ok_rate': _ok_rate(gb[ev]),
        'max_input_excess_before_clamp': float(np.max(r['input_excess'])),
        'max_visibility_violation_px': (None if np.all(np.isnan(pix)) else float(np.nanmax(pix))),
        'iterations': {
            'median': float(np.median(r['iterations'])),
            'max': int(np.max(r['iterations'])),
        },
        'success_rate': float(np.mean(r['success'])),
    }
    return out


def run_solver_bench(args: argparse.Namespace) -> dict:
    machine = machine_info(ROOT)
    bounds = ImageBounds()
    include_robust = not args.no_robust
    if not include_robust:
        log('[bench] robust mode not available in the core (or --no-robust): skipped')
    rand = random_starts(args.random_states, args.seed, bounds)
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
    # the compiled passes load before any timing: from numba's cache (a process's warm start),
    # or compiled (the first start after an install; scripts/env.sh does it at install)
    out['kernels_load_s'] = ibvs_kernels.warm_up()
    log(f'[bench] compiled solver passes loaded in {out["kernels_load_s"]:.2f} s')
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
            ip = rec[prob['ipopt']]
            for name, r in rec.items():
                s = summarise_solver(r, None if name == prob['ipopt'] else ip)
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
        'each solver cold). The compiled passes (`core/ibvs_kernels.py`) were loaded before '
        f'any timing, in {res.get("kernels_load_s", float("nan")):.2f} s (from the numba cache; '
        'compiling them, at the first start after an install, took 17 s on this machine). '
        'Cost = OUR cost of the (clamped) plan, eq (9) rolled out from e0. '
        'Gaps are relative, (J - J_ref) / max(|J_ref|, 1): *local* = to IPOPT polished from our '
        f'plan, started at the plan itself ("ok" = below {LOCAL_GAP_TOL:g}; IPOPT options '
        '`mu_init` 1e-6, `bound_push` = `bound_frac` = 1e-9); *best* = to the best of IPOPT from '
        f'its warm start, zero, {res["ipopt_options"]["random_starts"]} random starts and '
        'every polish. '
        'Warm = the trajectory states; cold = the random states. Ratio = our median solve time / '
        "IPOPT's median on the same states in the same run (IPOPT: wall time of the CasADi call, "
        'tol 1e-10). Converged = the solver reports convergence (ours: `MpcResult.converged`; '
        'IPOPT: its exit status), at the cold states. Excess = largest input-bound excess of the '
        'plan before clamping (px: largest pixel-bound excess of the predicted states).',
        '',
    ]
    for pname, p in res['problems'].items():
        lines += [
            f'### Problem `{pname}` (cost {p["config"]["cost"]}, T = {p["config"]["T"]}, '
            f'W2 = {p["config"]["W2"]}, WN = {p["config"]["WN"]}'
            f'{", pixel bounds" if p["pixel_bounds"] else ""}; '
            f'{p["trajectory_states"]} trajectory states)',
            '',
            '| N | solver | warm ms median / p95 / max | cold ms median / p95 / max '
            '| ratio to IPOPT warm / cold | converged (cold) | local gap ok warm / cold '
            '| local gap median / max | best gap median / max | excess '
            '| iterations median / max | median cost |',
            '|---|---|---|---|---|---|---|---|---|---|---|---|',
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


def _ms(st: dict) -> str:
    return f'{_fmt(st["median"], ".2f")} / {_fmt(st["p95"], ".2f")} / {_fmt(st["max"], ".1f")}'


def _pct(x: float | None) -> str:
    return '-' if x is None or not math.isfinite(x) else f'{100 * x:.0f} %'


def _md_row(N: int, name: str, s: dict) -> str:
    gl = s['gap_local']
    gl_txt = '-' if gl is None else f'{_fmt(gl["median"], ".1e")} / {_fmt(gl["max"], ".1e")}'
    ok = (
        '-'
        if gl is None
        else f'{_pct(s["local_gap_ok_rate_warm"])} / {_pct(s["local_gap_ok_rate_cold"])}'
    )
    viol = f'{s["max_input_excess_before_clamp"]:.3g}'
    if s['max_visibility_violation_px'] is not None:
        viol += f' (px {s["max_visibility_violation_px"]:.3g})'
    return (
        f'| {N} | {name} | {_ms(s["solve_ms"])} | {_ms(s["solve_ms_cold"])} '
        f'| {s["ratio_to_ipopt"]:.2f} / {s["ratio_to_ipopt_cold"]:.2f} '
        f'| {_pct(s["converged_rate"])} | {ok} | {gl_txt} '
        f'| {_fmt(s["gap_best"]["median"], ".1e")} / {_fmt(s["gap_best"]["max"], ".1e")} '
        f'| {viol} | {s["iterations"]["median"]:.0f} / {s["iterations"]["max"]} '
        f'| {s["cost"]["median"]:.4g} |'
    )


def _verdict(ok: bool) -> str:
    return 'met' if ok else 'NOT met'


def solver_targets(res: dict) -> list[str]:
    """The solver targets at N = 20, stated from the figures (whatever they are)."""
    if '20' not in {str(n) for n in res['horizons']}:
        return []
    out = ['### The solver targets at N = 20 (from the table above)', '']
    ref_of = {name: p['ipopt'] for p in res['problems'].values() for name in p['solvers']}
    for name, solver in res['solvers'].items():
        s = solver['N'].get('20')
        if s is None or name not in ref_of:
            continue
        ref = res['solvers'][ref_of[name]]['N']['20']
        w, c = s['ratio_to_ipopt'], s['ratio_to_ipopt_cold']
        line = (
            f'- `{name}` (against `{ref_of[name]}`): median {s["solve_ms"]["median"]:.2f} ms warm '
            f"= {w:.2f} x IPOPT's {ref['solve_ms']['median']:.2f} ms, cold "
            f"{s['solve_ms_cold']['median']:.2f} ms = {c:.2f} x IPOPT's "
            f'{ref["solve_ms_cold"]["median"]:.2f} ms; warm p95 {s["solve_ms"]["p95"]:.2f} ms '
            f"against IPOPT's {ref['solve_ms']['p95']:.2f} ms, cold p95 "
            f"{s['solve_ms_cold']['p95']:.2f} ms against IPOPT's "
            f'{ref["solve_ms_cold"]["p95"]:.2f} ms; converged at '
            f'{_pct(s["converged_rate"])} of the cold states; locally optimal at '
            f'{_pct(s["local_gap_ok_rate_warm"])} warm, {_pct(s["local_gap_ok_rate_cold"])} cold'
        )
        if s['max_visibility_violation_px'] is not None:
            line += f'; largest pixel-bound excess {s["max_visibility_violation_px"]:.2g} px'
        if name.startswith('ilqg_robust'):
            checks = [
                ('warm median <= 0.5 x', w <= 0.5),
                ('cold median <= 1.0 x', c <= 1.0),
                ("warm p95 <= IPOPT's", s['solve_ms']['p95'] <= ref['solve_ms']['p95']),
                ("cold p95 <= IPOPT's", s['solve_ms_cold']['p95'] <= ref['solve_ms_cold']['p95']),
                ('converged >= 98 % cold', s['converged_rate'] >= 0.98),
                (
                    'locally optimal >= 95 % warm and cold',
                    min(s['local_gap_ok_rate_warm'], s['local_gap_ok_rate_cold']) >= 0.95,
                ),
                ('excess <= 1e-6 px', (s['max_visibility_violation_px'] or 0.0) <= 1e-6),
            ]
            line += ' (' + '; '.join(f'{t}: {_verdict(ok)}' for t, ok in checks) + ')'
        elif name == 'ilqg_box':
            line += f' (cold median <= 1/3 x IPOPT: {_verdict(c <= 1.0 / 3.0)})'
        out.append(line + '.')
    return out + ['']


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


def print_solver_table(res: dict) -> None:
    print(
        f'{"N":>3} {"solver":<17} {"warm med":>8} {"warm p95":>8} {"cold med":>8} '
        f'{"ratio w":>7} {"ratio c":>7} {"conv":>5} {"loc ok w/c":>10} {"px exc":>9} '
        f'{"cost med":>9}'
    )
    for p in res['problems'].values():
        for N in res['horizons']:
            for name in [*p['solvers'], p['ipopt']]:
                s = res['solvers'][name]['N'][str(N)]
                px = s['max_visibility_violation_px']
                print(
                    f'{N:>3} {name:<17} {s["solve_ms"]["median"]:8.2f} '
                    f'{s["solve_ms"]["p95"]:8.2f} {s["solve_ms_cold"]["median"]:8.2f} '
                    f'{s["ratio_to_ipopt"]:7.2f} {s["ratio_to_ipopt_cold"]:7.2f} '
                    f'{100 * s["converged_rate"]:4.0f}% '
                    f'{100 * s["local_gap_ok_rate_warm"]:4.0f}/'
                    f'{100 * s["local_gap_ok_rate_cold"]:3.0f}% '
                    f'{"-" if px is None else format(px, ".2g"):>9} {s["cost"]["median"]:9.4g}'
                )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument(
        '--quick',
        action='store_true',
        help='smoke mode: 1 trajectory and 1 random state, N = 20',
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
    command = 'bash scripts/env.sh python scripts/bench_solver.py ' + ' '.join(
        sys.argv[1:] if argv is None else argv
    )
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

"""Smoke test of scripts/bench_solver.py: quick mode, JSON schema, IPOPT polishing.

Checks the figures' shape, not their speed (timing assertions do not belong in tests): the
JSON has the schema below, and IPOPT started from our plan never ends above our cost, i.e.
the reference is at least as good as what it is compared with.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from ros_harness import run_script

from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixel_bound_excess


@pytest.mark.slow
def test_bench_solver_quick_json_schema_and_polish(tmp_path: Path) -> None:
    pytest.importorskip('casadi', reason='bench_solver.py compares with IPOPT via CasADi (extra)')
    out, md = tmp_path / 'bench.json', tmp_path / 'bench.md'
    proc = run_script(
        'bench_solver.py',
        '--quick',
        '--no-robust',
        '--per-state',
        '--json',
        str(out),
        '--markdown',
        str(md),
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res['states'] == {'trajectory': 1, 'random': 1, 'seed': 0}
    assert set(res['solvers']) >= {'ilqg_dual', 'ilqg_box', 'ipopt'}
    for name, solver in res['solvers'].items():
        entry = solver['N']['20']
        for key in ('median', 'p95', 'max'):
            assert math.isfinite(entry['solve_ms'][key]) and entry['solve_ms'][key] > 0.0, name
        assert entry['solve_ms']['median'] <= entry['solve_ms']['p95'] <= entry['solve_ms']['max']
        assert math.isfinite(entry['ratio_to_ipopt']) and entry['ratio_to_ipopt'] > 0.0
        # warm (trajectory) and cold (random) states: one each in quick mode
        assert (entry['n_warm'], entry['n_cold']) == (1, 1)
        assert entry['solve_ms_cold']['median'] > 0.0
        assert math.isfinite(entry['ratio_to_ipopt_cold']) and entry['ratio_to_ipopt_cold'] > 0.0
        assert entry['converged_rate'] in (0.0, 1.0)
        assert entry['max_visibility_violation_px'] is None  # no pixel bounds in `paper`
        assert 0.0 <= entry['local_gap_ok_rate'] <= 1.0
        if name != 'ipopt':  # both polishes of our plans: at the plan and from IPOPT's start
            assert 0.0 <= entry['default_polish_gap_ok_rate'] <= 1.0
        assert entry['n_states'] == 2
        assert len(entry['per_state']['cost']) == 2
    assert res['solvers']['ipopt']['N']['20']['ratio_to_ipopt'] == pytest.approx(1.0)
    for name in ('ilqg_dual', 'ilqg_box'):
        gaps = res['solvers'][name]['N']['20']['per_state']['gap_local']
        # gap = (J_ours - J_polished) / max(|J_polished|, 1) >= 0 up to solver tolerance
        assert all(g is not None and g >= -1e-7 for g in gaps), (name, gaps)
        best = res['solvers'][name]['N']['20']['per_state']['gap_best']
        assert all(b >= g - 1e-9 for b, g in zip(best, gaps, strict=True)), (name, best, gaps)
        # the best of all starts includes the default-start polish too
        dflt = res['solvers'][name]['N']['20']['per_state']['gap_default_polish']
        assert all(b >= d - 1e-9 for b, d in zip(best, dflt, strict=True)), (name, best, dflt)
    # the box plan respects the input bounds before clamping; the table was written
    assert res['solvers']['ilqg_box']['N']['20']['max_input_excess_before_clamp'] <= 1e-9
    text = md.read_text()
    assert '<!-- solver:begin -->' in text and '| 20 | ilqg_box |' in text


@pytest.mark.slow
def test_bench_closed_loop_quick_json(tmp_path: Path) -> None:
    out = tmp_path / 'cl.json'
    proc = run_script(
        'bench_closed_loop.py',
        '--quick',
        '--no-robust',
        '--json',
        str(out),
        '--markdown',
        '-',
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert set(res['controllers']) == {'classic_ibvs', 'nmpc_quadratic', 'nmpc_lorentzian'}
    for c in res['controllers'].values():
        assert c['summary']['n'] == 2 and len(c['runs']) == 2  # the paper's start + 1


def test_ipopt_reference_scores_plans_with_our_cost_and_keeps_pixel_bounds() -> None:
    """IPOPT's objective is OUR cost of its plan; with pixel bounds its plan stays in view."""
    pytest.importorskip('casadi', reason='the IPOPT reference needs CasADi (benchmark extra)')
    from ibvs_ilqg_ros.tools.ipopt_reference import IpoptReference, plan_cost

    cfg = ControllerConfig(N=10)
    start = np.array([0.5, 0.1, 0.0])
    sol = IpoptReference(cfg).solve(start)
    assert sol.success, sol.status
    assert sol.cost == pytest.approx(plan_cost(cfg, start, sol.inputs), abs=1e-12)
    assert sol.objective == pytest.approx(sol.cost, rel=1e-7, abs=1e-7)
    bounds = ImageBounds()
    vis = IpoptReference(cfg, bounds).solve(start)
    assert vis.success, vis.status
    assert pixel_bound_excess(vis.errors[1:] + np.asarray(cfg.target), bounds) <= 1e-6
    assert np.all(np.abs(vis.inputs) <= 1.0) and vis.input_bound_excess <= 1e-6


def test_ipopt_reference_grows_the_margin_as_the_controller_does() -> None:
    """With ``margin_growth`` the reference's pixel box shrinks from the state's pixel as the
    controller's rows do (``visibility.tube_offsets``), and IPOPT's plan keeps the grown one."""
    pytest.importorskip('casadi', reason='the IPOPT reference needs CasADi (benchmark extra)')
    from ibvs_ilqg_ros.tools.ipopt_reference import IpoptReference

    start = np.array([0.5, 0.1, 0.0])
    fixed = ControllerConfig.for_mode('robust', N=10, margin_growth=0.0)
    grown = fixed.replace(margin_growth=0.1)
    lo0, hi0 = IpoptReference(fixed, fixed.image_bounds()).bounds_at(start)
    ref = IpoptReference(grown, grown.image_bounds())
    lo1, hi1 = ref.bounds_at(start)
    assert np.all(lo1 >= lo0) and np.all(hi1 <= hi0)
    assert np.any(lo1 > lo0 + 1e-6) or np.any(hi1 < hi0 - 1e-6)
    sol = ref.solve(start)
    assert sol.success, sol.status
    assert ref.pixel_excess(start, sol.errors) <= 1e-6
    assert ref.feasible(start, sol.inputs)

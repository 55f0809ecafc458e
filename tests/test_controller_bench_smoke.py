"""Smoke test of scripts/bench_controller_latency.py: a few steps, the JSON it saves.

Checks the figures' shape and consistency, never their speed (no timing assertions in tests).
"""

import json
import math
from pathlib import Path

import pytest
from ros_harness import run_script

pytestmark = pytest.mark.slow  # a process: the latency benchmark


def test_bench_controller_latency_quick_run(tmp_path: Path) -> None:
    out = tmp_path / 'lat.json'
    proc = run_script(
        'bench_controller_latency.py',
        '--steps',
        '8',
        '--warmup',
        '2',
        '--json',
        str(out),
        '--plot',
        '',
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'median' in proc.stdout and 'p99' in proc.stdout
    res = json.loads(out.read_text())
    assert res['N'] == 20 and res['steps'] == 8 and len(res['latency_ms_all']) == 8
    for part in ('latency', 'solve', 'overhead'):
        s = res[part]
        assert all(math.isfinite(v) for v in s.values()), part
        assert s['min_ms'] <= s['median_ms'] <= s['p99_ms'] <= s['max_ms'], part
    # the solve is part of the round trip
    assert res['solve']['median_ms'] < res['latency']['max_ms']
    assert res['latency']['min_ms'] > 0.0

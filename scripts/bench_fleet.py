#!/usr/bin/env python3
"""How many robots one machine holds: ``run_demo.py --robots K`` in real time, K = 1, 2, 4, ...

    bash scripts/env.sh python scripts/bench_fleet.py --robots 1 2 4 --seconds 30

Each K runs the fleet with the simulators on the wall clock (``sim_node.mode: realtime``, 6.67
Hz: one image per control period) for ``--seconds`` wall seconds after every node is up, then
reads the bag: per robot the ``cmd_vel`` and image rates over the window in which every robot
runs (from 2 s after the last robot's first command to the first robot's last), the share of
images answered,
the image-to-command latency (median, p99; tools/bag_io.latencies_ms) and the frames it lost.
CPU: user + system seconds of run_demo and every node process (the recorder included), per
robot and per wall second. Prints a table and writes JSON (``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.tools.bag_io import latencies_ms, load_run

ROOT = Path(__file__).resolve().parents[1]
RATE_HZ = 1.0 / 0.15  # the controller's T


def run_fleet(k: int, seconds: float, out: Path, startup_s: float) -> dict:
    """One fleet of k robots; the figures of each robot and the CPU of the whole run."""
    timeout = seconds + startup_s * k  # the robots start one after the other
    cmd = [
        sys.executable,
        str(ROOT / 'scripts' / 'run_demo.py'),
        '--robots',
        str(k),
        '--out',
        str(out),
        '--set',
        'sim_node.mode=realtime',
        '--no-stop-at-goal',
        '--no-plots',
        '--timeout',
        str(timeout),
        '--stall-timeout',
        str(timeout),
    ]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    text = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.monotonic() - t0
    if not (out / 'summary.json').is_file():
        raise RuntimeError(
            f'run_demo --robots {k} wrote no summary (exit {proc.returncode}):\n{text[-2000:]}'
        )
    summary = json.loads((out / 'summary.json').read_text())
    robots = summary['robots'] if 'robots' in summary else {'': summary}
    runs = {ns: load_run(out / 'bag', ns) for ns in robots}
    # the common steady window: from 2 s after the last robot's first command to the first
    # robot's last (start-up, each simulator frozen while its controller starts, left out)
    lo = max(r.cmd[0, 0] for r in runs.values() if len(r.cmd)) + 2.0
    hi = min(r.cmd[-1, 0] for r in runs.values() if len(r.cmd))
    span = max(hi - lo, 1e-9)
    per = {}
    for ns, run in runs.items():
        t, img = run.cmd[:, 0], run.image[:, 0]
        n_cmd = int(np.sum((t >= lo) & (t <= hi)))
        n_img = int(np.sum((img >= lo) & (img <= hi)))
        rate, img_rate = n_cmd / span, n_img / span
        lat = latencies_ms(run)
        per[ns or 'r1'] = {
            'cmd_hz': float(rate),
            'image_hz': float(img_rate),
            'answered': n_cmd / max(n_img, 1),
            'latency_ms_median': float(np.median(lat)) if len(lat) else None,
            'latency_ms_p99': float(np.percentile(lat, 99)) if len(lat) else None,
            'samples': int(len(lat)),
        }
    cpu = usage.ru_utime + usage.ru_stime
    rates = [r['cmd_hz'] for r in per.values()]
    p99 = [r['latency_ms_p99'] for r in per.values() if r['latency_ms_p99'] is not None]
    return {
        'robots': k,
        'window_s': span,
        'exit_code': proc.returncode,
        'wall_s': wall,
        'cpu_s': cpu,
        'cpu_s_per_robot': cpu / k,
        'cores_used': cpu / wall,
        'cores_per_robot': cpu / wall / k,
        'min_cmd_hz': min(rates),
        'worst_latency_p99_ms': max(p99) if p99 else None,
        'keeps_rate': bool(min(rates) >= 0.95 * RATE_HZ),
        'per_robot': per,
        'log_tail': text.splitlines()[-3:],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--robots', type=int, nargs='+', default=[1, 2, 4], metavar='K')
    ap.add_argument(
        '--seconds', type=float, default=30.0, help='wall seconds with every robot running'
    )
    ap.add_argument(
        '--startup', type=float, default=12.0, help='wall seconds allowed per robot to start'
    )
    ap.add_argument('--out', default='out/bench_fleet', help='run folders')
    ap.add_argument('--json', default=None, help='write the figures here')
    args = ap.parse_args(argv)
    rows = []
    for k in args.robots:
        row = run_fleet(k, args.seconds, Path(args.out) / f'k{k}', args.startup)
        rows.append(row)
        print(
            f'K={k:2d}  min cmd_vel {row["min_cmd_hz"]:5.2f} Hz (target {RATE_HZ:.2f})  '
            f'worst p99 latency {row["worst_latency_p99_ms"] or float("nan"):7.1f} ms  '
            f'CPU {row["cpu_s_per_robot"]:6.1f} s/robot = {row["cores_per_robot"]:.2f} '
            f'cores/robot ({row["cores_used"]:.2f} cores in all)  '
            f'{"keeps" if row["keeps_rate"] else "MISSES"} the rate '
            f'(window {row["window_s"]:.0f} s)',
            flush=True,
        )
        for ns, r in row['per_robot'].items():
            med = r['latency_ms_median']
            print(
                f'    {ns}: cmd_vel {r["cmd_hz"]:.2f} Hz, images {r["image_hz"]:.2f} Hz, '
                f'answered {r["answered"]:.3f}, latency median '
                f'{med if med is not None else float("nan"):.1f} ms p99 '
                f'{r["latency_ms_p99"] or float("nan"):.1f} ms'
            )
    result = {
        'machine': {'cpus': os.cpu_count(), 'python': platform.python_version()},
        'seconds': args.seconds,
        'fleets': rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())

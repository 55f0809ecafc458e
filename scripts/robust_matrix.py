#!/usr/bin/env python3
"""Regenerate the robustness matrix of docs/robust_mode.md: one evaluation per row.

Each row runs ``scripts/evaluate_controller.py`` (the deployed policy on the ROS-free loop) as a
subprocess with its flags, ``--n`` starts and ``--seed``, writes its JSON into ``--out`` and the
table between the markers of ``docs/robust_mode.md``. ``--render`` only rebuilds the table
from the JSON files already in ``--out``.

    nice -n 10 bash scripts/env.sh python scripts/robust_matrix.py --n 20 --seed 1
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / 'docs' / 'robust_mode.md'
BEGIN, END = '<!-- robust matrix begin -->', '<!-- robust matrix end -->'
ROWS = [
    ('nominal', []),
    ('hard', ['--starts', 'hard']),
    ('delay 1 step', ['--delay-steps', '1']),
    ('latency 30 ms', ['--latency', '0.03']),
    ('accel 1.0 2.0', ['--accel-limits', '1.0', '2.0']),
    ('accel 0.5 1.0', ['--accel-limits', '0.5', '1.0']),
    ('focal 0.95', ['--focal-scale', '0.95']),
    ('focal 1.05', ['--focal-scale', '1.05']),
    ('height 0.9', ['--height-scale', '0.9']),
    ('height 1.1', ['--height-scale', '1.1']),
    ('noise 1 px', ['--pixel-noise', '1.0']),
    (
        'combination',
        '--pixel-noise 1.0 --delay-steps 1 --height-scale 1.1 --focal-scale 0.95 '
        '--accel-limits 0.5 1.0'.split(),
    ),
    # a base and a camera that are not what the controller is told (it identifies the base)
    ('turn 0.85', ['--speed-scale', '1.0', '0.85']),
    ('turn 1.15', ['--speed-scale', '1.0', '1.15']),
    ('drive 0.85', ['--speed-scale', '0.85', '1.0']),
    ('delay told 0.5 x', ['--delay-steps', '1', '--delay-error', '0.5']),
    ('delay told 0.8 x', ['--delay-steps', '1', '--delay-error', '0.8']),
    ('delay told 1.2 x', ['--delay-steps', '1', '--delay-error', '1.2']),
    ('delay told 2 x', ['--delay-steps', '1', '--delay-error', '2.0']),
    ('frames missing 20 %', ['--drop-rate', '0.2']),
    ('5 frames missing', ['--drop-burst', '5']),
    ('period jitter 30 ms', ['--period-jitter', '0.03']),
    ('camera pitch 5 deg', ['--camera-pitch', '5']),
    ('principal point off', ['--principal-offset', '10', '-8']),
    (
        'uncalibrated combination',
        '--speed-scale 0.9 0.9 --camera-pitch 2 --delay-steps 1 --delay-error 0.8 '
        '--drop-rate 0.1 --pixel-noise 0.5'.split(),
    ),
]


def slug(name: str) -> str:
    return ''.join(c if c.isalnum() else '_' for c in name).strip('_')


def fmt(v, spec: str = '.2f') -> str:
    return '-' if v is None else format(v, spec)


def table(out: Path) -> str:
    lines = [
        '| case | flags | n | success | in view | runaways | final px (median / max) | '
        'final deg (median / max) | settle steps (median / max) | solve ms (median / p95) |',
        '|---|---|---|---|---|---|---|---|---|---|',
    ]
    for name, flags in ROWS:
        path = out / f'{slug(name)}.json'
        if not path.exists():
            lines.append(f'| {name} | `{" ".join(flags)}` | not run | | | | | | | |')
            continue
        d = json.loads(path.read_text())
        m = d['modes']['robust']
        st = m['settle_steps']
        lines.append(
            f'| {name} | `{" ".join(flags) or "-"}` | {m["n"]} (seed {d["seed"]}) | '
            f'{m["successes"]}/{m["n"]} | {100 * m["in_view_rate"]:.0f} % | {m["runaways"]} | '
            f'{fmt(m["final_error_px"]["median"])} / {fmt(m["final_error_px"]["max"])} | '
            f'{fmt(m["final_error_deg"]["median"], ".3f")} / '
            f'{fmt(m["final_error_deg"]["max"], ".3f")} | '
            f'{fmt(st["median"], ".0f")} / {fmt(st["max"], "d")} | '
            f'{m["solve_ms"]["median"]:.1f} / {m["solve_ms"]["p95"]:.1f} |'
        )
        for cat, c in (m.get('categories') or {}).items():
            lines.append(
                f'| &nbsp;&nbsp;{name}: {cat} | | {c["n"]} | {c["successes"]}/{c["n"]} | '
                f'{100 * c["in_view_rate"]:.0f} % | {c["runaways"]} | '
                f'{fmt(c["final_error_px"]["median"])} / {fmt(c["final_error_px"]["max"])} | '
                f'{fmt(c["final_error_deg"]["median"], ".3f")} / '
                f'{fmt(c["final_error_deg"]["max"], ".3f")} | '
                f'{fmt(c["settle_steps"]["median"], ".0f")} / '
                f'{fmt(c["settle_steps"]["max"], "d")} | '
                f'{c["solve_ms"]["median"]:.1f} / {c["solve_ms"]["p95"]:.1f} |'
            )
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--n', type=int, default=20)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--out', type=Path, default=REPO / 'docs' / 'robust_matrix')
    ap.add_argument('--rows', default='', help='comma list of row names to run (default: all)')
    ap.add_argument('--render', action='store_true', help='only rebuild the table')
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    wanted = {r.strip() for r in args.rows.split(',') if r.strip()}
    if not args.render:
        for name, flags in ROWS:
            if wanted and name not in wanted:
                continue
            cmd = [
                sys.executable,
                str(REPO / 'scripts' / 'evaluate_controller.py'),
                '--n',
                str(args.n),
                '--seed',
                str(args.seed),
                *flags,
                '--json',
                str(args.out / f'{slug(name)}.json'),
            ]
            print('$', ' '.join(cmd[1:]), flush=True)
            subprocess.run(cmd, check=True, stderr=subprocess.DEVNULL)
    text = DOC.read_text()
    block = f'{BEGIN}\n{table(args.out)}\n{END}'
    if BEGIN in text:
        head, _, rest = text.partition(BEGIN)
        _, _, tail = rest.partition(END)
        text = head + block + tail
    else:
        text += '\n' + block + '\n'
    DOC.write_text(text)
    print(f'wrote {DOC}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

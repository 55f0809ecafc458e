#!/usr/bin/env python3
"""Fault injection against the nodes as processes; writes docs/reliability.md and its JSON.

    bash scripts/env.sh nice -n 10 python scripts/fault_injection.py              # every case
    bash scripts/env.sh nice -n 10 python scripts/fault_injection.py --cases kill_sim_lockstep

Each case starts the nodes it needs (``python -m <pkg>.nodes.<node>``, their logs in
``--out``), plays the missing parts from this process (a probe node on system time: camera,
odometry, features, parameter changes) and measures on wall time: the time from the fault to
the first zero ``cmd_vel`` (or, for a killed controller, to the simulated base standing still),
whether control came back after the fault ended, and whether any command was NaN or outside
the hardware limits (1 m/s, 1 rad/s). The recorder cases SIGKILL ``scripts/record.py`` 10 s into
a run, recover the bag (``record.py --recover``) and count, against a reference subscription
of this process, the messages of each topic the bag lacks. tests/test_fault_injection.py runs
the same cases and asserts the promises; the figures here are one run on the machine at hand.
The cases live in ``ibvs_ilqg_ros.tools.fault_injection``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from ibvs_ilqg_ros.tools import fault_injection as fi

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--cases', nargs='+', choices=sorted(fi.CASES), default=list(fi.CASES))
    ap.add_argument('--out', default='out/fault_injection', help='logs, params and bags')
    ap.add_argument('--report', default=str(REPO / 'docs' / 'reliability.md'))
    args = ap.parse_args(argv)
    fi.SCRIPTS = REPO / 'scripts'
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = fi.run_cases(args.cases, out)
    command = 'bash scripts/env.sh nice -n 10 python scripts/fault_injection.py' + (
        '' if args.cases == list(fi.CASES) else ' --cases ' + ' '.join(args.cases)
    )
    report = Path(args.report)
    fi.write_report(rows, report, command)
    report.with_suffix('.json').write_text(json.dumps([asdict(r) for r in rows], indent=1) + '\n')
    print(f'{sum(r.ok for r in rows)} of {len(rows)} cases held; report {report}')
    return 0 if all(r.ok for r in rows) else 1


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""Fault injection against the nodes as processes; writes docs/reliability.md and its JSON.

    bash scripts/env.sh nice -n 10 python scripts/fault_injection.py              # every case
    bash scripts/env.sh nice -n 10 python scripts/fault_injection.py --cases kill_sim_node_lockstep

The cases (ibvs_ilqg_ros/tools/fault_injection.py) start the nodes they need as processes, play
the missing parts from this process and measure on wall time; tests/test_fault_injection.py
asserts the same cases. Run it on a domain of its own: ``ROS_DOMAIN_ID=<n>`` (env.sh picks one).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ibvs_ilqg_ros.tools import fault_injection as fi
from ibvs_ilqg_ros.tools.fault_injection import CASES, Row, run_cases

REPO = Path(__file__).resolve().parents[1]


def _fmt(v: Any) -> str:
    if v is None:
        return '-'
    if isinstance(v, bool):
        return 'yes' if v else 'no'
    if isinstance(v, float):
        return f'{v:.0f}'
    return str(v).replace('|', '/')


NOTES = """
How to read it:

- **Killed node** (`kill_<node>_<mode>`): SIGKILL of one process of the running loop (sim,
  perception, controller as separate processes; `lockstep`: the sim steps once per answer and
  the others run on its `/clock`). Time to safe: to the first zero `cmd_vel`; for the
  controller, to the first odometry with zero twist (the simulated base stopping on its
  `cmd_timeout`, 0.5 s, or in lock-step at its next step, after `lockstep_timeout`, 2 s, of
  wall time). The promise: zero within `feature_timeout` + 0.5 s (1 s; controller in
  lock-step: 2.5 s), and control again after a restart of the node (recovery: from the
  restart to the first non-zero command, including the new process's start-up; for the
  controller, to the first odometry with a non-zero twist). Lock-step runs at `speed` 1.
- **Impossible input** (`impossible_*`): a controller process fed at 10 Hz with the paper's
  camera, odometry and the feature of the paper's start; the input is corrupted for 1.5 s,
  then good again. The promise: zero within 0.5 s and no moving command while it lasts, an
  ERROR `holding: refused <input>` on `/diagnostics`, a warning naming the input (quoted),
  control again once the input is good (recovery from the first good message).
- **Unsafe parameters** (`param_*`): `ros2 param set`-like SetParameters calls on the running
  controller; the promise: refused, with the reason quoted.
- **Killed recorder** (`kill_recorder_<mode>_<storage>`): `scripts/record.py` SIGKILLed 10 s
  into a run, then `scripts/record.py --recover BAG`; a reference subscription in the probe
  counts what was published. A kill loses a suffix of what the recorder had received ("crash");
  a missing message with a later message of its topic in the bag was never delivered to the
  recorder ("never delivered": a reliable keep-last publisher, camera_info with depth 1,
  replaced it before the slower recorder took it; a clean stop loses it too). The promise:
  both readers (rosbags; for MCAP also the `mcap` / `mcap-ros2-support` reader) open the
  recovered bag with its metadata.yaml, and no crash loss older than 1 s.
- **Large images** (`images_<w>x<h>_<reliability>_<mode>`): the sim's images at that size into
  perception (lock-step: the closed loop with the controller). Messages lost: frames the sim
  published that perception never received (its `frames` count). The promise: >= 90 % arrive;
  in real time, where this machine cannot carry them, the status says frames are dropped, with
  the rate received (the last such status is quoted). The lock-step cases run the controller
  with `feature_timeout` and `odom_timeout` 3 s and the sim with `lockstep_timeout` 5 s: a step
  of 4000 x 4000 images takes longer than the default 0.5 s of wall time on this machine, and
  the controller's wall-time timeouts (which make a stopped `/clock` a lost input) would
  answer it with a hold's zero, which steps the sim before perception took the frame. With
  large images in lock-step, set the timeouts above the pipeline's wall time per step.
- This table: one run of every case (00:47-00:56 UTC), except kill_recorder_lockstep_sqlite3
  and the two best_effort lock-step rows, re-run at 00:57: in the first run the recorder case's
  loop did not start within 90 s (the machine was loaded; no kill happened) and the best_effort
  rows were judged by the >= 90 % rule meant for the reliable subscription.
- Lock-step and late observers: an unpaced lock-step run of the paper's start is over (the
  robot parked at the goal, zero commands) about a second after its first step. Earlier
  versions of these cases started the sim at once, and under load a probe (or a restarted
  node's new publisher) matched after that second saw a parked robot: "the loop never ran",
  or "not recovered" after a restart. The cases now start the sim only once the probe sees the
  controller's `cmd_vel` publisher, run the lock-step kill cases at `speed` 1 (real time, so
  the kill falls mid-run), and witness a restarted controller's commands by the base's
  odometry (the sim's publisher, long matched).
"""


def write_report(rows: list[Row], md: Path, command: str) -> None:
    lines = [
        '# Reliability: faults injected, figures measured',
        '',
        'Generated by `scripts/fault_injection.py` (do not edit by hand); the same cases are',
        'asserted by tests/test_fault_injection.py (slow tier). Every node runs as its own',
        'process on this machine (2 shared cores, other jobs running); times are wall time from',
        'the fault to the first zero `cmd_vel` seen by a probe subscriber (killed controller: to',
        'the first odometry with zero twist, the simulated base stopping), recovery from the end',
        'of the fault (restart of the node, good input again) to the first non-zero command.',
        '"Bad commands" counts NaN commands or commands beyond the hardware limits (1 m/s,',
        '1 rad/s) over the whole case. The promises: msg_conventions.md (controller safety,',
        'impossible input, safe bounds; sim safety), scripts/record.py (crash-safe recording).',
        '',
        f'Command: `{command}`',
        '',
        '| case | fault | time to safe (ms) | recovered | recovery (ms) | messages lost | '
        'bad commands | what the node said | promise held |',
        '|---|---|---|---|---|---|---|---|---|',
    ]
    for r in rows:
        lines.append(
            '| '
            + ' | '.join(
                _fmt(v)
                for v in (
                    r.case,
                    r.fault,
                    r.time_to_safe_ms,
                    r.recovered,
                    r.recovery_ms,
                    r.messages_lost or '-',
                    r.bad_commands,
                    (r.reason[:160] + ('...' if len(r.reason) > 160 else '')) or '-',
                    r.ok,
                )
            )
            + ' |'
        )
    held = sum(r.ok for r in rows)
    lines += ['', f'{held} of {len(rows)} cases held their promise.', NOTES]
    md.write_text('\n'.join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--cases', nargs='+', choices=sorted(CASES), default=list(CASES))
    ap.add_argument('--out', default='out/fault_injection', help='logs, params and bags')
    ap.add_argument('--report', default=str(REPO / 'docs' / 'reliability.md'))
    ap.add_argument(
        '--from-json',
        metavar='JSON',
        help='write the report from the rows of an earlier run (no case is run)',
    )
    ap.add_argument('--command', help='the command to quote (with --from-json)')
    args = ap.parse_args(argv)
    if args.from_json:
        rows = [Row(**r) for r in json.loads(Path(args.from_json).read_text())]
        write_report(rows, Path(args.report), args.command or 'see the JSON')
        return 0
    fi.RECORD_SCRIPT = REPO / 'scripts' / 'record.py'
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run_cases(args.cases, out)
    command = 'bash scripts/env.sh nice -n 10 python scripts/fault_injection.py' + (
        '' if args.cases == list(CASES) else ' --cases ' + ' '.join(args.cases)
    )
    report = Path(args.report)
    write_report(rows, report, command)
    report.with_suffix('.json').write_text(json.dumps([asdict(r) for r in rows], indent=1) + '\n')
    print(f'{sum(r.ok for r in rows)} of {len(rows)} cases held; report {report}')
    return 0 if all(r.ok for r in rows) else 1


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""Evaluate the shipped system: the real nodes in lock-step, from the ROS-free evaluation's starts.

The same flags and JSON as ``scripts/evaluate_controller.py`` (``tools/evaluation.py``); each start
runs sim_node, perception_node and controller_node in this process (``tools/lockstep_run.py``),
simulated time, one step per answered image. The effects are set on the simulator
(``cmd_delay``, ``a_max``, ``alpha_max``, ``camera_info_focal_scale``; the true camera height
stays, the controller is told ``h`` times ``--height-scale``) and the controller is configured as
a user would (``actuation_delay``, ``a_max``, ``alpha_max``, the target in pixels). Success,
in view, runaways and final errors come from the simulator's ground truth. A run stops when it
has settled (as the ROS-free loop), at the time limit, or once the feature has left the image
(it can no longer succeed; its final error is then the one at that step). ``--latency`` and
``--pixel-noise`` have no lock-step equivalent here (the pipeline's latency is its own; image
noise is grey-level noise, not a pixel offset) and are refused.

    nice -n 10 bash scripts/env.sh python scripts/evaluate_pipeline.py --n 20 --seed 1 \\
        --delay-steps 1 --accel-limits 1.0 2.0 --json /tmp/pipeline.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.visibility import ImageBounds, in_view, pixel_distance
from ibvs_ilqg_ros.tools import evaluation as ev
from ibvs_ilqg_ros.tools.lockstep_run import run_lockstep, settle_watch

T = 0.15
SETTLE_STEPS = 10


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ev.add_arguments(ap)
    ap.add_argument('--modes', default='robust', help='comma list: robust, paper')
    args = ap.parse_args(argv)
    effects = ev.effects_from(args)
    if effects.latency_s or effects.pixel_noise_px:
        ap.error('--latency and --pixel-noise have no lock-step equivalent (see the docstring)')
    sets = ev.parse_sets(args.set)
    bounds = ImageBounds()
    target = np.asarray(cl.PAPER_TARGET)
    starts, cats = ev.starts_from(args, bounds)
    max_steps = int(round(args.time_limit / T))
    out: dict = {
        'command': 'scripts/evaluate_pipeline.py ' + ' '.join(argv or sys.argv[1:]),
        'loop': 'ros lock-step',
        'starts': args.starts if not args.paper_start else 'paper',
        'seed': args.seed,
        'n': len(starts),
        'effects': effects.label(),
        'set': args.set,
        'start_states': starts.tolist(),
        'categories': cats,
        'modes': {},
    }
    settled = settle_watch(target, bounds.fx, bounds.fy, 1.0, 0.3, SETTLE_STEPS)

    def done(states: list[np.ndarray]) -> bool:
        return bool(states) and (not in_view(states[-1], bounds) or settled(states))

    for mode in [m.strip() for m in args.modes.split(',') if m.strip()]:
        controller = ev.controller_values(mode, effects, sets, bounds, 1.0)
        controller['sync_timeout'] = 1.0  # a loaded machine must not change the odometry used
        runs = []
        t0 = time.perf_counter()
        for i, (s, cat) in enumerate(zip(starts, cats, strict=True)):
            sim = {
                'mode': 'lockstep',
                'lockstep_timeout': 5.0,
                # the sim's command watchdog also runs on wall time: with a solve slower than
                # it on a loaded machine the robot would stop for a step the ROS-free loop
                # does not have (lock-step must not depend on the machine's speed)
                'cmd_timeout': 30.0,
                'initial_state': [float(v) for v in s],
                'cmd_delay': effects.delay_steps * T,
                'a_max': effects.a_max,
                'alpha_max': effects.alpha_max,
                'camera_info_focal_scale': effects.focal_scale,
                'seed': args.seed * 1000 + i,
            }
            r = run_lockstep({'sim_node': sim, 'controller_node': controller}, done, max_steps + 1)
            states = np.array(r.states) if r.states else np.array([s])
            views = [in_view(x, bounds) for x in states]
            err_px = [pixel_distance(x, target, bounds) for x in states]
            err_deg = [abs(math.degrees(conventions.wrap_angle(x[2] - target[2]))) for x in states]
            ok = settled(list(states)) and all(views)
            depth = 1.0 / states[:, 1]
            start_depth = 1.0 / s[1]
            settle = len(states) - SETTLE_STEPS if ok else None
            runs.append(
                {
                    'category': cat,
                    'success': bool(ok),
                    'in_view': bool(all(views)),
                    'runaway': bool(depth.max() > max(2 * start_depth, start_depth + 5.0)),
                    'final_error_px': float(err_px[-1]),
                    'final_error_deg': float(err_deg[-1]),
                    'settle_steps': settle,
                    'solve_ms': r.solve_ms,
                    'steps': len(states),
                    'lockstep_timeouts': r.timeouts,
                    'first_command': list(r.commands[0]) if r.commands else None,
                }
            )
            done_ok = sum(x['success'] for x in runs)
            print(
                f'[{mode}] {i + 1}/{len(starts)} {cat:8s} {"ok  " if ok else "FAIL"} '
                f'end {err_px[-1]:8.3f} px {err_deg[-1]:7.3f} deg steps {len(states):4d} '
                f'in view {all(views)!s:5} timeouts {r.timeouts}  so far {done_ok}/{i + 1}  '
                f'{time.perf_counter() - t0:6.1f} s',
                file=sys.stderr,
                flush=True,
            )
        summary = ev.report(runs)
        summary['wall_s'] = time.perf_counter() - t0
        for r in runs:
            r.pop('solve_ms', None)
        summary['runs'] = runs
        out['modes'][mode] = summary
        ev.print_summary(mode, summary)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

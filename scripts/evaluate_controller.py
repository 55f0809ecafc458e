#!/usr/bin/env python3
"""Evaluate the deployed control policy on the ROS-free loop, from seeded starts and effects.

Each start runs ``ibvs_ilqg_ros.core.closed_loop.run``: the exact unicycle observed through the
camera, with the effects of a real base and camera (``--delay-steps``, ``--latency``,
``--accel-limits``: the plant has them and the controller is configured with them, as a user
configures their base; ``--focal-scale``, ``--height-scale``: the controller's camera differs and
it does not know; ``--pixel-noise``; ``--speed-scale``, ``--delay-error``, ``--drop-rate``,
``--drop-burst``, ``--period-jitter``, ``--camera-pitch``, ``--principal-offset``: a base and
camera that differ from what the controller is told). The controller is
``core.policy.ControlPolicy`` built from controller_node's parameters
(``tools.evaluation.deployed_policy``), the target in pixels.
Success: below 1 px and 0.3 deg for 10 consecutive steps within the time limit, with the
feature inside the image at every step. A runaway: the feature's depth ever exceeded the
larger of twice its start and its start plus 5 m.

    nice -n 10 bash scripts/env.sh python scripts/evaluate_controller.py --starts hard --n 20 \\
        --delay-steps 1 --accel-limits 1.0 2.0 --json /tmp/eval.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.controller_params import DEFAULTS
from ibvs_ilqg_ros.core.visibility import ImageBounds
from ibvs_ilqg_ros.tools import evaluation as ev


def make_policy(mode: str, effects: ev.Effects, sets: dict, bounds: ImageBounds, h: float):
    """The policy of a mode: robust / paper (controller_node with that mode), ibvs (the
    classic law inside the same policy)."""
    K = ev.controller_camera(effects, bounds)
    if mode == 'ibvs':
        from ibvs_ilqg_ros.core.classic_ibvs import ClassicIbvs, ClassicIbvsConfig
        from ibvs_ilqg_ros.core.policy import ControlPolicy

        base = ev.deployed_policy(ev.controller_values('robust', effects, sets, bounds, h), K)
        c = base.config
        law = ClassicIbvs(ClassicIbvsConfig(h=c.h, target=c.target))
        return ControlPolicy(c, base.settings, law)
    return ev.deployed_policy(ev.controller_values(mode, effects, sets, bounds, h), K)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ev.add_arguments(ap)
    ap.add_argument('--modes', default='robust', help='comma list: robust, paper, ibvs')
    args = ap.parse_args(argv)
    effects = ev.effects_from(args)
    sets = ev.parse_sets(args.set)
    bounds = ImageBounds()
    starts, cats = ev.starts_from(args, bounds)
    loop = cl.LoopConfig(
        time_limit_s=args.time_limit,
        pixel_noise_px=effects.pixel_noise_px,
        delay_steps=effects.delay_steps,
        latency_s=effects.latency_s,
        a_max=effects.a_max,
        alpha_max=effects.alpha_max,
        T=float(sets.get('T', DEFAULTS['T'])),
        frame_late=float(sets.get('frame_late', DEFAULTS['frame_late'])),
        **effects.loop_effects(),
    )
    out: dict = {
        'command': 'scripts/evaluate_controller.py ' + ' '.join(argv or sys.argv[1:]),
        'loop': 'ros-free',
        'starts': args.starts if not args.paper_start else 'paper',
        'seed': args.seed,
        'n': len(starts),
        'effects': effects.label(),
        'set': args.set,
        'start_states': starts.tolist(),
        'categories': cats,
        'modes': {},
    }
    for mode in [m.strip() for m in args.modes.split(',') if m.strip()]:
        policy = make_policy(mode, effects, sets, bounds, loop.h)
        runs = []
        t0 = time.perf_counter()
        for i, (s, cat) in enumerate(zip(starts, cats, strict=True)):
            r = cl.run(policy, s, replace(loop, seed=args.seed * 1000 + i))
            runs.append(ev.run_record(r, cat))
            ok = sum(x['success'] for x in runs)
            print(
                f'[{mode}] {i + 1}/{len(starts)} {cat:8s} {"ok  " if r.success else "FAIL"} '
                f'end {r.final_error_px:8.3f} px {r.final_error_deg:7.3f} deg '
                f'steps {len(r.records):4d} in view {r.in_view_all!s:5} runaway {r.runaway!s:5} '
                f'max depth {r.max_depth:6.1f} m  so far {ok}/{i + 1}  '
                f'{time.perf_counter() - t0:6.1f} s',
                file=sys.stderr,
                flush=True,
            )
        summary = ev.report(runs)
        summary['wall_s'] = time.perf_counter() - t0
        summary['runs'] = runs if len(runs) <= 100 else None
        out['modes'][mode] = summary
        ev.print_summary(mode, summary)
    if args.json:
        for m in out['modes'].values():  # the per-run solve times stay out of the file
            for r in m.get('runs') or []:
                r.pop('solve_ms', None)
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())

#!/usr/bin/env python3
"""Evaluate the shipped system: the real nodes in lock-step, from the ROS-free evaluation's starts.

The same flags and JSON as ``scripts/evaluate_controller.py`` (``tools/evaluation.py``); each start
runs sim_node, perception_node and controller_node in this process (``tools/lockstep_run.py``),
simulated time, one step per answered image. The effects are set on the simulator
(``cmd_delay``, ``a_max``, ``alpha_max``, ``camera_info_focal_scale``; the true camera height
stays, the controller is told ``h`` times ``--height-scale``) and the controller is configured as
a user would (``actuation_delay``, ``a_max``, ``alpha_max``, the target in pixels). Effects the
controller is not told of are the simulator's too: ``--speed-scale V W`` (``linear_gain``,
``angular_gain``), ``--delay-error S`` (the controller's ``actuation_delay`` is S x the
simulator's ``cmd_delay``; needs ``--delay-steps``), ``--drop-rate P`` (``frame_drop_rate``),
``--drop-burst K`` (``frame_drop_burst``, from a step drawn in 5..60 as the ROS-free loop
draws it), ``--principal-offset DX DY`` (the images' principal point is (DX, DY) px off the
CameraInfo's), ``--period-jitter A`` (``period_jitter``), ``--camera-pitch DEG``
(``camera_pitch``). Success, in view, runaways and final errors come from the simulator's
ground truth, in the true (pitched, offset) camera's pixels. A run stops when it has settled
(as the ROS-free loop), at the time limit, once the feature has left the image (it can no
longer succeed; its final error is then the one at that step), or when the pipeline has stopped
answering (``STALL_TIMEOUTS`` lock-step timeouts: ``stalled``, a failure). ``--latency`` and
``--pixel-noise`` have no lock-step equivalent here (the pipeline's latency is its own; image
noise is grey-level noise, not a pixel offset) and are refused.

    nice -n 10 bash scripts/env.sh python scripts/evaluate_pipeline.py --n 20 --seed 1 \\
        --delay-steps 1 --accel-limits 1.0 2.0 --json /tmp/pipeline.json

The camera and the scene are sim_node's and perception_node's parameters: ``--node-set
sim_node.scene=cluttered`` (repeatable, ``NODE.PARAM=VALUE``, the value read as YAML), e.g. a
lens (``sim_node.distortion_coeffs=[-0.3,0.1,0.001,-0.001,-0.02]``) or the marker
(``sim_node.feature_type=aruco`` with ``perception_node.feature_type=aruco``).
``--initial-pixel`` gives perception_node the feature's raw pixel at each start (how a user
resolves a first frame with look-alikes of the disc). ``--max-start-depth M`` keeps, of the
same draw of starts, the first ``--n`` whose feature is at most M m ahead (a marker flat on
the floor is decoded only so far); ``--max-view-angle DEG`` the first whose line of sight to
the feature (heading ``theta + atan(x)``) is within DEG of an upright marker's normal
(sim_node's ``marker_heading``): seen more edge-on it is not decoded. A run whose first
frame is never answered (the feature is never found) is stopped after ``STALL_TIMEOUTS``
repeats of it beyond the start-up's and failed as stalled.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from ibvs_ilqg_ros.common import conventions, frame_loss, paper_scenario
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core.visibility import ImageBounds, pixels
from ibvs_ilqg_ros.node_support.ros_params import load_defaults
from ibvs_ilqg_ros.tools import evaluation as ev
from ibvs_ilqg_ros.tools.lockstep_run import START_GRACE, run_lockstep
from ibvs_sim_ros.core.simulator import pitched

T = 0.15
SETTLE_STEPS = 10
SUCCESS_PX, SUCCESS_DEG = 1.0, 0.3
# Lock-step timeouts that end a run: the pipeline stopped answering (perception lost a feature
# at the image border that the ground truth still has inside; the controller holds). Without
# it such a run would step every lockstep_timeout to the time limit.
STALL_TIMEOUTS = 3


def burst_start_s(seed: int, time_limit: float) -> float:
    """Simulated time of the first frame of a burst: the step the ROS-free loop draws for the
    same start seed (after its per-frame draws), so both lose the same frames in a row."""
    return frame_loss.burst_first_step(seed, int(round(time_limit / T))) * T


def sim_effects(effects: ev.Effects, bounds: ImageBounds, seed: int, time_limit: float) -> dict:
    """sim_node's parameters for the effects the controller is not told of."""
    dx, dy = effects.principal_offset_px
    out = {
        'linear_gain': effects.linear_gain,
        'angular_gain': effects.angular_gain,
        'frame_drop_rate': effects.drop_rate,
        'frame_drop_burst': effects.drop_burst,
        # the images' principal point is (dx, dy) off; CameraInfo reports the nominal one
        'cx': bounds.cx + dx,
        'cy': bounds.cy + dy,
        'camera_info_principal_offset': [-dx, -dy],
        'camera_pitch': effects.camera_pitch_deg,
        'period_jitter': effects.period_jitter_s,
    }
    if effects.drop_burst:
        out['frame_drop_burst_start'] = burst_start_s(seed, time_limit)
    return out


def start_pixel(sim_sets: dict, state: np.ndarray) -> list[float]:
    """The raw image pixel of the feature at a paper start, through sim_node's camera."""
    cfg = {**load_defaults('ibvs_sim_ros', 'sim.yaml', 'sim_node'), **sim_sets}
    cam = PinholeCamera(
        cfg['fx'],
        cfg['fy'],
        cfg['cx'],
        cfg['cy'],
        cfg['width'],
        cfg['height'],
        cfg['distortion_model'],
        tuple(cfg['distortion_coeffs']),
    )
    u, v = cam.project_rays(state[0], state[1])
    return [float(u), float(v)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ev.add_arguments(ap)
    ap.add_argument('--modes', default='robust', help='comma list: robust, paper')
    ap.add_argument(
        '--node-set',
        action='append',
        default=[],
        metavar='NODE.PARAM=VALUE',
        help='a sim_node or perception_node parameter (repeatable)',
    )
    ap.add_argument(
        '--initial-pixel',
        action='store_true',
        help="perception_node.initial_pixel = the feature's raw pixel at each start",
    )
    ap.add_argument(
        '--max-start-depth',
        type=float,
        default=None,
        metavar='M',
        help='only the starts whose feature is at most M m ahead (h = 1 m: y >= 1 / M), '
        'e.g. within the distance a marker is decoded from',
    )
    ap.add_argument(
        '--max-view-angle',
        type=float,
        default=None,
        metavar='DEG',
        help='only the starts whose line of sight to the feature is within DEG of an upright '
        "marker's normal (sim_node marker_heading)",
    )
    args = ap.parse_args(argv)
    node_sets: dict[str, dict] = {'sim_node': {}, 'perception_node': {}}
    for item in args.node_set:
        name, _, rest = item.partition('.')
        if name not in node_sets or '=' not in rest:
            ap.error(f'--node-set {item!r}: NODE.PARAM=VALUE with NODE sim_node or perception_node')
        node_sets[name].update(ev.parse_sets([rest]))
    effects = ev.effects_from(args)
    if effects.latency_s or effects.pixel_noise_px:
        ap.error('--latency and --pixel-noise have no lock-step equivalent (see the docstring)')
    if effects.delay_error != 1.0 and not effects.delay_steps:
        ap.error('--delay-error scales the delay of --delay-steps: give --delay-steps too')
    sets = ev.parse_sets(args.set)
    bounds = ImageBounds()
    # the true camera: the principal point the images have (the controller is told bounds')
    dx, dy = effects.principal_offset_px
    seen = ImageBounds(cx=bounds.cx + dx, cy=bounds.cy + dy)
    target = np.asarray(cl.PAPER_TARGET)
    target_px = pixels(target, bounds)
    starts, cats = ev.starts_from(args, bounds)
    filters = args.max_start_depth is not None or args.max_view_angle is not None
    if filters and not args.paper_start:
        # the same draw, only the starts within reach of the feature (h / y <= the depth) and
        # seen within the angle of the upright marker's normal
        pool, pool_cats = ev.starts_from(
            argparse.Namespace(**{**vars(args), 'n': 50 * args.n}), bounds
        )
        facing = float(
            node_sets['sim_node'].get(
                'marker_heading',
                load_defaults('ibvs_sim_ros', 'sim.yaml', 'sim_node')['marker_heading'],
            )
        )

        def kept(s: np.ndarray) -> bool:
            depth = paper_scenario.HEIGHT / s[1]  # the starts' camera height (zc = h / y)
            if args.max_start_depth is not None and not depth <= args.max_start_depth:
                return False
            sight = s[2] + math.atan(s[0]) - facing
            angle = abs(math.degrees(conventions.wrap_angle(sight)))
            return args.max_view_angle is None or angle <= args.max_view_angle

        near = [i for i, s in enumerate(pool) if kept(s)][: args.n]
        starts, cats = pool[near], [pool_cats[i] for i in near]
    max_steps = int(round(args.time_limit / T))
    out: dict = {
        'max_start_depth': args.max_start_depth,
        'max_view_angle': args.max_view_angle,
        'command': 'scripts/evaluate_pipeline.py ' + ' '.join(argv or sys.argv[1:]),
        'loop': 'ros lock-step',
        'starts': args.starts if not args.paper_start else 'paper',
        'seed': args.seed,
        'n': len(starts),
        'effects': effects.label(),
        'set': args.set,
        'node_set': args.node_set,
        'initial_pixel': args.initial_pixel,
        'start_states': starts.tolist(),
        'categories': cats,
        'modes': {},
    }

    def seen_pixel(x: np.ndarray) -> np.ndarray | None:
        """The true camera's pixel of the feature of level state ``x`` (pitched, offset);
        None when it is behind that camera."""
        if not x[1] > 0.0:
            return None
        xc, yc, zc = pitched(np.array([[x[0], x[1], 1.0]]), effects.camera_pitch_deg)[0]
        return pixels(np.array([xc / zc, yc / zc, 0.0]), seen) if zc > 1e-9 else None

    def visible(x: np.ndarray) -> bool:
        p = seen_pixel(x)
        return p is not None and 0.0 <= p[0] <= seen.width and 0.0 <= p[1] <= seen.height

    def error_px(x: np.ndarray) -> float:
        p = seen_pixel(x)
        return math.inf if p is None else float(np.linalg.norm(p - target_px))

    def error_deg(x: np.ndarray) -> float:
        return abs(math.degrees(conventions.wrap_angle(x[2] - target[2])))

    def settled(states: list[np.ndarray]) -> bool:
        last = states[-SETTLE_STEPS:]
        return len(last) == SETTLE_STEPS and all(
            error_px(x) < SUCCESS_PX and error_deg(x) < SUCCESS_DEG for x in last
        )

    def done(states: list[np.ndarray]) -> bool:
        return bool(states) and (not visible(states[-1]) or settled(states))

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
                **node_sets['sim_node'],
            }
            unknown = sim_effects(effects, bounds, args.seed * 1000 + i, args.time_limit)
            sim.update(unknown)
            perception = dict(node_sets['perception_node'])
            if args.initial_pixel:
                perception['initial_pixel'] = start_pixel(sim, s)
            r = run_lockstep(
                {'sim_node': sim, 'controller_node': controller, 'perception_node': perception},
                done,
                max_steps + 1,
                max_timeouts=STALL_TIMEOUTS,
            )
            states = np.array(r.states) if r.states else np.array([s])
            views = [visible(x) for x in states]
            err_px = [error_px(x) for x in states]
            err_deg = [error_deg(x) for x in states]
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
                    'stalled': r.timeouts >= STALL_TIMEOUTS
                    or r.start_repeats >= STALL_TIMEOUTS + START_GRACE,
                    'start_repeats': r.start_repeats,
                    'dropped_frames': r.dropped_frames,
                    'first_command': list(r.commands[0]) if r.commands else None,
                    'simulator': unknown,  # sim_node's values of the effects not told
                }
            )
            done_ok = sum(x['success'] for x in runs)
            print(
                f'[{mode}] {i + 1}/{len(starts)} {cat:8s} {"ok  " if ok else "FAIL"} '
                f'end {err_px[-1]:8.3f} px {err_deg[-1]:7.3f} deg steps {len(states):4d} '
                f'in view {all(views)!s:5} timeouts {r.timeouts} dropped {r.dropped_frames}  '
                f'so far {done_ok}/{i + 1}  '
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

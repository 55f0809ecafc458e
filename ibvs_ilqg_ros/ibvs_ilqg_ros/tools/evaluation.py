"""The evaluation of the deployed controller: starts, effects, the controller's parameters, figures.

Shared by ``scripts/evaluate_controller.py`` (the ROS-free loop, ``core.closed_loop``) and
``scripts/evaluate_pipeline.py`` (the real nodes in lock-step), so both run the same starts with
the same effects and report the same JSON. The controller is configured as the node is
(``core/controller_params.py`` ``deployed_policy``: the node's defaults and checks, no rclpy),
with the effects
a user would declare for their base (``actuation_delay``, ``a_max``, ``alpha_max``) and the
target given in pixels. Effects the controller cannot know (focal length and camera height
errors) change only what it is told about the camera.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.core import closed_loop as cl
from ibvs_ilqg_ros.core import controller_params
from ibvs_ilqg_ros.core.visibility import ImageBounds, in_view, pixels
from ibvs_ilqg_ros.tools.start_states import random_starts

HARD_CATEGORIES = ('far', 'border', 'heading', 'combined')


@dataclass(frozen=True)
class Effects:
    """What differs from the nominal simulation (``--delay-steps`` etc.)."""

    delay_steps: int = 0
    latency_s: float = 0.0
    a_max: float = 0.0
    alpha_max: float = 0.0
    focal_scale: float = 1.0  # controller's focal length / the camera's
    height_scale: float = 1.0  # controller's camera height / the true one
    pixel_noise_px: float = 0.0
    # what the controller is not told (its starting guesses stay the defaults)
    linear_gain: float = 1.0  # the base executes linear_gain x the commanded v
    angular_gain: float = 1.0  # ... and angular_gain x the commanded w
    delay_error: float = 1.0  # the controller's actuation_delay / the plant's delay
    drop_rate: float = 0.0  # probability that a frame is missing
    drop_burst: int = 0  # K consecutive frames missing once
    period_jitter_s: float = 0.0  # each period T + uniform(-A, A) s
    camera_pitch_deg: float = 0.0  # the camera pitched down (deg)
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # true - told principal point (px)

    def loop_effects(self) -> dict[str, Any]:
        """The ``closed_loop.LoopConfig`` fields of the effects the controller is not told."""
        return dict(
            linear_gain=self.linear_gain,
            angular_gain=self.angular_gain,
            drop_rate=self.drop_rate,
            drop_burst=self.drop_burst,
            period_jitter_s=self.period_jitter_s,
            camera_pitch_deg=self.camera_pitch_deg,
            principal_offset_px=tuple(self.principal_offset_px),
        )

    def label(self) -> str:
        parts = []
        if self.delay_steps:
            parts.append(f'--delay-steps {self.delay_steps}')
        if self.latency_s:
            parts.append(f'--latency {self.latency_s:g}')
        if self.a_max or self.alpha_max:
            parts.append(f'--accel-limits {self.a_max:g} {self.alpha_max:g}')
        if self.focal_scale != 1.0:
            parts.append(f'--focal-scale {self.focal_scale:g}')
        if self.height_scale != 1.0:
            parts.append(f'--height-scale {self.height_scale:g}')
        if self.pixel_noise_px:
            parts.append(f'--pixel-noise {self.pixel_noise_px:g}')
        if (self.linear_gain, self.angular_gain) != (1.0, 1.0):
            parts.append(f'--speed-scale {self.linear_gain:g} {self.angular_gain:g}')
        if self.delay_error != 1.0:
            parts.append(f'--delay-error {self.delay_error:g}')
        if self.drop_rate:
            parts.append(f'--drop-rate {self.drop_rate:g}')
        if self.drop_burst:
            parts.append(f'--drop-burst {self.drop_burst}')
        if self.period_jitter_s:
            parts.append(f'--period-jitter {self.period_jitter_s:g}')
        if self.camera_pitch_deg:
            parts.append(f'--camera-pitch {self.camera_pitch_deg:g}')
        if tuple(self.principal_offset_px) != (0.0, 0.0):
            dx, dy = self.principal_offset_px
            parts.append(f'--principal-offset {dx:g} {dy:g}')
        return ' '.join(parts) or 'none'


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """The flags both evaluation scripts take."""
    ap.add_argument('--starts', choices=('nominal', 'hard'), default='nominal')
    ap.add_argument('--n', type=int, default=50, help='number of starts')
    ap.add_argument('--seed', type=int, default=0, help='seed of the starts and of the noise')
    ap.add_argument('--paper-start', action='store_true', help="only the paper's start")
    ap.add_argument('--delay-steps', type=int, default=0, help='commands act K periods late')
    ap.add_argument('--latency', type=float, default=0.0, help='s from image to command')
    ap.add_argument(
        '--accel-limits', type=float, nargs=2, default=(0.0, 0.0), metavar=('A', 'ALPHA')
    )
    ap.add_argument('--focal-scale', type=float, default=1.0, help="controller's fx / true fx")
    ap.add_argument('--height-scale', type=float, default=1.0, help="controller's h / true h")
    ap.add_argument('--pixel-noise', type=float, default=0.0, help='sigma (px)')
    ap.add_argument(
        '--speed-scale',
        type=float,
        nargs=2,
        default=(1.0, 1.0),
        metavar=('V', 'W'),
        help='the base executes V x the commanded linear and W x the angular speed',
    )
    ap.add_argument(
        '--delay-error',
        type=float,
        default=1.0,
        metavar='S',
        help="the controller's actuation_delay is S x the plant's (with --delay-steps)",
    )
    ap.add_argument('--drop-rate', type=float, default=0.0, help='share of frames missing')
    ap.add_argument(
        '--drop-burst', type=int, default=0, metavar='K', help='K frames in a row missing once'
    )
    ap.add_argument(
        '--period-jitter', type=float, default=0.0, metavar='A', help='period T +- A s (uniform)'
    )
    ap.add_argument('--camera-pitch', type=float, default=0.0, help='camera pitched down (deg)')
    ap.add_argument(
        '--principal-offset',
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=('DX', 'DY'),
        help="the camera's principal point is (DX, DY) px off the one the controller is told",
    )
    ap.add_argument('--time-limit', type=float, default=60.0, help='seconds per run')
    ap.add_argument(
        '--set',
        action='append',
        default=[],
        metavar='PARAM=VALUE',
        help='a controller_node parameter (repeatable), e.g. --set N=30',
    )
    ap.add_argument('--json', default=None, help='write the figures here')


def effects_from(args: argparse.Namespace) -> Effects:
    return Effects(
        args.delay_steps,
        args.latency,
        float(args.accel_limits[0]),
        float(args.accel_limits[1]),
        args.focal_scale,
        args.height_scale,
        args.pixel_noise,
        float(args.speed_scale[0]),
        float(args.speed_scale[1]),
        args.delay_error,
        args.drop_rate,
        args.drop_burst,
        args.period_jitter,
        args.camera_pitch,
        (float(args.principal_offset[0]), float(args.principal_offset[1])),
    )


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``PARAM=VALUE`` pairs, values read as YAML (numbers that YAML 1.1 misses as floats)."""
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition('=')
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        out[key.strip()] = parsed
    return out


def _hard_start(category: str, rng: np.random.Generator, b: ImageBounds, theta_t: float):
    """One start of a hard category (paper state), or None to draw again."""
    far = category in ('far', 'combined')
    border = category in ('border', 'combined')
    turned = category in ('heading', 'combined')
    y = 1.0 / rng.uniform(12.5, 25.0) if far else rng.uniform(0.08, 0.4)
    if border:
        d = rng.uniform(20.0, 40.0)  # px from the image border
        side = rng.choice(('left', 'right', 'top')) if not far else rng.choice(('left', 'right'))
        if side == 'top':  # y from the pixel row (the paper's image: the horizon at cy)
            y = (d - b.cy) / b.fy
            px = rng.uniform(b.margin, b.width - b.margin)
        else:
            px = d if side == 'left' else b.width - d
        x = (px - b.cx) / b.fx
    else:
        x = rng.uniform(-0.5, 0.5)
    if turned:
        err = rng.uniform(math.pi / 2, math.pi) * rng.choice((-1.0, 1.0))
        theta = theta_t + err
    else:
        theta = rng.uniform(-math.pi / 3, math.pi / 3)
    s = np.array([x, y, conventions.wrap_angle(theta)])
    margin = 0.0 if border else b.margin
    return s if y > 0.0 and in_view(s, b, margin) else None


def hard_starts(n: int, seed: int, bounds: ImageBounds, theta_target: float):
    """``n`` hard starts, categories in a fixed cycle (far 12.5-25 m; feature 20-40 px from the
    border; heading error 90-180 deg; all three combined); returns (starts, categories)."""
    rng = np.random.default_rng(seed)
    starts, cats = [], []
    for i in range(n):
        cat = HARD_CATEGORIES[i % len(HARD_CATEGORIES)]
        s = None
        while s is None:
            s = _hard_start(cat, rng, bounds, theta_target)
        starts.append(s)
        cats.append(cat)
    return np.array(starts), cats


def starts_from(args: argparse.Namespace, bounds: ImageBounds) -> tuple[np.ndarray, list[str]]:
    if args.paper_start:
        return np.array([cl.PAPER_START]), ['paper']
    if args.starts == 'hard':
        return hard_starts(args.n, args.seed, bounds, cl.PAPER_TARGET[2])
    return random_starts(args.n, args.seed, bounds), ['nominal'] * args.n


def controller_values(
    mode: str, effects: Effects, sets: dict[str, Any], bounds: ImageBounds, h: float
) -> dict[str, Any]:
    """The controller_node parameters a user would set: the effects of the base they know,
    the target in pixels (the true camera's pixel of the paper's target), ``--set`` on top."""
    target_px = pixels(np.asarray(cl.PAPER_TARGET), bounds)
    values: dict[str, Any] = {
        'mode': mode,
        'target_type': 'pixel',
        'target_px': float(target_px[0]),
        'target_py': float(target_px[1]),
        'target_theta': float(cl.PAPER_TARGET[2]),
        'h': h * effects.height_scale,
    }
    if effects.delay_steps:
        values['actuation_delay'] = (
            effects.delay_error * effects.delay_steps * float(sets.get('T', 0.15))
        )
    if effects.a_max or effects.alpha_max:
        values['a_max'], values['alpha_max'] = effects.a_max, effects.alpha_max
    values.update(sets)
    return values


def controller_camera(effects: Effects, bounds: ImageBounds) -> np.ndarray:
    """The K the controller is told (CameraInfo): focal lengths times ``focal_scale``."""
    return conventions.camera_matrix(
        bounds.fx * effects.focal_scale, bounds.fy * effects.focal_scale, bounds.cx, bounds.cy
    )


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The JSON figures of one mode from per-run dicts (keys of :func:`run_record`)."""
    n = len(results)
    if n == 0:
        return {'n': 0}
    fpx = np.array([r['final_error_px'] for r in results])
    fdeg = np.array([r['final_error_deg'] for r in results])
    solve = np.concatenate([np.asarray(r['solve_ms'], dtype=float) for r in results])
    settle = [r['settle_steps'] for r in results if r['settle_steps'] is not None]
    return {
        'n': n,
        'successes': int(sum(r['success'] for r in results)),
        'success_rate': float(np.mean([r['success'] for r in results])),
        'in_view_rate': float(np.mean([r['in_view'] for r in results])),
        'runaways': int(sum(r['runaway'] for r in results)),
        'diverged_stops': int(sum(r.get('diverged', False) for r in results)),
        'final_error_px': {'median': float(np.median(fpx)), 'max': float(np.max(fpx))},
        'final_error_deg': {'median': float(np.median(fdeg)), 'max': float(np.max(fdeg))},
        'settle_steps': {
            'median': float(np.median(settle)) if settle else None,
            'max': int(max(settle)) if settle else None,
        },
        'solve_ms': {
            'median': float(np.median(solve)) if solve.size else 0.0,
            'p95': float(np.percentile(solve, 95)) if solve.size else 0.0,
        },
        'failed_solves': int(sum(r.get('failed_solves', 0) for r in results)),
    }


def run_record(r: cl.RunResult, category: str) -> dict[str, Any]:
    """The per-run figures of a ROS-free run."""
    return {
        'category': category,
        'success': bool(r.success),
        'in_view': bool(r.in_view_all),
        'runaway': bool(r.runaway),
        'diverged': bool(r.diverged),
        'final_error_px': float(r.final_error_px),
        'final_error_deg': float(r.final_error_deg),
        'settle_steps': r.settled_step,
        'solve_ms': r.solve_ms.tolist(),
        'failed_solves': int(r.failed_solves),
        'steps': len(r.records),
    }


def report(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The mode's figures, and per category when there are several."""
    out = summarise(results)
    cats = sorted({r['category'] for r in results})
    if len(cats) > 1:
        out['categories'] = {c: summarise([r for r in results if r['category'] == c]) for c in cats}
    return out


def print_summary(name: str, s: dict[str, Any], indent: str = '') -> None:
    st = s['settle_steps']
    print(
        f'{indent}== {name}: {s["successes"]}/{s["n"]} succeed ({100 * s["success_rate"]:.0f} %)'
        f', in view {100 * s["in_view_rate"]:.0f} %, runaways {s["runaways"]}, '
        f'final px median {s["final_error_px"]["median"]:.3g} max {s["final_error_px"]["max"]:.3g}'
        f', deg median {s["final_error_deg"]["median"]:.3g} max {s["final_error_deg"]["max"]:.3g}'
        f', settle median {st["median"]} max {st["max"]}, solve ms median '
        f'{s["solve_ms"]["median"]:.2f} p95 {s["solve_ms"]["p95"]:.2f}'
    )
    for c, cs in s.get('categories', {}).items():
        print_summary(c, cs, indent + '   ')


def deployed_policy(values: dict[str, Any], K: np.ndarray, size: tuple[int, int] = (640, 480)):
    """The ControlPolicy controller_node runs with these parameters (its defaults, the preset
    of the mode in effect, ``values`` on top) and this CameraInfo
    (``core/controller_params.py`` ``deployed_policy``, which the node's build functions are)."""
    camera = PinholeCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], size[0], size[1])
    return controller_params.deployed_policy(values, camera=camera)

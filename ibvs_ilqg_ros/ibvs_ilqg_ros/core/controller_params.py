"""controller_node's parameters and what they build, without rclpy.

The table: every ``ControllerConfig`` field that is a node parameter (``core/config.py`` writes
its default, range, unit and description) and the node's own parameters below (target,
feature filter, goal, timeouts, safety). ``mode`` is a switch: the node's default is
``DEPLOYED_MODE`` and the fields of its preset (``MODE_PRESETS``) take the preset's values;
``config/controller.yaml`` and ``msg_conventions.md`` are tested against this table
(``tests/test_parameter_table.py``).

What they build: :func:`build_config` (the core configuration, intrinsics from CameraInfo),
:func:`policy_settings` and :func:`deployed_policy`, the one way to build the policy the node
runs, for the node, the evaluation and users of the core from plain Python.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ibvs_ilqg_ros.common import paper_scenario
from ibvs_ilqg_ros.common.camera import PinholeCamera
from ibvs_ilqg_ros.common.parameters import Param, Switch
from ibvs_ilqg_ros.common.text import plain
from ibvs_ilqg_ros.core.base_estimate import BaseEstimateSettings
from ibvs_ilqg_ros.core.config import (
    CONFIG_PARAMS,
    MODE_PRESETS,
    NODE_FIELDS,
    ControllerConfig,
)
from ibvs_ilqg_ros.core.input_checks import input_bounds_problem
from ibvs_ilqg_ros.core.policy import ControlPolicy, PolicySettings
from ibvs_ilqg_ros.core.supervisor import GoalTolerance
from ibvs_ilqg_ros.core.visibility import pixel_bound_excess

NODE_NAME = 'controller_node'
DEPLOYED_MODE = 'robust'  # the node's mode unless told otherwise (docs/robust_mode.md)
# the mode switch: each mode's preset, less the mode itself, as parameter values
MODE_SWITCH = Switch(
    'mode',
    {m: {k: v for k, v in p.items() if k != 'mode'} for m, p in MODE_PRESETS.items()},
)

# The node's own parameters: the target, the feature filter and the goal (the policy's
# settings), the inputs' timeouts and the safety limits (the node's supervision).
# the paper's target, as a normalised point and as the paper camera's pixel
_TARGET = paper_scenario.TARGET
_TARGET_PX = tuple(float(v) for v in paper_scenario.CAMERA.project(_TARGET[0], _TARGET[1]))
OWN_PARAMS = [
    Param('target_type', 'how the target is given', choices=('normalized', 'pixel'),
          default='normalized'),
    Param('target_x', 'target normalised x* (target_type normalized)', -100.0, 100.0,
          default=_TARGET[0]),
    Param('target_y', 'target normalised y* > 0 (target_type normalized)', 0.0, 100.0,
          default=_TARGET[1], open_min=True),
    Param('target_px', 'target pixel column, through CameraInfo K (target_type pixel)', -1e5,
          1e5, default=_TARGET_PX[0], unit='px'),
    Param('target_py', 'target pixel row (target_type pixel)', -1e5, 1e5,
          default=_TARGET_PX[1], unit='px'),
    Param('target_theta', 'target heading theta* (paper convention)', -math.pi, math.pi,
          default=_TARGET[2], unit='rad'),
    Param('yaw0', "odometry yaw of the paper's theta = 0", -math.pi, math.pi, default=0.0,
          unit='rad'),
    Param('input', 'feature topic to use: feature (pixels) or feature/normalized',
          choices=('pixels', 'normalized'), read_only=True, default='pixels'),
    Param('trigger', 'when to solve: one solve and one cmd_vel per feature, or at rate Hz',
          choices=('on_feature', 'timer'), read_only=True, default='on_feature'),
    Param('rate', 'solve rate with trigger timer', 0.01, 1000.0, read_only=True, default=10.0,
          unit='Hz'),
    Param('cmd_vel_stamped', 'publish cmd_vel as TwistStamped (stamp: the answered image, frame '
          'base_link); false: Twist', read_only=True, default=False),
    Param('feature_timeout', 'feature age that counts as lost: zero and hold', 1e-3, 3600.0,
          default=0.5, unit='s'),
    Param('odom_timeout', 'odometry age that counts as stale: zero and hold', 1e-3, 3600.0,
          default=0.5, unit='s'),
    Param('sync_timeout', 'wait for the odometry (stamp >= the feature\'s) and the first '
          'camera_info of a feature (0: do not wait)', 0.0, 1.0, default=0.1, unit='s'),
    Param('stop_at_goal', 'hold still inside the goal tolerance (false: keep regulating)',
          default=True),
    Param('goal_tolerance_px', 'goal reached below this pixel error ...', 0.0, 1e4,
          default=0.4, unit='px'),
    Param('goal_tolerance_deg', '... and this heading error', 0.0, 180.0, default=0.15,
          unit='deg'),
    Param('resume_tolerance_px', 'at the goal, resume after resume_steps in a row above this '
          'pixel error', 0.0, 1e4, default=0.9, unit='px'),
    Param('resume_tolerance_deg', '... or this heading error', 0.0, 180.0, default=0.28,
          unit='deg'),
    Param('settle_tolerance_px', 'goal also reached after settle_steps in a row inside this '
          'pixel error ...', 0.0, 1e4, default=0.8, unit='px'),
    Param('settle_tolerance_deg', '... and this heading error (a unicycle fixes the last tenth '
          'of a degree only by a parking manoeuvre)', 0.0, 180.0, default=0.25, unit='deg'),
    Param('settle_steps', 'steps inside the settle tolerance that reach the goal (0: off)', 0,
          10_000, default=15),
    Param('resume_steps', 'steps in a row beyond the resume tolerance that end a hold', 1,
          10_000, default=5),
    Param('diagnostics_period', 'seconds between unchanged /diagnostics', 0.01, 60.0,
          default=0.5, unit='s'),
    Param('filter_gain', 'feature filter gain per (x, y, theta); 1 = raw measurement (0.1 '
          'averages 0.5 px noise that WN = 2000 would turn into ~20 px of jitter)', 0.0, 1.0,
          default=(0.1, 0.1, 0.1), open_min=True),
    Param('filter_predict', 'feature filter predicts with the commands sent along the exact '
          'arc', default=True),
    Param('filter_track_px', 'feature filter: the estimate stays within this of the measured '
          'feature (0: no bound)', 0.0, 1e4, default=5.0, unit='px'),
    Param('filter_track_deg', 'feature filter: the estimate stays within this of the measured '
          'heading (0: no bound)', 0.0, 360.0, default=2.0, unit='deg'),
    Param('frame_late', 'a frame this share of the period T past its expected time is late: '
          'the node steps without it (the plan from the estimate moved by the commands sent; '
          'trigger on_feature; 0: never)', 0.0, 10.0, default=0.5),
    Param('dead_reckoning_time', 'a step without a new feature (a missing frame) plans from the '
          'estimate moved by the commands sent for this long after the last feature, then '
          'sends zero', 0.0, 10.0, default=1.0, unit='s'),
    Param('identify_base', "identify the base's linear and angular gains and its delay online "
          '(actuation_delay: the prior) and predict and plan with them', default=True),
    Param('base_gain_min', 'identified gains are used within [base_gain_min, base_gain_max]',
          0.1, 1.0, default=0.5),
    Param('base_gain_max', '... (a gain: executed / commanded speed)', 1.0, 5.0, default=1.5),
    Param('base_delay_max', 'largest delay the identification considers', 0.0, 2.0,
          default=0.5, unit='s'),
    Param('base_gain_prior_std', "the gains' prior: 1 within this (standard deviation)", 1e-3,
          10.0, default=0.1),
    Param('base_delay_prior_std', "the delay's prior: actuation_delay within this (standard "
          'deviation)', 1e-3, 10.0, default=0.05, unit='s'),
    Param('identify_pitch', "identify the camera's pitch online (needs identify_base) and "
          'take the features and the target as a level camera would see them', default=True),
    Param('horizon_band', 'a feature measured up to this far (normalised y) below y_min, at or '
          'above the horizon, is taken at y_min until the pitch is identified (a camera '
          'pitched down sees far features there; 0.1 covers 5.7 deg; 0: refused)', 0.0, 1.0,
          default=0.1),
    Param('v_limit', "the base's hardware limit |v|: u_min and u_max stay within it", 1e-6,
          100.0, read_only=True, default=1.0, unit='m/s'),
    Param('w_limit', "the base's hardware limit |w|: u_min and u_max stay within it", 1e-6,
          100.0, read_only=True, default=1.0, unit='rad/s'),
    Param('feature_tolerance_px', 'a feature may lie this far outside the camera_info image; '
          'farther: refused, zero cmd_vel', 0.0, 1e4, default=10.0, unit='px'),
    Param('stamp_tolerance', 'between a feature or odometry stamp and the node clock; farther: '
          'refused', 1e-3, 1e6, default=5.0, unit='s'),
]  # fmt: skip


def _deployed(name: str) -> Param:
    """A core field as the node declares it: the deployed mode's preset is its default."""
    param = CONFIG_PARAMS[name]
    preset = MODE_PRESETS[DEPLOYED_MODE]
    return replace(param, default=preset[name]) if name in preset else param


CORE_PARAMS = [_deployed(name) for name in NODE_FIELDS]
PARAMS = CORE_PARAMS + OWN_PARAMS
SPECS: dict[str, Param] = {p.name: p for p in PARAMS}
DEFAULTS: dict[str, Any] = {p.name: p.default for p in PARAMS}


def parameter_values(
    defaults: Mapping[str, Any] | None = None, overrides: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The values the node declares: ``defaults`` (the table's), the preset of the mode in
    effect, then ``overrides`` (as ``-p`` or a params file give them)."""
    defaults = DEFAULTS if defaults is None else defaults
    overrides = dict(overrides or {})
    mode = SPECS['mode'].check(overrides.get('mode', defaults['mode']))
    return {**defaults, **MODE_SWITCH.presets[mode], **overrides}


def checked_values(values: Mapping[str, Any]) -> dict[str, Any]:
    """Every value through its parameter's check (loose number types, as the node declares
    them); ValueError naming the first bad one or an unknown name."""
    unknown = sorted(set(values) - set(SPECS))
    if unknown:
        raise ValueError(f'unknown controller_node parameter(s): {", ".join(unknown)}')
    return {name: SPECS[name].check(v) for name, v in values.items()}


def _plain(v: Any) -> Any:
    return tuple(v) if not isinstance(v, (str, bool, int, float)) else v


def build_config(
    values: Mapping[str, Any], camera: PinholeCamera | None = None
) -> ControllerConfig:
    """ControllerConfig from parameter values and CameraInfo; ValueError names the bad field.

    The values are used as they are (the mode's preset is already in them: MODE_SWITCH). The
    camera (from CameraInfo) gives the intrinsics and image size; a pixel target needs it, and
    before CameraInfo arrives the normalised target stands in (the node does not solve without
    a camera anyway).
    """
    changes = {name: _plain(values[name]) for name in NODE_FIELDS if name in values}
    if camera is not None:
        changes.update(fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy)
        if camera.size is not None:
            changes.update(width=float(camera.width), height=float(camera.height))
    x, y = values['target_x'], values['target_y']
    if values['target_type'] == 'pixel' and camera is not None:
        x, y = camera.normalize(values['target_px'], values['target_py'])
    changes['target'] = (float(x), float(y), float(values['target_theta']))
    try:
        config = ControllerConfig(**changes)
    except ValueError as exc:
        if values['target_type'] == 'pixel' and 'target' in str(exc):
            raise ValueError(
                f'target pixel ({values["target_px"]}, {values["target_py"]}) gives {exc}'
            ) from None
        raise
    if config.feature_radius > 0.0 and camera is not None:
        # the extent's rows must hold at the target, or the plan can never reach it
        excess = pixel_bound_excess(np.asarray(config.target), config.image_bounds())
        if excess > 0.0:
            raise ValueError(
                f'feature_radius = {plain(config.feature_radius)} m with margin = '
                f'{plain(config.margin)} px: at the target the feature extends {excess:.1f} px '
                'beyond the margin (a smaller margin or feature_radius)'
            )
    return config


def goal_tolerance(values: Mapping[str, Any]) -> GoalTolerance:
    """The goal test's tolerances from parameter values; ValueError on an inconsistent set."""
    return GoalTolerance(
        values['goal_tolerance_px'],
        values['goal_tolerance_deg'],
        values['resume_tolerance_px'],
        values['resume_tolerance_deg'],
        values['settle_tolerance_px'],
        values['settle_tolerance_deg'],
        values['settle_steps'],
        values['resume_steps'],
    )


def policy_settings(values: Mapping[str, Any]) -> PolicySettings:
    """The control policy's settings from parameter values; ValueError on a bad set."""
    gain = tuple(float(g) for g in values['filter_gain'])
    if len(gain) != 3 or not all(0.0 < g <= 1.0 for g in gain):
        raise ValueError(f'filter_gain = {plain(gain)}: must be 3 numbers in (0, 1]')
    return PolicySettings(
        filter_gain=gain,  # type: ignore[arg-type]
        filter_predict=bool(values['filter_predict']),
        filter_track_px=float(values['filter_track_px']),
        filter_track_deg=float(values['filter_track_deg']),
        goal=goal_tolerance(values),
        stop_at_goal=bool(values['stop_at_goal']),
        dead_reckoning_time=float(values['dead_reckoning_time']),
        identify_base=bool(values['identify_base']),
        identify_pitch=bool(values['identify_pitch']),
        horizon_band=float(values['horizon_band']),
        base=BaseEstimateSettings(
            delay_max=float(values['base_delay_max']),
            gain_min=float(values['base_gain_min']),
            gain_max=float(values['base_gain_max']),
            gain_prior_std=float(values['base_gain_prior_std']),
            delay_prior_std=float(values['base_delay_prior_std']),
        ),
    )


def check_input_bounds(values: Mapping[str, Any]) -> None:
    """ValueError with the reason when u_min / u_max could not stop the robot or exceed the
    base's hardware limits (v_limit, w_limit)."""
    problem = input_bounds_problem(
        values['u_min'], values['u_max'], (values['v_limit'], values['w_limit'])
    )
    if problem is not None:
        raise ValueError(problem)


def command_bounds(
    values: Mapping[str, Any], config: ControllerConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of every command sent: ``u_min``/``u_max`` within the base's hardware limits
    (``v_limit``, ``w_limit``)."""
    limit = np.array([values['v_limit'], values['w_limit']], dtype=float)
    return np.maximum(np.array(config.u_min), -limit), np.minimum(np.array(config.u_max), limit)


def check_values(values: Mapping[str, Any], camera: PinholeCamera | None = None) -> None:
    """A set of values as a whole, as the node checks a change: the input bounds, the core
    configuration and the policy settings they build (ValueError with the reason)."""
    check_input_bounds(values)
    build_config(values, camera)
    policy_settings(values)


def read_params_file(path: str | Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """The ``<node_name>: ros__parameters`` (or ``/**``) section of a ROS 2 params file."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    section = data.get(node_name) or data.get('/' + node_name) or data.get('/**') or {}
    return dict(section.get('ros__parameters', {}))


def deployed_values(
    overrides: Mapping[str, Any] | None = None, params_file: str | Path | None = None
) -> dict[str, Any]:
    """The parameter values the node starts with: the table's defaults, the mode's preset,
    the params file, then ``overrides``, each checked as the node checks it."""
    given = dict(read_params_file(params_file)) if params_file is not None else {}
    given.update(overrides or {})
    given.pop('use_sim_time', None)  # rclpy's own parameter, not the controller's
    return checked_values(parameter_values(DEFAULTS, checked_values(given)))


def deployed_policy(
    overrides: Mapping[str, Any] | None = None,
    params_file: str | Path | None = None,
    camera: PinholeCamera | None = None,
) -> ControlPolicy:
    """The ControlPolicy controller_node runs with these parameters and this camera (its
    CameraInfo; default: the paper's camera), validated as the node validates them."""
    values = deployed_values(overrides, params_file)
    check_values(values, camera)
    config = build_config(values, paper_scenario.CAMERA if camera is None else camera)
    return ControlPolicy(config, policy_settings(values))

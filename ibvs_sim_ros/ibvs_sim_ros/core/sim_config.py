"""Building the Simulator from sim_node's parameters, and the checks ranges cannot express.

ROS-free (a plain dict of parameter values), so start-up validation is testable without a node;
every error names the parameter, as a start-up refusal must.
"""

from __future__ import annotations

from typing import Any

from ibvs_ilqg_ros.common import conventions
from ibvs_ilqg_ros.common.camera import DISTORTION_MODELS, PinholeCamera
from ibvs_ilqg_ros.common.geometry import Pose, pose_from_paper_state
from ibvs_sim_ros.core.frame_drops import FrameDrops
from ibvs_sim_ros.core.render import marker_texture
from ibvs_sim_ros.core.robot import Limits
from ibvs_sim_ros.core.simulator import Camera, Simulator
from ibvs_sim_ros.core.step_timing import StepTiming

LENS_MODELS = tuple(DISTORTION_MODELS)


def validate(cfg: dict[str, Any]) -> None:
    """Checks beyond ranges, raising ValueError that names the parameter."""
    for name in ('fx', 'fy'):
        if cfg[name] == 0.0:
            raise ValueError(f'parameter {name!r} = 0.0: must be non-zero')
    for name in ('initial_state', 'initial_pose'):
        if len(cfg[name]) != 3:
            raise ValueError(f'parameter {name!r} = {cfg[name]!r}: needs 3 values')
    f = cfg['features']
    if len(f) < 2 or len(f) % 2:
        raise ValueError(f'parameter features = {f!r}: needs X, Z pairs (an even count >= 2)')
    lens = any(float(c) != 0.0 for c in cfg['distortion_coeffs'])
    if cfg['camera_pitch'] != 0.0 and (cfg['scene'] != 'plain' or lens):
        raise ValueError(
            f'parameter camera_pitch = {cfg["camera_pitch"]}: the cluttered scene and a lens '
            'are rendered for a level camera only; use camera_pitch 0'
        )
    if cfg['camera_pitch'] != 0.0 and cfg['disc_radius_m'] > 0.0:
        raise ValueError(
            f'parameter camera_pitch = {cfg["camera_pitch"]}: a ground disc (disc_radius_m > 0) '
            'is drawn for a level camera only; use camera_pitch 0 or disc_radius_m 0'
        )
    if not cfg['period_jitter'] < 1.0 / cfg['rate']:
        raise ValueError(
            f'parameter period_jitter = {cfg["period_jitter"]}: must be below the period '
            f'1 / rate = {1.0 / cfg["rate"]:g} s'
        )
    try:
        PinholeCamera(1.0, 1.0, 0.0, 0.0, 0, 0, cfg['distortion_model'], cfg['distortion_coeffs'])
    except ValueError as exc:
        raise ValueError(f'parameters distortion_model, distortion_coeffs: {exc}') from None
    if cfg['feature_type'] == 'aruco':
        try:
            marker_texture(cfg['aruco_dictionary'], int(cfg['aruco_id']))
        except ValueError as exc:
            raise ValueError(f'parameters aruco_dictionary, aruco_id: {exc}') from None
    if cfg['initial_state_source'] == 'paper' and not cfg['initial_state'][1] > 0.0:
        raise ValueError(
            f'parameter initial_state = {cfg["initial_state"]!r}: y must be > 0 '
            '(the feature below the horizon, docs/spec.md §1)'
        )


def build_simulator(cfg: dict[str, Any]) -> Simulator:
    """The Simulator a validated parameter set describes."""
    validate(cfg)
    features = [cfg['features'][i : i + 2] for i in range(0, len(cfg['features']), 2)]
    h = cfg['camera_height']
    if cfg['initial_state_source'] == 'paper':
        pose = pose_from_paper_state(cfg['initial_state'], features[0], h)
    else:
        pose = Pose(*(float(v) for v in cfg['initial_pose']))
    camera = Camera(
        K=conventions.camera_matrix(cfg['fx'], cfg['fy'], cfg['cx'], cfg['cy']),
        width=cfg['width'],
        height=cfg['height'],
        encoding=cfg['encoding'],
        distortion_model=cfg['distortion_model'],
        distortion_coeffs=tuple(float(c) for c in cfg['distortion_coeffs']),
        scene=cfg['scene'],
        feature_type=cfg['feature_type'],
        aruco_id=int(cfg['aruco_id']),
        aruco_dictionary=cfg['aruco_dictionary'],
        marker_size_m=float(cfg['marker_size_m']),
        marker_orientation=cfg['marker_orientation'],
        marker_heading=float(cfg['marker_heading']),
        distractors=int(cfg['distractors']) if cfg['scene'] == 'cluttered' else 0,
        occlusion=float(cfg['occlusion']),
        exposure_s=float(cfg['exposure_s']) if cfg['scene'] == 'cluttered' else 0.0,
    )
    sim = Simulator(pose, features, h, camera, limits_from(cfg), seed=cfg['seed'])
    apply_camera_settings(sim.camera, cfg)
    apply_base_settings(sim, cfg)
    return sim


def limits_from(cfg: dict[str, Any]) -> Limits:
    """Hardware limits from the parameters."""
    return Limits(cfg['v_max'], cfg['w_max'], cfg['a_max'], cfg['alpha_max'])


def apply_base_settings(sim: Simulator, cfg: dict[str, Any]) -> None:
    """The base's response to commands (may change at run time)."""
    sim.set_gains(float(cfg['linear_gain']), float(cfg['angular_gain']))


def frame_drops_from(cfg: dict[str, Any]) -> FrameDrops:
    """The frames the camera loses, seeded by the simulator's ``seed``."""
    return FrameDrops(
        float(cfg['frame_drop_rate']),
        int(cfg['frame_drop_burst']),
        float(cfg['frame_drop_burst_start']),
        int(cfg['seed']),
    )


def step_timing_from(cfg: dict[str, Any]) -> StepTiming:
    """Each step's length: 1 / rate, jittered by period_jitter (seeded by seed)."""
    return StepTiming(1.0 / float(cfg['rate']), float(cfg['period_jitter']), int(cfg['seed']))


def apply_camera_settings(camera: Camera, cfg: dict[str, Any]) -> None:
    """The camera settings that may change at run time."""
    camera.radius_px = float(cfg['disc_radius_px'])
    camera.disc_radius_m = float(cfg['disc_radius_m'])
    camera.background = int(cfg['background'])
    camera.foreground = int(cfg['foreground'])
    camera.noise_sigma = float(cfg['noise_sigma'])
    scale = float(cfg['camera_info_focal_scale'])
    if not scale > 0.0:
        raise ValueError(f'parameter camera_info_focal_scale = {scale}: must be > 0')
    camera.info_focal_scale = scale
    offset = [float(v) for v in cfg['camera_info_principal_offset']]
    if len(offset) != 2:
        raise ValueError(
            f'parameter camera_info_principal_offset = {offset}: needs 2 values (dx, dy) px'
        )
    camera.info_principal_offset = (offset[0], offset[1])
    if cfg['camera_pitch'] != 0.0 and camera.disc_radius_m > 0.0:
        raise ValueError('camera_pitch with a ground disc (disc_radius_m > 0) is not drawn')
    camera.pitch_deg = float(cfg['camera_pitch'])

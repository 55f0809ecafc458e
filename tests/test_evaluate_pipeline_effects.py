"""scripts/evaluate_pipeline.py: the effects the controller is not told of reach sim_node, and
those the simulator lacks are refused."""

from __future__ import annotations

import json

import pytest
from ros_harness import run_script

pytestmark = pytest.mark.slow


def test_speed_scale_and_dropped_frames_reach_the_simulator(tmp_path):
    out = tmp_path / 'e.json'
    args = ['--paper-start', '--time-limit', '4', '--speed-scale', '1.1', '0.85']
    args += ['--drop-rate', '0.3', '--drop-burst', '3', '--seed', '2', '--json', str(out)]
    args += ['--period-jitter', '0.02', '--camera-pitch', '2', '--principal-offset', '10', '-8']
    proc = run_script('evaluate_pipeline.py', *args, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads(out.read_text())
    assert data['effects'] == (
        '--speed-scale 1.1 0.85 --drop-rate 0.3 --drop-burst 3 --period-jitter 0.02 '
        '--camera-pitch 2 --principal-offset 10 -8'
    )
    (run,) = data['modes']['robust']['runs']
    sim = run['simulator']
    assert (sim['linear_gain'], sim['angular_gain'], sim['camera_pitch']) == (1.1, 0.85, 2.0)
    assert (sim['cx'], sim['cy'], sim['camera_info_principal_offset']) == (330, 232, [-10, 8])
    assert sim['period_jitter'] == 0.02 and 5 * 0.15 <= sim['frame_drop_burst_start'] <= 9.0
    # 27 steps in 4 s; 30 % of them and a burst of 3 missing: never stalled on a missing one
    assert run['dropped_frames'] >= 5 and run['lockstep_timeouts'] == 0
    assert run['steps'] >= 26


@pytest.mark.parametrize(
    'args, says',
    [
        (['--delay-error', '0.8'], 'give --delay-steps too'),
        (['--latency', '0.03'], 'no lock-step equivalent'),
    ],
)
def test_what_the_simulator_cannot_do_is_refused(args, says):
    proc = run_script('evaluate_pipeline.py', '--paper-start', *args, timeout=120)
    assert proc.returncode == 2 and says in proc.stderr


def test_max_view_angle_keeps_the_starts_facing_the_marker(tmp_path):
    """No mode run (``--modes ,``): the starts alone, of the same draw."""
    import math

    def starts(*extra: str) -> list[list[float]]:
        out = tmp_path / 's.json'
        proc = run_script(
            'evaluate_pipeline.py',
            '--n',
            '6',
            '--seed',
            '0',
            '--modes',
            ',',
            '--json',
            str(out),
            *extra,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads(out.read_text())['start_states']

    def off_normal(s: list[float], facing: float) -> float:
        return abs(math.degrees(math.remainder(s[2] + math.atan(s[0]) - facing, 2 * math.pi)))

    every = starts()
    assert max(off_normal(s, math.pi / 4) for s in every) > 30.0  # the draw has some beyond
    kept = starts('--max-view-angle', '30')
    assert len(kept) == 6 and all(off_normal(s, math.pi / 4) <= 30.0 for s in kept)
    facing_pi_4 = [s for s in every if off_normal(s, math.pi / 4) <= 30.0]
    assert kept[: len(facing_pi_4)] == facing_pi_4  # the same draw, in order
    facing = starts('--max-view-angle', '30', '--node-set', 'sim_node.marker_heading=0.0')
    assert all(off_normal(s, 0.0) <= 30.0 for s in facing) and facing != kept

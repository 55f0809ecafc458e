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

"""scripts/run_demo.py end to end, shortly: a crashed node is named, and both modes agree.

Each run is a subprocess (``sys.executable``, this test's environment from env.sh) with a few
simulated seconds in lock-step, so the closed loop is deterministic and the runs comparable.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO
from ros_harness import LineReader
from rosbags.rosbag2 import Reader

from ibvs_ilqg_ros.tools.bag_io import load_run

SCRIPT = REPO / 'scripts' / 'run_demo.py'
pytestmark = pytest.mark.slow  # processes and demos

LOOP_TOPICS = {
    '/camera/image_raw',
    '/camera/camera_info',
    '/odom',
    '/feature',
    '/cmd_vel',
    '/ibvs/error',
    '/ibvs/predicted_path',
    '/sim/ground_truth',
    '/clock',
}


def _start(out, *extra, lockstep_timeout: float = 0.5):
    # A shorter lock-step timeout: an unanswered first image (see run_demo) costs less wall time.
    proc = subprocess.Popen(
        [
            sys.executable,
            str(SCRIPT),
            '--out',
            str(out),
            '--set',
            f'sim_node.lockstep_timeout={lockstep_timeout}',
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )
    return proc, LineReader(proc)


def test_crashed_node_is_named_and_the_bag_closed(tmp_path):
    out = tmp_path / 'run'
    proc, lines = _start(
        out, '--duration', '60', '--timeout', '120', '--no-plots', '--no-stop-at-goal'
    )
    try:
        m = lines.wait_for(r'started controller_node \(pid (\d+)\)')
        pid = int(m.group(1))
        lines.wait_for(r'all nodes up')
        lines.wait_for(r'steps [1-9]')  # the loop runs (a fixed wait flaked under load)
        os.kill(pid, signal.SIGKILL)
        text = lines.finish()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, text
    assert 'controller_node crashed (exit code -9)' in text
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['crashed'] == ['controller_node']
    assert summary['nodes_exit']['controller_node'] == -9
    assert summary['nodes_exit']['sim_node'] == 0
    assert summary['stop_reason'] == 'crash'
    with Reader(out / 'bag') as reader:  # closed properly: index and metadata readable
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts['/cmd_vel'] >= 1 and counts['/camera/image_raw'] >= counts['/cmd_vel']
    assert summary['message_counts']['/cmd_vel'] == counts['/cmd_vel']


def test_in_process_and_processes_give_the_same_run(tmp_path):
    runs = {}
    for mode, extra in (('processes', ()), ('in-process', ('--in-process',))):
        # The default 2 s lock-step timeout, plus margin, and stamped commands: when the first
        # answer takes longer than the timeout (once 1.3 s in CI, over 3 s with three busy
        # loops on the 2 cores), step 0 is published again; the late answer steps it, and the
        # controller answers the repeat with the same command, which a Twist (no stamp) would
        # have the simulator take for the next image: the runs would differ from then on.
        proc, lines = _start(
            tmp_path / mode,
            '--duration',
            '1.5',
            '--timeout',
            '120',
            '--no-plots',
            '--set',
            'controller_node.cmd_vel_stamped=true',
            *extra,
            lockstep_timeout=3.0,
        )
        try:
            text = lines.finish(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
        summary = json.loads((tmp_path / mode / 'summary.json').read_text())
        # 1.5 s of the paper's 11 s scenario: an honest run that did not reach its goal
        assert proc.returncode == 3 and summary['converged'] is False, text
        assert '[run_demo] goal not reached (--duration 1.5 s of simulated time)' in text
        assert summary['mode'] == mode
        assert set(summary['nodes_exit'].values()) == {0}, summary['nodes_exit']
        runs[mode] = (summary, load_run(tmp_path / mode / 'bag'))
        decoded = _decode_with_mcap(tmp_path / mode / 'bag')
        assert decoded == {t: n for t, n in summary['message_counts'].items() if n}

    (s_p, r_p), (s_i, r_i) = runs['processes'], runs['in-process']
    for s in (s_p, s_i):
        # 1.5 s at T = 0.15 s: 10 steps; one fewer recorded when the first image or the last
        # error is in flight as the run starts or stops (the alignment below allows for it)
        assert s['steps'] >= 9
        assert LOOP_TOPICS <= {t for t, n in s['message_counts'].items() if n > 0}
        # a step's latency pairs its image with the cmd_vel received after it nearest to its
        # ibvs/error (bag_io.latencies_ms): one sample per answered step
        assert s['latency_ms']['samples'] >= s['steps'] - 2 and s['latency_ms']['median'] > 0
        assert max(s['max_abs_cmd']) <= 1.0
    # Lock-step: the same error at every step, to the last bit. Only the start may differ:
    # between processes a node can miss the very first image (DDS matching still under way
    # when the simulator starts); that step goes unanswered, the robot stays still, and the
    # run is the same one step later. So the runs are aligned on the first recorded error.
    e_p, e_i = r_p.error[:, 2:7], r_i.error[:, 2:7]
    k = next(k for k in range(3) if np.array_equal(e_i[k], e_p[0]))
    n = min(len(e_p), len(e_i) - k)
    assert n >= 8
    assert np.array_equal(e_p[:n], e_i[k : k + n])
    assert r_i.error[0, 1] == r_i.clock[0, 1]  # in one process the first step is answered


def _decode_with_mcap(bag) -> dict[str, int]:
    """Every message of the bag decoded by the mcap package from the file's own schemas."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    (path,) = bag.glob('*.mcap')
    with path.open('rb') as f:
        for _, channel, _, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            assert msg is not None
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_sigint_stops_the_run_cleanly_with_plots(tmp_path):
    out = tmp_path / 'run'
    proc, lines = _start(out, '--duration', '60', '--timeout', '120', '--no-stop-at-goal')
    try:
        lines.wait_for(r'all nodes up')
        # interrupt once the loop runs (a fixed delay may still be before the first step
        # on a loaded machine)
        lines.wait_for(r'steps [1-9]')
        proc.send_signal(signal.SIGINT)
        text = lines.finish()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGINT, text  # 130: stopped by the user
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['stop_reason'] == 'signal SIGINT'
    assert summary['nodes_exit'] == {'sim_node': 0, 'perception_node': 0, 'controller_node': 0}
    assert summary['steps'] >= 1 and summary['cmd_within_bounds'] is True
    pngs = sorted(p.name for p in (out / 'plots').glob('*.png'))
    assert pngs == ['error.png', 'image_plane.png', 'inputs.png', 'world_path.png']
    assert all((out / 'plots' / p).stat().st_size > 10_000 for p in pngs)
    # scripts/plot_bag.py makes the same figures from the bag alone.
    again = tmp_path / 'again'
    subprocess.run(
        [
            sys.executable,
            str(REPO / 'scripts' / 'plot_bag.py'),
            str(out / 'bag'),
            '--out',
            str(again),
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    assert sorted(p.name for p in again.glob('*.png')) == pngs


def test_default_run_converges_to_the_goal(tmp_path):
    """The README's first command (only --out differs): the paper's scenario to the goal."""
    out = tmp_path / 'demo'
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), '--out', str(out), '--no-plots'],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:]
    s = json.loads((out / 'summary.json').read_text())
    assert s['converged'] is True and s['stop_reason'] == 'goal reached and held'
    assert s['final_error_deg'] < 0.5
    assert float(np.hypot(*s['final_error_px'])) < 1.0
    assert s['cmd_within_bounds'] is True and max(s['max_abs_cmd']) <= 1.0
    assert s['storage'] == 'mcap' and s['bag'] == 'bag'
    assert LOOP_TOPICS <= {t for t, n in s['message_counts'].items() if n > 0}
    assert s['nodes_exit'] == {'sim_node': 0, 'perception_node': 0, 'controller_node': 0}
    assert _decode_with_mcap(out / 'bag') == {t: n for t, n in s['message_counts'].items() if n}


def test_fleet_of_two_robots_converges_without_crosstalk(tmp_path):
    """run_demo --robots 2: namespaces r1, r2, each its own clock and frames; both converge.
    Both run the same scenario in lock-step: unless a lock-step timeout or a sync miss (a
    loaded machine) changed a step (msg_conventions.md, Reproducibility), the same run to the
    bit."""
    from rosbags.typesys import Stores, get_typestore

    out = tmp_path / 'fleet'
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), '--out', str(out), '--robots', '2', '--no-plots'],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stdout[-3000:]
    s = json.loads((out / 'summary.json').read_text())
    assert s['fleet']['robots_converged'] == 2 and set(s['robots']) == {'r1', 'r2'}
    held = [s['robots'][r]['goal_held'] for r in ('r1', 'r2')]
    if not any(_step_breaks(out / 'bag').values()):  # no timeout, no sync miss in either
        assert held[0] == held[1], 'the same run, to the bit'
    for r, one in s['robots'].items():
        assert one['converged'] and float(np.hypot(*one['final_error_px'])) < 1.0
        assert one['final_error_deg'] < 0.5 and one['frame_prefix'] == f'{r}/'
        counts = one['message_counts']
        assert counts[f'/{r}/clock'] > 0 and counts[f'/{r}/cmd_vel'] > 0
    assert '/clock' not in s['robots']['r1']['message_counts'], 'no shared clock'
    ts = get_typestore(Stores.ROS2_JAZZY)
    frames = {}
    with Reader(out / 'bag') as reader:
        odom = [c for c in reader.connections if c.topic.endswith('/odom')]
        for conn, _, raw in reader.messages(connections=odom):
            m = ts.deserialize_cdr(raw, conn.msgtype)
            frames[conn.topic] = (m.header.frame_id, m.child_frame_id)
    assert frames == {
        '/r1/odom': ('r1/odom', 'r1/base_link'),
        '/r2/odom': ('r2/odom', 'r2/base_link'),
    }


def _step_breaks(bag) -> dict[str, int]:
    """Per node, lock-step timeouts and sync misses in its last /diagnostics status."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    last: dict[str, int] = {}
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == '/diagnostics']
        for conn, _, raw in reader.messages(connections=conns):
            for st in ts.deserialize_cdr(raw, conn.msgtype).status:
                vals = {kv.key: kv.value for kv in st.values}
                for key in ('lockstep_timeouts', 'sync_misses'):
                    if key in vals:
                        last[f'{st.name} {key}'] = int(vals[key])
    return last

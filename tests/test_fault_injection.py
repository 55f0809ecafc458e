"""Fault injection against the nodes as processes (slow tier): the promises of docs/reliability.md.

Runs the cases of ibvs_ilqg_ros/tools/fault_injection.py (scripts/fault_injection.py regenerates
docs/reliability.md from them)
and asserts each one: a killed node gives a zero command in time (the lock-step sim killed:
within feature_timeout + 0.5 s of wall time) and control returns after a restart; an impossible
input gives zero, an ERROR status and a warning naming the input, then control again; an unsafe
bound is refused with its reason; a recorder SIGKILLed 10 s into a run leaves, after
``record.py --recover``, a bag both readers open with every message received more than 1 s
before the kill; large images reach perception. No case may publish a NaN command or one
beyond the hardware limits.
"""

from __future__ import annotations

import pytest
from conftest import REPO

from ibvs_ilqg_ros.tools import fault_injection as fi

pytestmark = pytest.mark.slow
fi.RECORD_SCRIPT = REPO / 'scripts' / 'record.py'


NEVER_RAN = 'the loop never ran'


def _run(rclpy_context, tmp_path, name: str) -> list:
    """Run a case; a loop that never started (the case's precondition) is started once more.

    Such a run exercises no fault. The cases start the sim only once the probe listens
    (docs/reliability.md: an unpaced lock-step run can end before a late observer matches), so
    this should not happen; if it does, a second start failure fails the test with the reason.
    """
    for attempt in range(2):
        rows = fi.CASES[name](rclpy_context, tmp_path / f'attempt{attempt}')
        assert rows
        if not rows[0].reason.startswith(NEVER_RAN):
            break
    assert not rows[0].reason.startswith(NEVER_RAN), rows[0]
    for row in rows:
        assert row.bad_commands == 0, row
    return rows


@pytest.mark.parametrize(
    'name', [n for n in fi.CASES if n.startswith('kill_') and 'recorder' not in n]
)
def test_killed_node(rclpy_context, tmp_path, name):
    """Zero in time after the kill; after a restart, control again."""
    (row,) = _run(rclpy_context, tmp_path, name)
    assert row.time_to_safe_ms is not None, row
    assert row.time_to_safe_ms <= row.extra['bound_ms'], row
    assert row.recovered, row
    assert row.ok, row


def test_lockstep_sim_killed_gives_zero_within_timeout_plus_half_a_second(rclpy_context, tmp_path):
    (row,) = _run(rclpy_context, tmp_path, 'kill_sim_node_lockstep')
    assert row.time_to_safe_ms is not None and row.time_to_safe_ms <= 1e3 * (
        fi.FEATURE_TIMEOUT + 0.5
    ), row
    assert 'wall time' in row.reason, row


@pytest.mark.parametrize('name', [n for n in fi.CASES if n.startswith('impossible_')])
def test_impossible_input(rclpy_context, tmp_path, name):
    (row,) = _run(rclpy_context, tmp_path, name)
    kind = fi.IMPOSSIBLE[name.removeprefix('impossible_')][0]
    assert row.time_to_safe_ms is not None and row.time_to_safe_ms <= 500.0, row
    assert row.extra['moving_commands_during_fault'] == 0, row
    assert row.extra['error_statuses'] > 0 and row.extra['warnings'] > 0, row
    assert f'refused {kind}' in row.reason and 'np.' not in row.reason, row
    assert row.recovered, row
    assert row.ok, row


def test_unsafe_parameters_refused(rclpy_context, tmp_path):
    rows = _run(rclpy_context, tmp_path, 'unsafe_parameters')
    assert len(rows) == len(fi.UNSAFE)
    for row in rows:
        assert not row.extra['accepted'], row
        assert 'excludes 0' in row.reason or 'hardware limit' in row.reason, row
        assert 'array(' not in row.reason, row


@pytest.mark.parametrize('name', [n for n in fi.CASES if n.startswith('kill_recorder_')])
def test_killed_recorder_bag_recovers(rclpy_context, tmp_path, name):
    (row,) = _run(rclpy_context, tmp_path, name)
    assert all(row.extra['readers'].values()), row
    assert row.extra['published_old'] > 100, row
    lost = {t: c for t, c in row.extra['per_topic'].items() if c['crash_old']}
    assert row.extra['crash_old'] == 0, (row.messages_lost, lost)
    assert row.ok, row
    # the report names the bag, not the folder of this machine it was written to
    (said,) = row.extra['recover']
    assert said.startswith('recovered ') and f' into bag_{name.split("_", 2)[2]}' in said, said
    assert str(tmp_path) not in said, said


@pytest.mark.parametrize(
    'name', ['images_1920x1080_auto_lockstep', 'images_4000x4000_auto_lockstep']
)
def test_large_images_reach_perception(rclpy_context, tmp_path, name):
    (row,) = _run(rclpy_context, tmp_path, name)
    assert row.extra['published'] > 0
    assert row.extra['received'] >= 0.9 * row.extra['published'], row

"""Test isolation: every run stays on this machine and on a ROS domain of its own.

``scripts/env.sh`` sets both already; this covers a bare ``pytest`` in an activated venv.
The ``rclpy_context`` fixture gives a test its own rclpy context and shuts it down; every
process a test started and left running (it failed or timed out before stopping it) is ended
before the next test (``process_reaper.py``).
"""

import os
import sys
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 100 + 1))
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def reap_left_processes():
    """End the processes a test leaves behind, whatever its outcome, before the next one."""
    import process_reaper

    before = process_reaper.descendants()
    yield
    left = process_reaper.reap_new(before)
    if left:
        sys.stderr.write(f'\n[conftest] ended {len(left)} processes left by the test: {left}\n')


@pytest.fixture(scope='session', autouse=True)
def compiled_kernels():
    """The solver's compiled passes loaded once for the session: a node made by a test then
    starts no background warm-up (whose numpy passes would time the first tests differently);
    the warm-up itself is tested on its own (test_kernel_warmup.py, test_startup_signals.py)."""
    import process_reaper

    from ibvs_ilqg_ros.core import ibvs_kernels

    process_reaper.become_subreaper()
    ibvs_kernels.warm_up()


@pytest.fixture
def rclpy_context():
    """A fresh rclpy context for one test; every node made on it must be destroyed by the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.shutdown(context=context)

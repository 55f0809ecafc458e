"""The processes a failed or timed-out test leaves are ended before the next test (conftest).

A node left running keeps publishing on the test domain; a script killed by a timeout leaves
its own children (run_demo's nodes), reparented to the pytest process (a child subreaper).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import process_reaper
import pytest

SIM = Path(sys.prefix) / 'lib' / 'ibvs_sim_ros' / 'sim_node'


@pytest.mark.slow
def test_a_left_node_and_a_killed_scripts_children_are_ended():
    before = process_reaper.descendants()
    node = subprocess.Popen([str(SIM)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    script = subprocess.Popen(
        [sys.executable, '-c', 'import subprocess, time\n'
         'subprocess.Popen(["sleep", "120"])\n'
         'time.sleep(120)'],
    )  # fmt: skip
    end = time.monotonic() + 60.0  # the failure bound (a loaded machine)
    while time.monotonic() < end and len(process_reaper.descendants() - before) < 3:
        time.sleep(0.05)
    assert len(process_reaper.descendants() - before) == 3, 'node, script and its child'
    os.kill(script.pid, signal.SIGKILL)  # a timed-out script: its child lives on
    script.wait()
    left = process_reaper.descendants() - before
    assert node.pid in left and len(left) == 2, 'the node and the orphaned sleep'
    names = process_reaper.reap_new(before)
    assert any('sleep 120' in n for n in names) and any('sim_node' in n for n in names), names
    assert not process_reaper.descendants() - before
    assert node.wait(timeout=5.0) is not None

"""Shutting a node process down: SIGINT, then SIGTERM, then SIGKILL; and in-process crashes.

The "nodes" here are small Python programs standing in for a node that ignores a signal, so
the escalation is tested without waiting on a real node's timing.
"""

from __future__ import annotations

import sys
import time

import pytest

from ibvs_ilqg_ros.tools import orchestration
from ibvs_ilqg_ros.tools.orchestration import Console, NodeProcess, NodeSpec

SPEC = NodeSpec('fake_node', 'ibvs_ilqg_ros', 'none.yaml')


def _program(ignore: str) -> list[str]:
    # SIGINT's default first: a shell's background job (`cmd &`) starts its children with
    # SIGINT ignored, and Python then installs no KeyboardInterrupt handler.
    # Short sleeps in a loop, not one long one: Python's handler only sets a flag, and a signal
    # caught after the interpreter's last check but before the sleep's system call (a process
    # stopped or preempted right there) would wait for the whole sleep; the loop's backward
    # jump checks the flag every 50 ms.
    code = (
        'import signal, sys, time\n'
        'signal.signal(signal.SIGINT, signal.default_int_handler)\n'
        f'for s in {ignore!r}.split():\n'
        '    signal.signal(getattr(signal, s), signal.SIG_IGN)\n'
        'print("ready", flush=True)\n'
        'end = time.monotonic() + 60\n'
        'while time.monotonic() < end:\n'
        '    time.sleep(0.05)\n'
    )
    return [sys.executable, '-c', code]


def wait_ready(p: NodeProcess, timeout: float = 10.0) -> None:
    """Until the program printed ``ready`` (its signal dispositions are in place)."""
    end = time.monotonic() + timeout
    while '\nready\n' not in p.log_path.read_text() and time.monotonic() < end:
        assert not p.crashed(), p.log_path.read_text()
        time.sleep(0.02)  # polling a log file: no event to wait on
    assert '\nready\n' in p.log_path.read_text(), p.log_path.read_text()


@pytest.mark.slow
@pytest.mark.parametrize(('ignore', 'rc'), [('', -2), ('SIGINT', -15), ('SIGINT SIGTERM', -9)])
def test_stop_escalates(monkeypatch, tmp_path, ignore, rc):
    monkeypatch.setattr(orchestration, 'node_command', lambda spec: _program(ignore))
    p = NodeProcess(SPEC, [], tmp_path, Console())
    wait_ready(p)
    # a signal that is obeyed ends the program at once; the long grace only covers a loaded
    # machine's scheduling (seen: over 2 s once), the short ones are waited out in full
    grace = 10.0 if rc == -2 else 0.3
    t0 = time.monotonic()
    assert p.wait_stopped(grace_s=grace, term_s=0.3 if rc != -15 else 10.0) == rc
    assert time.monotonic() - t0 < 15
    assert not p.crashed()  # asked to stop: not a crash


@pytest.mark.slow
def test_exit_without_being_asked_is_a_crash(monkeypatch, tmp_path):
    monkeypatch.setattr(
        orchestration,
        'node_command',
        lambda spec: [sys.executable, '-c', 'print("bye"); raise SystemExit(3)'],
    )
    p = NodeProcess(SPEC, [], tmp_path, Console())
    p.proc.wait(timeout=10)
    assert p.crashed() and p.poll() == 3
    assert p.wait_stopped() == 3
    assert 'bye' in p.log_path.read_text()


@pytest.mark.slow
def test_paused_process_still_stops(monkeypatch, tmp_path):
    monkeypatch.setattr(orchestration, 'node_command', lambda spec: _program(''))
    p = NodeProcess(SPEC, [], tmp_path, Console())
    wait_ready(p)  # its signal handlers are set: the SIGINT after SIGCONT is the one that stops it
    p.pause()
    assert p.wait_stopped(grace_s=10.0, term_s=1.0) == -2  # SIGCONT before the SIGINT


def test_in_process_exception_names_its_node(rclpy_context, monkeypatch):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ibvs_ilqg_ros.tools.orchestration import InProcess

    class Faulty(Node):
        def __init__(self, **kwargs):
            super().__init__('faulty_node', **kwargs)
            self.create_timer(0.01, self.tick)

        def tick(self):
            raise RuntimeError('boom')

    executor = SingleThreadedExecutor(context=rclpy_context)
    inproc = InProcess(executor, Console())
    monkeypatch.setattr(
        orchestration, 'create_in_process', lambda spec, args, context: Faulty(context=context)
    )
    try:
        inproc.add(SPEC, [], rclpy_context)
        inproc.start()
        end = time.monotonic() + 10
        while not inproc.crashed() and time.monotonic() < end:
            time.sleep(0.02)
        inproc.join()
        assert inproc.crashed() == ['fake_node']
        assert inproc.stop() == {'fake_node': 1}
    finally:
        executor.shutdown()

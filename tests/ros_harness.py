"""The shared ROS test harness: nodes on an executor of the test's own context, spin-until,
and wait-for-line on a subprocess's output.

Tests synchronise on what they wait for (a message arrived, a node is discovered, a line was
printed), never on fixed sleeps: ``spin_until`` returns as soon as its condition holds, and its
timeout is only the failure bound, generous enough for a loaded machine.
"""

from __future__ import annotations

import queue
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

REPO = Path(__file__).resolve().parents[1]


def run_script(name: str, *args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """``scripts/<name>`` run to its end by this interpreter from the repository root, its
    output captured (the environment, ROS domain included, is the test's)."""
    return subprocess.run(
        [sys.executable, str(REPO / 'scripts' / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
    )


def spin_until(
    executor: SingleThreadedExecutor,
    done: Callable[[], object],
    timeout: float = 5.0,
    period: float = 0.005,
    each: Callable[[], None] | None = None,
) -> bool:
    """Spin until ``done()`` is true or ``timeout`` s passed; returns the final ``done()``.

    ``each`` runs before every spin (e.g. to publish until someone listens).
    """
    end = time.monotonic() + timeout
    while not done():
        if time.monotonic() >= end:
            break
        if each is not None:
            each()
        executor.spin_once(timeout_sec=period)
    return bool(done())


def spin_for(
    executor: SingleThreadedExecutor,
    seconds: float,
    period: float = 0.005,
    each: Callable[[], None] | None = None,
) -> None:
    """Spin for ``seconds`` (to let traffic that may or may not come arrive, e.g. to show that
    nothing more is published); not a substitute for waiting on a condition."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if each is not None:
            each()
        executor.spin_once(timeout_sec=period)


class Rig:
    """Nodes on one executor of the test's context; :meth:`close` destroys every node."""

    def __init__(self, context: Context, *nodes: Node) -> None:
        self.context = context
        self.executor = SingleThreadedExecutor(context=context)
        self.nodes: list[Node] = []
        for n in nodes:
            self.add(n)

    def add(self, node: Node) -> Node:
        self.executor.add_node(node)
        self.nodes.append(node)
        return node

    def spin_until(
        self,
        done: Callable[[], object],
        timeout: float = 5.0,
        period: float = 0.005,
        each: Callable[[], None] | None = None,
    ) -> bool:
        return spin_until(self.executor, done, timeout, period, each)

    def spin_for(
        self, seconds: float, period: float = 0.005, each: Callable[[], None] | None = None
    ) -> None:
        spin_for(self.executor, seconds, period, each)

    def close(self) -> None:
        for n in self.nodes:
            self.executor.remove_node(n)
            n.destroy_node()
        self.nodes.clear()
        self.executor.shutdown()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LineReader:
    """A subprocess's text output read line by line on a thread, to wait on lines as they come.

    ``proc`` must have ``stdout=PIPE`` and text mode; :meth:`wait_for` returns the first match of
    a pattern (and keeps every line seen in :attr:`lines`); :meth:`finish` waits for the process
    to exit and for the reader to reach the end of its output, and returns all of it.
    """

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._eof = False
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._queue.put(line)
        self._queue.put(None)  # end of output

    def _next(self, timeout: float) -> str | None:
        """The next line, None at the end of the output; queue.Empty after ``timeout``."""
        item = self._queue.get(timeout=timeout)
        if item is None:
            self._eof = True
        else:
            self.lines.append(item)
        return item

    def text(self) -> str:
        return ''.join(self.lines)

    def wait_for(self, pattern: str, timeout: float = 60.0) -> re.Match:
        """The first match of ``pattern`` in a line still to come; AssertionError with the
        output so far when the process ends or ``timeout`` s pass first."""
        end = time.monotonic() + timeout
        while not self._eof:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                line = self._next(min(left, 0.5))
            except queue.Empty:
                continue
            if line is not None and (m := re.search(pattern, line)):
                return m
        why = 'the output ended' if self._eof else f'{timeout} s passed'
        raise AssertionError(f'no line matching {pattern!r} ({why}):\n{self.text()}')

    def finish(self, timeout: float = 60.0) -> str:
        """Wait for the process to exit and its output to end; all output read so far."""
        self.proc.wait(timeout=timeout)
        end = time.monotonic() + timeout
        while not self._eof and time.monotonic() < end:
            try:
                self._next(0.5)
            except queue.Empty:
                pass
        return self.text()

"""The processes a test leaves behind, found and ended before the next test starts.

A test that fails or times out between starting a node process and stopping it (an assert, a
``subprocess.TimeoutExpired``) would leave the node running: it keeps publishing on the test
domain and answers the next test's subscriptions. This process becomes a child subreaper
(Linux ``PR_SET_CHILD_SUBREAPER``), so that the grandchildren of a killed script (run_demo's
nodes) are reparented here and found too; :func:`reap_new` ends every descendant that was not
there before the test (SIGTERM, then SIGKILL) and collects its exit status.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

PR_SET_CHILD_SUBREAPER = 36
GRACE_S = 3.0  # s between SIGTERM and SIGKILL (node_main forces its own exit after 5 s)


def become_subreaper() -> bool:
    """Orphans of our descendants come to us (Linux); False where it is not available."""
    try:
        import ctypes

        return ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1) == 0
    except (OSError, AttributeError):
        return False


def descendants(root: int | None = None) -> set[int]:
    """Every live process under ``root`` (this process by default), from /proc."""
    root = os.getpid() if root is None else root
    children: dict[int, list[int]] = {}
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / 'stat').read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(')') + 2 :].split()
        if fields[0] == 'Z':  # a zombie: exited already, only its status is left
            continue
        children.setdefault(int(fields[1]), []).append(int(d.name))
    found: set[int] = set()
    todo = [root]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in found:
                found.add(c)
                todo.append(c)
    return found


def _collect_zombies() -> None:
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return


def reap_new(before: set[int]) -> list[str]:
    """End the descendants not in ``before``; their command lines."""
    left = descendants() - before
    if not left:
        return []
    names = []
    for pid in left:
        try:
            names.append(Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode())
            os.kill(pid, signal.SIGTERM)
        except (OSError, ProcessLookupError):
            pass
    end = time.monotonic() + GRACE_S
    while time.monotonic() < end and descendants() & left:
        time.sleep(0.05)
    for pid in descendants() & left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    time.sleep(0.1)
    _collect_zombies()
    return names

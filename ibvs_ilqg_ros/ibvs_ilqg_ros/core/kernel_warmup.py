"""The compiled solver passes made ready in the background, the numpy passes serving until then.

The numba kernels (``ibvs_kernels.py``, ``condensed_kernels.py``) compile on the first start
after an install (tens of seconds on a loaded 2-core machine) and load from numba's cache after
that (a second or two). A node that waited for them before controlling would be silent that
long. A current cache is loaded at once (:func:`load_cached`, as a node starts); without one
:class:`BackgroundWarmUp` compiles in a child process and loads the result on a thread; while
it runs, :func:`compiled_ready` is False and the solvers take the numpy passes (``ilqg.py``'s
``_PythonPasses``, the polish's numpy condensing and plain-Python active-set step): the same
arithmetic, the plans equal to ~1e-4 (``tests/test_core_ibvs_kernels.py``). A compiled kernel
is never called while another thread compiles, so the control thread never waits for numba's
compiler lock.
"""

from __future__ import annotations

import importlib.util
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType

from ibvs_ilqg_ros.core import condensed_kernels, ibvs_kernels

_compiling = threading.Event()  # set while a background warm-up runs
_start_lock = threading.Lock()
_twins: dict[str, ModuleType] = {}


def compiled_ready() -> bool:
    """Whether the compiled kernels may be called now (numba installed, no warm-up running)."""
    return ibvs_kernels.AVAILABLE and not _compiling.is_set()


def python_twin(module: ModuleType) -> ModuleType:
    """``module`` executed once more without numba: its kernels as plain Python functions
    that also call each other as plain Python (a dispatcher's ``py_func`` would call the
    compiled callees). Made in the calling thread before any warm-up thread starts: numba is
    hidden from the import system while the twin's code runs."""
    twin = _twins.get(module.__name__)
    if twin is not None:
        return twin
    spec = importlib.util.spec_from_file_location(f'{module.__name__}_python', module.__file__)
    assert spec is not None and spec.loader is not None
    twin = importlib.util.module_from_spec(spec)
    hidden = sys.modules.get('numba')
    sys.modules['numba'] = None  # type: ignore[assignment]  # `import numba` -> ImportError
    try:
        spec.loader.exec_module(twin)
    finally:
        if hidden is None:
            del sys.modules['numba']
        else:
            sys.modules['numba'] = hidden
    _twins[module.__name__] = twin
    return twin


def condensed() -> ModuleType:
    """The polish's kernels to call now: compiled when ready, else their plain-Python twin."""
    if compiled_ready() or not condensed_kernels.AVAILABLE:
        return condensed_kernels
    return python_twin(condensed_kernels)


def _dispatchers() -> list:
    return [
        f
        for m in (ibvs_kernels, condensed_kernels)
        for f in vars(m).values()
        if hasattr(f, 'stats') and hasattr(f, 'py_func')
    ]


def cached() -> bool:
    """Whether numba's cache holds a current entry for every kernel: a load then, not a
    compile (an index left by an earlier install of other sources does not count)."""
    try:
        return all(d._cache._cache_file._load_index() for d in _dispatchers())
    except Exception:  # noqa: BLE001 - another numba's internals: not known to be cached
        return False


@dataclass(frozen=True)
class WarmUpReport:
    """What the warm-up did: seconds it took, kernels compiled (0: all loaded from the cache)."""

    seconds: float
    compiled: int
    error: str | None = None

    def text(self) -> str:
        if self.error is not None:
            return f'compiling the solver passes failed ({self.error}): numpy passes only'
        if self.compiled:
            return (
                f'compiled the solver passes in {self.seconds:.1f} s ({self.compiled} kernels, '
                'cached now): compiled passes from now on'
            )
        return f'solver passes: cache loaded in {self.seconds:.1f} s, compiled passes from now on'


def load_cached() -> WarmUpReport | None:
    """Load a current cache here and now (a second or a few): the compiled passes from the
    first step, as on every start but the first after an install, so a lock-step run stays
    the same run whatever the machine's load. None, and nothing done, when the cache is not
    current (then :class:`BackgroundWarmUp` compiles while the numpy passes serve) or the
    kernels are loaded or loading already."""
    with _start_lock:
        if not ibvs_kernels.AVAILABLE or _compiling.is_set() or _loaded() or not cached():
            return None
        t0, before = time.perf_counter(), _misses()
        try:
            ibvs_kernels.warm_up()
        except Exception:  # noqa: BLE001 - the background warm-up tries again
            return None
        return WarmUpReport(time.perf_counter() - t0, _misses() - before)


class BackgroundWarmUp:
    """The kernels compiled in a child process, then loaded here, on a daemon thread.

    The compile runs in its own interpreter: numba's compiler is Python, and on this thread it
    would hold the GIL for most of half a minute, slowing the control thread's numpy passes
    several times over. The child writes numba's cache; this process then loads it (a second
    or two). The child dies with the thread that started it (``PR_SET_PDEATHSIG``), so a node
    stopped during the compile leaves nothing behind.
    """

    def __init__(self, on_done: Callable[[WarmUpReport], None] | None = None) -> None:
        self.on_done = on_done
        self.report: WarmUpReport | None = None
        self.done = threading.Event()
        self._thread: threading.Thread | None = None
        self._child: subprocess.Popen | None = None

    def start(self) -> bool:
        """Start the warm-up; False (nothing to do) without numba, when the kernels are loaded
        in this process already or another warm-up is loading them."""
        with _start_lock:
            if not ibvs_kernels.AVAILABLE or _compiling.is_set() or _loaded():
                self.done.set()
                return False
            python_twin(condensed_kernels)  # before the thread: it hides numba while it runs
            _compiling.set()
        self._thread = threading.Thread(target=self._run, name='kernel-warm-up', daemon=True)
        self._thread.start()
        return True

    def stop(self) -> None:
        """End a compile still running (the node stops); the numpy passes stay in use."""
        child = self._child
        if child is not None and child.poll() is None:
            child.kill()

    def _run(self) -> None:
        t0 = time.perf_counter()
        compiled, error = 0, None
        try:
            compiled = self._compile_in_child()
            before = _misses()
            ibvs_kernels.warm_up()  # loads what the child cached (compiles what it did not)
            compiled += _misses() - before
        except Exception as exc:  # noqa: BLE001 - the numpy passes keep serving
            error = f'{type(exc).__name__}: {exc}'
        self.report = WarmUpReport(time.perf_counter() - t0, compiled, error)
        if error is None:
            _compiling.clear()
        self.done.set()
        if self.on_done is not None:
            self.on_done(self.report)

    def _compile_in_child(self) -> int:
        """Run :func:`compile_and_cache` in a child interpreter; the kernels it compiled."""
        self._child = subprocess.Popen(
            [sys.executable, '-c', f'import {__name__} as w; print(w.compile_and_cache())'],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_die_with_parent,
        )
        out, err = self._child.communicate()
        if self._child.returncode != 0:
            raise RuntimeError(
                f'the compiling process exited {self._child.returncode}: {err.strip()[-300:]}'
            )
        return int(out.split()[-1])


def begin(loaded: WarmUpReport | None, log: Callable[[str, bool], None]) -> BackgroundWarmUp:
    """A node's compiled passes: ``loaded`` (``load_cached()``, before the node joined the
    graph) or a background warm-up, the numpy passes serving until it ends. Each event is told
    through ``log(text, is_warning)``."""
    warm = BackgroundWarmUp(lambda report: log(report.text(), bool(report.error)))
    if loaded is not None:
        log(loaded.text(), False)
    elif warm.start():
        log(
            'loading the compiled solver passes from the cache (numpy passes until then)'
            if cached()
            else 'compiling the solver passes (first start only; numpy passes until then)',
            False,
        )
    return warm


def compile_and_cache() -> int:
    """Compile (or load) every kernel into numba's cache; the number compiled (cache misses)."""
    before = _misses()
    ibvs_kernels.warm_up()
    return _misses() - before


def _misses() -> int:
    return sum(sum(d.stats.cache_misses.values()) for d in _dispatchers())


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL when the thread that started it ends (Linux)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# the kernels ibvs_kernels.warm_up calls (their callees are compiled into them, inline)
_ENTRY_POINTS = {
    ibvs_kernels: (
        'rollout_cost', 'backward', 'forward', 'line_search', 'iterate', 'forward_rate',
        'rollout_rate', 'rate_value', 'line_search_rate', 'backward_rate', 'backward_dense',
    ),
    condensed_kernels: ('condensed', 'row_jacobians', 'active_set_step'),
}  # fmt: skip


def _loaded() -> bool:
    """Every kernel the solvers call has a compiled overload in this process already."""
    return all(getattr(m, n).signatures for m, names in _ENTRY_POINTS.items() for n in names)

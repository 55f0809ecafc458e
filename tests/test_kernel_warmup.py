"""While the compiled passes load in the background, the numpy passes serve (kernel_warmup.py).

No compiled kernel is called during a warm-up (the control thread would wait for numba's
compiler), the plans are those of the numpy passes exactly, and the same as the compiled
passes' to the solver's tolerance; once the warm-up ends the compiled passes are used again.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_core_ibvs_kernels import CFG, HI, LO, problem

from ibvs_ilqg_ros.core import condensed_kernels, ibvs_kernels, kernel_warmup
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.ilqg import _CompiledPasses, _passes, _PythonPasses, solve
from ibvs_ilqg_ros.core.mpc import MpcController, make_settings

pytestmark = pytest.mark.skipif(not ibvs_kernels.AVAILABLE, reason='numba not installed')


@pytest.fixture
def warming(monkeypatch):
    """A warm-up under way (the flag the background thread holds while it runs)."""
    ibvs_kernels.warm_up()  # loaded in this process: nothing may compile behind the test
    kernel_warmup._compiling.set()

    def refuse(*_a, **_k):
        raise AssertionError('a compiled kernel was called during the warm-up')

    for name in ('iterate', 'backward', 'forward', 'line_search', 'backward_dense'):
        monkeypatch.setattr(ibvs_kernels, name, refuse)
    for name in ('row_jacobians', 'active_set_step', 'condensed'):
        monkeypatch.setattr(condensed_kernels, name, refuse)
    yield
    kernel_warmup._compiling.clear()


def test_the_numpy_passes_serve_during_a_warm_up(warming) -> None:
    model, cost, e0, us = problem(0, True)
    s = make_settings(CFG)
    assert not kernel_warmup.compiled_ready()
    assert isinstance(_passes(model, cost, s, 3, 2), _PythonPasses)
    assert not _passes(model, cost, s, 3, 2).dense
    assert kernel_warmup.condensed().__name__.endswith('_python')


@pytest.mark.parametrize('seed', range(3))
def test_a_solve_during_a_warm_up_is_the_numpy_solve(seed: int, monkeypatch) -> None:
    from dataclasses import replace

    model, cost, e0, us = problem(seed, True)
    s = make_settings(CFG)
    numpy_plan = solve(model, cost, e0, us, replace(s, compiled=False), 0.0, 1.0, LO, HI)
    compiled_plan = solve(model, cost, e0, us, s, 0.0, 1.0, LO, HI)
    kernel_warmup._compiling.set()
    try:
        during = solve(model, cost, e0, us, s, 0.0, 1.0, LO, HI)
    finally:
        kernel_warmup._compiling.clear()
    np.testing.assert_array_equal(during.inputs, numpy_plan.inputs)
    np.testing.assert_allclose(during.inputs[0], compiled_plan.inputs[0], atol=1e-4)
    assert isinstance(_passes(model, cost, s, 3, 2), _CompiledPasses), 'compiled again after'


def test_a_robust_step_during_a_warm_up_calls_no_compiled_kernel(warming) -> None:
    """The whole robust step (box iLQG, the second guess, the pixel-bound polish) in plain
    Python and numpy: every compiled entry point raises in this test."""
    cfg = ControllerConfig.for_mode('robust')
    mpc = MpcController(cfg)
    res = mpc.solve(np.array([0.5, 0.1, 0.0]))
    assert res.success and res.u.shape == (2,) and all(math.isfinite(v) for v in res.u)


def test_warm_up_report_says_what_happened() -> None:
    assert 'cache loaded' in kernel_warmup.WarmUpReport(1.2, 0).text()
    assert 'compiled the solver passes in 40.0 s' in kernel_warmup.WarmUpReport(40.0, 28).text()
    failed = kernel_warmup.WarmUpReport(1.0, 0, 'RuntimeError: x').text()
    assert 'failed' in failed and 'numpy passes only' in failed

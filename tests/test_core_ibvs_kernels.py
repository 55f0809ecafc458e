"""The compiled passes of the IBVS problem (core/ibvs_kernels.py) against the Python passes over
the model's and the cost's interfaces: the same cost, gains, value expansion and trials, with
and without the augmented-Lagrangian rows, the input box and the second-order terms."""

from dataclasses import replace

import numpy as np
import pytest

from ibvs_ilqg_ros.core import ibvs_kernels
from ibvs_ilqg_ros.core.config import ControllerConfig
from ibvs_ilqg_ros.core.constrained import _AlCost
from ibvs_ilqg_ros.core.ilqg import (
    BackwardResult,
    NotPositiveDefinite,
    _CompiledPasses,
    _passes,
    _PythonPasses,
    solve,
)
from ibvs_ilqg_ros.core.model import ErrorModel
from ibvs_ilqg_ros.core.planner import make_cost, make_settings
from ibvs_ilqg_ros.core.visibility import pixel_constraints

pytestmark = pytest.mark.skipif(not ibvs_kernels.AVAILABLE, reason='numba is not installed')

CFG = ControllerConfig.for_mode('robust', N=15)
LO, HI = np.array([-1.0, -1.0]), np.array([1.0, 1.0])


def problem(seed: int, rows: bool):
    """A random valid trajectory of the robust problem; the AL cost with multipliers on some
    rows (and rows beyond their bound) when ``rows``."""
    rng = np.random.default_rng(seed)
    model = ErrorModel(CFG.T, CFG.h, CFG.target)
    base = make_cost(CFG)
    e0 = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.25, 0.05), rng.uniform(-1.0, 1.0)])
    us = rng.uniform(-1.0, 1.0, size=(CFG.N, 2))
    us[rng.random(CFG.N) < 0.3, 0] = 1.0  # some inputs on their bound
    cost = base
    if rows:
        target = np.asarray(CFG.target)
        cons = pixel_constraints(CFG.image_bounds(), target, origin=e0 + target, growth=0.1)
        some = rng.random((CFG.N + 1, cons.rows)) < 0.3
        lam = np.where(some, rng.uniform(0.0, 5.0, (CFG.N + 1, cons.rows)), 0.0)
        lam[0] = 0.0
        # rows with a large margin so that some are beyond their bound on the trajectory
        cons = replace(cons, d=cons.d - 150.0 * np.abs(cons.C).sum(axis=1) * 0.002)
        cost = _AlCost(base, cons, lam, 3.0)
    return model, cost, e0, us


def assert_same_pass(a, b, vxx: bool) -> None:
    """Two backward-pass results agree: gains, value expansion (``Vxx`` too if ``vxx``)."""
    ka, Ka = a.gains()
    kb, Kb = b.gains()
    np.testing.assert_allclose(ka, kb, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(Ka, Kb, rtol=1e-8, atol=1e-8 * (1 + np.max(np.abs(Kb))))
    np.testing.assert_allclose(a.Vx, b.Vx, rtol=1e-8, atol=1e-8)
    if vxx:
        np.testing.assert_allclose(a.Vxx, b.Vxx, rtol=1e-8, atol=1e-6)
    np.testing.assert_allclose(a.dV, b.dV, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize('rows', [False, True])
@pytest.mark.parametrize('second', [False, True])
@pytest.mark.parametrize('seed', range(4))
def test_compiled_passes_equal_the_python_passes(seed: int, second: bool, rows: bool) -> None:
    model, cost, e0, us = problem(seed, rows)
    settings = replace(make_settings(CFG), second_order=second)
    fast = _passes(model, cost, settings, 3, 2)
    slow = _PythonPasses(model, cost, second, 3, 2, False)
    assert isinstance(fast, _CompiledPasses)
    es_f, J_f, ok_f = fast.start(e0, us)
    es_s, J_s, ok_s = slow.start(e0, us)
    assert ok_f and ok_s
    np.testing.assert_allclose(es_f, es_s, rtol=0, atol=1e-14)
    assert J_f == pytest.approx(J_s, rel=1e-12, abs=1e-12)
    checked = 0
    for mu in (0.0, 1e-3, 1.0, 100.0, 1e4, 1e6):
        for bounds in ((None, None), (LO, HI)):
            bf = fast.backward(es_s, us, mu, *bounds)
            bs = slow.backward(es_s, us, mu, *bounds)
            assert type(bf) is type(bs)
            if isinstance(bs, NotPositiveDefinite):
                assert bf.step == bs.step
                assert bf.min_eig == pytest.approx(bs.min_eig, rel=1e-9, abs=1e-9)
                continue
            assert isinstance(bf, BackwardResult)
            checked += 1
            kf, Kf = bf.gains()
            ks, Ks = bs.gains()
            scale = 1.0 + np.max(np.abs(ks))
            np.testing.assert_allclose(kf, ks, rtol=1e-9, atol=1e-9 * scale)
            np.testing.assert_allclose(Kf, Ks, rtol=1e-9, atol=1e-9 * (1.0 + np.max(np.abs(Ks))))
            np.testing.assert_allclose(bf.dV, bs.dV, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(bf.Vx, bs.Vx, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(bf.Vxx, bs.Vxx, rtol=1e-9, atol=1e-6)
            assert bf.n_clamped == bs.n_clamped
            assert bf.step_norm == pytest.approx(bs.step_norm, rel=1e-9, abs=1e-12)
            for alpha in (1.0, 0.25):
                xf, uf, Jf = fast.forward(e0, bf, alpha, *bounds)
                xs, us_s, Js = slow.forward(e0, bs, alpha, *bounds)
                if np.isfinite(Js):  # a valid trial: the same one
                    np.testing.assert_allclose(uf, us_s, rtol=1e-9, atol=1e-9 * scale)
                    np.testing.assert_allclose(xf, xs, rtol=1e-9, atol=1e-9 * scale)
                    assert Jf == pytest.approx(Js, rel=1e-8, abs=1e-8)
                else:  # rejected by both
                    assert not np.isfinite(Jf)
    assert checked > 0


def test_the_compiled_passes_run_only_where_they_apply() -> None:
    """The IBVS model with the Lorentzian cost (with or without rows) gets them; the quadratic
    cost, a per-step row set and ``compiled = False`` get the Python passes."""
    model, cost, e0, us = problem(0, True)
    s = make_settings(CFG)
    assert isinstance(_passes(model, make_cost(CFG), s, 3, 2), _CompiledPasses)
    assert isinstance(_passes(model, cost, s, 3, 2), _CompiledPasses)
    assert isinstance(_passes(model, cost, replace(s, compiled=False), 3, 2), _PythonPasses)
    quad = make_cost(CFG.replace(cost='quadratic'))
    assert isinstance(_passes(model, quad, s, 3, 2), _PythonPasses)
    per_step = replace(
        cost.cons,
        C=np.broadcast_to(cost.cons.C, (CFG.N + 1, 5, 3)).copy(),
        d=np.broadcast_to(cost.cons.d, (CFG.N + 1, 5)).copy(),
    )
    stepwise = _AlCost(cost.base, per_step, cost.lam, 3.0)
    assert isinstance(_passes(model, stepwise, s, 3, 2), _PythonPasses)


@pytest.mark.parametrize('seed', range(3))
def test_a_solve_gives_the_same_plan_either_way(seed: int) -> None:
    """Whole box-constrained solves from the same guess: the same plan (to the tolerance the
    solver converges to) and the same first input."""
    model, cost, e0, us = problem(seed, True)
    s = make_settings(CFG)
    a = solve(model, cost, e0, us, s, 0.0, 1.0, LO, HI)
    b = solve(model, cost, e0, us, replace(s, compiled=False), 0.0, 1.0, LO, HI)
    assert a.success and b.success
    assert a.cost == pytest.approx(b.cost, rel=1e-7, abs=1e-7)
    np.testing.assert_allclose(a.inputs[0], b.inputs[0], atol=1e-4)


@pytest.mark.parametrize('seed', range(3))
@pytest.mark.parametrize('budget', [None, 'deadline'])
def test_the_compiled_iterations_are_the_python_loop_bit_for_bit(
    seed: int, budget, monkeypatch
) -> None:
    """``ibvs_kernels.iterate`` (the whole iteration loop in one call) against ``ilqg._iterate``
    over the same compiled passes: the same plan, cost, iterations, regularisation, message and
    cost history, exactly; under a deadline too (one compiled call per iteration)."""
    model, cost, e0, us = problem(seed, True)
    s = replace(make_settings(CFG), max_iterations=40)
    deadline = None if budget is None else float('inf')
    a = solve(model, cost, e0, us, s, 0.0, 1.0, LO, HI, deadline)
    monkeypatch.delattr(_CompiledPasses, 'iterate')
    b = solve(model, cost, e0, us, s, 0.0, 1.0, LO, HI, deadline)
    assert a.iterations > 1
    np.testing.assert_array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(a.states, b.states)
    assert (a.cost, a.iterations, a.accepted, a.mu, a.delta, a.message, a.converged) == (
        b.cost, b.iterations, b.accepted, b.mu, b.delta, b.message, b.converged,
    )  # fmt: skip
    assert a.costs == b.costs


def test_warm_up_runs_every_kernel() -> None:
    """The node's start-up call leaves every kernel compiled (loaded) for float64 arrays."""
    assert ibvs_kernels.warm_up() >= 0.0
    kernels = (
        ibvs_kernels.rollout_cost,
        ibvs_kernels.backward,
        ibvs_kernels.forward,
        ibvs_kernels.forward_rate,
        ibvs_kernels.rollout_rate,
        ibvs_kernels.rate_value,
        ibvs_kernels.backward_rate,
    )
    for kernel in kernels:
        assert kernel.signatures, kernel
    model, cost, e0, us = problem(1, True)
    assert _passes(model, cost, make_settings(CFG), 3, 2).start(e0, us)[2]


@pytest.mark.parametrize('second', [False, True])
@pytest.mark.parametrize('seed', range(4))
def test_compiled_dense_pass_equals_the_general_pass_on_the_rate_model(
    seed: int, second: bool
) -> None:
    """Five states (the last input joins the state, core/rate_plan.py), boxed rates, the AL rows
    on pixels and velocities: the compiled general recursion gives the numpy one's gains."""
    from ibvs_ilqg_ros.core.constrained import LinearStateConstraints
    from ibvs_ilqg_ros.core.ilqg import _backward_dense, backward_pass, rollout
    from ibvs_ilqg_ros.core.rate_plan import RateCost, RateModel, velocity_constraints

    rng = np.random.default_rng(seed)
    model = RateModel(ErrorModel(CFG.T, CFG.h, CFG.target))
    cost0 = RateCost(make_cost(CFG), model)
    target = np.asarray(CFG.target)
    rows = LinearStateConstraints.stack(
        pixel_constraints(CFG.image_bounds(), target, n=5), velocity_constraints(LO, HI)
    )
    lam = np.where(rng.random((CFG.N + 1, rows.rows)) < 0.3, 2.0, 0.0)
    lam[0] = 0.0
    cost = _AlCost(cost0, rows, lam, 5.0)
    z0 = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.05), rng.uniform(-1, 1), 0.4, -0.2])
    dus = rng.uniform(-0.15, 0.15, size=(CFG.N, 2))
    dus[rng.random(CFG.N) < 0.3, 1] = 0.15  # some rates on their bound
    zs = rollout(model, z0, dus)
    fe, fu = model.jacobians(zs[:-1], dus)
    fee, fue = model.hessians(zs[:-1], dus) if second else (None, None)
    st, tm = cost.stage(zs[:-1], dus), cost.terminal(zs[-1])
    rlo, rhi = np.array([-0.15, -0.3]), np.array([0.15, 0.3])
    compared = 0
    for mu in (0.0, 1e-2, 1.0, 1e2, 1e4, 1e6, 1e8):
        for bounds in ((None, None), (rlo, rhi)):
            a = _backward_dense(fe, fu, st, tm, mu, dus, *bounds, fee, fue)
            b = backward_pass(fe, fu, st, tm, mu, dus, *bounds, fee, fue)
            assert type(a) is type(b)
            if isinstance(b, NotPositiveDefinite):
                assert a.step == b.step
                assert a.min_eig == pytest.approx(b.min_eig, rel=1e-9, abs=1e-9)
                continue
            compared += 1
            assert_same_pass(a, b, vxx=True)
            assert a.n_clamped == b.n_clamped
    assert compared > 0


@pytest.mark.parametrize('second', [False, True])
@pytest.mark.parametrize('seed', range(3))
def test_compiled_rate_passes_equal_the_python_passes(seed: int, second: bool) -> None:
    """The rate model's compiled passes (derivatives inline) against the numpy ones: cost,
    gains, value expansion and trials."""
    from ibvs_ilqg_ros.core.constrained import LinearStateConstraints
    from ibvs_ilqg_ros.core.ilqg import _CompiledRatePasses
    from ibvs_ilqg_ros.core.rate_plan import RateCost, RateModel, velocity_constraints

    rng = np.random.default_rng(10 + seed)
    model = RateModel(ErrorModel(CFG.T, CFG.h, CFG.target))
    target = np.asarray(CFG.target)
    rows = LinearStateConstraints.stack(
        pixel_constraints(CFG.image_bounds(), target, n=5), velocity_constraints(LO, HI)
    )
    lam = np.where(rng.random((CFG.N + 1, rows.rows)) < 0.3, 2.0, 0.0)
    lam[0] = 0.0
    cost = _AlCost(RateCost(make_cost(CFG), model), rows, lam, 5.0)
    z0 = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.05), rng.uniform(-1, 1), 0.9, -0.2])
    dus = rng.uniform(-0.15, 0.15, size=(CFG.N, 2))
    s = replace(make_settings(CFG), second_order=second)
    fast = _passes(model, cost, s, 5, 2)
    slow = _PythonPasses(model, cost, second, 5, 2, False)
    assert isinstance(fast, _CompiledRatePasses)
    zf, Jf, okf = fast.start(z0, dus)
    zs, Js, oks = slow.start(z0, dus)
    assert okf and oks
    np.testing.assert_allclose(zf, zs, rtol=1e-14, atol=1e-14)
    assert Jf == pytest.approx(Js, rel=1e-12, abs=1e-12)
    rlo, rhi = np.array([-0.15, -0.3]), np.array([0.15, 0.3])
    compared = 0
    for mu in (0.0, 1e-2, 1.0, 1e2, 1e4, 1e6, 1e8, 1e10, 1e12):
        for bounds in ((None, None), (rlo, rhi)):
            a = fast.backward(zs, dus, mu, *bounds)
            b = slow.backward(zs, dus, mu, *bounds)
            assert type(a) is type(b)
            if isinstance(b, NotPositiveDefinite):
                assert a.step == b.step
                continue
            compared += 1
            assert_same_pass(a, b, vxx=False)
            for alpha in (1.0, 0.3):
                xa, ua, Ja = fast.forward(z0, a, alpha, *bounds)
                xb, ub, Jb = slow.forward(z0, b, alpha, *bounds)
                if np.isfinite(Jb):
                    np.testing.assert_allclose(ua, ub, rtol=1e-8, atol=1e-10)
                    np.testing.assert_allclose(xa, xb, rtol=1e-8, atol=1e-10)
                    assert Ja == pytest.approx(Jb, rel=1e-9, abs=1e-9)
                else:
                    assert not np.isfinite(Ja)
    assert compared > 0


# instances on which the rate solve iterates (at seeds 2 and 3 its Q_uu stays indefinite up to
# mu_max: one iteration, nothing to compare)
@pytest.mark.parametrize('seed', [0, 1, 4])
def test_the_compiled_line_searches_are_the_python_loop_bit_for_bit(seed: int, monkeypatch) -> None:
    """``line_search`` and ``line_search_rate`` (every trial step in one call) against the loop
    of ``ilqg._iterate`` over the same compiled forward passes: the same solves, exactly, for
    the IBVS model and for the rate model."""
    from ibvs_ilqg_ros.core.constrained import LinearStateConstraints
    from ibvs_ilqg_ros.core.ilqg import _CompiledRatePasses
    from ibvs_ilqg_ros.core.rate_plan import RateCost, RateModel, velocity_constraints

    rng = np.random.default_rng(20 + seed)
    rate = RateModel(ErrorModel(CFG.T, CFG.h, CFG.target))
    rows = LinearStateConstraints.stack(
        pixel_constraints(CFG.image_bounds(), np.asarray(CFG.target), n=5),
        velocity_constraints(LO, HI),
    )
    lam = np.where(rng.random((CFG.N + 1, rows.rows)) < 0.3, 2.0, 0.0)
    lam[0] = 0.0
    rate_cost = _AlCost(RateCost(make_cost(CFG), rate), rows, lam, 5.0)
    z0 = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.05), rng.uniform(-1, 1), 0.4, -0.2])
    dus = rng.uniform(-0.15, 0.15, size=(CFG.N, 2))
    rlo, rhi = np.array([-0.15, -0.3]), np.array([0.15, 0.3])
    model, cost, e0, us = problem(seed, True)
    s = replace(make_settings(CFG), max_iterations=40)
    cases = [(model, cost, e0, us, LO, HI), (rate, rate_cost, z0, dus, rlo, rhi)]

    def solves():
        return [solve(m, c, x0, u, s, 0.0, 1.0, lo, hi) for m, c, x0, u, lo, hi in cases]

    compiled = solves()
    monkeypatch.delattr(_CompiledPasses, 'iterate')  # the Python loop, compiled line search
    searched = solves()
    monkeypatch.delattr(_CompiledPasses, 'line_search')
    monkeypatch.delattr(_CompiledRatePasses, 'line_search')
    looped = solves()  # one compiled forward pass per trial step
    for a, b, c in zip(compiled, searched, looped, strict=True):
        assert b.iterations > 1
        for x in (a, b):
            np.testing.assert_array_equal(x.inputs, c.inputs)
            assert (x.cost, x.iterations, x.mu, x.message, x.costs) == (
                c.cost, c.iterations, c.mu, c.message, c.costs,
            )  # fmt: skip

"""The compiled allocator kernel (allocator/_fastpath.c) against the numpy path.

Both compute the same allocation in the same order, so they must agree to
rounding on every field, for every structure the Allocator takes: K = 1-4,
any compensating set, torque limits on some joints of some arms (fixed limits
on arms outside C), internal limits on some components, scalar and per-axis
alpha, fixed alpha, any orientation and load shares. Input the kernel does not
take goes to the numpy path, which then raises or answers as it always did.
"""

from __future__ import annotations

import shutil
import sys
import time

import numpy as np
import pytest

from allocator import Allocator, ArmConfig
from allocator.native import disabled, fastpath
from benchmarks import family

FIELDS = ("alpha", "wrenches", "internal", "object_wrench", "residual", "analytic_wrenches",
          "max_limit_ratio")

pytestmark = pytest.mark.skipif(disabled() or (shutil.which("cc") is None and shutil.which("gcc") is None),
                                reason="no C compiler, or COOPLOAD_NO_KERNEL: the numpy path runs alone")


def test_the_kernel_builds_and_loads():
    assert fastpath() is not None
    arms = [ArmConfig("a", False, 7, (100.0,) * 7), ArmConfig("b", True, 7, (100.0,) * 7)]
    assert Allocator(arms)._kernel is not None


class _Counter:
    """Counts the allocations that went the numpy way."""

    def __init__(self, alloc):
        self.n = 0
        self._inner = alloc._allocate_numpy
        alloc._allocate_numpy = self

    def __call__(self, *args):
        self.n += 1
        return self._inner(*args)


def _same(a, b, context):
    assert a.status == b.status, context
    assert a.active_limits == b.active_limits, context
    assert [v["name"] for v in a.violations] == [v["name"] for v in b.violations], context
    for name in FIELDS:
        x, y = np.asarray(getattr(a, name), float), np.asarray(getattr(b, name), float)
        assert x.shape == y.shape, (context, name)
        scale = max(1.0, float(np.max(np.abs(y))) if y.size else 1.0)
        assert np.all(np.abs(x - y) <= 1e-9 * scale), (context, name, float(np.max(np.abs(x - y))))
    for t, u in zip(a.torques, b.torques):
        assert (t is None) == (u is None), context
        if t is not None:
            assert np.allclose(t, u, rtol=0, atol=1e-9 * max(1.0, float(np.max(np.abs(u))))), context


def _numpy_twin(alloc_kwargs, arms):
    twin = Allocator(arms, **alloc_kwargs)
    twin._kernel = None  # the numpy path alone
    return twin


def _random_structure(rng):
    k = int(rng.integers(1, 5))
    comp = rng.uniform(size=k) < 0.6
    if not comp.any():
        comp[rng.integers(k)] = True
    arms, jac, bias = [], [], []
    for i in range(k):
        n = int(rng.integers(6, 8))
        lim = rng.uniform(10, 150, n)
        lim[rng.uniform(size=n) < 0.3] = np.inf  # some joints unlimited
        with_robot = rng.uniform() < 0.85
        arms.append(ArmConfig(f"arm{i}", bool(comp[i]), n, tuple(lim) if with_robot else None,
                              float(rng.uniform(0.5, 2)), float(rng.uniform(0.5, 2))))
        jac.append(rng.normal(scale=0.6, size=(6, n)) if with_robot else None)
        bias.append(rng.normal(scale=5, size=n) if with_robot else None)
    internal = None
    if rng.uniform() < 0.5:
        f, t = rng.uniform(5, 40, 3), rng.uniform(1, 10, 3)
        f[rng.uniform(size=3) < 0.3] = np.inf
        internal = (tuple(f), tuple(t))
    return arms, jac, bias, internal


def test_random_structures_match_the_numpy_path():
    rng = np.random.default_rng(11)
    compiled_answers = 0
    for trial in range(300):
        arms, jac, bias, internal = _random_structure(rng)
        k = len(arms)
        per_axis = rng.uniform() < 0.3
        fixed = rng.uniform() < 0.2
        method = "analytic" if rng.uniform() < 0.25 else "qp"
        kw = dict(method=method, solver="daqp", alpha_mode="per_axis" if per_axis else "scalar",
                  internal_limit=internal, fixed_alpha=fixed)
        alloc, twin = Allocator(arms, **kw), _numpy_twin(kw, arms)
        counter = _Counter(alloc)
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        for tick in range(2):
            grasps = rng.normal(0, 0.3, (k, 3))
            dist = rng.normal(0, 15, (k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
            fo = rng.normal(0, 20, 6)
            alpha = None
            if fixed or (method == "analytic" and rng.uniform() < 0.5):
                alpha = rng.uniform(0, 1, 6) if per_axis and rng.uniform() < 0.5 else float(rng.uniform())
            args = (fo, grasps, dist, jac, bias, rot if rng.uniform() < 0.7 else None, alpha)
            before = counter.n
            got = alloc.allocate(*args)
            want = twin.allocate(*args)
            _same(got, want, (trial, tick, kw))
            if got.status == "optimal":  # the kernel answers every feasible tick itself
                assert counter.n == before, (trial, tick, kw)
                compiled_answers += 1
    assert compiled_answers >= 300


@pytest.mark.parametrize("solver", ["daqp", "quadprog", "proxsuite", "piqp"])
def test_family_matches_the_numpy_path(solver):
    problems = family.generate(per_regime=3, seed=5)["problems"]
    for p in problems:
        for method in ("qp", "analytic"):
            alloc = family.make_allocator(p, method=method, solver=solver)
            twin = family.make_allocator(p, method=method, solver=solver)
            twin._kernel = None
            a = family.tick_arrays(p)
            for _ in range(2):
                _same(alloc.allocate(*a), twin.allocate(*a), (p["regime"], method, solver))


def _pair():
    rng = np.random.default_rng(2)
    arms = [ArmConfig("arm1", False, 7, (80.0,) * 7), ArmConfig("arm2", True, 7, (30.0,) * 7)]
    jac = [rng.normal(scale=0.5, size=(6, 7)) for _ in range(2)]
    bias = [rng.normal(scale=5, size=7) for _ in range(2)]
    fo = np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])
    grasps = np.array([[-0.3, 0, 0], [0.3, 0, 0]])
    dist = np.zeros((2, 6))
    dist[0, :3] = [25.0, 0, 0]
    return arms, (fo, grasps, dist, jac, bias, np.eye(3))


def test_other_array_forms_give_the_same_answer():
    arms, (fo, grasps, dist, jac, bias, rot) = _pair()
    alloc = Allocator(arms)
    want = alloc.allocate(fo, grasps, dist, jac, bias, rot)
    forms = [
        (list(fo), grasps.tolist(), dist.tolist(), jac, bias, rot.tolist()),  # lists
        (fo.astype(np.float32).astype(float), grasps.ravel(), dist.ravel(), tuple(jac), tuple(bias), rot),
        (fo, np.asfortranarray(grasps), np.asfortranarray(dist), [np.asfortranarray(j) for j in jac],
         bias, np.asfortranarray(rot)),
        (fo, grasps, dist, [j.astype(np.float32) for j in jac], bias, rot),
    ]
    for form in forms:
        got = alloc.allocate(*form)
        tol = 1e-5 if form[3][0].dtype == np.float32 else 1e-12
        assert got.status == want.status and abs(got.alpha - want.alpha) <= tol
        assert np.allclose(got.wrenches, want.wrenches, atol=tol * 100)


@pytest.mark.parametrize("case", ["short wrench", "grasps", "missing jacobian", "jacobian rows",
                                  "bias length", "alpha size"])
def test_bad_input_raises_as_the_numpy_path_does(case):
    arms, (fo, grasps, dist, jac, bias, rot) = _pair()
    args = dict(desired_wrench=fo, grasps=grasps, disturbances=dist, jacobians=jac, biases=bias,
                object_rotation=rot)
    fixed = case == "alpha size"
    if case == "short wrench":
        args["desired_wrench"] = fo[:5]
    elif case == "grasps":
        args["grasps"] = grasps[:, :2]
    elif case == "missing jacobian":
        args["jacobians"] = [jac[0], None]
    elif case == "jacobian rows":
        args["jacobians"] = [jac[0], jac[1][:5]]
    elif case == "bias length":
        args["biases"] = [bias[0], bias[1][:6]]
    else:
        args["alpha"] = [0.5, 0.5]
    compiled = Allocator(arms, fixed_alpha=fixed)
    reference = _numpy_twin(dict(fixed_alpha=fixed), arms)
    with pytest.raises(Exception) as want:
        reference.allocate(**args)
    with pytest.raises(want.type):
        compiled.allocate(**args)


def test_the_kernel_keeps_no_references_and_results_own_their_memory():
    arms, args = _pair()
    alloc = Allocator(arms)
    counts = [sys.getrefcount(a) for a in args[:3]] + [sys.getrefcount(a) for a in args[3] + args[4]]
    first = alloc.allocate(*args)
    kept = first.wrenches.copy()
    for _ in range(500):
        alloc.allocate(*args)
    assert counts == [sys.getrefcount(a) for a in args[:3]] + [sys.getrefcount(a) for a in args[3] + args[4]]
    assert np.array_equal(first.wrenches, kept)  # a later tick did not write into an old result
    for name in ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches"):
        assert getattr(first, name).flags.owndata


def test_out_of_order_calls_are_refused():
    arms, args = _pair()
    kernel = Allocator(arms)._kernel
    with pytest.raises(RuntimeError):
        kernel.finish(0.0, 0)
    with pytest.raises(RuntimeError):
        kernel.after_qp(np.zeros(0))
    assert kernel.assemble(*args, None) == 1
    with pytest.raises(RuntimeError):
        kernel.after_qp(np.zeros(0))


def test_infeasible_and_failed_solves_take_the_numpy_path():
    arms, args = _pair()
    tight = [arms[0], ArmConfig("arm2", True, 7, (1e-3,) * 7)]  # even alpha = 0 breaks it
    alloc = Allocator(tight)
    counter = _Counter(alloc)
    res = alloc.allocate(*args)
    assert res.status == "infeasible" and res.conflicts and counter.n == 1


def test_solve_time_is_measured():
    arms, args = _pair()
    t = time.perf_counter()
    res = Allocator(arms).allocate(*args)
    assert 0 < res.solve_time_us <= (time.perf_counter() - t) * 1e6


def test_daqp_leaves_its_sense_array_alone():
    """The DAQP backend reuses its sense array without resetting it."""
    import daqp

    rng = np.random.default_rng(4)
    for _ in range(50):
        n, m = 4, 12
        A = rng.normal(size=(m, n))
        upper = np.concatenate([np.ones(n), rng.uniform(0.1, 1, m)])
        lower = np.concatenate([-np.ones(n), np.full(m, -1e20)])
        sense = np.zeros(n + m, dtype=np.int32)
        x, _, flag, _ = daqp.solve(np.zeros((n, n)), rng.normal(size=n), A, upper, lower, sense,
                                   eps_prox=1e-3)
        assert flag == 1 and not sense.any()


def test_an_interrupt_during_the_solve_is_not_swallowed(monkeypatch):
    import allocator.solvers.daqp_backend as daqp_backend

    arms, args = _pair()
    alloc = Allocator(arms)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(daqp_backend.daqp, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        alloc.allocate(*args)
    monkeypatch.undo()
    assert alloc.allocate(*args).status == "optimal"  # and the kernel is usable again


def test_stage_two_back_off_matches_the_numpy_path(monkeypatch):
    """A backend that refuses every first stage-2 solve: both paths back alpha off by 1e-7."""
    from allocator.solvers import daqp_backend
    from allocator.solvers.base import RawResult

    real_call = daqp_backend.DaqpBackend._call
    refused = {"n": 0}

    def refusing(self, H, q, A, settings):
        if H is not self._zero_hessian:  # a stage-2 QP
            refused["n"] += 1
            if refused["n"] % 2:
                return RawResult(None, "failed")
        return real_call(self, H, q, A, settings)

    monkeypatch.setattr(daqp_backend.DaqpBackend, "_call", refusing)
    problems = [p for p in family.generate(per_regime=4, seed=9)["problems"] if p["regime"] == "share_k3"]
    for p in problems:
        alloc = family.make_allocator(p)
        twin = family.make_allocator(p)
        twin._kernel = None
        a = family.tick_arrays(p)
        got, want = alloc.allocate(*a), twin.allocate(*a)
        _same(got, want, p["regime"])
        if p["ref_status"] == "optimal" and float(np.max(p["ref_alpha"])) > 1e-6:
            assert abs(got.alpha - float(p["ref_alpha"][0])) <= 2e-7  # backed off by at most 1e-7
    assert refused["n"] >= 2 * len(problems)

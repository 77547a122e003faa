"""The optimised hot path against independent references.

Benchmark-family problems (every regime, warm second ticks, fixed alpha): judged
by the benchmark's own criterion, alpha against a HiGHS LP in full variables and
every residual from first principles (benchmarks/reference.py). The analytic
path against the cached closed form (benchmarks/closed_form.py). Random K-arm
problems without robots against tests/reference.py.
"""

from __future__ import annotations

import time

import numpy as np
import pytest


from coopload.core import Allocator, ArmConfig
from coopload.core.compensation import CompensationPlan, compensator_sets
from coopload.core.grasp import GraspMatrixBuilder, grasp_matrix, share_weights, wrench_rotation
from benchmarks import family, reference
from benchmarks.closed_form import ClosedFormAnalytic
from benchmarks.solvers_bench import judge

from .reference import G_of, reference_alpha, reference_wrenches, weighted_pinv

TOL = 1e-9


def _close(a, b, what, scale=None):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if scale is None:
        scale = max(1.0, float(np.max(np.abs(b))) if b.size else 1.0)
    assert a.shape == b.shape, what
    assert np.all(np.abs(a - b) <= TOL * scale), (what, np.max(np.abs(a - b)))


@pytest.fixture(scope="module")
def problems():
    return family.generate(per_regime=4, seed=7, regimes=family.RIGID_REGIMES)["problems"]


def _pair(p, cls, **kw):
    arms = [ArmConfig(name=f"arm{i + 1}", compensates=bool(p["compensates"][i]), n_joints=7,
                      torque_limit=tuple(p["torque_limit"][i]), mass_share=p["mass_share"][i],
                      inertia_share=p["inertia_share"][i]) for i in range(p["k"])]
    il = p.get("internal_limit")
    return cls(arms, alpha_mode=p["alpha_mode"],
               internal_limit=None if il is None else (tuple(il[0]), tuple(il[1])), **kw)


@pytest.mark.parametrize("solver", ["daqp", "proxsuite", "quadprog"])
def test_family_meets_the_independent_reference(problems, solver):
    for p in problems:
        a = family.tick_arrays(p)
        alloc = _pair(p, Allocator, solver=solver)
        for _ in range(2):  # a warm second tick too
            verdict = judge(p, alloc.allocate(*a))
            assert verdict["ok"], (p["regime"], verdict)


def test_analytic_matches_the_closed_form(problems):
    for p in problems:
        a = family.tick_arrays(p)
        res = _pair(p, Allocator, method="analytic").allocate(*a)
        wrenches, torques, internal, object_wrench, residual, ratio = ClosedFormAnalytic(p)(*a)
        scale = max(1.0, float(np.max(np.abs(wrenches))))
        _close(res.wrenches, wrenches, "wrenches", scale)
        _close(res.internal, internal, "internal", scale)
        _close(res.object_wrench, object_wrench, "object_wrench", scale)
        _close(res.residual, residual, "residual", scale)
        for t, u in zip(res.torques, torques):
            _close(t, u, "torques")
        assert abs(res.max_limit_ratio - ratio) <= TOL * max(1.0, ratio)


def test_fixed_alpha_keeps_alpha_and_meets_the_limits(problems):
    checked = 0
    for p in problems:
        if p["ref_status"] != "optimal":
            continue
        checked += 1
        a = family.tick_arrays(p)
        alpha = 0.5 * np.asarray(p["ref_alpha"], float)  # below alpha*: feasible
        alloc = _pair(p, Allocator, solver="daqp", fixed_alpha=True)
        res = alloc.allocate(*a, alpha=alpha if p["alpha_mode"] == "per_axis" else float(alpha[0]))
        assert res.status == "optimal"
        _close(np.atleast_1d(res.alpha), alpha if p["alpha_mode"] == "per_axis" else alpha[:1], "alpha")
        assert reference.check(p, res.wrenches, res.alpha)["primal"] <= 1e-6
    assert checked >= len(problems) // 2


def test_random_k_arms_without_robots():
    """Internal limits only (no joint model), identity orientation, random shares."""
    rng = np.random.default_rng(3)
    checked = 0
    for trial in range(40):
        k = int(rng.integers(2, 5))
        comp = list(rng.uniform(size=k) < 0.7)
        comp[0] = True
        shares = rng.uniform(0.5, 2, (k, 2))
        arms = [ArmConfig(name=f"a{i}", compensates=bool(comp[i]), mass_share=float(shares[i, 0]),
                          inertia_share=float(shares[i, 1])) for i in range(k)]
        grasps = rng.normal(0, 0.3, (k, 3))
        dist = rng.normal(0, 20, (k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
        fo = rng.normal(0, 20, 6)
        bound = np.full(6, rng.uniform(10, 40))
        p = dict(grasps=grasps, J=[None] * k, b=[None] * k, dist=dist, comp=comp, fo=fo,
                 tau_max=[None] * k, internal=bound, w=np.repeat(shares, 3, axis=1).ravel())
        ref = reference_alpha(p)
        res = Allocator(arms, solver="daqp", internal_limit=(tuple(bound[:3]), tuple(bound[3:]))).allocate(
            fo, grasps, dist)
        if ref is None:
            assert res.status == "infeasible"
            continue
        assert res.status == "optimal" and abs(res.alpha - ref) <= 1e-7
        f_ref = reference_wrenches(p, res.alpha)
        _close(res.wrenches.ravel(), f_ref, "wrenches", 1e3 * max(1.0, float(np.max(np.abs(f_ref)))))
        checked += 1
    assert checked >= 20


def test_grasp_matrix_builder_and_compensation_plan():
    rng = np.random.default_rng(5)
    for k in (1, 2, 3, 5):
        build = GraspMatrixBuilder(k)
        for _ in range(3):
            r = rng.normal(size=(k, 3))
            assert np.array_equal(build(r), grasp_matrix(r))
    checked = 0
    for trial in range(100):
        k = int(rng.integers(2, 5))
        comp = rng.uniform(size=k) < 0.6
        r = rng.normal(size=(k, 3))
        fe = rng.normal(size=(k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
        w = share_weights(rng.uniform(0.5, 2, k), rng.uniform(0.5, 2, k))
        g = grasp_matrix(r)
        r6 = wrench_rotation(np.linalg.qr(rng.normal(size=(3, 3)))[0])
        sets = compensator_sets(comp)
        for per_axis in (False, True):
            # N(alpha) = B alpha from its definition: -sum_d G^W_{C_d} [R6 diag(alpha) R6^T] G_d F_d^ext
            b_ref = np.zeros((6 * k, 6 if per_axis else 1))
            for d in range(k):
                if not sets[d] or not fe[d].any():
                    continue
                cols = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in sets[d]])
                wd = G_of(r)[:, 6 * d : 6 * d + 6] @ fe[d]
                u = r6 @ np.diag(r6.T @ wd) if per_axis else wd[:, None]
                b_ref[cols] -= weighted_pinv(G_of(r)[:, cols], w[cols]) @ u
            got = CompensationPlan(comp, w, per_axis)(g, fe, r6 if per_axis else None)
            _close(got.b, b_ref, "compensation")
            checked += 1
    assert checked == 200


@pytest.mark.parametrize("solver", ["proxsuite", "osqp", "daqp", "quadprog", "clarabel", "piqp", "casadi"])
def test_backends_leave_the_reused_arrays_alone(problems, solver):
    """q, lb and ub are built once per structure and handed to every solve."""
    for p in problems[::3]:
        alloc = _pair(p, Allocator, solver=solver)
        saved = [v.copy() for v in (alloc._q1, alloc._lb, alloc._ub)]
        for _ in range(2):
            alloc.allocate(*family.tick_arrays(p))
        for v, s in zip((alloc._q1, alloc._lb, alloc._ub), saved):
            assert np.array_equal(v, s)


def test_casadi_time_limit_is_per_call_not_per_lifetime(problems):
    """CasADi's HiGHS keeps its run time across calls; the backend must not time out after N ticks."""
    p = next(q for q in problems if q["regime"] == "torque")
    arms = [ArmConfig(name=f"arm{i + 1}", compensates=bool(p["compensates"][i]), n_joints=7,
                      torque_limit=tuple(p["torque_limit"][i])) for i in range(p["k"])]
    # a limit no single call comes near, even on a loaded machine, but that the calls' summed time
    # passes many times over: a lifetime clock would time out part-way
    limit = 0.05
    # per-axis alpha on the numpy path: each tick solves an LP (alpha alone needs no solve, and the
    # kernel answers repeated ticks on the kept working set)
    alloc = Allocator(arms, solver="casadi", time_limit_s=limit, alpha_mode="per_axis")
    alloc._kernel = None
    a = family.tick_arrays(p)
    t0 = time.perf_counter()
    statuses = [alloc.allocate(*a).status for _ in range(1000)]
    assert time.perf_counter() - t0 > 3 * limit  # the lifetime total did pass the limit
    assert statuses.count("optimal") == 1000

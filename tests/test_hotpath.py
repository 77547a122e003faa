"""The optimised hot path returns what the straightforward implementation did.

benchmarks/baseline is a frozen copy of the allocator's core before the
performance work; on random problems of the benchmark family (every regime,
every method, fixed alpha too) and on random K-arm problems without robots,
both must agree to 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest


from allocator import Allocator, ArmConfig
from allocator.compensation import CompensationPlan, compensation
from allocator.grasp import GraspMatrixBuilder, grasp_matrix, share_weights, wrench_rotation
from benchmarks import family
from benchmarks.baseline import BaselineAllocator

TOL = 1e-9


def _close(a, b, what, scale=None):
    a, b = np.asarray(a, float), np.asarray(b, float)
    if scale is None:
        scale = max(1.0, float(np.max(np.abs(b))) if b.size else 1.0)
    assert a.shape == b.shape, what
    assert np.all(np.abs(a - b) <= TOL * scale), (what, np.max(np.abs(a - b)))


def _same(r, s):
    assert r.status == s.status
    _close(r.alpha, s.alpha, "alpha")
    scale = max(1.0, float(np.max(np.abs(s.wrenches))), float(np.max(np.abs(s.object_wrench))))
    for field in ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches"):
        _close(getattr(r, field), getattr(s, field), field, scale)
    for t, u in zip(r.torques, s.torques):
        assert (t is None) == (u is None)
        if t is not None:
            _close(t, u, "torques")
    assert abs(r.max_limit_ratio - s.max_limit_ratio) <= TOL * max(1.0, s.max_limit_ratio)
    assert r.active_limits == s.active_limits
    assert [v["name"] for v in r.violations] == [v["name"] for v in s.violations]
    assert [c["name"] for c in r.conflicts] == [c["name"] for c in s.conflicts]


@pytest.fixture(scope="module")
def problems():
    return family.generate(per_regime=4, seed=7)["problems"]


def _pair(p, cls, **kw):
    arms = [ArmConfig(name=f"arm{i + 1}", compensates=bool(p["compensates"][i]), n_joints=7,
                      torque_limit=tuple(p["torque_limit"][i]), mass_share=p["mass_share"][i],
                      inertia_share=p["inertia_share"][i]) for i in range(p["k"])]
    il = p.get("internal_limit")
    return cls(arms, alpha_mode=p["alpha_mode"],
               internal_limit=None if il is None else (tuple(il[0]), tuple(il[1])), **kw)


@pytest.mark.parametrize("solver", ["daqp", "proxsuite", "quadprog"])
def test_family_matches_baseline(problems, solver):
    for p in problems:
        a = family.tick_arrays(p)
        new, old = _pair(p, Allocator, solver=solver), _pair(p, BaselineAllocator, solver=solver)
        for _ in range(2):  # a warm second tick too
            _same(new.allocate(*a), old.allocate(*a))


def test_analytic_and_fixed_alpha_match_baseline(problems):
    for p in problems:
        a = family.tick_arrays(p)
        _same(_pair(p, Allocator, method="analytic").allocate(*a),
              _pair(p, BaselineAllocator, method="analytic").allocate(*a))
        alpha = 0.3 if p["alpha_mode"] == "scalar" else np.linspace(0, 1, 6)
        _same(_pair(p, Allocator, solver="daqp", fixed_alpha=True).allocate(*a, alpha=alpha),
              _pair(p, BaselineAllocator, solver="daqp", fixed_alpha=True).allocate(*a, alpha=alpha))


def test_random_k_arms_without_robots():
    rng = np.random.default_rng(3)
    for trial in range(40):
        k = int(rng.integers(2, 5))
        comp = rng.uniform(size=k) < 0.7
        arms = [ArmConfig(name=f"a{i}", compensates=bool(comp[i]), mass_share=float(rng.uniform(0.5, 2)),
                          inertia_share=float(rng.uniform(0.5, 2))) for i in range(k)]
        il = ((40.0, 40.0, np.inf), (5.0, np.inf, 5.0)) if trial % 2 else None
        mode = "per_axis" if trial % 3 == 0 else "scalar"
        new = Allocator(arms, solver="daqp", alpha_mode=mode, internal_limit=il)
        old = BaselineAllocator(arms, solver="daqp", alpha_mode=mode, internal_limit=il)
        grasps = rng.normal(0, 0.3, (k, 3))
        dist = rng.normal(0, 20, (k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        rot *= np.sign(np.linalg.det(rot))
        fo = rng.normal(0, 20, 6)
        _same(new.allocate(fo, grasps, dist, object_rotation=rot), old.allocate(fo, grasps, dist, object_rotation=rot))
        _same(new.allocate(fo, grasps), old.allocate(fo, grasps))


def test_grasp_matrix_builder_and_compensation_plan():
    rng = np.random.default_rng(5)
    for k in (1, 2, 3, 5):
        build = GraspMatrixBuilder(k)
        for _ in range(3):
            r = rng.normal(size=(k, 3))
            assert np.array_equal(build(r), grasp_matrix(r))
    for trial in range(100):
        k = int(rng.integers(2, 5))
        comp = rng.uniform(size=k) < 0.6
        r = rng.normal(size=(k, 3))
        fe = rng.normal(size=(k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
        w = share_weights(rng.uniform(0.5, 2, k), rng.uniform(0.5, 2, k))
        g = grasp_matrix(r)
        r6 = wrench_rotation(np.linalg.qr(rng.normal(size=(3, 3)))[0])
        for per_axis in (False, True):
            ref = compensation(g, w, r, fe, comp, r6 if per_axis else None)
            got = CompensationPlan(comp, w, per_axis)(g, fe, r6 if per_axis else None)
            for x, y in ((got.b, ref.b), (got.w_comp, ref.w_comp), (got.d_alpha, ref.d_alpha)):
                _close(x, y, "compensation")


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
    alloc = Allocator(arms, solver="casadi", time_limit_s=0.005)
    a = family.tick_arrays(p)
    assert all(alloc.allocate(*a).status == "optimal" for _ in range(150))

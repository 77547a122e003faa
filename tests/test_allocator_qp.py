"""The QP: alpha* against an independent HiGHS LP, stage 2 against an
independent QP, every backend agreeing, and QP = analytic without binding limits."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from coopload.core import Allocator, ArmConfig, grasp_matrix
from coopload.core.solvers import SOLVER_NAMES

from .problems import random_problem, solve
from .reference import analytic, reference_alpha, reference_wrenches

CASES = [  # (seed, K, compensators, both hit, internal limit)
    (0, 2, 1, False, False), (1, 2, 1, False, False), (2, 2, 1, False, True),
    (3, 2, 2, True, False), (4, 3, 2, False, False), (5, 3, 2, False, True),
    (6, 3, 3, True, True), (7, 4, 3, False, False),
]


def _check_constraints(p, res):
    f = res.wrenches.ravel()
    g = grasp_matrix(p["grasps"])
    _, f0, _, w_comp = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
    np.testing.assert_allclose(g @ f + res.alpha * w_comp, p["fo"], atol=1e-8)
    for i in range(len(p["grasps"])):
        if not p["comp"][i]:
            np.testing.assert_allclose(f[6 * i : 6 * i + 6], f0[6 * i : 6 * i + 6], atol=1e-8)
        assert np.all(np.abs(res.torques[i]) <= p["tau_max"][i] * (1 + 1e-6))
    if p.get("internal") is not None:
        assert np.all(np.abs(res.internal) <= p["internal"] * (1 + 1e-6))


@pytest.mark.parametrize("case", CASES, ids=[f"seed{c[0]}-K{c[1]}-C{c[2]}" for c in CASES])
def test_alpha_star_matches_independent_highs_lp(case):
    seed, k, nc, both, internal = case
    p = random_problem(seed, k, nc, both, internal)
    ref = reference_alpha(p)
    assert ref is not None and 0 < ref <= 1
    if nc == 1:
        assert ref < 1, "the generated limits should bind"
    res = solve(p, "proxsuite")
    assert res.status == "optimal"
    assert abs(res.alpha - ref) <= 1e-6
    _check_constraints(p, res)
    if ref < 1 - 1e-6:
        assert res.active_limits, "alpha* < 1 must be held back by some limit"
    # stage 2: the nearest F to F_a(alpha*) (W^-1 metric), from an independent full-variable QP
    f_ref = reference_wrenches(p, res.alpha)
    np.testing.assert_allclose(res.wrenches.ravel(), f_ref, atol=1e-5 * max(1, np.abs(f_ref).max()))


@pytest.mark.parametrize("solver", SOLVER_NAMES)
@pytest.mark.parametrize("case", CASES[::2] + [CASES[3]], ids=lambda c: f"seed{c[0]}" if isinstance(c, tuple) else c)
def test_every_backend_agrees(solver, case):
    seed, k, nc, both, internal = case
    p = random_problem(seed, k, nc, both, internal)
    base = solve(p, "daqp")
    res = solve(p, solver)
    assert res.status == "optimal", res.status
    tol = 1e-6
    assert abs(res.alpha - base.alpha) <= tol
    scale = max(1.0, np.abs(base.wrenches).max())
    np.testing.assert_allclose(res.wrenches, base.wrenches, atol=1e-4 * scale if solver == "osqp" else 1e-5 * scale)
    _check_constraints(p, res)


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_backends_warm_start_across_ticks(solver):
    """One Allocator, many ticks of a drifting problem: answers equal a cold solve."""
    arms = None
    alloc = None
    optimal = 0
    for t in range(6):
        p = random_problem(100 + t, 3, 2)
        if alloc is None:
            arms = [ArmConfig(f"arm{i + 1}", p["comp"][i], 7, tuple(p["tau_max"][i])) for i in range(3)]
            alloc = Allocator(arms, solver=solver)
        # keep the structure (limits) fixed, change the tick data
        p["tau_max"] = [np.array(a.torque_limit) for a in arms]
        res = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        ref = reference_alpha(p)
        if ref is None:
            assert res.status == "infeasible"
            continue
        assert res.status == "optimal"
        assert abs(res.alpha - ref) <= 1e-6
        optimal += 1
    assert optimal >= 1  # seeds 100-105: one feasible tick, five infeasible ones


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(2, 4), solver=st.sampled_from(["daqp", "proxsuite", "quadprog"]))
def test_property_no_binding_limit_gives_analytic(seed, k, solver):
    p = random_problem(seed, k, n_comp=k - 1, internal=False, tight=False)
    res = solve(p, solver)
    assert res.status == "optimal"
    assert res.alpha == pytest.approx(1.0, abs=1e-9)
    fa, *_ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
    np.testing.assert_allclose(res.wrenches.ravel(), fa, atol=1e-6 * max(1, np.abs(fa).max()))
    assert res.active_limits == []


def test_fixed_alpha_qp_keeps_alpha():
    p = random_problem(4, 3, 2)
    ref = reference_alpha(p)
    arms = [ArmConfig(f"arm{i + 1}", p["comp"][i], 7, tuple(p["tau_max"][i])) for i in range(3)]
    alloc = Allocator(arms, solver="daqp", fixed_alpha=True)
    res = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"], alpha=ref / 2)
    assert res.status == "optimal" and res.alpha == ref / 2
    f_ref = reference_wrenches(p, ref / 2)
    np.testing.assert_allclose(res.wrenches.ravel(), f_ref, atol=1e-5 * np.abs(f_ref).max())
    too_much = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"], alpha=1.0)
    assert too_much.status == "infeasible" and too_much.conflicts


def test_per_axis_alpha_qp_dominates_scalar():
    p = random_problem(0, 2, 1)
    scalar = solve(p, "daqp")
    per_axis = solve(p, "daqp", alpha_mode="per_axis")
    assert per_axis.status == "optimal"
    assert np.all((per_axis.alpha >= -1e-9) & (per_axis.alpha <= 1 + 1e-9))
    assert per_axis.alpha.sum() >= 6 * scalar.alpha - 1e-6
    for i in range(2):
        assert np.all(np.abs(per_axis.torques[i]) <= p["tau_max"][i] * (1 + 1e-6))
    # the object sees (1 - alpha_k) of each object-axis component of w_ext
    w_ext = grasp_matrix(p["grasps"]) @ p["dist"].ravel()
    np.testing.assert_allclose(per_axis.residual, (1 - per_axis.alpha) * w_ext, atol=1e-8)
    # and every solver finds the same sum
    for s in SOLVER_NAMES:
        other = solve(p, s, alpha_mode="per_axis")
        assert other.status == "optimal"
        assert abs(other.alpha.sum() - per_axis.alpha.sum()) <= 6e-6, s

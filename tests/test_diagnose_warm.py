"""allocator.diagnose.Diagnosis: the warm diagnosis of tick after tick, against the cold one and
the independent (x, s) references of tests/test_diagnose.py (HiGHS's interior point for stage 1,
PIQP for stage 2)."""

from __future__ import annotations

import numpy as np
import pytest

import coopload.core.diagnose as dg
from coopload.core.diagnose import Diagnosis, minimal_violation

from .test_diagnose import _check_point, _ipm_minimum, _piqp_stage2, _psd, _small_lps


def _sequences(count, seed, ticks, step):
    """Slowly changing infeasible ticks: each problem of _small_lps drifts by ``step`` per tick."""
    rng = np.random.default_rng(seed)
    for A, h, lb, ub in _small_lps(count, seed=seed):
        n = A.shape[1]
        if n == 0:
            continue
        hess, lin = _psd(rng, n, n)
        hess = hess + 1e-2 * np.eye(n)  # positive definite: stage 2's answer is unique
        seq = []
        for _ in range(ticks):
            A = A + step * rng.normal(size=A.shape)
            h = h + step * rng.normal(size=h.shape)
            seq.append((A.copy(), h.copy()))
        yield seq, lb, ub, hess, lin


@pytest.fixture
def daqp_calls(monkeypatch):
    """Stage 2's DAQP calls (its rows end with the budget's: one more row than A has)."""
    calls = []
    real = dg._daqp

    def spy(form, *a, **k):
        calls.append(form[2].shape[0] % 2 == 1)
        return real(form, *a, **k)

    monkeypatch.setattr(dg, "_daqp", spy)
    return calls


def test_slowly_changing_ticks_warm_equal_cold_and_the_references(daqp_calls):
    checked = infeasible = referenced = warm_daqp = 0
    gap = 0.0
    for seq, lb, ub, hess, lin in _sequences(20, seed=31, ticks=12, step=1e-3):
        warm = Diagnosis()
        for A, h in seq:
            before = sum(daqp_calls)
            slack, x = warm(A, h, lb, ub, hessian=hess, linear=lin)
            warm_daqp += sum(daqp_calls) - before
            _check_point(A, h, lb, ub, slack, x)
            s_cold, x_cold = minimal_violation(A, h, lb, ub, hessian=hess, linear=lin)
            # the cold answer is DAQP's, KKT-checked to KKT_TOL (so within ~1e-8 here); the warm one
            # is the exact optimum on the working set
            gap = max(gap, float(np.abs(x - x_cold).max()) / max(1.0, np.abs(x_cold).max()))
            assert np.abs(slack - s_cold).max() <= 1e-7
            s_star = _ipm_minimum(A, h, lb, ub)
            budget = s_star * (1 + dg.STAGE2_SLACK_TOL) + dg.STAGE2_SLACK_TOL
            assert slack.sum() <= budget + 1e-8 * max(1.0, s_star)
            try:
                want = _piqp_stage2(A, h, lb, ub, hess, lin, budget)
            except AssertionError:  # PIQP's own iteration cap: no reference for this tick
                want = None
            if want is not None:
                assert abs(0.5 * x @ hess @ x + lin @ x - want) <= 1e-6 * max(1.0, abs(want))  # as test_diagnose
                referenced += 1
            checked += 1
            infeasible += s_star > 1e-6
    assert checked >= 150 and infeasible >= 80 and referenced >= 0.9 * checked
    assert gap <= 1e-7
    # stage 2 of most ticks was settled on the previous tick's working set, without DAQP
    assert warm_daqp <= 0.4 * checked, (warm_daqp, checked)


def test_cold_ticks_through_one_diagnosis_are_fresh_answers():
    """Unrelated problems in a row: a stale working set is never kept, each answer is the cold one."""
    rng = np.random.default_rng(4)
    warm = Diagnosis()
    checked = 0
    for A, h, lb, ub in _small_lps(60, seed=32):
        n = A.shape[1]
        if n == 0:
            continue
        hess, lin = _psd(rng, n, n)
        hess = hess + 1e-2 * np.eye(n)
        slack, x = warm(A, h, lb, ub, hessian=hess, linear=lin)
        s_cold, x_cold = minimal_violation(A, h, lb, ub, hessian=hess, linear=lin)
        assert np.abs(x - x_cold).max() <= 1e-12 * max(1.0, np.abs(x_cold).max())  # the same path
        assert np.abs(slack - s_cold).max() <= 1e-12
        checked += 1
    assert checked >= 40


def test_a_wrong_working_set_is_refused():
    """The exact solve on a guessed working set passes only with the KKT conditions: a guess from
    another problem, or one constraint dropped, gives None (then the solvers decide)."""
    (A, h, lb, ub), (A2, h2, _, _) = list(_small_lps(2, seed=33, max_half=8))[:2]
    m, n = A.shape
    rng = np.random.default_rng(0)
    hess, lin = _psd(rng, n, n)
    hess = hess + 1e-2 * np.eye(n)
    s1, _ = minimal_violation(A, h, lb, ub)
    budget = s1.sum() * (1 + dg.STAGE2_SLACK_TOL) + dg.STAGE2_SLACK_TOL
    form = dg._stage2_form(A, h, lb, ub, hess, lin, budget)
    found = dg._daqp(form, None, dg.STAGE2_EPS_PROX)
    working = dg._working_set(found, n, m)
    exact = dg._on_working_set(form, working)
    assert exact is not None  # the right guess: certified, and DAQP's answer to its accuracy
    assert np.abs(exact[0] - found[0]).max() <= 1e-6
    idx, side = working
    refused = 0
    for k in range(len(idx)):  # drop each held constraint in turn
        dropped = (np.delete(idx, k), np.delete(side, k))
        got = dg._on_working_set(form, dropped)
        refused += got is None or np.abs(got[0] - exact[0]).max() <= 1e-9  # or it was not needed
    assert refused == len(idx)
    if A2.shape == A.shape:
        s2, _ = minimal_violation(A2, h2, lb, ub)
        other = dg._stage2_form(A2, h2, lb, ub, hess, lin, s2.sum() * (1 + 1e-9) + 1e-9)
        got = dg._on_working_set(other, working)
        if got is not None:  # the same working set can be right for both: then it is the optimum
            assert dg._kkt_ok(other, *got, dg.EXACT_TOL)


def test_allocator_ticks_warm_equal_a_fresh_allocator():
    """An infeasible pair (arm 2's joint 3 below its nominal load) under a slowly turning disturbance:
    every tick of one Allocator (warm diagnosis) answers as a fresh Allocator does (cold)."""
    from coopload.core import Allocator, ArmConfig

    from .problems import random_problem
    from .reference import analytic

    p = random_problem(11, 2, 1)
    _, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
    limits = list(p["tau_max"][1])
    limits[3] = 0.5 * abs((p["J"][1].T @ f0[6:] + p["b"][1])[3])
    arms = [ArmConfig("arm1", False, 7, tuple(p["tau_max"][0])), ArmConfig("arm2", True, 7, tuple(limits))]
    loop = Allocator(arms, solver="daqp")
    dist = np.array(p["dist"], dtype=float)
    checked = 0
    for t in range(15):
        dist[0, :3] += 0.05 * np.array([np.cos(t), np.sin(t), 0.3])
        res = loop.allocate(p["fo"], p["grasps"], dist, p["J"], p["b"])
        ref = Allocator(arms, solver="daqp").allocate(p["fo"], p["grasps"], dist, p["J"], p["b"])
        assert res.status == ref.status == "infeasible"
        assert np.abs(res.wrenches - ref.wrenches).max() <= 1e-9 * max(1.0, np.abs(ref.wrenches).max())
        assert [c["name"] for c in res.conflicts] == [c["name"] for c in ref.conflicts]
        assert np.allclose([c["excess"] for c in res.conflicts], [c["excess"] for c in ref.conflicts],
                           rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked == 15

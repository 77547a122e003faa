"""allocator.diagnose.minimal_violation: stage 1 (least total violation), stage 2 (the
closest least-violation point), deadlines and input checks."""

import time

import numpy as np
import piqp
import pytest
from scipy.optimize import linprog

import coopload.core.diagnose as dg
from coopload.core.diagnose import DiagnosisTimeout, minimal_violation
from benchmarks.solvers_bench import largest_problem


def _small_lps(count, seed, max_half: int = 30):
    """The allocator's row pattern (+-row pairs, x = (y, alpha)), mostly infeasible."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        ny = int(rng.choice([0, 6, 12]))
        p = int(rng.choice([1, 6]))
        half = int(rng.integers(3, max_half))
        a = rng.normal(size=(half, ny + p))
        v = rng.normal(scale=1.5, size=half)
        A = np.vstack([a, -a])
        h = np.concatenate([1 - v, 1 + v])
        lb = np.concatenate([np.full(ny, -np.inf), np.zeros(p)])
        ub = np.concatenate([np.full(ny, np.inf), np.ones(p)])
        yield A, h, lb, ub


def _large_lps(seeds=range(3)):
    for s in seeds:
        q, A, h, lb, ub = largest_problem(s, "infeasible")["lp"]
        yield A, h, lb, ub


def _ipm_minimum(A, h, lb, ub):
    """The slack LP by HiGHS's interior-point method (a different algorithm from the simplex)."""
    m, n = A.shape
    c = np.concatenate([np.zeros(n), np.ones(m)])
    bounds = [(None if not np.isfinite(l) else l, None if not np.isfinite(u) else u) for l, u in zip(lb, ub)]
    res = linprog(c, A_ub=np.hstack([A, -np.eye(m)]), b_ub=h, bounds=bounds + [(0, None)] * m,
                  method="highs-ipm")
    assert res.status == 0
    return res.fun


def _psd(rng, n, rank):
    r = rng.normal(size=(n, rank))
    hess = r @ r.T
    return hess / np.max(np.diag(hess)), rng.normal(scale=0.3, size=n)


def _piqp_stage2(A, h, lb, ub, hess, lin, budget):
    """Stage 2 by PIQP, formulated independently: z = (x, s) with the budget as a row."""
    m, n = A.shape
    p = np.zeros((n + m, n + m))
    p[:n, :n] = hess
    g = np.vstack([np.hstack([A, -np.eye(m)]), np.concatenate([np.zeros(n), np.ones(m)])])
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = solver.settings.eps_rel = 1e-10
    solver.settings.max_iter = 500
    solver.setup(p, np.concatenate([lin, np.zeros(m)]), None, None, g, np.full(m + 1, -np.inf),
                 np.concatenate([h, [budget]]), np.concatenate([lb, np.zeros(m)]),
                 np.concatenate([ub, np.full(m, np.inf)]))
    status = str(solver.solve())
    assert "SOLVED" in status.upper() and "UN" not in status.upper(), status
    x = np.array(solver.result.x[:n])
    return 0.5 * x @ hess @ x + lin @ x


def _check_point(A, h, lb, ub, slack, x):
    assert np.all(slack >= 0)
    assert np.all(A @ x - slack <= h + 1e-7)
    assert np.all(x >= lb - 1e-9) and np.all(x <= ub + 1e-9)


def test_stage1_reaches_the_least_total_violation():
    checked = infeasible = 0
    for A, h, lb, ub in [*_small_lps(150, seed=11), *_large_lps()]:
        want = _ipm_minimum(A, h, lb, ub)
        slack, x = minimal_violation(A, h, lb, ub)
        _check_point(A, h, lb, ub, slack, x)
        assert abs(slack.sum() - want) <= 1e-7 * max(1.0, want)
        checked += 1
        infeasible += want > 1e-6
    assert checked == 153
    assert infeasible >= 90  # most of them: the slack LP has work to do


@pytest.mark.parametrize("route", ["daqp", "clarabel"])
def test_stage2_is_the_closest_least_violation_point(monkeypatch, route):
    """Stage 2 against PIQP on its own formulation: the same total violation and the same
    objective. ``clarabel``: the large-problem route, forced on the small problems too."""
    if route == "clarabel":
        monkeypatch.setattr(dg, "DAQP_MAX_UNKNOWNS", 0)
    rng = np.random.default_rng(5)
    checked = 0
    cases = list(_small_lps(60, seed=12)) + (list(_large_lps(range(2))) if route == "clarabel" else [])
    for A, h, lb, ub in cases:
        n = A.shape[1]
        if n == 0:
            continue
        hess, lin = _psd(rng, n, rank=max(1, n - 2))  # singular
        s1, _ = minimal_violation(A, h, lb, ub)
        slack, x = minimal_violation(A, h, lb, ub, hessian=hess, linear=lin)
        _check_point(A, h, lb, ub, slack, x)
        assert np.allclose(slack, np.maximum(A @ x - h, 0.0))
        budget = s1.sum() * (1 + dg.STAGE2_SLACK_TOL) + dg.STAGE2_SLACK_TOL
        assert slack.sum() <= budget + 1e-7 * max(1.0, s1.sum())
        want = _piqp_stage2(A, h, lb, ub, hess, lin, budget)
        got = 0.5 * x @ hess @ x + lin @ x
        assert abs(got - want) <= 1e-6 * max(1.0, abs(want))
        checked += 1
    assert checked >= (40 if route == "daqp" else 42)


def test_stage2_with_a_zero_hessian_and_no_linear_term():
    """H = 0, linear None: any least-violation point is optimal; stage 2 still answers one."""
    checked = 0
    for A, h, lb, ub in _small_lps(20, seed=13):
        n = A.shape[1]
        s1, _ = minimal_violation(A, h, lb, ub)
        slack, x = minimal_violation(A, h, lb, ub, hessian=np.zeros((n, n)))
        _check_point(A, h, lb, ub, slack, x)
        assert slack.sum() <= s1.sum() + 1e-7 * max(1.0, s1.sum())
        checked += 1
    assert checked == 20


def test_deadline_in_the_past_raises_at_once():
    A, h, lb, ub = next(_small_lps(1, seed=14))
    t0, c0 = time.perf_counter(), time.thread_time()
    with pytest.raises(DiagnosisTimeout):
        minimal_violation(A, h, lb, ub, deadline=t0 - 1.0)
    assert time.thread_time() - c0 < 0.05  # CPU time: no solve ran (a loaded machine adds no CPU time)
    assert issubclass(DiagnosisTimeout, TimeoutError)


def test_short_deadline_on_a_large_problem(monkeypatch):
    """Raises DiagnosisTimeout, or answers with every reading of its own clock before the deadline;
    within a generous margin of CPU time (the test's wall time would judge the machine's load)."""
    readings = []

    def clock():
        readings.append(time.perf_counter())
        return readings[-1]

    monkeypatch.setattr(dg, "perf_counter", clock)
    checked = timeouts = 0
    n = None
    for A, h, lb, ub in _large_lps(range(3)):
        n = A.shape[1]
        hess, lin = _psd(np.random.default_rng(0), n, n - 6)
        for budget_s in (1e-4, 3e-3):
            t0, c0 = time.perf_counter(), time.thread_time()
            readings.clear()
            try:
                minimal_violation(A, h, lb, ub, hessian=hess, linear=lin, deadline=t0 + budget_s)
                assert readings and max(readings) <= t0 + budget_s  # answered: its clock never passed it
            except DiagnosisTimeout:
                timeouts += 1
                assert readings[-1] > t0 + budget_s  # timed out: its own clock said so
            assert time.thread_time() - c0 < budget_s + 1.0
            checked += 1
    assert checked == 6 and timeouts >= 3


def test_no_answer_raises_runtime_error(monkeypatch):
    A, h, lb, ub = next(_large_lps(range(1)))

    class Failed:
        status, message, x = 4, "numerical difficulties", None

    monkeypatch.setattr(dg, "linprog", lambda *a, **k: Failed())
    with pytest.raises(RuntimeError, match="diagnosis LP failed"):
        minimal_violation(A, h, lb, ub)


@pytest.mark.parametrize("kwargs, field", [
    ({"A": np.zeros(3)}, "A"),
    ({"h": np.zeros(2)}, "h"),
    ({"lb": np.zeros(5)}, "lb"),
    ({"hessian": np.zeros((2, 2))}, "hessian"),
    ({"linear": np.full(4, np.nan)}, "linear"),
])
def test_bad_input_names_the_field(kwargs, field):
    args = {"A": np.ones((3, 4)), "h": np.ones(3), "lb": np.zeros(4), "ub": np.ones(4)}
    extra = {k: kwargs.pop(k) for k in ("hessian", "linear") if k in kwargs}
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        minimal_violation(args["A"], args["h"], args["lb"], args["ub"], **extra)

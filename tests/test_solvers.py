"""Backends: deadlines, stdout silence, and the osqp backend's extra variable."""

import time

import numpy as np
import pytest

from coopload.core.solvers import SOLVER_NAMES, make_backend
from coopload.core.solvers import base
from benchmarks.solvers_bench import largest_problem

#: generous: a call asked for past its deadline must come back well within this much CPU time [s]
AT_ONCE_S = 0.05
#: generous: a call with a deadline spends at most its time left + this much CPU time [s] (proxsuite
#: and quadprog cannot be interrupted; their caps bound one call). CPU time of the calling thread, not
#: wall time: a loaded machine pauses the process without adding to it (the solvers run in this thread)
LATE_MARGIN_S = 2.0
# a backend that cannot stop itself (proxsuite: its iteration caps alone bound a call) gets more room:
# its uninterruptible QP on the largest legal problem took 0.6-1.7 s of CPU here, and 2.2 s on a
# CI run with other jobs sharing the cores (docs/solvers.md, "Time limits")
UNINTERRUPTIBLE_MARGIN_S = 5.0


def _random_problem(rng, n, m, binding: bool):
    """A feasible QP/LP in the backends' standard form; ``binding`` False: nothing binds at the
    QP's optimum (the case that made OSQP print)."""
    a = rng.normal(size=(m, n))
    x_star = rng.uniform(-0.5, 0.5, n)
    slack = rng.uniform(0.0, 0.3, m) if binding else rng.uniform(5.0, 6.0, m)
    h = a @ x_star + slack
    if binding:
        h[: max(1, m // 3)] = (a @ x_star)[: max(1, m // 3)]
    lb, ub = np.full(n, -2.0), np.full(n, 2.0)
    r = rng.normal(size=(n, n))
    H = r @ r.T + np.eye(n)
    q = -H @ (x_star + (rng.normal(size=n) if binding else 0.0))
    return H, q, a, h, lb, ub


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_past_deadline_answers_timeout_at_once(solver):
    rng = np.random.default_rng(1)
    H, q, A, h, lb, ub = _random_problem(rng, 4, 6, binding=True)
    backend = make_backend(solver, 4, 6)
    assert backend.solve(H, q, A, h, lb, ub).status == "optimal"  # warm it up
    backend.deadline = time.perf_counter() - 1.0
    checked = 0
    for hess in (None, H):
        t0 = time.thread_time()
        res = backend.solve(hess, q, A, h, lb, ub)
        assert time.thread_time() - t0 < AT_ONCE_S
        assert res.status == "timeout" and res.x is None
        checked += 1
    buf = backend.bind(lb, ub)
    buf[:] = h
    for hess in (None, H):
        t0 = time.thread_time()
        res = backend.solve_bound(hess, q, np.ascontiguousarray(A))
        assert time.thread_time() - t0 < AT_ONCE_S
        assert res.status == "timeout"
        checked += 1
    assert checked == 4
    backend.deadline = None  # no deadline: solves again
    assert backend.solve(H, q, A, h, lb, ub).status == "optimal"


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_short_deadline_on_the_largest_problem(solver, monkeypatch):
    """Within deadline + a generous margin; an answer decided late says "timeout".

    "Late" is judged at the backend's own final clock reading (the last one ``solve`` takes),
    not at the test's: between the two, a loaded machine may pass the deadline."""
    readings = []

    def clock():
        readings.append(time.perf_counter())
        return readings[-1]

    monkeypatch.setattr(base, "perf_counter", clock)
    checked = 0
    for seed, variant in ((0, "infeasible"), (1, "tight")):
        prob = largest_problem(seed, variant)
        for stage in ("lp", "qp"):
            args = prob[stage]
            hess, rest = (None, args) if stage == "lp" else (args[0], args[1:])
            backend = make_backend(solver, rest[1].shape[1], rest[1].shape[0])
            t0, c0 = time.perf_counter(), time.thread_time()
            backend.deadline = t0 + 0.002
            res = backend.solve(hess, *rest)
            margin = UNINTERRUPTIBLE_MARGIN_S if solver == "proxsuite" else LATE_MARGIN_S
            assert time.thread_time() - c0 < 0.002 + margin
            if readings[-1] > backend.deadline:
                assert res.status == "timeout"
            assert res.status in ("optimal", "infeasible", "failed", "timeout")
            checked += 1
    assert checked == 4


def test_time_limit_is_the_shorter_of_limit_and_deadline():
    backend = make_backend("clarabel", 2, 2, time_limit_s=10.0)
    assert backend.call_limit() == 10.0
    backend.deadline = time.perf_counter() + 1.0
    assert 0.5 < backend.call_limit() <= 1.0
    backend.deadline = time.perf_counter() - 1.0
    assert 0 < backend.call_limit() <= 1e-5  # never 0: several solvers read it as "no limit"


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_backends_print_nothing(capfd, solver):
    """Nothing on fd 1 (nor sys.stdout) over many solves: LPs, QPs with and without binding
    rows, infeasible ones, with and without a deadline, warm and cold objects."""
    rng = np.random.default_rng(7)
    solves = 0
    for warm in (True, False):
        for size in ((3, 4), (8, 20)):
            backend = make_backend(solver, *size, warm_start=warm)
            for i in range(30):
                H, q, A, h, lb, ub = _random_problem(rng, *size, binding=bool(i % 2))
                if i % 5 == 4:  # infeasible: two opposite rows that cannot both hold
                    A[1], h[0], h[1] = -A[0], -1.0, -1.0
                backend.deadline = time.perf_counter() + 1.0 if i % 3 == 0 else None
                backend.solve(H, q, A, h, lb, ub)
                backend.solve(None, q, A, h, lb, ub)
                solves += 2
    out, _ = capfd.readouterr()
    assert out == ""
    assert solves == 2 * 2 * 2 * 30


def test_osqp_extra_variable_leaves_the_answer_alone():
    """The variable that keeps OSQP quiet is dropped from x; answers match DAQP's."""
    rng = np.random.default_rng(3)
    checked = 0
    for binding in (False, True):
        for n, m in ((1, 3), (5, 12)):
            osqp_b, daqp_b = make_backend("osqp", n, m), make_backend("daqp", n, m)
            for _ in range(10):
                prob = _random_problem(rng, n, m, binding)
                a, b = osqp_b.solve(*prob), daqp_b.solve(*prob)
                assert a.status == b.status == "optimal"
                assert a.x.shape == (n,)
                assert np.max(np.abs(a.x - b.x)) <= 1e-5 * max(1.0, np.max(np.abs(b.x)))
                checked += 1
    assert checked == 40

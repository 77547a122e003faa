"""Capacity at the edges (issue 18): no 500 on schema-valid inputs, and the time limit holds.

- Bodies whose LPs HiGHS could not solve (numbers spanning many decades; found by schemathesis and by
  a fuzzer) are answered 200, schema-valid: the LPs see rows normalised to unit normals, and an LP
  HiGHS still cannot solve is a typed 'solver_failed' on its direction or polytope, with HiGHS's status.
- The time limit is judged on the product's own clock (allocator.capacity's, recorded), not on wall time.
"""

from __future__ import annotations

import json
import time
import types
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

import coopload.capacity.polytope as cap
from coopload.capacity.polytope import LPFailed, capacity
from coopload.service.schemas.capacity import CapacityRequest, CapacityResponse
from benchmarks.edge_bench import capacity_request

from .test_capacity import IIWA_LIMITS, three_arm_request

EXTREME = json.loads((Path(__file__).with_name("capacity_extreme_bodies.json")).read_text())


@pytest.fixture(scope="module")
def client():
    from fastapi.testclient import TestClient

    from coopload.http.app import create_app

    with TestClient(create_app(token=None)) as c:
        yield c


@pytest.mark.parametrize("name", list(EXTREME))
def test_extreme_bodies_are_answered(client, name):
    """Each of these answered 500 (RuntimeError 'HiGHS: ...'). Now: 200, the response schema holds, and a
    direction or polytope without a number says why."""
    r = client.post("/v1/capacity", json=EXTREME[name])
    assert r.status_code == 200, r.text
    out = CapacityResponse.model_validate_json(r.content)
    for d in out.directions:
        assert (d.status == "solver_failed") == (d.message is not None), d
        if d.status == "solver_failed":
            assert "HiGHS" in d.message and (d.s_full is None or d.s_any is None)
    if out.polytope is not None:
        assert (out.polytope.status == "solver_failed") == (out.polytope.message is not None)
    failed = any(d.status == "solver_failed" for d in out.directions) or (
        out.polytope is not None and out.polytope.status == "solver_failed")
    assert out.status == ("timeout" if out.status == "timeout" else "incomplete" if failed else "complete")


def test_row_normalisation_is_exact():
    """The warm LP hands HiGHS each row over its norm: the optimum, the duals and the slacks it reports
    are those of the caller's rows (checked against linprog on the rows as given)."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(12, 4)) * np.logspace(-5, 7, 12)[:, None]  # rows twelve decades apart
    b = rng.uniform(0.5, 2.0, 12) * np.abs(a).sum(axis=1)
    lo, hi = np.full(4, -10.0), np.full(4, 10.0)
    c = rng.normal(size=4)
    lp = cap._WarmLP(a, b, lo, hi)
    lp.cost(c)
    status, x, dual, slack = lp.solve(None)
    ref = linprog(-c, A_ub=a, b_ub=b, bounds=list(zip(lo, hi)), method="highs-ds")
    assert status == "optimal" and ref.status == 0
    assert c @ x == pytest.approx(-ref.fun, rel=1e-9)
    np.testing.assert_allclose(slack, b - a @ x, rtol=1e-12)
    np.testing.assert_allclose(dual, np.abs(ref.ineqlin.marginals), rtol=1e-6, atol=1e-12)


def test_an_optimum_that_misses_its_rows_is_refused():
    """An 'optimal' answer whose x breaks a row beyond the tolerance is LPFailed, not a number."""
    lp = cap._WarmLP(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 1.0]), np.zeros(2), np.full(2, 5.0))
    with pytest.raises(LPFailed, match="misses a row"):
        lp._checked(np.array([1.0, 1.5]))
    assert lp._checked(np.array([1.0, 0.5])) == pytest.approx([0.0, 0.5])


def _failing(monkeypatch, target: str, after: int = 0, message: str = "HiGHS model status 'Solve error'"):
    """Make CapacityModel.<target> raise LPFailed from its (after+1)-th call on (HiGHS's failure, injected)."""
    calls = []
    real = getattr(cap.CapacityModel, target)

    def failing(self, *args, **kwargs):
        calls.append(1)
        if len(calls) > after:
            raise LPFailed(message)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(cap.CapacityModel, target, failing)
    return calls


def test_a_direction_lp_highs_cannot_solve_is_typed(client, monkeypatch):
    """s_any's LP fails on every direction: each direction keeps its s_full, s_any is null, the status is
    'solver_failed' with which LP and HiGHS's status; the query is 'incomplete', never a 500."""
    body = {**three_arm_request(1), "disturbed": 0, "directions": [[0, 0, 1], [1, 0, 0, 0, 0, 0.2]],
            "polytope": False}
    want = capacity(CapacityRequest.model_validate(body))
    _failing(monkeypatch, "_lp_any")
    r = client.post("/v1/capacity", json=body)
    assert r.status_code == 200, r.text
    out = CapacityResponse.model_validate_json(r.content)
    assert out.status == "incomplete"
    for d, w in zip(out.directions, want.directions):
        assert d.status == "solver_failed" and d.s_any is None and d.s_full == pytest.approx(w.s_full, rel=1e-12)
        assert d.message == "s_any LP: HiGHS model status 'Solve error'"
    _failing(monkeypatch, "_lp_full")
    out = capacity(CapacityRequest.model_validate(body))
    assert [d.s_full for d in out.directions] == [None, None]
    assert all(d.message.startswith("s_full LP: ") and "; s_any LP: " in d.message for d in out.directions)


def test_a_support_lp_highs_cannot_solve_ends_the_polytope_typed(client, monkeypatch):
    """A support LP failing part-way: the polytope is the hull so far, uncertified, 'solver_failed', and
    says which LP; the directions then take an LP each (the polytope cannot tell them)."""
    body = {**three_arm_request(3), "disturbed": 0, "n_directions": 200, "s_any": False, "time_limit_ms": 5000.0}
    _failing(monkeypatch, "support", after=40)
    r = client.post("/v1/capacity", json=body)
    assert r.status_code == 200, r.text
    out = CapacityResponse.model_validate_json(r.content)
    assert out.status == "incomplete" and out.polytope.status == "solver_failed" and not out.polytope.certified
    assert out.polytope.message == "support LP 41: HiGHS model status 'Solve error'" and out.polytope.lps == 41
    assert len(out.polytope.vertices) >= 4 and out.polytope.least_s_full is None
    assert all(d.status == "ok" and d.method == "lp" for d in out.directions)


def test_the_support_lp_budget_is_a_typed_status(monkeypatch):
    monkeypatch.setattr(cap, "MAX_POLYTOPE_LPS", 30)
    model = cap.CapacityModel(three_arm_request(3), 0)
    p = cap.force_polytope(model, deadline=time.perf_counter() + 60)
    assert p.status == "solver_failed" and not p.certified and p.message == "support LP 30: more than 30 support LPs"


class _Clock:
    """allocator.capacity's clock, recorded (real readings, or virtual: ``step`` seconds a reading), and
    the LPs that ran."""

    def __init__(self, monkeypatch, step: float | None = None, source=time.perf_counter):
        self.step, self.source, self.readings, self.lp_deadlines = step, source, [], []
        monkeypatch.setattr(cap, "time", types.SimpleNamespace(perf_counter=self.perf_counter))
        solve = cap._WarmLP.solve

        def recorded(lp, deadline):  # (when it began, its deadline) for each LP that ran (did not time out)
            start = self.perf_counter()
            out = solve(lp, deadline)
            self.lp_deadlines.append((start, deadline))
            return out

        monkeypatch.setattr(cap._WarmLP, "solve", recorded)

    def perf_counter(self) -> float:
        t = self.source() if self.step is None else len(self.readings) * self.step
        self.readings.append(t)
        return t


def test_the_worst_query_stops_by_its_own_clock(monkeypatch):
    """The worst legal query (8 arms x 12 joints, 4096 directions, polytope, s_any), cut by its limit. On
    the product's own clock: every LP that ran had a deadline at or before the query's and began before
    it, the time the response took is its own last reading, and at most 4 readings come after the
    deadline (an LP's start and end, the per-direction loop's, the response's): no loop runs on past it."""
    limit_ms = 400.0
    clock = _Clock(monkeypatch)
    out = capacity(CapacityRequest.model_validate(capacity_request(limit_ms)))
    deadline = clock.readings[0] + limit_ms / 1e3
    assert out.status == "timeout" and len(out.directions) == 4096 and out.directions[-1].status == "timeout"
    assert clock.lp_deadlines and all(t <= deadline and d <= deadline for t, d in clock.lp_deadlines)
    assert sum(t > deadline for t in clock.readings) <= 4, [t - deadline for t in clock.readings[-6:]]
    assert out.time_us == pytest.approx((clock.readings[-1] - clock.readings[0]) * 1e6, abs=1.0)


def test_no_work_after_the_deadline_on_a_cpu_clock(monkeypatch):
    """The same query with this thread's CPU time as the product's clock (a loaded machine's pauses do not
    advance it; work does): the query's own last reading is within 10 ms of CPU of its limit. (Before the
    fix the hull's finish and the rows built after the limit put it some 70 ms of CPU past a 400 ms one.)"""
    limit_ms = 400.0
    clock = _Clock(monkeypatch, source=time.thread_time)
    out = capacity(CapacityRequest.model_validate(capacity_request(limit_ms)))
    assert out.status == "timeout"
    assert out.time_us / 1e3 <= limit_ms + 10.0, out.time_us / 1e3 - limit_ms


def test_the_ratio_test_loop_stops_at_the_deadline(monkeypatch):
    """K = 2 (closed-form ratio test, no LP): the per-direction loop over 4096 directions reads the clock
    as it goes; on a virtual clock (1 ms a reading) a 10 ms limit cuts it part-way, in order."""
    clock = _Clock(monkeypatch, step=1e-3)
    out = capacity(CapacityRequest.model_validate({**IIWA_LIMITS, "n_directions": 4096, "polytope": False,
                                                   "s_any": False, "time_limit_ms": 10.0}))
    done = sum(d.status == "ok" for d in out.directions)
    assert out.status == "timeout" and 0 < done < 4096
    assert [d.status for d in out.directions] == ["ok"] * done + ["timeout"] * (4096 - done)
    assert all(d.method == "ratio_test" for d in out.directions[:done])
    assert sum(t > 0.010 for t in clock.readings) <= 3

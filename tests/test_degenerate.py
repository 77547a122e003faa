"""Degenerate vertices (issue 19): several limit rows active at the optimum.

tests/data/degenerate.json is ``benchmarks.family.degenerate(per_shape=5, seed=0)``: pads with
tight torque limits, and contact, rigid (K = 2, both arms compensating) and K = 3 problems with
extra torque rows tightened onto the optimal vertex. alpha* is recomputed here by the
independent full-variable LPs (benchmarks.reference, benchmarks.contact_reference: SciPy
HiGHS, sharing nothing with the allocator's reduced form). Every backend must return alpha
within 1e-9 (relative) of it with accuracy "exact", or say "approximate".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from coopload.core import allocator as core
from coopload.core.native import fastpath
from coopload.core.solvers import SOLVER_NAMES, available_solvers
from coopload.core.solvers import crossover
from coopload.core.solvers.daqp_backend import DaqpBackend
from benchmarks import contact_reference, reference
from benchmarks import family as fam

DATA = Path(__file__).parent / "data" / "degenerate.json"
REL_TOL = 1e-9


@pytest.fixture(scope="module")
def problems():
    probs = fam.load(DATA)["problems"]
    for p in probs:  # alpha* anew, by the independent formulation
        ref = (contact_reference if p.get("contact") else reference).solve_reference(p)
        assert ref[0] == "optimal"
        p["ref_alpha"] = [float(ref[1][0])]
        if p.get("contact"):
            p["ref_grip"] = ref[2].tolist()
    return probs


def _check(p, res, solver):
    assert res.status == "optimal", (p["id"], solver, res.status, res.warnings)
    assert res.accuracy in core.ACCURACIES
    ref = p["ref_alpha"][0]
    err = abs(res.alpha - ref) / max(1.0, abs(ref))
    chk = (contact_reference if p.get("contact") else reference).check(p, res.wrenches, res.alpha)
    if res.accuracy == "exact":
        assert err <= REL_TOL, (p["id"], solver, res.alpha, ref)
        assert chk["primal"] <= 1e-9, (p["id"], solver, chk)
    else:  # honest, and still within the backend's own tolerance
        assert err <= 1e-6 and chk["primal"] <= 1e-6, (p["id"], solver, err, chk)


def test_the_family_is_degenerate(problems):
    shapes = {p["regime"] for p in problems}
    assert shapes == set(fam.DEGENERATE_SHAPES)
    for p in problems:  # at least two torque rows at their limit at the reference's vertex
        assert p["active_torque_rows"] >= 2


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_every_backend_is_exact_on_degenerate_vertices(problems, solver):
    if solver not in available_solvers():
        pytest.skip(f"{solver} not installed")
    for p in problems:
        alloc = fam.make_allocator(p, solver=solver)
        _check(p, fam.call(alloc, p), solver)
        alloc._kernel = None  # and the numpy path
        _check(p, fam.call(alloc, p), solver)


class _Noisy(DaqpBackend):
    """DAQP with its answers moved by 1e-6: a backend inexact at its own tolerance."""

    def solve(self, *args):
        res = super().solve(*args)
        if res.x is not None:
            res.x = res.x + 1e-6 * np.cos(np.arange(len(res.x)))
        return res

    def solve_bound(self, H, q, A):
        res = super().solve_bound(H, q, A)
        if res.x is not None:
            res.x = res.x + 1e-6 * np.cos(np.arange(len(res.x)))
        return res


@pytest.fixture
def noisy(monkeypatch):
    import coopload.core.solvers as solvers

    monkeypatch.setitem(solvers._REGISTRY, "daqp", ("daqp_backend", "_Noisy", "daqp"))
    monkeypatch.setattr("coopload.core.solvers.daqp_backend._Noisy", _Noisy, raising=False)


def test_an_inexact_backend_is_made_exact(problems, noisy):
    for p in problems:
        alloc = fam.make_allocator(p, solver="daqp")
        assert isinstance(alloc._backend(1), _Noisy)
        for compiled in (True, False):
            if not compiled:
                alloc._kernel = None
            res = fam.call(alloc, p)
            assert res.accuracy == "exact"
            _check(p, res, "noisy daqp")


def test_an_uncertified_answer_says_approximate(problems, monkeypatch):
    """No certificate and no exact method: the backend's answer, and accuracy says so."""
    monkeypatch.setattr(crossover, "LADDER", ())
    monkeypatch.setattr(crossover, "exact_solve", lambda *a, **k: None)
    monkeypatch.setattr(core, "vertex_answer", lambda *a, **k: None)
    p = next(p for p in problems if p["regime"] == "rigid_tightened")
    alloc = fam.make_allocator(p, solver="daqp")
    alloc._kernel = None  # the compiled certificate would settle it: judge the Python finish
    res = fam.call(alloc, p)
    assert res.status == "optimal" and res.accuracy == "approximate"
    assert abs(res.alpha - p["ref_alpha"][0]) <= 1e-5


def _degenerate_lp():
    """max a over (y, a): three rows through the vertex (y, a) = (1, 0.5), one redundant."""
    A = np.array([[1.0, 1.0], [-1.0, 1.0], [0.0, 1.0], [0.0, -1.0]])
    h = np.array([1.5, -0.5, 0.5, 0.0])
    return None, np.array([0.0, -1.0]), A, h, np.array([-np.inf, 0.0]), np.array([np.inf, 1.0])


def test_certify_moves_onto_a_degenerate_vertex():
    H, q, A, h, lb, ub = _degenerate_lp()
    x_near = np.array([1.0 + 3e-8, 0.5 - 2e-8])
    R, r = crossover._rows(A, h, lb, ub)
    assert crossover.certify(H, q, R, r, x_near, 1e-9) is None  # rows not within 1e-9
    x = crossover.certify(H, q, R, r, x_near, 1e-7)
    np.testing.assert_allclose(x, [1.0, 0.5], atol=1e-15)
    x2, certified = crossover.finish(H, q, A, h, lb, ub, x_near)
    assert certified
    np.testing.assert_allclose(x2, [1.0, 0.5], atol=1e-15)
    x3, certified = crossover.finish(H, q, A, h, lb, ub, None)  # no answer: the exact method
    assert certified
    np.testing.assert_allclose(x3, [1.0, 0.5], atol=1e-12)


def test_certify_refuses_what_it_cannot_prove():
    H, q, A, h, lb, ub = _degenerate_lp()
    R, r = crossover._rows(A, h, lb, ub)
    assert crossover.certify(H, q, R, r, np.array([1.0, 0.4]), 1e-3) is None  # no row near: not optimal
    assert crossover.certify(H, q, R, r, np.array([0.2, 0.2]), 1e-3) is None  # the rows there do not bound a
    # past the vertex, but with its rows: moved onto it (the certificate is of the point returned)
    np.testing.assert_allclose(crossover.certify(H, q, R, r, np.array([1.0, 0.5 + 1e-4]), 1e-3), [1.0, 0.5],
                               atol=1e-15)


@pytest.mark.skipif(fastpath() is None, reason="compiled kernel not built")
def test_compiled_certificate_agrees_with_the_python_one():
    rng = np.random.default_rng(7)
    H, q, A, h, lb, ub = _degenerate_lp()
    module = fastpath()
    x = module.certify(None, q, A, h, lb, ub, np.array([1.0, 0.5 + 1e-12]))
    np.testing.assert_allclose(x, [1.0, 0.5], atol=1e-15)
    assert module.certify(None, q, A, h, lb, ub, np.array([1.0, 0.4])) is None
    for _ in range(20):  # QPs: min 1/2 |x - c|^2 over random rows, from the exact answer +- 1e-12
        n, m = 4, 9
        A = rng.normal(size=(m, n))
        h = rng.uniform(0.1, 1.0, m)
        c = rng.normal(size=n) * 3
        H = np.eye(n)
        lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
        x_exact = crossover.exact_solve(H, -c, A, h, lb, ub)
        R, r = crossover._rows(A, h, lb, ub)
        x_py = crossover.certify(H, -c, R, r, x_exact, 1e-9)
        x_c = module.certify(H, -c, A, h, lb, ub, x_exact)
        assert x_py is not None and x_c is not None
        np.testing.assert_allclose(x_c, x_py, atol=1e-12)


def test_the_http_answer_carries_accuracy():
    """POST /v1/allocate says "exact" for a certified answer, null when not optimal."""
    from fastapi.testclient import TestClient

    from coopload.http.app import create_app
    from benchmarks.api_latency import k2_request

    with TestClient(create_app(token=None)) as client:
        body = client.post("/v1/allocate", json=k2_request()).json()
        assert body["status"] == "optimal" and body["accuracy"] == "exact"
        tight = k2_request()
        for arm in tight["arms"]:
            arm["torque_limit"] = [1e-3] * len(arm["torque_limit"])  # nothing meets these
        body = client.post("/v1/allocate", json=tight).json()
        assert body["status"] == "infeasible" and body["accuracy"] is None

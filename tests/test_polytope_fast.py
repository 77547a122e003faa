"""The force polytope when y is empty (K = 2, one compensating arm): the half-space route
(coopload.capacity.polytope._halfspace_polytope) against the support-LP route, and against pycapacity."""

from __future__ import annotations

import numpy as np
import pytest

import coopload.capacity.polytope as cap
from coopload.capacity.polytope import CapacityModel, force_polytope
from coopload.service.schemas.allocation import AllocationRequest
from benchmarks.capacity_bench import iiwa_pair, pycapacity_problem, random_pair

CASES = {"iiwa14 pair": iiwa_pair(), **{f"random pair {s}": random_pair(s) for s in range(4)}}


def _gap(a: np.ndarray, b: np.ndarray) -> float:
    """Hausdorff distance between two vertex sets [N]."""
    return max(max(np.linalg.norm(b - v, axis=1).min() for v in a), max(np.linalg.norm(a - v, axis=1).min() for v in b))


def _planes_match(n1, b1, n2, b2, tol) -> bool:
    """Every plane (n . f <= b) of one set is a plane of the other."""
    def inside(na, ba, nb, bb):
        return all(any(np.abs(n - m).max() <= 1e-6 and abs(o - p) <= tol for m, p in zip(nb, bb))
                   for n, o in zip(na, ba))
    return len(b1) == len(b2) and inside(n1, b1, n2, b2) and inside(n2, b2, n1, b1)


@pytest.mark.parametrize("name", list(CASES))
def test_the_half_space_route_is_the_support_route(name, monkeypatch):
    model = CapacityModel(AllocationRequest.model_validate(CASES[name]), 0)
    assert model.ny == 0
    fast = force_polytope(model)
    assert fast.status == "ok" and fast.certified and fast.bounded and fast.lps == 0  # no LP solved
    monkeypatch.setattr(cap, "_halfspace_polytope", lambda *a: None)
    slow = force_polytope(model)
    assert slow.status == "ok" and slow.lps > 0
    scale = max(1.0, float(np.abs(slow.vertices).max()))
    assert len(fast.vertices) == len(slow.vertices)
    assert _gap(fast.vertices, slow.vertices) <= 1e-9 * scale
    assert _planes_match(fast.A, fast.b, slow.A, slow.b, 1e-9 * scale)
    # every face carries its vertices (>= 3, on its plane) and names the rows that make it
    for n, b, fv, rows in zip(fast.A, fast.b, fast.face_vertices, fast.face_rows):
        assert len(fv) >= 3 and rows
        assert np.all(np.abs(fast.vertices[list(fv)] @ n - b) <= 1e-9 * scale)
    assert sorted(fast.face_rows) == sorted(slow.face_rows)
    assert np.all(fast.vertices @ fast.A.T <= fast.b + 1e-9 * scale)


@pytest.mark.parametrize("name", ["iiwa14 pair", "random pair 0"])
def test_the_polytope_is_pycapacitys(name):
    """The same set from pycapacity's force_polytope on the request's physics (J_c^T, the rod's lever
    arm, the nominal torques as bias): the same vertices (to pycapacity's accuracy) and faces."""
    pyc = pytest.importorskip("pycapacity.robot")
    request = AllocationRequest.model_validate(CASES[name])
    ours = force_polytope(CapacityModel(request, 0))
    theirs = pyc.force_polytope(*pycapacity_problem(request, 0), options={"calculate_faces": True})
    pv = np.asarray(theirs.vertices, dtype=float).T
    scale = max(1.0, float(np.abs(pv).max()))
    assert _gap(ours.vertices, pv) <= 1e-6 * scale
    # pycapacity's faces are hull triangles: merged into planes, they are ours
    from scipy.spatial import ConvexHull

    eq = ConvexHull(pv).equations
    normals, offsets = eq[:, :3], -eq[:, 3]
    keep = [i for i in range(len(eq)) if not any(np.abs(normals[i] - normals[j]).max() <= 1e-6
                                                 and abs(offsets[i] - offsets[j]) <= 1e-6 * scale for j in range(i))]
    assert _planes_match(ours.A, ours.b, normals[keep], offsets[keep], 1e-6 * scale)
    assert len(ours.b) >= 4

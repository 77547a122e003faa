"""Compensation capacity (coopload/capacity/polytope.py, issue 13), checked against independent LPs.

The references here write the capacity problem in full variables (F, s) from the README's
definition of the QP (G (F + alpha F^ext-part) = F_o^d, F_i = (G^W F_o^d)_i outside C, every
limit row) and solve it with SciPy's HiGHS; they share no code with the engine's reduced
(y, s) form, only the request's inputs (Jacobians, biases, grasps from ``service.resolve``).
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

from coopload.service import allocate as service
from coopload.capacity.polytope import CapacityModel, capacity, fibonacci_directions, force_polytope, least_capacity
from coopload.service.schemas.capacity import CapacityRequest
from coopload.core.grasp import rotation_from_quaternion
from coopload.service.schemas.allocation import AllocationRequest

from .reference import G_of, weighted_pinv

ROOT = Path(__file__).resolve().parents[1]
IIWA = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())
IIWA_LIMITS = json.loads((ROOT / "examples" / "paper_iiwa_limits.json").read_text())
REL = 1e-6


# -- requests ---------------------------------------------------------------------------------------


def three_arm_request(seed: int) -> dict:
    """K = 3, explicit 7-joint Jacobians, torque and internal limits, a rotated object: arm 0 disturbed,
    arms 1 and 2 compensate (so the engine has internal-wrench freedom y and uses LPs)."""
    rng = np.random.default_rng(seed)
    arms = []
    for i, grasp in enumerate(([-0.3, 0.0, 0.0], [0.3, 0.1, 0.0], [0.0, -0.25, 0.05])):
        jac = rng.normal(scale=0.4, size=(6, 7))
        arms.append({"name": f"arm{i + 1}", "grasp": grasp, "jacobian": jac.tolist(),
                     "bias": rng.uniform(-3, 3, 7).tolist(), "torque_limit": rng.uniform(40, 80, 7).tolist()})
    arms[0]["internal_limit"] = {"force": 1e5, "torque": 1e5}  # the compensators' limits shape the capacity
    q = rng.normal(size=4)
    return {"desired_wrench": {"force": [0.0, 0.0, 30.0], "torque": [0.0, 0.5, 0.0]},
            "object_orientation": (q / np.linalg.norm(q)).tolist(),
            "internal_limit": {"force": [60.0, 60.0, 40.0], "torque": [None, 12.0, 15.0]}, "arms": arms}


def unbounded_request() -> dict:
    """K = 2, tau = F for both arms (identity Jacobians); the compensating arm's torque limit only on
    force x and y, so full compensation along z is never stopped."""
    eye = np.eye(6).tolist()
    return {"desired_wrench": {"force": [0.0, 0.0, 20.0], "torque": [0.0, 0.0, 0.0]},
            "arms": [{"name": "arm1", "grasp": [-0.25, 0, 0], "jacobian": eye, "bias": [0.0] * 6},
                     {"name": "arm2", "grasp": [0.25, 0, 0], "jacobian": eye, "bias": [0.0] * 6,
                      "torque_limit": [30.0, 45.0, None, None, None, None]}]}


def derated_iiwa() -> dict:
    """The paper's iiwa14 pair, arm-2's joint 5 derated to 7 N*m, no internal limit."""
    req = copy.deepcopy(IIWA)
    configs = service.resolve(AllocationRequest.model_validate(req)).configs
    limit = [float(x) for x in configs[1].torque_limit]
    limit[4] = 7.0
    req["arms"][1]["torque_limit"] = limit
    return req


def partial_limits_request() -> dict:
    """three_arm_request with null torque_limit entries (public API) on joints 0, 2 and 5 of every arm:
    the limited joints are no prefix and their biases differ, so each row needs its own joint's bias."""
    req = three_arm_request(3)
    for arm in req["arms"]:
        arm["torque_limit"] = [None if j in (0, 2, 5) else 0.45 * v for j, v in enumerate(arm["torque_limit"])]
    return req


CASES = {"iiwa_limits": (IIWA_LIMITS, 0), "three_arms": (three_arm_request(3), 0),
         "iiwa_derated": (derated_iiwa(), "arm1"), "partial_limits": (partial_limits_request(), 0)}


# -- the independent reference ------------------------------------------------------------------------


class Reference:
    """The capacity LPs in full variables z = (F (6K), [beta (p)], s or f), by HiGHS."""

    def __init__(self, req: dict, d: int):
        request = AllocationRequest.model_validate(req)
        r = service.resolve(request)
        configs, grasps, jacs, biases = r.configs, r.grasps, r.jacobians, r.biases
        self.k, self.d = len(configs), d
        self.comp = [c.compensates if i != d else bool(request.arms[d].compensates) for i, c in enumerate(configs)]
        self.G = G_of(grasps)
        self.GW = weighted_pinv(self.G, np.ones(6 * self.k))
        self.fo = np.array(request.desired_wrench.force + request.desired_wrench.torque, dtype=float)
        self.F0 = self.GW @ self.fo
        rot = rotation_from_quaternion(request.object_orientation)
        self.R6 = np.kron(np.eye(2), rot)
        self.jacs, self.biases = jacs, biases
        self.torque = [None if c.torque_limit is None else np.array(c.torque_limit, dtype=float) for c in configs]
        def bounds(il):
            if il is None:
                return None
            parts = [[il_part] * 3 if not isinstance(il_part, list) else il_part for il_part in (il.force, il.torque)]
            return np.array([math.inf if x is None else x for x in parts[0] + parts[1]], dtype=float)

        default = bounds(request.internal_limit)  # an arm's own internal_limit overrides the request's
        self.internal = [bounds(a.internal_limit) if a.internal_limit is not None else default for a in request.arms]
        self.per_axis = request.alpha_mode == "per_axis"
        self.names = [c.name for c in configs]

    def _rows(self, n_extra: int, ext_cols: np.ndarray):
        """Inequalities a z <= b over z = (F, extra...): torque and internal, with F^ext = ext_cols @ extra."""
        k, n = self.k, 6 * self.k + n_extra
        a_ub, b_ub = [], []
        for i in range(k):
            if self.torque[i] is None:
                continue
            lim = self.torque[i]
            for j in np.flatnonzero(np.isfinite(lim)):
                row = np.zeros(n)
                row[6 * i : 6 * i + 6] = self.jacs[i][:, j]
                a_ub += [row, -row]
                b_ub += [lim[j] - self.biases[i][j], lim[j] + self.biases[i][j]]
        proj = np.eye(6 * k) - self.GW @ self.G  # internal = P (F + F^ext), each block in object axes
        for i in range(k):
            if self.internal[i] is None:
                continue
            block = self.R6.T @ proj[6 * i : 6 * i + 6]
            for c in np.flatnonzero(np.isfinite(self.internal[i])):
                row = np.concatenate([block[c], block[c] @ ext_cols])
                a_ub += [row, -row]
                b_ub += [self.internal[i][c], self.internal[i][c]]
        return np.array(a_ub).reshape(-1, n), np.array(b_ub)

    def _equalities(self, n_extra: int, comp_cols: np.ndarray):
        """G F + comp_cols @ extra = F_o^d, and F_i = F0_i for arms outside C."""
        k, n = self.k, 6 * self.k + n_extra
        a_eq = [np.hstack([self.G, comp_cols])]
        b_eq = [self.fo]
        for i in range(k):
            if not self.comp[i]:
                e = np.zeros((6, n))
                e[:, 6 * i : 6 * i + 6] = np.eye(6)
                a_eq.append(e)
                b_eq.append(self.F0[6 * i : 6 * i + 6])
        return np.vstack(a_eq), np.concatenate(b_eq)

    def _ext(self, u6):
        col = np.zeros(6 * self.k)
        col[6 * self.d : 6 * self.d + 6] = u6
        return col

    def _solve(self, cost, a_ub, b_ub, a_eq, b_eq, bounds):
        res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs",
                      options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
        assert res.status in (0, 2, 3), res.message
        if res.status:
            return math.nan if res.status == 2 else math.inf
        return -res.fun

    def s_full(self, u6) -> float:
        ext = self._ext(u6)
        a_ub, b_ub = self._rows(1, ext[:, None])
        a_eq, b_eq = self._equalities(1, (self.G @ ext)[:, None])
        cost = np.zeros(6 * self.k + 1)
        cost[-1] = -1
        return self._solve(cost, a_ub, b_ub, a_eq, b_eq, [(None, None)] * (6 * self.k) + [(0, None)])

    def s_any(self, u6) -> float:
        """z = (F, beta, s): G F + [R6 diag(beta) R6^T] G_d u = F_o^d, 0 <= beta <= s (beta = alpha s)."""
        ext = self._ext(u6)
        w = self.G @ ext
        p = 6 if self.per_axis else 1
        comp_cols = self.R6 @ np.diag(self.R6.T @ w) if self.per_axis else w[:, None]
        ext_cols = np.zeros((6 * self.k, p + 1))
        ext_cols[:, -1] = ext
        a_ub, b_ub = self._rows(p + 1, ext_cols)
        rows = np.zeros((p, 6 * self.k + p + 1))
        rows[:, 6 * self.k : 6 * self.k + p] = np.eye(p)
        rows[:, -1] = -1
        a_ub, b_ub = np.vstack([a_ub, rows]), np.concatenate([b_ub, np.zeros(p)])
        a_eq, b_eq = self._equalities(p + 1, np.hstack([comp_cols, np.zeros((6, 1))]))
        cost = np.zeros(6 * self.k + p + 1)
        cost[-1] = -1
        bounds = [(None, None)] * (6 * self.k) + [(0, None)] * (p + 1)
        return self._solve(cost, a_ub, b_ub, a_eq, b_eq, bounds)

    def binding_at(self, u6, s: float, tol: float = 1e-6) -> set[str]:
        """The limit rows at their bound with the disturbance s u6 fully compensated, F from a zero-cost
        HiGHS LP at that s (unique when the engine has no internal-wrench freedom), named as the README
        names rows: arm.torque[j], arm.internal.force[c] / arm.internal.torque[c]."""
        ext = self._ext(u6)
        a_ub, b_ub = self._rows(0, np.zeros((6 * self.k, 0)))
        a_eq, b_eq = self._equalities(0, np.zeros((6, 0)))
        b_eq = b_eq - np.concatenate([self.G @ ext * s, np.zeros(len(b_eq) - 6)])
        a_ub_s, b_ub_s = self._rows(1, ext[:, None])
        b_ub = b_ub_s - a_ub_s[:, -1] * s  # the internal rows read F^ext = s u6
        res = linprog(np.zeros(6 * self.k), A_ub=a_ub, b_ub=b_ub + tol, A_eq=a_eq, b_eq=b_eq,
                      bounds=[(None, None)] * (6 * self.k), method="highs")
        assert res.status == 0, res.message
        F, names = res.x, set()
        for i in range(self.k):
            if self.torque[i] is not None:
                tau = self.jacs[i].T @ F[6 * i : 6 * i + 6] + self.biases[i]
                for j in np.flatnonzero(np.isfinite(self.torque[i])):
                    if abs(tau[j]) >= self.torque[i][j] * (1 - tol) - tol:
                        names.add(f"{self.names[i]}.torque[{j}]")
            if self.internal[i] is not None:
                proj = np.eye(6 * self.k) - self.GW @ self.G
                inner = (self.R6.T @ proj[6 * i : 6 * i + 6]) @ (F + ext * s)
                for c in np.flatnonzero(np.isfinite(self.internal[i])):
                    if abs(inner[c]) >= self.internal[i][c] * (1 - tol) - tol:
                        part = "force" if c < 3 else "torque"
                        names.add(f"{self.names[i]}.internal.{part}[{c % 3}]")
        return names

    def support(self, n3, box: float | None = None) -> float:
        """max n . f over the forces f at arm d fully compensated: z = (F, f)."""
        ext_cols = np.zeros((6 * self.k, 3))
        ext_cols[6 * self.d : 6 * self.d + 3] = np.eye(3)
        a_ub, b_ub = self._rows(3, ext_cols)
        a_eq, b_eq = self._equalities(3, self.G @ ext_cols)
        cost = np.concatenate([np.zeros(6 * self.k), -np.asarray(n3, dtype=float)])
        fb = (-box, box) if box else (None, None)
        return self._solve(cost, a_ub, b_ub, a_eq, b_eq, [(None, None)] * (6 * self.k) + [fb] * 3)


def directions_for(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    six = rng.normal(size=(4, 6))
    force = np.hstack([fibonacci_directions(10), np.zeros((10, 3))])
    return np.vstack([force, six / np.linalg.norm(six, axis=1, keepdims=True)])


def close(a: float, b: float, rel: float = REL) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= rel * max(1.0, abs(b))


# -- s_full and s_any against the reference ---------------------------------------------------------


@pytest.mark.parametrize("name", list(CASES))
def test_s_full_and_s_any_match_an_independent_lp(name):
    req, disturbed = CASES[name]
    model = CapacityModel(AllocationRequest.model_validate(req), disturbed)
    ref = Reference(req, model.disturbed)
    assert model.nominal_feasible
    u = directions_for(7)
    results = model.evaluate(u, method="lp")
    model.polytope()  # built: force directions now read s_full off its faces
    results += model.evaluate(u)
    checked = 0
    for r in results:
        assert r.status == "ok"
        assert close(r.s_full, ref.s_full(r.direction)), (name, r.direction, r.s_full, ref.s_full(r.direction))
        assert close(r.s_any, ref.s_any(r.direction)), (name, r.direction, r.s_any, ref.s_any(r.direction))
        assert r.s_any >= r.s_full - REL * max(1.0, r.s_full)
        if math.isfinite(r.s_full):
            assert r.binding  # something stops full compensation
        checked += 1
    assert checked == 2 * len(u) == 28
    methods = {r.method for r in results}  # every path: the closed form, the polytope's faces, LPs
    assert methods == ({"ratio_test", "lp"} if model.ny == 0 else {"polytope", "lp"}), methods


@pytest.mark.parametrize("name", ["iiwa_limits", "iiwa_derated", "near_the_limit"])
def test_ratio_test_binding_rows_and_small_capacities_match_the_reference(name):
    """With no internal-wrench freedom s_full comes from the closed-form ratio test: its binding rows are
    the rows the reference finds at their bound at s_full; near_the_limit (arm2's joint 5 rated just above
    its nominal torque) has capacities well under 1 N, which must not read as 'none'."""
    if name == "near_the_limit":
        req = derated_iiwa()
        r = service.resolve(AllocationRequest.model_validate(req))
        configs, jacs, biases = r.configs, r.jacobians, r.biases
        ref0 = Reference(req, 0)
        tau0 = jacs[1].T @ ref0.F0[6:12] + biases[1]
        req["arms"][1]["torque_limit"][4] = float(abs(tau0[4])) + 0.05
        disturbed = "arm1"
    else:
        req, disturbed = CASES[name]
    model = CapacityModel(AllocationRequest.model_validate(req), disturbed)
    ref = Reference(req, model.disturbed)
    assert model.ny == 0 and model.nominal_feasible
    small = checked = 0
    for r in model.evaluate(directions_for(13)):
        s_ref = ref.s_full(r.direction)
        assert close(r.s_full, s_ref), (r.direction, r.s_full, s_ref)
        if not math.isfinite(s_ref):
            continue
        assert r.method == "ratio_test"
        assert set(r.binding) == ref.binding_at(r.direction, s_ref), (r.direction, r.binding)
        small += s_ref < 1.0
        checked += 1
    assert checked >= 10 and (small >= 3 if name == "near_the_limit" else True), (checked, small)


def test_per_axis_s_any_matches_the_reference():
    req = copy.deepcopy(IIWA_LIMITS)
    req["alpha_mode"] = "per_axis"
    model = CapacityModel(AllocationRequest.model_validate(req), 0)
    scalar = CapacityModel(AllocationRequest.model_validate(IIWA_LIMITS), 0)
    ref = Reference(req, 0)
    u = directions_for(11)
    checked = 0
    for r, s in zip(model.evaluate(u), scalar.evaluate(u, s_any=False)):
        assert close(r.s_full, s.s_full)  # at alpha = 1 the modes agree
        assert close(r.s_any, ref.s_any(r.direction)), (r.direction, r.s_any, ref.s_any(r.direction))
        checked += 1
    assert checked == 14


def contact_pads() -> dict:
    """Two pads squeezing a box (examples/contact_two_pads.json) with an internal-force limit: the
    friction / centre-of-pressure rows and the pressing arm's lambda >= 0 come from the engine's rows."""
    req = json.loads((ROOT / "examples" / "contact_two_pads.json").read_text())
    req["internal_limit"] = {"force": 60.0, "torque": 3.0}
    return req


@pytest.mark.parametrize("name", ["iiwa_limits", "three_arms", "contact"])
def test_capacity_is_where_the_qp_stops_compensating_fully(name):
    """Just inside s_full the engine's QP returns alpha = 1; just past it, alpha < 1; past s_any, infeasible."""
    req, disturbed = CASES[name] if name in CASES else (contact_pads(), 0)
    model = CapacityModel(AllocationRequest.model_validate(req), disturbed)
    u = directions_for(5)[:6]
    checked = 0
    for r in model.evaluate(u):
        assert math.isfinite(r.s_full)
        if name == "contact":
            assert any(".contact." in b for b in model.row_names)
        inside = model.alpha(r.direction[None], r.s_full * (1 - 1e-6))[0]
        past = model.alpha(r.direction[None], r.s_full * (1 + 1e-3))[0]
        assert inside >= 1 - 1e-7 and past < 1 - 1e-6, (inside, past)
        if math.isfinite(r.s_any):
            assert math.isnan(model.alpha(r.direction[None], r.s_any * (1 + 1e-3))[0])  # infeasible
            assert not math.isnan(model.alpha(r.direction[None], r.s_any * (1 - 1e-6))[0])
        checked += 1
    assert checked == 6


def test_a_nominal_share_that_breaks_a_limit_is_said_so():
    """arm-2's joint 2 at 50 N*m (below what holding the rod needs): no disturbance force is fully
    compensable, none leaves the QP feasible, and the polytope is empty; the reference agrees."""
    req = copy.deepcopy(IIWA_LIMITS)
    req["arms"][1]["torque_limit"][1] = 50.0
    model = CapacityModel(AllocationRequest.model_validate(req), 0)
    ref = Reference(req, 0)
    assert not model.nominal_feasible
    checked = 0
    for r in model.evaluate(directions_for(3)):
        assert r.status == "nominal_infeasible"
        assert close(r.s_full, ref.s_full(r.direction)) and close(r.s_any, ref.s_any(r.direction))
        checked += 1
    assert checked == 14
    empty = force_polytope(model)
    assert empty.status == "empty" and empty.bounded is True and math.isnan(ref.support([0.0, 0.0, 1.0]))


def test_identity_derated_joint_only_torque_rows_bind():
    """Only torque rows bind (no internal limit), so with F = F_a(alpha) the QP's alpha* for a 25 N push
    is s_full / 25 exactly."""
    req = derated_iiwa()
    push = AllocationRequest.model_validate(req)  # arm1 carries the paper's 25 N +z push
    assert push.arms[0].disturbance.force == [0.0, 0.0, 25.0]
    alpha = service.allocate(push).alpha
    model = CapacityModel(push, "arm1")
    (r,) = model.evaluate(np.array([[0.0, 0.0, 1.0]]))
    assert 0 < alpha < 1
    assert r.binding and all(".torque[" in b for b in r.binding), r.binding
    assert "arm2.torque[4]" in r.binding
    assert abs(r.s_full - 25.0 * alpha) <= 1e-6 * r.s_full, (r.s_full, 25.0 * alpha)


# -- the polytope --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["iiwa_limits", "three_arms", "iiwa_derated"])
def test_polytope_faces_and_vertices_against_the_lp(name):
    req, disturbed = CASES[name]
    model = CapacityModel(AllocationRequest.model_validate(req), disturbed)
    ref = Reference(req, model.disturbed)
    poly = force_polytope(model)
    assert poly.status == "ok" and poly.bounded and poly.certified
    scale = max(1.0, float(np.abs(poly.vertices).max()))
    tol = REL * scale
    checked = 0
    for j, (n, b) in enumerate(zip(poly.A, poly.b)):  # every face supports the set
        assert abs(ref.support(n) - b) <= tol, (j, ref.support(n), b)
        assert len(poly.face_vertices[j]) >= 3 and poly.face_rows[j]
        on = poly.vertices[list(poly.face_vertices[j])] @ n
        assert np.all(np.abs(on - b) <= tol)
        checked += 1
    for v in poly.vertices:  # every vertex is fully compensable, and on the boundary
        assert np.all(poly.A @ v <= poly.b + tol)
        s = ref.s_full(np.concatenate([v, np.zeros(3)]) / np.linalg.norm(v))
        assert abs(s - np.linalg.norm(v)) <= tol, (v, s)
        checked += 1
    u = fibonacci_directions(20)
    for n in u:  # the support function of the hull is the LP's
        assert abs(float(np.max(poly.vertices @ n)) - ref.support(n)) <= tol
        checked += 1
    s_full = np.array([r.s_full for r in model.evaluate(u, s_any=False)])
    assert np.allclose(poly.capacity(u), s_full, rtol=REL, atol=0)  # the faces give s_full too
    least, along, rows = least_capacity(poly)  # the weakest direction, exactly: no sampling beats it
    assert abs(ref.s_full(np.r_[along, 0.0, 0.0, 0.0]) - least) <= tol and rows
    assert least <= s_full.min() + tol
    assert checked == len(poly.b) + len(poly.vertices) + 20 and len(poly.b) >= 4


def test_unbounded_polytope_is_clipped_and_said_so():
    req = unbounded_request()
    model = CapacityModel(AllocationRequest.model_validate(req), 0)
    ref = Reference(req, 0)
    (up,) = model.evaluate(np.array([[0.0, 0.0, 1.0]]))
    assert up.s_full == math.inf and up.s_any == math.inf and up.binding == ()
    poly = force_polytope(model, box=500.0)
    assert poly.status == "ok" and not poly.bounded and poly.box == 500.0
    boxed = [n for n, bx in zip(poly.A, poly.box_faces) if bx]
    assert sorted(round(float(n[2])) for n in boxed) == [-1, 1]  # the box closes it along z only
    checked = 0
    for j, (n, b) in enumerate(zip(poly.A, poly.b)):
        assert abs(ref.support(n, box=500.0) - b) <= 1e-6 * 500
        assert bool(poly.face_rows[j]) != poly.box_faces[j]  # a limit's face names it; a box face none
        checked += 1
    assert checked == len(poly.b) == 6
    # the support LP itself, unclipped: unbounded along +z and -z, finite across (the reference agrees)
    for n3, unbounded in (([0.0, 0.0, 1.0], True), ([0.0, 0.0, -1.0], True), ([1.0, 0.0, 0.0], False)):
        value, point, rows = model.support(np.array(n3))
        assert (value == math.inf) == unbounded and (point is None) == unbounded, (n3, value)
        assert close(value, ref.support(n3)), (n3, value, ref.support(n3))


# -- requests, HTTP and the CLI ------------------------------------------------------------------------


def test_fibonacci_directions():
    u = fibonacci_directions(200)
    assert u.shape == (200, 3) and np.allclose(np.linalg.norm(u, axis=1), 1)
    assert np.array_equal(u, fibonacci_directions(200))
    assert abs(u.mean(axis=0)).max() < 0.01  # spread over the sphere
    with pytest.raises(ValueError, match="n_directions"):
        fibonacci_directions(0)


@pytest.fixture(scope="module")
def client():
    from fastapi.testclient import TestClient

    from coopload.http.app import create_app

    with TestClient(create_app(token=None)) as c:
        yield c


def test_http_capacity_answers(client):
    r = client.post("/v1/capacity", json={**IIWA_LIMITS, "directions": [[0, 0, 1], [0, 0, 1, 0, 0, 0.1]]})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["status"] == "complete" and out["disturbed"] == "arm1"
    assert [d["method"] for d in out["directions"]] == ["ratio_test"] * 2
    model = CapacityModel(AllocationRequest.model_validate(IIWA_LIMITS), 0)
    want = model.evaluate(np.array([[0, 0, 1.0, 0, 0, 0], [0, 0, 1, 0, 0, 0.1]]))
    assert [d["s_full"] for d in out["directions"]] == pytest.approx([w.s_full for w in want], rel=1e-12)
    assert out["polytope"]["status"] == "ok" and len(out["polytope"]["faces"]) >= 4
    assert out["min_s_full"] == min(d["s_full"] for d in out["directions"])


BAD = [
    ({"disturbed": 7}, "disturbed"),
    ({"disturbed": "arm9"}, "disturbed"),
    ({"disturbed": True}, "disturbed"),
    ({"directions": [[0, 0, 0]]}, "directions.0"),
    ({"directions": [[1, 0, 0, 0]]}, "directions.0"),
    ({"directions": [[1, 0, 0]], "n_directions": 4}, "n_directions"),
    ({"n_directions": 0}, "n_directions"),
    ({"n_directions": 5000}, "n_directions"),
    ({"polytope": False}, "polytope"),
    ({"alpha": 0.5}, "alpha"),
    ({"time_limit_ms": 0}, "time_limit_ms"),
    ({"box": -1}, "box"),
]


def test_bad_requests_name_the_field(client):
    checked = 0
    for change, field in BAD:
        r = client.post("/v1/capacity", json={**IIWA_LIMITS, **change})
        assert r.status_code == 422, (change, r.text)
        assert field in [e["field"] for e in r.json()["detail"]], (change, r.json())
        checked += 1
    other = copy.deepcopy(IIWA_LIMITS)
    other["arms"][1]["disturbance"] = {"force": [1.0, 0, 0], "torque": [0, 0, 0]}
    r = client.post("/v1/capacity", json={**other, "disturbed": 0})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "arms.1.disturbance"
    r = client.post("/v1/capacity", content=b'{"arms": [{"grasp": [0, 0, NaN]}]}',
                    headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"][0]["field"].startswith("arms.0.grasp")
    assert checked == len(BAD)


class _Clock:
    """allocator.capacity's clock, recorded: each reading is the real perf_counter, or, with ``step``,
    a virtual one that advances by ``step`` seconds per reading (a count of readings, not of load)."""

    def __init__(self, step: float | None = None):
        self.step, self.readings = step, []

    def perf_counter(self) -> float:
        t = time.perf_counter() if self.step is None else len(self.readings) * self.step
        self.readings.append(t)
        return t


def _lp_starts(monkeypatch, clock: _Clock) -> list:
    """Patch the capacity LPs to record, per solve, the clock's reading when it began and whether it
    raised CapacityTimeout (the product reads its clock first thing in a solve)."""
    import types

    from coopload.capacity import polytope as cap

    monkeypatch.setattr(cap, "time", types.SimpleNamespace(perf_counter=clock.perf_counter))
    starts, solve = [], cap._WarmLP.solve

    def recorded(self, deadline):
        first = len(clock.readings)
        raised = True
        try:
            out = solve(self, deadline)
            raised = False
        finally:
            starts.append((clock.readings[first] if len(clock.readings) > first else None, deadline, raised))
        return out

    monkeypatch.setattr(cap._WarmLP, "solve", recorded)
    return starts


def test_time_limit_answers_in_time(client, monkeypatch):
    """A query far larger than its time limit (a ~0.3 s polytope, 1024 directions) is marked 'timeout';
    6-D directions (an LP each) are cut part-way. Judged on the product's own clock readings, not on
    the test's wall time (a loaded machine may pause any process between two readings): no LP runs
    once the clock has passed the deadline, and the query ends a few readings after it."""
    req = {**three_arm_request(3), "disturbed": 0, "n_directions": 1024, "time_limit_ms": 30.0}
    r = client.post("/v1/capacity", json={**req, "time_limit_ms": 5.0})
    assert r.status_code == 200 and r.json()["status"] == "timeout"
    clock = _Clock()
    starts = _lp_starts(monkeypatch, clock)
    out = capacity(CapacityRequest.model_validate(req))
    assert out.status == "timeout" and out.directions[-1].status == "timeout" and out.directions[-1].s_full is None
    assert out.polytope is not None and out.polytope.status == "timeout" and not out.polytope.certified
    deadline = clock.readings[0] + 0.030  # capacity() reads t0 first
    # every LP that ran began before the deadline, on the product's clock (how many ran is the machine's),
    # with a deadline at or before the query's (the work stops in time to build the response)
    assert all(t is not None and t <= deadline and d <= deadline for t, d, raised in starts if not raised)
    # the first reading past the deadline may end an LP that began before it (HiGHS checks its own time
    # limit between iterations); from that reading on, the query notices and ends within 4 more
    assert sum(t > deadline for t in clock.readings) <= 5, [t - deadline for t in clock.readings[-7:]]
    assert abs(out.time_us - (clock.readings[-1] - clock.readings[0]) * 1e6) < 1.0  # its own last reading
    six = np.random.default_rng(2).normal(size=(600, 6)).tolist()
    clock = _Clock(step=1e-3)  # 1 ms a reading: the 50 ms limit passes after 50 readings, on any machine
    starts = _lp_starts(monkeypatch, clock)
    out = capacity(CapacityRequest.model_validate({**req, "n_directions": None, "directions": six,
                                                   "polytope": False, "time_limit_ms": 50.0}))
    done = [d for d in out.directions if d.status == "ok"]
    assert out.status == "timeout" and 0 < len(done) < 600 and all(d.method == "lp" for d in done)
    assert [d.status for d in out.directions] == ["ok"] * len(done) + ["timeout"] * (600 - len(done))
    assert all(t <= 0.050 for t, _, raised in starts if not raised)
    assert sum(t > 0.050 for t in clock.readings) <= 4


def test_a_query_within_its_time_limit_is_complete(monkeypatch):
    """No deadline passes (the product's clock stands still: a loaded machine cannot make it late):
    status 'complete', every direction 'ok' and the polytope built (the values themselves are checked
    against the reference above)."""
    _lp_starts(monkeypatch, _Clock(step=0.0))
    req = {**IIWA_LIMITS, "disturbed": 0, "n_directions": 8, "time_limit_ms": 5000.0}
    out = capacity(CapacityRequest.model_validate(req))
    assert out.status == "complete" and [d.status for d in out.directions] == ["ok"] * 8
    assert out.polytope is not None and out.polytope.status == "ok" and out.time_us == 0.0


def test_cli_capacity(tmp_path):
    from typer.testing import CliRunner

    from coopload.cli.main import app

    src = tmp_path / "req.json"
    src.write_text(json.dumps(IIWA_LIMITS))
    runner = CliRunner()
    ok = runner.invoke(app, ["capacity", str(src), "--directions", "6", "--plot", str(tmp_path / "p.png")])
    assert ok.exit_code == 0, ok.output
    out = json.loads(ok.stdout)
    assert len(out["directions"]) == 6 and out["polytope"]["status"] == "ok"
    assert (tmp_path / "p.png").stat().st_size > 10_000
    empty = copy.deepcopy(IIWA_LIMITS)
    empty["arms"][1]["torque_limit"][1] = 50.0  # the nominal share breaks it: nothing to draw but the status
    (tmp_path / "empty.json").write_text(json.dumps(empty))
    drawn = runner.invoke(app, ["capacity", str(tmp_path / "empty.json"), "--plot", str(tmp_path / "e.png")])
    assert drawn.exit_code == 0 and json.loads(drawn.stdout)["polytope"]["status"] == "empty", drawn.output
    assert (tmp_path / "e.png").stat().st_size > 5_000
    checked = 0
    for args, message in ((["--disturbed", "arm9"], "error: disturbed: no arm named 'arm9'"),
                          (["--directions", "0"], "error: n_directions: "),
                          (["--disturbed", "5"], "error: disturbed: arm index 5 out of range")):
        bad = runner.invoke(app, ["capacity", str(src), *args])
        assert bad.exit_code == 2 and bad.stderr.startswith(message), bad.stderr
        checked += 1
    assert checked == 3

"""Contact grasps in the allocator (issue 12): the rest grip, the pressing arms, the QP.

Every figure is judged against a reference written here from the issue's model,
in full variables and sharing no code with coopload/core/allocator.py's reduced form:

- the rest grip: min 1/2 F_g^T W^-1 F_g over (F_g, t) with G F_g = 0 and each
  pad's cone in epigraph form (t >= |.| for the yaw terms, not the sign cases),
  solved by Clarabel or PIQP through qpsolvers (whichever the backend under
  test is not);
- alpha*: an LP in z = (F, alpha, lambda, t) by SciPy HiGHS: G F + alpha w_comp =
  F_o^d, rigid arms outside C fixed at F_a(0), contact arms outside C at
  F_a(0) + lambda [R n; 0] with lambda >= 0, every pad's cone and torque limit;
- the wrenches: the QP min 1/2 (F - F_a(alpha*))^T W^-1 (F - F_a(alpha*)) over the
  same rows, alpha held.
"""

from __future__ import annotations

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

from coopload.core import Allocator, ArmConfig
from coopload.core.contact import ContactSpec
from coopload.core.solvers import SOLVER_NAMES

from .reference import G_of, analytic

HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}
G_ACC = 9.81


# -- the reference, in full variables ------------------------------------------------


def _cone_rows(spec, rot, n, col_f, cols_t):
    """Rows (A, b), A z <= b on w_c = T F_i (T = blockdiag(Rc^T, Rc^T), F_i = z[col_f:col_f + 6]),
    the |.| terms through the 4 epigraph variables z[cols_t]."""
    rc = rot @ np.column_stack([spec.tangent, np.cross(spec.normal, spec.tangent), spec.normal])
    t_map = np.block([[rc.T, np.zeros((3, 3))], [np.zeros((3, 3)), rc.T]])
    mu, (x, y) = spec.mu, spec.half_size
    fx, fy, fz, tx, ty, tz = np.eye(6)
    t1, t2, t3, t4 = cols_t
    cons = [(-fz, (), -spec.min_normal_force)]
    for u, bound in ((fx, mu * fz), (fy, mu * fz), (tx, y * fz), (ty, x * fz)):
        cons += [(u - bound, (), 0.0), (-u - bound, (), 0.0)]
    for t, u in ((t1, y * fx - mu * tx), (t2, x * fy - mu * ty), (t3, y * fx + mu * tx), (t4, x * fy + mu * ty)):
        cons += [(u, ((t, -1.0),), 0.0), (-u, ((t, -1.0),), 0.0)]
    cons += [(-mu * (x + y) * fz - tz, ((t1, 1.0), (t2, 1.0)), 0.0),
             (tz - mu * (x + y) * fz, ((t3, 1.0), (t4, 1.0)), 0.0)]
    a, b = np.zeros((len(cons), n)), np.zeros(len(cons))
    for r, (coef, tc, bound) in enumerate(cons):
        a[r, col_f : col_f + 6] = coef @ t_map
        for col, c in tc:
            a[r, col] = c
        b[r] = bound
    return a, b, rc


def _ref_grip(sc, solver):
    """(F_grip (6K,), feasible) by the full-variable grip QP; None when infeasible."""
    k, w = sc["k"], sc["w"]
    G = G_of(sc["grasps"])
    f_plain = w * (G.T @ np.linalg.solve(G * w @ G.T, sc["fo"]))
    pads = [i for i in range(k) if sc["specs"][i] is not None]
    n = 6 * k + 4 * len(pads)
    a_ub, b_ub = [], []
    for slot, i in enumerate(pads):
        a, b, _ = _cone_rows(sc["specs"][i], sc["rot"], n, 6 * i, range(6 * k + 4 * slot, 6 * k + 4 * slot + 4))
        a_ub.append(a)
        b_ub.append(b - a[:, 6 * i : 6 * i + 6] @ f_plain[6 * i : 6 * i + 6])  # at f_plain + F_g
    a_ub, b_ub = np.vstack(a_ub), np.concatenate(b_ub)
    a_eq = np.hstack([G, np.zeros((6, n - 6 * k))])
    feas = linprog(np.zeros(n), A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=np.zeros(6), bounds=[(None, None)] * n,
                   method="highs", options=HIGHS)
    if feas.status == 2:
        return None
    P = np.zeros((n, n))
    P[: 6 * k, : 6 * k] = np.diag(1 / w)
    P[6 * k :, 6 * k :] = 1e-9 * np.eye(n - 6 * k)  # t only needs to be feasible
    x = _qp(solver, P, np.zeros(n), a_ub, b_ub, a_eq, np.zeros(6))
    assert x is not None, "reference grip QP failed"
    return x[: 6 * k]


def _qp(solver, *args):
    """qpsolvers' answer, tightest tolerances first (an interior point may stall at 1e-11)."""
    ladder = {"clarabel": [dict(tol_gap_abs=t, tol_gap_rel=t, tol_feas=t) for t in (1e-11, 1e-10, 1e-9)],
              "piqp": [dict(eps_abs=t, eps_rel=t) for t in (1e-11, 1e-10, 1e-9)]}[solver]
    for opts in ladder:
        x = qpsolvers.solve_qp(*args, solver=solver, **opts)
        if x is not None:
            return x
    return None


def _ref_rows(sc, f_a0, alpha_fixed=None):
    """The full problem in z = (F, alpha, lambda, t): (n, a_eq, b_eq, a_ub, b_ub, layout)."""
    k, w, rot = sc["k"], sc["w"], sc["rot"]
    comp, specs, dist = sc["comp"], sc["specs"], sc["dist"]
    G = G_of(sc["grasps"])
    *_, w_comp = analytic(sc["fo"], sc["grasps"], list(dist), comp, w)
    has_c = any(comp)
    press = [i for i in range(k) if not comp[i] and specs[i] is not None and has_c]
    pads = [i for i in range(k) if specs[i] is not None]
    ia, il = 6 * k, 6 * k + 1
    it = il + len(press)
    n = it + 4 * len(pads)
    a_eq = [np.hstack([G, w_comp[:, None], np.zeros((6, n - ia - 1))])]
    b_eq = [sc["fo"]]
    a_ub, b_ub = [], []
    for i in range(k):
        if comp[i]:
            continue
        e = np.zeros((6, n))
        e[:, 6 * i : 6 * i + 6] = np.eye(6)
        if i in press:
            rn = rot @ specs[i].normal
            e[:3, il + press.index(i)] = -rn  # F_i - lambda [R n; 0] = F_a(0)_i
        a_eq.append(e)
        b_eq.append(f_a0[6 * i : 6 * i + 6])
    for slot, i in enumerate(pads):
        a, b, _ = _cone_rows(specs[i], rot, n, 6 * i, range(it + 4 * slot, it + 4 * slot + 4))
        a_ub.append(a)
        b_ub.append(b - a[:, 6 * i : 6 * i + 6] @ dist[i])  # w_c of F_i + F_i^ext
    for i in range(k):
        row = np.zeros((7, n))
        row[:, 6 * i : 6 * i + 6] = sc["J"][i].T
        for sign in (1, -1):
            a_ub.append(sign * row)
            b_ub.append(sc["tau_max"][i] - sign * sc["b"][i])
    bounds = [(None, None)] * (6 * k) + [(0, 1)] + [(0, None)] * len(press) + [(None, None)] * (4 * len(pads))
    return n, np.vstack(a_eq), np.concatenate(b_eq), np.vstack(a_ub), np.concatenate(b_ub), bounds, ia


def _reference(sc, solver="clarabel"):
    """(grip, alpha*, F) of the full-variable problem; alpha* None when infeasible."""
    k, w = sc["k"], sc["w"]
    grip = _ref_grip(sc, solver)
    if grip is None:
        return None, None, None
    _, f_plain, N, _ = analytic(sc["fo"], sc["grasps"], list(sc["dist"]), sc["comp"], w)
    f_a0 = f_plain + grip
    n, a_eq, b_eq, a_ub, b_ub, bounds, ia = _ref_rows(sc, f_a0)
    c = np.zeros(n)
    c[ia] = -1
    lp = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq, bounds=bounds, method="highs", options=HIGHS)
    assert lp.status in (0, 2), lp.message
    if lp.status == 2:
        return grip, None, None
    alpha = float(lp.x[ia])
    # stage 2: alpha held (just inside alpha*, where the set may be a single point)
    a_hold = max(alpha - 1e-9, 0.0)
    fa = f_a0 + a_hold * N
    P = np.zeros((n, n))
    P[: 6 * k, : 6 * k] = np.diag(1 / w)
    idx = [j for j in range(n) if j >= 6 * k and j != ia]
    P[idx, idx] = 1e-9  # lambda and t: feasibility only (their cost is ~1e-9 relative)
    q = np.zeros(n)
    q[: 6 * k] = -fa / w
    lb = np.array([-np.inf if lo is None else lo for lo, _ in bounds])
    ub = np.array([np.inf if hi is None else hi for _, hi in bounds])
    lb[ia] = ub[ia] = a_hold
    x = _qp(solver, P, q, a_ub, b_ub, a_eq, b_eq, lb, ub)
    assert x is not None, "reference QP failed"
    return grip, alpha, x[: 6 * k]


# -- scenes ------------------------------------------------------------------------------


def _pad(rng, normal, fmin=0.0):
    normal = np.asarray(normal, float)
    start = np.eye(3)[int(np.argmin(np.abs(normal)))]
    t = start - (start @ normal) * normal
    t /= np.linalg.norm(t)
    ang = rng.uniform(0, 2 * np.pi)
    t = np.cos(ang) * t + np.sin(ang) * np.cross(normal, t)
    return ContactSpec(normal, t, rng.uniform(0.4, 1.0), (rng.uniform(0.02, 0.06), rng.uniform(0.02, 0.06)), fmin)


def _scene(seed):
    """K = 2-4 arms on a box (half extent a): side pads on +-x (and +-y for K = 4), a palm under it,
    or rigid grasps, by seed; arm1 (index 0) is pushed and, mostly, outside C."""
    rng = np.random.default_rng(seed)
    k = 2 + seed % 3
    rot = Rotation.from_rotvec(rng.uniform(-0.3, 0.3, 3)).as_matrix()
    a = rng.uniform(0.1, 0.2)
    faces = [((-a, 0, 0), (1, 0, 0)), ((a, 0, 0), (-1, 0, 0)), ((0, -a, 0), (0, 1, 0)), ((0, a, 0), (0, -1, 0))]
    mixed = seed % 2 == 1 and k > 2  # some rigid arms among the pads
    grasps, specs = [], []
    for i in range(k):
        r, n = faces[i]
        r = np.array(r) + np.r_[0.0, 0.0, rng.uniform(-0.02, 0.02)]
        grasps.append(rot @ r)
        rigid = mixed and i == k - 1 or (seed % 5 == 4 and i == 0)
        specs.append(None if rigid else _pad(rng, n, fmin=rng.uniform(0, 2)))
    comp = [seed % 7 == 3] + [True] * (k - 1)  # now and then the pushed arm compensates too
    dist = np.zeros((k, 6))
    dist[0] = np.r_[rng.uniform(-30, 30, 3), rng.uniform(-0.8, 0.8, 3)]
    fo = np.r_[rng.uniform(-2, 2, 2), rng.uniform(15, 35), rng.uniform(-0.5, 0.5, 3)]
    w = np.concatenate([[m] * 3 + [j] * 3 for m, j in rng.uniform(0.5, 2.0, (k, 2))])
    J = [rng.normal(scale=0.4, size=(6, 7)) for _ in range(k)]
    b = [rng.normal(scale=3, size=7) for _ in range(k)]
    tau_max = [np.abs(b[i]) + rng.uniform(15, 70, 7) for i in range(k)]
    return dict(k=k, rot=rot, grasps=np.array(grasps), specs=specs, comp=comp, dist=dist, fo=fo, w=w, J=J, b=b,
                tau_max=tau_max)


def _allocator(sc, solver="daqp", method="qp", **kw):
    arms = [ArmConfig(f"arm{i + 1}", sc["comp"][i], 7, tuple(sc["tau_max"][i]), mass_share=sc["w"][6 * i],
                      inertia_share=sc["w"][6 * i + 3], contact=sc["specs"][i]) for i in range(sc["k"])]
    return Allocator(arms, solver=solver, method=method, contact_force_scale=10.0, **kw)


def _args(sc):
    return sc["fo"], sc["grasps"], sc["dist"], sc["J"], sc["b"], sc["rot"]


def _check(sc, res, ref_solver, counts):
    grip, alpha, f = _reference(sc, ref_solver)
    k = sc["k"]
    scale = max(1.0, float(np.abs(sc["fo"]).max()))
    if grip is None:
        assert res.status == "infeasible" and res.conflicts, res.status
        assert all(".contact." in c["name"] for c in res.conflicts)
        counts["grip_infeasible"] += 1
        return
    np.testing.assert_allclose(res.grip.ravel(), grip, atol=1e-6 * scale * 10)
    if alpha is None:
        assert res.status == "infeasible", (res.status, res.alpha)
        counts["infeasible"] += 1
        return
    assert res.status == "optimal", (res.status, alpha)
    assert abs(res.alpha - alpha) <= 1e-6, (res.alpha, alpha)
    np.testing.assert_allclose(res.wrenches.ravel(), f, atol=1e-5 * scale * 10)
    for i in range(k):
        if sc["specs"][i] is not None:
            assert res.contacts[i].margin >= -1e-6 * scale, (i, res.contacts[i])
    counts["optimal"] += 1
    counts["binding"] += res.alpha < 1 - 1e-6
    counts["pressed"] += any(sc["specs"][i] is not None and not sc["comp"][i] for i in range(k))


# -- tests -------------------------------------------------------------------------------


def test_two_pad_box_grip_is_weight_over_two_mu():
    """A box of mass m squeezed by two opposing pads, vertical load: f_n = m g / (2 mu), no moment."""
    checked = 0
    for mass, mu, yaw, a in ((2.0, 0.5, 0.0, 0.1), (1.2, 0.8, 0.7, 0.15), (5.0, 0.35, -1.2, 0.08)):
        rot = Rotation.from_rotvec([0, 0, yaw]).as_matrix()  # about the vertical: the load stays vertical
        pads = [ContactSpec([1, 0, 0], [0, 0, 1], mu, (0.03, 0.02)), ContactSpec([-1, 0, 0], [0, 0, 1], mu, (0.03, 0.02))]
        grasps = np.array([rot @ [-a, 0, 0], rot @ [a, 0, 0]])
        weight = mass * G_ACC
        fo = np.array([0, 0, weight, 0, 0, 0])
        for method in ("qp", "analytic"):
            alloc = Allocator([ArmConfig("arm1", False, contact=pads[0]), ArmConfig("arm2", True, contact=pads[1])],
                              method=method, contact_force_scale=10.0)
            res = alloc.allocate(fo, grasps, None, object_rotation=rot)
            assert res.status == "optimal"
            f_n = weight / (2 * mu)
            for i, sign in ((0, 1.0), (1, -1.0)):
                np.testing.assert_allclose(res.grip[i, :3], sign * f_n * (rot @ [1, 0, 0]), atol=1e-9 * weight)
                np.testing.assert_allclose(res.grip[i, 3:], 0.0, atol=1e-9 * weight)
                wc = res.contacts[i].wrench  # contact axes: (tangent = up, y, normal)
                np.testing.assert_allclose(wc, [weight / 2, 0, f_n, 0, 0, 0], atol=1e-9 * weight)
                assert res.contacts[i].margin == pytest.approx(0.0, abs=1e-9 * weight)
                assert res.contacts[i].row.startswith("friction_x") or res.contacts[i].row.startswith("yaw")
            checked += 1
    assert checked == 6


def test_no_contact_means_no_grip():
    alloc = Allocator([ArmConfig("arm1", False), ArmConfig("arm2", True)])
    res = alloc.allocate(np.r_[0, 0, 30.0, 0, 0, 0], [[-0.2, 0, 0], [0.2, 0, 0]], [[0, 0, 5.0, 0, 0, 0], [0] * 6])
    assert res.grip is None and res.contacts == [] and not alloc.grip_limits and not alloc.press


def test_random_contact_structures_match_the_full_variable_reference():
    counts = dict(optimal=0, binding=0, pressed=0, infeasible=0, grip_infeasible=0, k2=0, k3=0, k4=0, mixed=0)
    for seed in range(36):
        sc = _scene(seed)
        counts[f"k{sc['k']}"] += 1
        counts["mixed"] += any(s is None for s in sc["specs"])
        alloc = _allocator(sc)
        res = alloc.allocate(*_args(sc))
        numpy_res = alloc.solve(alloc.build(*_args(sc)))
        assert res.status == numpy_res.status, seed
        if res.status == "optimal":
            assert abs(res.alpha - numpy_res.alpha) <= 1e-9
            np.testing.assert_allclose(res.wrenches, numpy_res.wrenches, atol=1e-9 * 40)
        _check(sc, res, "clarabel", counts)
    assert counts["k2"] == counts["k3"] == counts["k4"] == 12, counts
    assert counts["mixed"] >= 10 and counts["optimal"] >= 20 and counts["binding"] >= 8, counts
    assert counts["pressed"] >= 10, counts


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_every_backend_on_contact_structures(solver):
    counts = dict(optimal=0, binding=0, pressed=0, infeasible=0, grip_infeasible=0)
    ref_solver = "piqp" if solver == "clarabel" else "clarabel"
    seeds = (0, 12, 16, 20)  # K = 2, 2, 3, 4, alpha* < 1
    failed = 0
    for seed in seeds:
        sc = _scene(seed)
        res = _allocator(sc, solver=solver).allocate(*_args(sc))
        if solver in ("osqp", "proxsuite") and res.status == "solver_failed":
            # ADMM (osqp) does not settle these LPs, and ProxQP's proximal LP / stage 2 now and then
            # refuses these degenerate rows: each says so (the nominal share), never a wrong answer
            assert res.alpha == 0.0 and not res.active_limits
            failed += 1
            continue
        _check(sc, res, ref_solver, counts)
    assert sum(counts.values()) - counts["binding"] - counts["pressed"] + failed == len(seeds)
    assert counts["optimal"] >= (1 if solver == "osqp" else 3), counts


def test_analytic_is_the_paper_allocation_on_the_rest_grip():
    checked = 0
    for seed in range(12):
        sc = _scene(seed)
        grip = _ref_grip(sc, "clarabel")
        if grip is None:
            continue
        _, f_plain, N, _ = analytic(sc["fo"], sc["grasps"], list(sc["dist"]), sc["comp"], sc["w"])
        res = _allocator(sc, method="analytic").allocate(*_args(sc))
        scale = float(np.abs(sc["fo"]).max())
        np.testing.assert_allclose(res.wrenches.ravel(), f_plain + grip + N, atol=1e-5 * scale)
        np.testing.assert_allclose(res.analytic_wrenches.ravel(), f_plain + grip + N, atol=1e-5 * scale)
        checked += 1
    assert checked >= 8


def test_rest_grip_infeasible_names_the_rows():
    # two palms under the box (normals up) cannot pull it down
    pads = [ContactSpec([0, 0, 1], [1, 0, 0], 0.5, (0.03, 0.03), 1.0) for _ in range(2)]
    checked = 0
    for method in ("qp", "analytic"):
        alloc = Allocator([ArmConfig("arm1", False, contact=pads[0]), ArmConfig("arm2", True, contact=pads[1])],
                          method=method)
        res = alloc.allocate([0, 0, -20.0, 0, 0, 0], [[-0.1, 0, -0.1], [0.1, 0, -0.1]])
        assert res.status == "infeasible" and res.alpha is None
        names = {c["name"] for c in res.conflicts}
        assert {"arm1.contact.min_normal", "arm2.contact.min_normal"} <= names, names
        assert all(".contact." in n for n in names)
        assert any("rest grip infeasible" in w for w in res.warnings)
        # the least-violation grip still gives the object the desired wrench
        np.testing.assert_allclose(res.residual, 0.0, atol=1e-9)
        checked += 1
    assert checked == 2


def test_pushed_pad_presses_harder():
    """The pushed pad's extra squeeze lambda: its normal force rises above the rest grip's."""
    pads = [ContactSpec([1, 0, 0], [0, 0, 1], 0.5, (0.03, 0.03)), ContactSpec([-1, 0, 0], [0, 0, 1], 0.5, (0.03, 0.03))]
    alloc = Allocator([ArmConfig("arm1", False, contact=pads[0]), ArmConfig("arm2", True, contact=pads[1])],
                      contact_force_scale=10.0)
    assert len(alloc.press) == 1 and alloc.ny == 1
    res = alloc.allocate([0, 0, 19.62, 0, 0, 0], [[-0.1, 0, 0], [0.1, 0, 0]], [[0, 0, 5.0, 0, 0, 0], [0] * 6])
    assert res.status == "optimal" and res.alpha == pytest.approx(1.0)
    # arm1's pad now carries 9.81 + 5 N tangentially: at least (9.81 + 5) / 0.5 N normal
    assert res.contacts[0].wrench[2] >= (9.81 + 5) / 0.5 - 1e-9
    assert min(c.margin for c in res.contacts) >= -1e-9
    # the object feels exactly the desired wrench
    np.testing.assert_allclose(res.residual, 0.0, atol=1e-9)


@pytest.mark.parametrize("method", ["qp", "analytic"])
def test_compiled_path_equals_numpy_on_contact_structures(method):
    from coopload.core.native import fastpath

    from .test_fastpath import _Counter, _same

    assert fastpath() is not None
    seen = dict(compiled=0, ticks=0, pressed=0, gripped=0)
    for seed in range(24):
        sc = _scene(seed)
        alloc, twin = _allocator(sc, method=method), _allocator(sc, method=method)
        twin._kernel = None
        assert alloc._kernel is not None
        counter = _Counter(alloc)
        for tick in range(2):  # a second tick on other numbers: the kernel's state is per tick
            if tick:
                sc["dist"][0] *= 0.5
                sc["fo"][2] *= 1.1
            before = counter.n
            got, ref = alloc.allocate(*_args(sc)), twin.allocate(*_args(sc))
            _same(got, ref, (seed, tick))
            assert (got.grip is None) == (ref.grip is None)
            np.testing.assert_allclose(got.grip, ref.grip, atol=1e-9 * 40)
            for c, d in zip(got.contacts, ref.contacts):
                assert (c is None) == (d is None)
                if c is not None:
                    np.testing.assert_allclose(c.wrench, d.wrench, atol=1e-9 * 40)
                    assert c.margin == pytest.approx(d.margin, abs=1e-9 * 40)  # (rows may tie at 0)
            seen["ticks"] += 1
            seen["compiled"] += counter.n == before
            seen["gripped"] += bool(np.any(got.grip))
            seen["pressed"] += got.status == "optimal" and bool(alloc.press)
    assert seen["ticks"] == 48 and seen["gripped"] >= 30, seen
    assert seen["compiled"] >= 30, seen  # every feasible tick; infeasible ones go the numpy way


# -- schema, HTTP and CLI ---------------------------------------------------------------

_PAD = {"normal": [1, 0, 0], "tangent": [0, 0, 1], "mu": 0.5, "half_size": [0.03, 0.02]}


def _box_request(**arm1_contact):
    return {"desired_wrench": {"force": [0, 0, 19.62], "torque": [0, 0, 0]},
            "arms": [{"name": "arm1", "grasp": [-0.1, 0, 0], "contact": {**_PAD, **arm1_contact}},
                     {"name": "arm2", "grasp": [0.1, 0, 0], "contact": {**_PAD, "normal": [-1, 0, 0]}}]}


@pytest.fixture(scope="module")
def client():
    from fastapi.testclient import TestClient

    from coopload.http.app import create_app

    with TestClient(create_app(token=None)) as c:
        yield c


def test_http_two_pad_box(client):
    body = client.post("/v1/allocate", json=_box_request()).json()
    assert body["status"] == "optimal"
    arm1 = body["arms"][0]
    assert arm1["grip"]["force"] == pytest.approx([19.62, 0, 0], abs=1e-9)
    assert arm1["contact"]["wrench"]["force"] == pytest.approx([9.81, 0, 19.62], abs=1e-9)
    assert arm1["contact"]["margin"] == pytest.approx(0.0, abs=1e-9)
    assert arm1["contact"]["margin_row"].startswith("arm1.contact.")
    # a rigid arm reports no contact
    req = _box_request()
    del req["arms"][1]["contact"]
    body = client.post("/v1/allocate", json=req).json()
    assert body["arms"][1]["contact"] is None and body["arms"][0]["contact"] is not None


def test_http_compare_names_the_cone_rows_the_analytic_answer_breaks(client):
    req = _box_request()
    req["arms"][0]["disturbance"] = {"force": [0, 0, 5.0], "torque": [0, 0, 0]}
    body = client.post("/v1/compare", json=req).json()
    broken = {v["name"] for v in body["differences"]["analytic_violations"]}
    assert "arm1.contact.friction_x+" in broken, broken
    assert body["qp"]["status"] == "optimal" and not body["qp"]["violations"]
    assert all(a["contact"]["margin"] >= -1e-9 for a in body["qp"]["arms"])


def test_http_bad_contact_is_422_naming_the_field(client):
    cases = [
        ("arms.0.contact.tangent", dict(tangent=[1, 0, 0])),  # not perpendicular
        ("arms.0.contact.tangent", dict(tangent=[0, 0, 2])),  # not unit
        ("arms.0.contact.normal", dict(normal=[0.5, 0, 0])),
        ("arms.0.contact.mu", dict(mu=0)),
        ("arms.0.contact.mu", dict(mu=-1)),
        ("arms.0.contact.half_size.1", dict(half_size=[0.03, 0])),
        ("arms.0.contact.half_size", dict(half_size=[0.03])),
        ("arms.0.contact.min_normal_force", dict(min_normal_force=-1)),
        ("arms.0.contact.normal", dict(normal=[1, 0])),
        ("arms.0.contact.extra", dict(extra=1)),
    ]
    checked = 0
    for field, change in cases:
        r = client.post("/v1/allocate", json=_box_request(**change))
        assert r.status_code == 422, (field, r.text)
        fields = [e["field"] for e in r.json()["detail"]]
        assert field in fields, (field, fields)
        checked += 1
    assert checked == len(cases)


def test_cli_bad_contact_exits_2(tmp_path):
    import json

    from typer.testing import CliRunner

    from coopload.cli.main import app

    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_box_request(tangent=[1, 0, 0])))
    res = CliRunner().invoke(app, ["allocate", str(path)])
    assert res.exit_code == 2
    assert "error: arms.0.contact.tangent:" in res.output


def test_per_axis_and_fixed_alpha_with_contacts_compiled_equals_numpy():
    from .test_fastpath import _same

    seen: dict = {}
    for seed in range(12):
        sc = _scene(seed)
        for kw, extra in ((dict(alpha_mode="per_axis"), {}), (dict(fixed_alpha=True), dict(alpha=0.5))):
            alloc, twin = _allocator(sc, **kw), _allocator(sc, **kw)
            twin._kernel = None
            got = alloc.allocate(*_args(sc), **extra)
            _same(got, twin.allocate(*_args(sc), **extra), (seed, kw))
            if got.status == "optimal":  # every pad inside its cone
                assert min(c.margin for c in got.contacts if c is not None) >= -1e-6 * 40
            key = (next(iter(kw)), got.status)
            seen[key] = seen.get(key, 0) + 1
    assert sum(seen.values()) == 24
    assert seen.get(("alpha_mode", "optimal"), 0) >= 6 and seen.get(("fixed_alpha", "optimal"), 0) >= 4, seen


def test_bad_contact_structure_names_the_argument():
    pad = ContactSpec([1, 0, 0], [0, 0, 1], 0.5, (0.03, 0.03))
    checked = 0
    for kwargs, field in ((dict(contact_force_scale=0.0), "contact_force_scale"),
                          (dict(contact_force_scale=float("nan")), "contact_force_scale")):
        with pytest.raises(ValueError, match=f"^{field}:"):
            Allocator([ArmConfig("arm1", False, contact=pad), ArmConfig("arm2", True)], **kwargs)
        checked += 1
    with pytest.raises(ValueError, match=r"^arms\[0\]\.contact:"):
        Allocator([ArmConfig("arm1", False, contact={"normal": [1, 0, 0]}), ArmConfig("arm2", True)])
    checked += 1
    assert checked == 3


def _box_needing_a_grip(monkeypatch, grip_status):
    """The two-pad box (its plain share slips: the rest grip must squeeze), numpy path, with the
    rest grip's backend made by ``make_backend`` answering ``grip_status`` and recording the deadline
    it was given when it solved."""
    import time

    import coopload.core.allocator as core
    from coopload.core.solvers.base import RawResult

    seen = []
    real = core.make_backend

    def make(name, n, m, **kw):
        backend = real(name, n, m, **kw)
        if n == 6:  # the rest grip: 6 (K - 1) variables with K = 2
            def solve(*args, **kws):
                seen.append(backend.deadline)
                return RawResult(None, grip_status)
            backend.solve = solve
        return backend

    monkeypatch.setattr(core, "make_backend", make)
    pads = [ContactSpec([1, 0, 0], [0, 0, 1], 0.5, (0.03, 0.02)), ContactSpec([-1, 0, 0], [0, 0, 1], 0.5, (0.03, 0.02))]
    alloc = Allocator([ArmConfig("arm1", False, contact=pads[0]), ArmConfig("arm2", True, contact=pads[1])],
                      contact_force_scale=10.0, time_limit_s=30.0)
    alloc._kernel = None
    weight = 2.0 * G_ACC
    before = time.perf_counter()
    return alloc, np.array([0, 0, weight, 0, 0, 0]), np.array([[-0.1, 0, 0], [0.1, 0, 0]]), seen, before


def _nominal_share_check(res, fo, seen, before):
    import time

    after = time.perf_counter()
    assert res.grip is not None and not np.any(res.grip)  # no grip decided: the plain share
    np.testing.assert_allclose(res.object_wrench, fo, atol=1e-9 * fo[2])  # still carries the box
    assert len(seen) == 1 and seen[0] is not None  # the grip's backend had the tick's deadline
    assert before + 30.0 <= seen[0] <= after + 30.0


def test_rest_grip_whose_solvers_fail_answers_solver_failed(monkeypatch):
    alloc, fo, r, seen, before = _box_needing_a_grip(monkeypatch, "infeasible")

    def no_diagnosis(*args, **kw):
        raise RuntimeError("neither diagnosis solver settled")

    monkeypatch.setattr(alloc, "_diagnose_grip", no_diagnosis)
    res = alloc.allocate(fo, r, None)
    assert res.status == "solver_failed"
    _nominal_share_check(res, fo, seen, before)


def test_late_rest_grip_answers_timeout(monkeypatch):
    """The grip's backend ran out of time, and the diagnosis finds the deadline passed (its clock
    moved a minute on): 'timeout' with the nominal share."""
    import coopload.core.diagnose as diagnose

    alloc, fo, r, seen, before = _box_needing_a_grip(monkeypatch, "timeout")
    real_clock = diagnose.perf_counter
    monkeypatch.setattr(diagnose, "perf_counter", lambda: real_clock() + 60.0)
    res = alloc.allocate(fo, r, None)
    assert res.status == "timeout"
    _nominal_share_check(res, fo, seen, before)

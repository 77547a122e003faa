"""The contact wrench cone as a limit kind (coopload/core/limits/contact.py; its spec and geometry:
coopload/core/contact.py; issue 12).

Each part is judged against a formulation written here from the issue's model:
the yaw rows against the |.| form, the whole cone against Caron et al.'s span
form (forces in the friction pyramid at the pad's four corners, an LP), and the
allocator's alpha* against a full-variable HiGHS LP in (F, alpha, t) whose cone
rows use epigraph variables t >= |.| instead of sign cases.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial.transform import Rotation

from coopload.core import Allocator, ArmConfig
from coopload.core.contact import ROW_LABELS, ContactSpec, cone_margin, contact_wrench
from coopload.core.limits import ContactWrenchCone
from coopload.core.limits import Tick

from .reference import full_constraints

HIGHS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def _perpendicular(normal, angle):
    """A unit tangent perpendicular to ``normal``, at ``angle`` about it from a fixed start."""
    start = np.eye(3)[int(np.argmin(np.abs(normal)))]
    t0 = start - (start @ normal) * normal
    t0 /= np.linalg.norm(t0)
    return np.cos(angle) * t0 + np.sin(angle) * np.cross(normal, t0)


def _random_spec(rng, normal=None, min_normal=0.0):
    n = rng.normal(size=3) if normal is None else np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    return ContactSpec(n, _perpendicular(n, rng.uniform(0, 2 * np.pi)), rng.uniform(0.3, 1.2),
                       (rng.uniform(0.01, 0.08), rng.uniform(0.01, 0.08)), min_normal)


def _rows_at(cone: ContactWrenchCone, rotation, f_i, f_ext_i):
    """The limit's values lower <= value <= upper at F_i, through compute_rows (the protocol)."""
    k = cone.arm + 1
    dist = np.zeros((k, 6))
    dist[cone.arm] = f_ext_i
    rows = cone.compute_rows(Tick(np.zeros(6), np.zeros((k, 3)), dist, rotation, [None] * k, [None] * k))
    return rows.wrench @ f_i + rows.offset


def _w_c(spec, rotation, f):
    """Contact wrench, written from the issue: Rc = R [t, n x t, n]; blockdiag(Rc^T, Rc^T) f."""
    rc = rotation @ np.column_stack([spec.tangent, np.cross(spec.normal, spec.tangent), spec.normal])
    return np.r_[rc.T @ f[:3], rc.T @ f[3:]]


def _yaw_bounds(spec, w):
    fx, fy, fz, tx, ty, _ = w
    mu, (x, y) = spec.mu, spec.half_size
    lo = -mu * (x + y) * fz + abs(y * fx - mu * tx) + abs(x * fy - mu * ty)
    hi = mu * (x + y) * fz - abs(y * fx + mu * tx) - abs(x * fy + mu * ty)
    return lo, hi


def test_row_names_and_structure():
    spec = ContactSpec([0, 0, 1], [1, 0, 0], 0.5, (0.04, 0.03), 2.0)
    cone = ContactWrenchCone(1, "arm2", spec, force_scale=10.0)
    assert cone.names[0] == "arm2.contact.min_normal" and "arm2.contact.cop_y-" in cone.names
    assert "arm2.contact.friction_x+" in cone.names and "arm2.contact.yaw_max+-" in cone.names
    assert len(set(cone.names)) == cone.n_rows == len(ROW_LABELS) == 17
    assert cone.lower[0] == 2.0 and cone.upper[0] == np.inf
    assert np.all(cone.upper[1:] == 0) and np.all(cone.lower[1:] == -np.inf)
    # friction row f_x - mu f_z: coefficients (1, -mu) -> 10 N * sqrt(1 + mu^2)
    assert cone.scale[1] == pytest.approx(10.0 * np.sqrt(1.25))
    assert not cone.reads_internal and not cone.constant_rows


def test_yaw_rows_against_the_absolute_value_form():
    """The 4 + 4 sign-expanded yaw rows hold iff the |.| inequalities hold, on random wrenches."""
    rng = np.random.default_rng(12)
    counts = {"min_in": 0, "min_out": 0, "max_in": 0, "max_out": 0}
    checked = 0
    labels = np.array(ROW_LABELS)
    yaw_min = np.char.startswith(labels, "yaw_min")
    yaw_max = np.char.startswith(labels, "yaw_max")
    for case in range(3000):
        spec = _random_spec(rng)
        rot = Rotation.random(random_state=rng).as_matrix()
        cone = ContactWrenchCone(0, "arm1", spec)
        fz = rng.uniform(0.5, 20)
        w = np.r_[rng.uniform(-1.5, 1.5, 2) * spec.mu * fz, fz,
                  rng.uniform(-1.5, 1.5) * spec.half_size[1] * fz,
                  rng.uniform(-1.5, 1.5) * spec.half_size[0] * fz, 0.0]
        lo, hi = _yaw_bounds(spec, w)
        # tau_z on either side of either bound
        w[5] = (lo if case % 2 else hi) + rng.uniform(-1, 1) * spec.mu * sum(spec.half_size) * fz
        lo_ok, hi_ok = w[5] >= lo, w[5] <= hi
        if min(abs(w[5] - lo), abs(w[5] - hi)) < 1e-9 * fz:
            continue
        # back to world axes at the grasp, split into the arm's wrench and a disturbance
        rc = rot @ spec.frame
        f_total = np.r_[rc @ w[:3], rc @ w[3:]]
        f_ext = rng.normal(scale=5, size=6)
        value = _rows_at(cone, rot, f_total - f_ext, f_ext)
        tol = 1e-9 * fz
        assert bool(np.all(value[yaw_min] <= tol)) == lo_ok, case
        assert bool(np.all(value[yaw_max] <= tol)) == hi_ok, case
        counts["min_in" if lo_ok else "min_out"] += 1
        counts["max_in" if hi_ok else "max_out"] += 1
        checked += 1
    assert checked >= 2900 and min(counts.values()) >= 500, (checked, counts)


def _in_span(spec, w):
    """Caron et al.'s span form: w = sum over the corners of (f_j, p_j x f_j), f_j in the friction pyramid."""
    mu, (x, y) = spec.mu, spec.half_size
    corners = [np.array([sx * x, sy * y, 0.0]) for sx in (1, -1) for sy in (1, -1)]
    a_eq = np.zeros((6, 12))
    a_ub = []
    for j, p in enumerate(corners):
        cols = slice(3 * j, 3 * j + 3)
        a_eq[:3, cols] = np.eye(3)
        a_eq[3:, cols] = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])  # p x f
        for axis in (0, 1):
            for sign in (1, -1):
                row = np.zeros(12)
                row[3 * j + axis] = sign
                row[3 * j + 2] = -mu
                a_ub.append(row)
    bounds = [(None, None), (None, None), (0, None)] * 4
    res = linprog(np.zeros(12), A_ub=np.array(a_ub), b_ub=np.zeros(len(a_ub)), A_eq=a_eq, b_eq=w,
                  bounds=bounds, method="highs", options=HIGHS)
    assert res.status in (0, 2), res.message
    return res.status == 0


def test_the_cone_is_the_span_of_the_corner_friction_pyramids():
    """In the 17 rows (min_normal_force 0) iff a sum of corner forces inside their pyramids."""
    rng = np.random.default_rng(15)
    inside = outside = skipped = 0
    for case in range(1500):
        spec = _random_spec(rng)
        rot = Rotation.random(random_state=rng).as_matrix()
        cone = ContactWrenchCone(0, "arm1", spec)
        # a point of the span, then stretched along a random direction: both sides of the boundary
        mu, (x, y) = spec.mu, spec.half_size
        w = np.zeros(6)
        for sx in (1, -1):
            for sy in (1, -1):
                fz = rng.uniform(0, 10)
                f = np.r_[rng.uniform(-mu, mu, 2) * fz, fz]
                p = np.array([sx * x, sy * y, 0.0])
                w += np.r_[f, np.cross(p, f)]
        scale = np.r_[np.full(3, 10.0), np.full(3, 10.0 * max(x, y))]
        w += rng.uniform(0, 0.6) * rng.normal(size=6) * scale
        rc = rot @ spec.frame
        f_total = np.r_[rc @ w[:3], rc @ w[3:]]
        f_ext = rng.normal(scale=5, size=6)
        value = _rows_at(cone, rot, f_total - f_ext, f_ext)
        worst = float(np.max(np.r_[cone.lower[0] - value[0], value[1:] - cone.upper[1:]] / cone.scale))
        if abs(worst) < 1e-6:
            skipped += 1
            continue
        assert _in_span(spec, w) == (worst < 0), (case, worst)
        inside += worst < 0
        outside += worst > 0
    assert inside >= 300 and outside >= 300 and skipped <= 15, (inside, outside, skipped)


def test_contact_wrench_and_margin_helpers():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        spec = _random_spec(rng, min_normal=rng.uniform(0, 3))
        rot = Rotation.random(random_state=rng).as_matrix()
        f, f_ext = rng.normal(scale=10, size=6), rng.normal(scale=3, size=6)
        w = contact_wrench(spec, rot, f, f_ext)
        np.testing.assert_allclose(w, _w_c(spec, rot, f + f_ext), atol=1e-12)
        margin, label = cone_margin(spec, rot, f, f_ext)
        # by hand: the slacks of the |.| form, each in its row's unit
        fx, fy, fz, tx, ty, tz = w
        mu, (x, y) = spec.mu, spec.half_size
        lo, hi = _yaw_bounds(spec, w)
        slack = {"min_normal": fz - spec.min_normal_force, "friction_x": mu * fz - abs(fx),
                 "friction_y": mu * fz - abs(fy), "cop_x": x * fz - abs(ty), "cop_y": y * fz - abs(tx),
                 "yaw_min": tz - lo, "yaw_max": hi - tz}
        assert margin == pytest.approx(min(slack.values()), abs=1e-9)
        assert slack[label.rstrip("+-")] == pytest.approx(margin, abs=1e-9)
        checked += 1
    assert checked == 200


# -- in the Allocator ---------------------------------------------------------------


def _scene(seed):
    """Pads on a box (object axes), by seed % 4; arm1 (index 0) is the pushed arm.

    0: K = 2, two side pads squeezing along x, both compensating. 1: K = 2, two palms under the box
    (+z normals), both compensating: no squeeze, so the cones bound alpha. 2: K = 3, arm1 rigid and
    outside C, two palms under it. 3: K = 3, arm1 a palm under it and outside C (its cone is a fixed
    check), two side pads. Torque limits bound the squeeze.
    """
    rng = np.random.default_rng(seed)
    variant = seed % 4
    k = 2 if variant < 2 else 3
    rot = Rotation.from_rotvec(rng.uniform(-0.25, 0.25, 3)).as_matrix()
    a = rng.uniform(0.12, 0.25)
    jitter = lambda: rng.uniform(-0.03, 0.03)  # noqa: E731
    side = [((-a, jitter(), jitter()), (1.0, 0, 0)), ((a, jitter(), jitter()), (-1.0, 0, 0))]
    under = [((-a, jitter(), -0.1), (0, 0, 1.0)), ((a, jitter(), -0.1), (0, 0, 1.0))]
    pads = {0: side, 1: under, 2: [((0, 0, 0.1), None)] + under, 3: [((0, 0, -0.1), (0, 0, 1.0))] + side}[variant]
    grasps = np.array([rot @ np.array(r) for r, _ in pads])
    specs = [None if n is None else _random_spec(rng, normal=n, min_normal=rng.uniform(0, 3)) for _, n in pads]
    comp = [True, True] if k == 2 else [False, True, True]
    dist = np.zeros((k, 6))
    dist[0] = np.r_[rng.uniform(-15, 15, 2), rng.uniform(10, 40), rng.uniform(-1, 1, 3)]
    dist[0, :3] = rot @ dist[0, :3]  # mostly into the object along z (object axes)
    fo = np.r_[rng.uniform(-3, 3, 2), rng.uniform(20, 40), rng.uniform(-1, 1, 3)]
    J = [rng.normal(scale=0.5, size=(6, 7)) for _ in range(k)]
    b = [rng.normal(scale=5, size=7) for _ in range(k)]
    tau_max = [np.abs(b[i]) + rng.uniform(15, 60, 7) for i in range(k)]
    p = dict(grasps=grasps, J=J, b=b, dist=dist, comp=comp, fo=fo, tau_max=tau_max)
    return p, rot, specs


def _reference_alpha(p, rot, specs):
    """max alpha in z = (F, alpha, t): the full problem plus each pad's cone, |.| through t >= |.|."""
    a_eq, b_eq, a_ub, b_ub = full_constraints(p)
    k = len(p["grasps"])
    n_f = 6 * k + 1
    pads = [i for i in range(k) if specs[i] is not None]
    n = n_f + 4 * len(pads)
    a_eq = np.hstack([a_eq, np.zeros((len(a_eq), n - n_f))])
    rows, rhs = [np.hstack([a_ub, np.zeros((len(a_ub), n - n_f))])], [b_ub]

    def row(coef_w, t_coef=()):  # coef_w . w_c + sum t_coef <= rhs, with w_c affine in F_i
        r = np.zeros(n)
        r[6 * i : 6 * i + 6] = coef_w @ t_map
        for col, c in t_coef:
            r[col] = c
        return r, -coef_w @ t_map @ p["dist"][i]

    for slot, i in enumerate(pads):
        spec = specs[i]
        rc = rot @ np.column_stack([spec.tangent, np.cross(spec.normal, spec.tangent), spec.normal])
        t_map = np.block([[rc.T, np.zeros((3, 3))], [np.zeros((3, 3)), rc.T]])  # w_c = t_map (F_i + F_ext)
        mu, (x, y) = spec.mu, spec.half_size
        fx, fy, fz, tx, ty, tz = np.eye(6)
        t1, t2, t3, t4 = (n_f + 4 * slot + j for j in range(4))
        cons = [(-fz, (), -spec.min_normal_force)]  # f_z >= f_min
        for u, bound in ((fx, mu * fz), (fy, mu * fz), (tx, y * fz), (ty, x * fz)):
            cons += [(u - bound, (), 0.0), (-u - bound, (), 0.0)]  # |u| <= bound
        u1, u2 = y * fx - mu * tx, x * fy - mu * ty
        u3, u4 = y * fx + mu * tx, x * fy + mu * ty
        for t, u in ((t1, u1), (t2, u2), (t3, u3), (t4, u4)):
            cons += [(u, ((t, -1.0),), 0.0), (-u, ((t, -1.0),), 0.0)]  # t >= |u|
        cons += [(-mu * (x + y) * fz - tz, ((t1, 1.0), (t2, 1.0)), 0.0),  # tau_min + |.| + |.| <= tau_z
                 (tz - mu * (x + y) * fz, ((t3, 1.0), (t4, 1.0)), 0.0)]  # tau_z <= tau_max - |.| - |.|
        for coef, tc, bound in cons:
            r, shift = row(coef, tc)
            rows.append(r[None])
            rhs.append(np.array([bound + shift]))
    c = np.zeros(n)
    c[6 * k] = -1
    bounds = [(None, None)] * (6 * k) + [(0, 1)] + [(0, None)] * (n - n_f)
    res = linprog(c, A_ub=np.vstack(rows), b_ub=np.concatenate(rhs), A_eq=a_eq, b_eq=b_eq, bounds=bounds,
                  method="highs", options=HIGHS)
    assert res.status in (0, 2), res.message
    return None if res.status == 2 else float(res.x[6 * k])


def _brute_margin(spec, w):
    fx, fy, fz, tx, ty, tz = w
    mu, (x, y) = spec.mu, spec.half_size
    lo, hi = _yaw_bounds(spec, w)
    return min(fz - spec.min_normal_force, mu * fz - abs(fx), mu * fz - abs(fy), x * fz - abs(ty),
               y * fz - abs(tx), tz - lo, hi - tz)


@pytest.mark.parametrize("solver", ["daqp", "clarabel"])
def test_alpha_with_contact_cones_matches_an_independent_lp(solver):
    counts = {"binding_contact": 0, "full": 0, "infeasible": 0, "optimal": 0, "k2": 0, "k3": 0}
    compiled = 0
    for seed in range(80):
        p, rot, specs = _scene(seed)
        k = len(p["grasps"])
        arms = [ArmConfig(f"arm{i + 1}", p["comp"][i], 7, tuple(p["tau_max"][i])) for i in range(k)]
        # plain cone rows (no rest grip, no pressing): the rows alone against the LP
        limits = [ContactWrenchCone(i, f"arm{i + 1}", s, force_scale=10.0, rest_grip=False)
                  for i, s in enumerate(specs) if s]
        # cold starts: the two paths then see the same solver state
        alloc = Allocator(arms, solver=solver, limits=limits, warm_start=False)
        args = (p["fo"], p["grasps"], p["dist"], p["J"], p["b"], rot)
        res = alloc.allocate(*args)
        numpy_res = alloc.solve(alloc.build(*args))
        compiled += alloc._kernel is not None
        assert res.status == numpy_res.status, seed
        ref = _reference_alpha(p, rot, specs)
        counts[f"k{k}"] += 1
        if ref is None:
            assert res.status == "infeasible", (seed, res.status, res.alpha)
            counts["infeasible"] += 1
            continue
        assert res.status == "optimal", (seed, res.status, ref)
        assert abs(res.alpha - ref) <= 1e-6, (seed, res.alpha, ref)
        assert abs(res.alpha - numpy_res.alpha) <= 1e-9, seed
        np.testing.assert_allclose(res.wrenches, numpy_res.wrenches, atol=1e-9, err_msg=str(seed))
        for i, spec in enumerate(specs):
            if spec is not None:  # every pad inside its cone, by the |.| form
                w = _w_c(spec, rot, res.wrenches[i] + p["dist"][i])
                assert _brute_margin(spec, w) >= -1e-6 * max(1.0, float(np.abs(w).max())), (seed, i)
        counts["optimal"] += 1
        counts["full"] += res.alpha > 1 - 1e-9
        counts["binding_contact"] += res.alpha < 1 - 1e-6 and any(".contact." in n for n in res.active_limits)
    assert counts["k2"] == counts["k3"] == 40, counts
    assert counts["optimal"] >= 50 and counts["binding_contact"] >= 20 and counts["full"] >= 10, counts
    assert counts["infeasible"] >= 8, counts
    assert compiled in (0, 80)


def test_bad_specs_name_the_field():
    good = dict(normal=[0, 0, 1], tangent=[1, 0, 0], mu=0.5, half_size=(0.04, 0.03), min_normal_force=1.0)
    cases = [
        ("contact.normal", dict(normal=[0, 0, 2])),
        ("contact.normal", dict(normal=[0, 0])),
        ("contact.normal", dict(normal=[0, np.nan, 1])),
        ("contact.tangent", dict(tangent=[1, 1, 0])),
        ("contact.tangent", dict(tangent=[0.6, 0, 0.8])),  # unit, not perpendicular
        ("contact.mu", dict(mu=0.0)),
        ("contact.mu", dict(mu=-1.0)),
        ("contact.mu", dict(mu="high")),
        ("contact.half_size", dict(half_size=(0.04, 0.0))),
        ("contact.half_size", dict(half_size=(0.04,))),
        ("contact.half_size", dict(half_size=(0.04, np.inf))),
        ("contact.min_normal_force", dict(min_normal_force=-0.1)),
        ("contact.min_normal_force", dict(min_normal_force=np.nan)),
    ]
    checked = 0
    for field, change in cases:
        with pytest.raises(ValueError, match="^" + re.escape(field) + ":"):
            ContactSpec(**{**good, **change})
        checked += 1
    assert checked == len(cases)
    with pytest.raises(ValueError, match=r"^arms\[1\]\.contact\.mu:"):
        ContactSpec(**{**good, "mu": 0}, where="arms[1].contact")
    with pytest.raises(ValueError, match="^force_scale:"):
        ContactWrenchCone(0, "arm1", ContactSpec(**good), force_scale=0.0)
    with pytest.raises(ValueError, match="^contact:"):
        ContactWrenchCone(0, "arm1", good)
    # within the input tolerance, the frame is stored exactly orthonormal
    spec = ContactSpec(**{**good, "normal": [0, 1e-7, 1 + 1e-7]})
    np.testing.assert_allclose(spec.frame.T @ spec.frame, np.eye(3), atol=1e-15)


def test_a_bad_force_scale_names_the_field_and_the_rows_are_read_only():
    spec = ContactSpec([0, 0, 1], [1, 0, 0], 0.5, (0.04, 0.03), 2.0)
    for bad in (-1.0, 0.0, "x", float("nan")):
        with pytest.raises(ValueError, match=r"^force_scale: "):
            ContactWrenchCone(0, "arm1", spec, force_scale=bad)
    cone = ContactWrenchCone(0, "arm1", spec)
    # the compiled path reads the rows fixed to the object once: nobody may change them after
    assert not cone.object_rows.flags.writeable
    with pytest.raises(ValueError):
        cone.object_rows[0, 0] = 1.0

"""The limit protocol: a new kind written here alone, the built problem as a value,
per-arm internal limits, the checks on the inputs, and the contract on odd outcomes
(no compensator, infeasible). Each is judged against an independent formulation in
full variables (F, alpha) (tests/reference.py)."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import qpsolvers
from scipy.optimize import linprog

from coopload.core import Allocator, ArmConfig
from coopload.core.limits import Limit, LimitRows, Tick

from .problems import random_problem
from .reference import G_of, analytic, full_constraints, reference_alpha, reference_wrenches, weighted_pinv


class ForceBox(Limit):
    """|f_x|, |f_y|, |f_z| <= bound on arm i's force (world axes) [N]: a box around a force-norm bound."""

    def __init__(self, arm: int, name: str, bound: float):
        super().__init__(arm, [f"{name}.force_box[{a}]" for a in "xyz"], [-bound] * 3, [bound] * 3)
        self._rows = LimitRows(np.eye(3, 6), None, None)

    def compute_rows(self, tick: Tick) -> LimitRows:
        return self._rows


class PressAtLeast(Limit):
    """A one-sided row: arm i pushes along world z by at least ``minimum`` [N] (f_z >= minimum)."""

    def __init__(self, arm: int, name: str, minimum: float, scale: float = 10.0):
        super().__init__(arm, [f"{name}.press_z"], [minimum], [np.inf], [scale])
        self._rows = LimitRows(np.eye(6)[2:3], None, None)

    def compute_rows(self, tick: Tick) -> LimitRows:
        return self._rows


class OneSided(Limit):
    """One row with a single finite side on arm i's force along world ``axis`` [N]."""

    def __init__(self, arm: int, name: str, axis: int, lower: float, upper: float, scale: float):
        super().__init__(arm, [f"{name}.one_sided[{axis}]"], [lower], [upper], [scale])
        self._rows = LimitRows(np.eye(6)[axis : axis + 1], None, None)

    def compute_rows(self, tick: Tick) -> LimitRows:
        return self._rows


def _full_rows_with(p, extra):
    """The full problem's rows plus ``extra``: a list of (arm, rows (n, 6), lower, upper) on F_arm."""
    a_eq, b_eq, a_ub, b_ub = full_constraints(p)
    n = a_eq.shape[1]
    rows, rhs = [a_ub], [b_ub]
    for arm, coef, lower, upper in extra:
        block = np.zeros((len(coef), n))
        block[:, 6 * arm : 6 * arm + 6] = coef
        for sign, bound in ((1, upper), (-1, lower)):
            keep = np.isfinite(bound)
            rows.append(sign * block[keep])
            rhs.append(sign * np.asarray(bound, float)[keep])
    return a_eq, b_eq, np.vstack(rows), np.concatenate(rhs)


def _lp_alpha(a_eq, b_eq, a_ub, b_ub):
    n = a_eq.shape[1]
    c = np.zeros(n)
    c[-1] = -1
    res = linprog(c, A_ub=a_ub, b_ub=b_ub, A_eq=a_eq, b_eq=b_eq,
                  bounds=[(None, None)] * (n - 1) + [(0, 1)], method="highs",
                  options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    return None if res.status == 2 else float(res.x[-1])


def _arms(p):
    return [ArmConfig(f"arm{i + 1}", p["comp"][i], 7, tuple(p["tau_max"][i])) for i in range(len(p["grasps"]))]


@pytest.mark.parametrize("solver", ["daqp", "quadprog", "proxsuite"])
def test_a_new_limit_kind_defined_here_gets_alpha_from_an_independent_lp(solver):
    """A force box written in this file alone binds alpha; the allocator agrees with HiGHS on (F, alpha)."""
    checked = binding = 0
    for seed in range(40):
        k = 2 + seed % 3
        p = random_problem(300 + seed, k, n_comp=k - 1, tight=False)
        fa1, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
        # the busiest arm's nominal force: full compensation needs more for most seeds
        bound = float(np.max(np.abs(f0.reshape(k, 6)[:, :3])))
        extra = [ForceBox(i, f"arm{i + 1}", bound) for i in range(k)]
        ref = _lp_alpha(*_full_rows_with(p, [(i, np.eye(3, 6), [-bound] * 3, [bound] * 3) for i in range(k)]))
        res = Allocator(_arms(p), solver=solver, limits=extra).allocate(
            p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        if ref is None:
            assert res.status == "infeasible"
            continue
        assert res.status == "optimal", seed
        assert abs(res.alpha - ref) <= 1e-6, (seed, res.alpha, ref)
        assert np.all(np.abs(res.wrenches[:, :3]) <= bound * (1 + 1e-6))
        binding += res.alpha < 1 - 1e-6 and any(".force_box[" in n for n in res.active_limits)
        checked += 1
    assert checked >= 35 and binding >= 15, (checked, binding)


def test_a_one_sided_row_binds_alpha_like_the_independent_lp():
    """arm2 must keep pressing up by at least some force: a lower bound only, no upper side."""
    checked = 0
    for seed in range(20):
        p = random_problem(500 + seed, 2, n_comp=1, tight=False)
        fa1, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
        fz0, fz1 = f0[8], fa1[8]
        if abs(fz1 - fz0) < 1.0:
            continue
        minimum = min(fz0, fz1) + 0.3 * abs(fz1 - fz0) if fz1 < fz0 else fz0 - 1.0
        ref = _lp_alpha(*_full_rows_with(p, [(1, np.eye(6)[2:3], [minimum], [np.inf])]))
        res = Allocator(_arms(p), limits=[PressAtLeast(1, "arm2", minimum)]).allocate(
            p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        assert ref is not None and res.status == "optimal"
        assert abs(res.alpha - ref) <= 1e-7
        assert res.wrenches[1, 2] >= minimum - 1e-6
        checked += 1
    assert checked >= 10


def test_the_built_problem_is_a_value_that_another_solver_can_solve():
    """build() exposes the rows; HiGHS on (A, h, lb, ub) finds the same alpha, and solve(build()) == allocate()."""
    checked = 0
    for seed in range(15):
        p = random_problem(700 + seed, 3, n_comp=2, internal=True)
        internal = (tuple(p["internal"][:3]), tuple(p["internal"][3:]))
        alloc = Allocator(_arms(p), internal_limit=internal)
        pb = alloc.build(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        assert pb.A.shape == (len(pb.h), pb.variables) and len(pb.row_names) == pb.L.shape[0]
        assert pb.L.shape[1] == 6 * 3 and pb.M.shape == (18, pb.variables)
        assert all(name in alloc.row_names for name in pb.row_names)
        res = linprog(pb.q1, A_ub=pb.A, b_ub=pb.h, bounds=list(zip(pb.lb, pb.ub)), method="highs")
        direct = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        solved = alloc.solve(pb)
        if res.status == 2:
            assert direct.status == solved.status == "infeasible"
            continue
        assert direct.status == solved.status == "optimal"
        assert abs(res.x[-1] - solved.alpha) <= 1e-6
        np.testing.assert_allclose(solved.wrenches, direct.wrenches, atol=1e-9)
        # the rows say what the report says: value = L F + c at the answer
        value = pb.L @ solved.wrenches.ravel() + pb.c
        ratio = np.abs(value) / pb.upper
        assert abs(ratio.max() - solved.max_limit_ratio) <= 1e-9
        checked += 1
    assert checked >= 8


def test_per_arm_internal_limit_overrides_the_default():
    """arm2 carries its own internal bound; arm1 the request-level one."""
    r = np.array([[-0.25, 0, 0], [0.25, 0, 0]])
    dist = [[0, 0, 25.0, 0, 0, 0], [0] * 6]
    inf = (np.inf,) * 3
    default = ((np.inf, np.inf, 100.0), inf)
    arms = [ArmConfig("arm1", False), ArmConfig("arm2", True, internal_limit=((np.inf, np.inf, 20.0), inf))]
    alloc = Allocator(arms, internal_limit=default)
    assert alloc.row_names == ("arm1.internal.force[2]", "arm2.internal.force[2]")
    res = alloc.allocate(np.zeros(6), r, dist)
    # by hand (tests/test_allocator_infeasible.py): arm2's 20 N binds at alpha = 1 - 5 / share
    share = 12.5 + 0.25 * 6.25 / 2.125
    assert res.alpha == pytest.approx(1 - 5 / share, abs=1e-9)
    assert res.active_limits == ["arm2.internal.force[2]"]


def test_no_compensating_arm_says_so_instead_of_alpha_one():
    r = np.array([[-0.25, 0, 0], [0.25, 0, 0]])
    both_hit = [[0, 0, 25.0, 0, 0, 0], [0, 0, -5.0, 0, 0, 0]]
    checked = 0
    for method in ("qp", "analytic"):
        for arms, grasps, dist in (([ArmConfig("solo", False)], r[:1], both_hit[:1]),
                                   ([ArmConfig("arm1", False), ArmConfig("arm2", False)], r, both_hit)):
            res = Allocator(arms, method=method).allocate([0, 0, 10.0, 0, 0, 0], grasps, dist)
            assert res.status == "optimal" and res.alpha == 0.0
            assert res.warnings and "no arm can compensate" in res.warnings[0]
            g = G_of(grasps)
            np.testing.assert_allclose(res.residual, g @ np.ravel(dist), atol=1e-9)
            checked += 1
        # undisturbed: nothing to say
        res = Allocator([ArmConfig("solo", False)], method=method).allocate([0, 0, 10.0, 0, 0, 0], r[:1])
        assert res.warnings == []
    assert checked == 4


def _least_violation_reference(pb, alloc):
    """Independent: in (x, s), min sum(s), then min |F - F_a(0)|^2_{W^-1} with sum(s) at its minimum."""
    m, n = pb.A.shape
    a_ub = np.hstack([pb.A, -np.eye(m)])
    bounds = [(lo if np.isfinite(lo) else None, up if np.isfinite(up) else None) for lo, up in zip(pb.lb, pb.ub)]
    lp = linprog(np.r_[np.zeros(n), np.ones(m)], A_ub=a_ub, b_ub=pb.h, bounds=bounds + [(0, None)] * m,
                 method="highs")
    assert lp.status == 0
    s_star = lp.fun
    w_inv = 1.0 / alloc.w_diag
    hess = np.zeros((n + m, n + m))
    hess[:n, :n] = pb.M.T @ (w_inv[:, None] * pb.M) + 1e-12 * np.eye(n)
    lin = np.zeros(n + m)
    lin[:n] = pb.M.T @ (w_inv * (pb.offset - pb.f0))
    g = np.vstack([a_ub, np.r_[np.zeros(n), np.ones(m)][None]])
    hh = np.r_[pb.h, s_star + 1e-9]
    lb = np.r_[[b if b is not None else -1e20 for b, _ in bounds], np.zeros(m)]
    ub = np.r_[[b if b is not None else 1e20 for _, b in bounds], np.full(m, 1e20)]
    with warnings.catch_warnings():  # an "AlmostSolved" status is taken, and checked just below
        warnings.simplefilter("ignore")
        sol = qpsolvers.solve_problem(qpsolvers.Problem(hess, lin, g, hh, lb=lb, ub=ub), solver="clarabel",
                                      tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    # the least-violation set can be a thin sliver: Clarabel may stop at its reduced accuracy there
    assert str(sol.extras["status"]) in ("Solved", "AlmostSolved"), sol.extras["status"]
    z = sol.x
    return s_star, pb.offset + pb.M @ z[:n]


def _fixed_torque_excesses(arms, p, res) -> dict:
    """{row name: (excess, limit)} of the torque rows over their limits of the arms outside C (their
    wrenches fixed at the load share, outside the least-violation LP), from J^T F + b of the answer."""
    out = {}
    for i, arm in enumerate(arms):
        if arm.compensates:
            continue
        tau = p["J"][i].T @ res.wrenches[i] + p["b"][i]
        for j, (t, lim) in enumerate(zip(tau, arm.torque_limit)):
            if abs(t) > lim * (1 + 1e-9):
                out[f"{arm.name}.torque[{j}]"] = (abs(t) - lim, lim)
    return out


@pytest.mark.parametrize("shares", [None, ((1.0, 2.5, 0.6), (1.0, 0.5, 3.0))], ids=["equal", "load_shares"])
def test_infeasible_answers_are_the_least_violation_wrenches_nearest_the_nominal_share(shares):
    """Load shares change the metric W^-1 of 'nearest': unequal ones tell W from W^-1."""
    checked = 0
    for seed in range(60 if shares is None else 30):
        p = random_problem(900 + seed, 3, n_comp=2, internal=True)
        p["internal"] = p["internal"] * 0.15  # too tight: infeasible for most seeds
        internal = (tuple(p["internal"][:3]), tuple(p["internal"][3:]))
        arms = _arms(p)
        if shares is not None:
            arms = [ArmConfig(a.name, a.compensates, a.n_joints, a.torque_limit, mass_share=ms, inertia_share=js)
                    for a, ms, js in zip(arms, *shares)]
        alloc = Allocator(arms, internal_limit=internal)
        res = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        if res.status != "infeasible":
            continue
        assert res.alpha is None and res.conflicts
        pb = alloc.build(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        s_star, f_ref = _least_violation_reference(pb, alloc)
        # each conflict's excess is in its limit's unit; as fractions of the limits they add up to s*
        # plus the fixed arms' own excesses (rows no x can move)
        fixed = _fixed_torque_excesses(arms, p, res)
        total = sum(c["excess"] / abs(c["limit"]) for c in res.conflicts)
        s_fixed = sum(e / lim for e, lim in fixed.values())
        assert abs(total - s_star - s_fixed) <= 1e-6 * max(1.0, s_star)
        # the point: violation at s* (to the diagnosis' 1e-9 relative budget), then no farther from
        # F_a(0) than the reference. The least-violation set can be a thin sliver, so the wrenches
        # themselves are compared loosely.
        x = np.linalg.lstsq(pb.M, res.wrenches.ravel() - pb.offset, rcond=None)[0]
        np.testing.assert_allclose(pb.offset + pb.M @ x, res.wrenches.ravel(), atol=1e-9)
        violation = np.maximum(pb.A @ x - pb.h, 0).sum()
        assert violation <= s_star * (1 + 1e-8) + 1e-8
        w_inv = 1.0 / alloc.w_diag
        dist = lambda f: 0.5 * (f - pb.f0) @ (w_inv * (f - pb.f0))  # noqa: E731
        assert dist(res.wrenches.ravel()) <= dist(f_ref) * (1 + 1e-6) + 1e-9
        scale = max(1.0, float(np.max(np.abs(f_ref))))
        np.testing.assert_allclose(res.wrenches.ravel(), f_ref, atol=1e-2 * scale)
        checked += 1
    assert checked >= (10 if shares is None else 5), checked


def test_conflict_excesses_add_up_to_the_least_violation_with_load_shares():
    """The conflicts are the answer's own excesses: the variable rows' fractions of their limits add
    up to the least violation s* of an independent LP, and an arm outside C (its wrench fixed at its
    load share) adds its torque excesses, computed here from J^T F + b against its torque limit."""
    p = random_problem(900, 3, n_comp=2, internal=True)
    p["internal"] = p["internal"] * 0.15
    internal = (tuple(p["internal"][:3]), tuple(p["internal"][3:]))
    arms = [ArmConfig(a.name, a.compensates, a.n_joints, a.torque_limit, mass_share=ms, inertia_share=js)
            for a, ms, js in zip(_arms(p), (1.0, 2.5, 0.6), (1.0, 0.5, 3.0))]
    alloc = Allocator(arms, internal_limit=internal)
    res = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
    assert res.status == "infeasible"
    pb = alloc.build(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
    s_star, _ = _least_violation_reference(pb, alloc)
    x = np.linalg.lstsq(pb.M, res.wrenches.ravel() - pb.offset, rcond=None)[0]
    assert np.maximum(pb.A @ x - pb.h, 0).sum() <= s_star * (1 + 1e-8) + 1e-8  # the point is right
    fixed = _fixed_torque_excesses(arms, p, res)
    assert fixed, "the case must have an arm outside C over its torque limit"
    by_name = {c["name"]: c for c in res.conflicts}
    for name, (excess, lim) in fixed.items():
        assert by_name[name]["excess"] == pytest.approx(excess, rel=1e-9)
        assert abs(by_name[name]["limit"]) == pytest.approx(lim, rel=1e-12)
    variable = sum(c["excess"] / abs(c["limit"]) for c in res.conflicts if c["name"] not in fixed)
    assert abs(variable - s_star) <= 1e-6 * max(1.0, s_star)
    total = sum(c["excess"] / abs(c["limit"]) for c in res.conflicts)
    assert total == pytest.approx(s_star + sum(e / lim for e, lim in fixed.values()), rel=1e-6)


def test_a_one_sided_row_in_conflict_reports_its_own_finite_bound():
    """Two arms push 30 N along z with f_z <= 5 (scale 4) and <= 7 (scale 2), and 0 N along x with
    f_x >= 10 (scale 3) and >= 12 (scale 6). By hand: the 18 N short along z go over the row whose
    fraction is cheaper (scale 4), the 22 N along x under the scale-6 row; each conflict names the
    finite side it crosses, never the open one."""
    arms = [ArmConfig("arm1", True, 7, (500.0,) * 7), ArmConfig("arm2", True, 7, (500.0,) * 7)]
    limits = [OneSided(0, "arm1", 2, -np.inf, 5.0, 4.0), OneSided(1, "arm2", 2, -np.inf, 7.0, 2.0),
              OneSided(0, "arm1", 0, 10.0, np.inf, 3.0), OneSided(1, "arm2", 0, 12.0, np.inf, 6.0)]
    r = np.array([[-0.25, 0, 0], [0.25, 0, 0]])
    res = Allocator(arms, limits=limits).allocate(np.array([0, 0, 30.0, 0, 0, 0]), r, np.zeros((2, 6)),
                                                  [np.eye(6, 7)] * 2, [np.zeros(7)] * 2)
    assert res.status == "infeasible"
    by_name = {c["name"]: c for c in res.conflicts}
    assert set(by_name) == {"arm1.one_sided[2]", "arm2.one_sided[0]"}
    assert by_name["arm1.one_sided[2]"]["limit"] == 5.0  # the upper side of an upper-only row
    assert by_name["arm2.one_sided[0]"]["limit"] == 12.0  # the lower side of a lower-only row
    assert by_name["arm1.one_sided[2]"]["excess"] == pytest.approx(18.0, rel=1e-6)
    assert by_name["arm2.one_sided[0]"]["excess"] == pytest.approx(22.0, rel=1e-6)
    # the excesses are the answer's own: its wrenches cross those bounds by that much
    assert res.wrenches[0, 2] - 5.0 == pytest.approx(18.0, rel=1e-6)
    assert 12.0 - res.wrenches[1, 0] == pytest.approx(22.0, rel=1e-6)


def test_inputs_are_checked_and_named():
    arms = [ArmConfig("arm1", False, 7, (50.0,) * 7), ArmConfig("arm2", True, 7, (50.0,) * 7)]
    alloc = Allocator(arms)
    r = np.array([[-0.25, 0, 0], [0.25, 0, 0]])
    j, b = [np.eye(6, 7)] * 2, [np.zeros(7)] * 2
    ok = dict(desired_wrench=np.zeros(6), grasps=r, disturbances=np.zeros((2, 6)), jacobians=j, biases=b)
    cases = [
        ("desired_wrench", dict(desired_wrench=[np.nan, 0, 0, 0, 0, 0])),
        ("disturbances", dict(disturbances=[[np.inf, 0, 0, 0, 0, 0], [0] * 6])),
        ("grasps", dict(grasps=r[:1])),
        ("desired_wrench", dict(desired_wrench=np.zeros(5))),
        ("jacobians[1]", dict(jacobians=[np.eye(6, 7), np.eye(6, 5)])),
        ("biases[0]", dict(biases=[np.zeros(6), np.zeros(7)])),
        ("object_rotation", dict(object_rotation=np.eye(2))),
    ]
    checked = 0
    for field, change in cases:
        with pytest.raises(ValueError, match="^" + re.escape(field)):
            alloc.allocate(**{**ok, **change})
        checked += 1
    assert checked == len(cases)
    with pytest.raises(ValueError, match=r"^arms\[0\]\.torque_limit: 2 entries"):
        Allocator([ArmConfig("a", True, 7, (1.0, 1.0))])
    with pytest.raises(ValueError, match=r"^jacobians\[1\]: this arm has a torque limit"):
        alloc.allocate(np.zeros(6), r, None, [np.eye(6, 7), None], [np.zeros(7), None])
    with pytest.raises(ValueError, match=r"^alpha"):
        Allocator(arms, method="analytic").allocate(np.zeros(6), r, None, j, b, alpha=1.5)
    assert np.allclose(weighted_pinv(G_of(r), np.ones(12)), np.linalg.pinv(G_of(r)))


def test_constant_rows_are_read_once_by_the_compiled_path():
    """A limit that declares constant_rows is asked once; its rows still bind every tick."""

    class CountedBox(ForceBox):
        constant_rows = True
        calls = 0

        def compute_rows(self, tick):
            CountedBox.calls += 1
            return super().compute_rows(tick)

    p = random_problem(321, 2, n_comp=1, tight=False)
    _, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
    bound = float(np.max(np.abs(f0.reshape(2, 6)[:, :3])))
    alloc = Allocator(_arms(p), limits=[CountedBox(1, "arm2", bound)])
    results = [alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"]) for _ in range(10)]
    want = alloc.solve(alloc.build(p["fo"], p["grasps"], p["dist"], p["J"], p["b"]))
    assert all(r.status == want.status and r.alpha == pytest.approx(want.alpha, abs=1e-12) for r in results)
    asked = CountedBox.calls - 1  # build() above asked once more
    assert asked == (1 if alloc._kernel is not None else 10)


class RestingPlate(Limit):
    """A kind defined here alone, with every contact-era attribute: arm i's total wrench pushes the
    object along its object-axes normal n by at least ``minimum`` [N] (value = n . f >= minimum), at
    rest too (holds_at_rest); outside C the arm may press harder along n (press); the rows are fixed
    to the object (object_rows), so the compiled path forms them itself."""

    holds_at_rest = True

    def __init__(self, arm: int, name: str, normal, minimum: float):
        super().__init__(arm, [f"{name}.plate"], [minimum], [np.inf], [10.0])
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        self.object_rows = np.concatenate([n, np.zeros(3)])[None]
        self.press = 2.0 * np.concatenate([n, np.zeros(3)])
        self.calls = 0

    def compute_rows(self, tick: Tick) -> LimitRows:
        self.calls += 1
        w = np.zeros((1, 6))
        w[0, :3] = self.object_rows[0, :3] @ tick.rotation.T
        return LimitRows(w, None, w @ tick.disturbances[self.arm])


def test_grip_press_and_object_rows_of_a_kind_defined_here():
    """Two plates squeezing a rod along x: the rest grip meets both minima with the least internal
    force (an independent closed form: each plate's n . f at the plain share, raised to the minimum
    by an equal and opposite squeeze), the pushed arm presses, and the kernel equals numpy."""
    from coopload.core.native import fastpath

    checked = 0
    rng = np.random.default_rng(4)
    for trial in range(12):
        rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        rot *= np.sign(np.linalg.det(rot))
        a = rng.uniform(0.1, 0.3)
        grasps = np.array([rot @ [-a, 0, 0], rot @ [a, 0, 0]])
        fo = rng.normal(0, 10, 6)
        minimum = rng.uniform(5, 40)
        plates = lambda: [RestingPlate(0, "arm1", [1, 0, 0], minimum),  # noqa: E731
                          RestingPlate(1, "arm2", [-1, 0, 0], minimum)]
        arms = [ArmConfig("arm1", False), ArmConfig("arm2", True)]
        limits = plates()
        alloc = Allocator(arms, limits=limits)
        twin = Allocator(arms, limits=plates())
        twin._kernel = None
        assert alloc._kernel is not None or fastpath() is None
        assert len(alloc.press) == 1 and alloc.grip_limits
        dist = np.zeros((2, 6))
        dist[0, :3] = rng.normal(0, 10, 3)
        res, ref = alloc.allocate(fo, grasps, dist, object_rotation=rot), twin.allocate(fo, grasps, dist,
                                                                                         object_rotation=rot)
        assert res.status == ref.status == "optimal"
        if alloc._kernel is not None:  # the kernel formed the rows from object_rows
            assert limits[0].calls == limits[1].calls == 0
        np.testing.assert_allclose(res.wrenches, ref.wrenches, atol=1e-9 * 40)
        np.testing.assert_allclose(res.grip, ref.grip, atol=1e-9 * 40)
        # the grip by hand: x = R e_x; plate values at the plain share, squeeze s x / -s x (G F = 0)
        x = rot[:, 0]
        plain = weighted_pinv(G_of(grasps), np.ones(12)) @ fo
        v1, v2 = plain[:3] @ x, -(plain[6:9] @ x)
        s = max(0.0, minimum - v1, minimum - v2)
        np.testing.assert_allclose(res.grip.ravel(), np.r_[s * x, 0, 0, 0, -s * x, 0, 0, 0], atol=1e-9 * 40)
        # every plate row met with the push on (the pushed arm pressing harder when it must)
        assert (res.wrenches[0, :3] + dist[0, :3]) @ x >= minimum - 1e-7
        assert -(res.wrenches[1, :3] + dist[1, :3]) @ x >= minimum - 1e-7
        checked += 1
    assert checked == 12


def _partial_limits(seed):
    """A tight random problem whose arms limit some joints only (None for the others, the public
    API's null entries), never only the first ones, so each limited joint needs its own bias."""
    p = random_problem(700 + seed, 2 + seed % 2, n_comp=1 + seed % 2, tight=True)
    rng = np.random.default_rng(seed)
    limited = []
    for i, lim in enumerate(p["tau_max"]):
        keep = rng.random(7) < 0.6
        keep[1 + int(np.argmax(np.abs(p["J"][i].T @ np.ones(6))[1:]))] = True
        keep[0] = False  # joint 0 free: the limited joints are never a prefix
        p["tau_max"][i] = [float(v) if k else None for v, k in zip(lim, keep)]
        limited.append(np.flatnonzero(keep))
    return p, limited


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_torque_limits_on_some_joints_match_the_independent_lp(compiled):
    """Null entries in torque_limit: alpha*, the wrenches and max_limit_ratio against the full-variable
    HiGHS LP / QP of tests/reference.py and |J^T F + b| / limit over the limited joints, by hand."""
    checked = binding = 0
    for seed in range(12):
        p, limited = _partial_limits(seed)
        ref = reference_alpha(p)
        alloc = Allocator(_arms(p), solver="daqp")
        if not compiled:
            alloc._kernel = None  # the numpy path: Allocator.solve(Allocator.build(...))
        elif alloc._kernel is None:
            pytest.skip("COOPLOAD_NO_KERNEL, or no C compiler built the extension: the numpy path runs alone")
        res = alloc.allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        if ref is None:
            assert res.status == "infeasible", seed
            continue
        assert res.status == "optimal", seed
        assert abs(res.alpha - ref) <= 1e-6, (seed, res.alpha, ref)
        f_ref = reference_wrenches(p, res.alpha)
        np.testing.assert_allclose(res.wrenches.ravel(), f_ref, atol=1e-5 * max(1, np.abs(f_ref).max()))
        ratio = 0.0
        for i, joints in enumerate(limited):
            tau = p["J"][i].T @ f_ref[6 * i : 6 * i + 6] + p["b"][i]
            np.testing.assert_allclose(res.torques[i], tau, atol=1e-5 * max(1, np.abs(tau).max()))
            bound = np.array(p["tau_max"][i], dtype=float)[joints]
            ratio = max(ratio, float(np.max(np.abs(tau[joints]) / bound)))
        assert abs(res.max_limit_ratio - ratio) <= 1e-5, (seed, res.max_limit_ratio, ratio)
        binding += ref < 1 - 1e-6
        checked += 1
    assert checked >= 8 and binding >= 4, (checked, binding)


@pytest.mark.parametrize("raw_status", ["timeout", "failed"])
def test_a_backend_that_times_out_or_fails_answers_so_with_the_nominal_share(raw_status, monkeypatch):
    """The stage-1 backend answers 'timeout' (or fails) on every call: the allocation says 'timeout' and
    answers with the nominal share F_a(0) = G^W F_o^d (tests/reference.py); a failed backend's stage is
    solved by the exact method instead (coopload.core.solvers.crossover): alpha* of the independent LP, with
    a warning that names the backend. Never a traceback."""
    from coopload.core.solvers.base import RawResult

    made = Allocator._backend

    def backend(self, stage):
        b = made(self, stage)
        if stage == 1:
            b.solve = lambda *a, **k: RawResult(None, raw_status)
            b.solve_bound = lambda *a, **k: RawResult(None, raw_status)
        return b

    monkeypatch.setattr(Allocator, "_backend", backend)
    checked = 0
    for seed in range(4):
        # two compensators: stage 1 has internal wrenches to choose, so it calls the backend (over
        # alpha alone the ratio test answers it without one)
        p = random_problem(40 + seed, 2 + seed % 2, n_comp=2)
        res = Allocator(_arms(p), solver="daqp").allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
        if raw_status == "timeout":
            assert res.status == "timeout", (seed, res.status)
            _, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
            np.testing.assert_allclose(res.wrenches.ravel(), f0, atol=1e-9 * max(1.0, np.abs(f0).max()))
        else:
            # these problems are feasible (the reference LP finds alpha*): the exact method answers it
            ref = reference_alpha(p)
            assert ref is not None and res.status == "optimal" and res.accuracy == "exact", res.status
            assert abs(res.alpha - ref) <= 1e-9 * max(1.0, ref), (seed, res.alpha, ref)
            assert any("daqp did not converge" in w for w in res.warnings), res.warnings
        checked += 1
    assert checked == 4

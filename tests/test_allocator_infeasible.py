"""Infeasibility: no alpha >= 0 meets the limits, and the conflicts are named."""

import numpy as np
import pytest

from coopload.core import Allocator, ArmConfig
from coopload.core.solvers import SOLVER_NAMES

from .problems import random_problem
from .test_diagnose import _small_lps
from .reference import analytic

R = np.array([[-0.25, 0, 0], [0.25, 0, 0]])


@pytest.mark.parametrize("solver", SOLVER_NAMES)
def test_compensating_arm_limit_below_its_nominal_load(solver):
    """arm2's joint 3 cannot even carry its share of the weight (alpha = 0)."""
    p = random_problem(11, 2, 1)
    _, f0, _, _ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"])
    tau0 = p["J"][1].T @ f0[6:] + p["b"][1]
    limits = list(p["tau_max"][1])
    limits[3] = 0.5 * abs(tau0[3])
    arms = [ArmConfig("arm1", False, 7, tuple(p["tau_max"][0])), ArmConfig("arm2", True, 7, tuple(limits))]
    res = Allocator(arms, solver=solver).allocate(p["fo"], p["grasps"], p["dist"], p["J"], p["b"])
    assert res.status == "infeasible"
    names = [c["name"] for c in res.conflicts]
    assert names == ["arm2.torque[3]"]
    # the L1-least excess is exactly how far the nominal load is past the limit
    assert res.conflicts[0]["excess"] == pytest.approx(abs(tau0[3]) - limits[3], rel=1e-6)
    assert res.active_limits == names


def test_fixed_arm_over_its_limit_is_named_with_its_value():
    """The disturbed arm keeps its nominal share; if that is over a rating, say so."""
    J = [np.eye(6, 7), np.eye(6, 7)]
    b = [np.zeros(7), np.zeros(7)]
    arms = [ArmConfig("left", False, 7, (5.0,) * 7), ArmConfig("right", True, 7, (100.0,) * 7)]
    res = Allocator(arms, solver="daqp").allocate([0, 0, 30.0, 0, 0, 0], R, [[0, 0, 25.0, 0, 0, 0], [0] * 6], J, b)
    assert res.status == "infeasible"
    assert res.conflicts[0]["name"] == "left.torque[2]"
    assert res.conflicts[0]["value"] == pytest.approx(15.0)
    assert res.conflicts[0]["excess"] == pytest.approx(10.0)


def test_internal_limit_below_the_disturbance_is_infeasible_and_named():
    """The push itself strains the rod past a tiny internal limit, even with alpha = 0."""
    arms = [ArmConfig("arm1", False), ArmConfig("arm2", True)]
    alloc = Allocator(arms, solver="quadprog", internal_limit=((0.1, 0.1, 0.1), (np.inf,) * 3))
    res = alloc.allocate([0, 0, 30.0, 0, 0, 0], R, [[0, 0, 25.0, 0, 0, 0], [0] * 6])
    assert res.status == "infeasible"
    names = {c["name"] for c in res.conflicts}
    assert names and names <= {"arm1.internal.force[2]", "arm2.internal.force[2]"}


def test_internal_limit_binds_alpha():
    """25 N up on arm1 at x = -0.25, arm2 at +0.25 compensating, no desired wrench.

    Worked by hand: the object sees (1 - alpha) w_ext with w_ext = (0, 0, 25, 0, 6.25, 0).
    G^+ gives arm1 a z force of 12.5 + 0.25 tau' for it, tau' = 6.25 / (2 + 2 * 0.25^2)
    (the torque share of G G^T). Arm1's internal z force is 25 - (1 - alpha) share, so a
    20 N bound allows alpha = 1 - 5 / share = 0.6222..."""
    share = 12.5 + 0.25 * 6.25 / 2.125
    expected = 1 - 5 / share
    arms = [ArmConfig("arm1", False), ArmConfig("arm2", True)]
    alloc = Allocator(arms, solver="daqp", internal_limit=((np.inf, np.inf, 20.0), (np.inf,) * 3))
    res = alloc.allocate(np.zeros(6), R, [[0, 0, 25.0, 0, 0, 0], [0] * 6])
    assert res.status == "optimal"
    assert res.alpha == pytest.approx(expected, abs=1e-9)
    assert res.internal[0, 2] == pytest.approx(20.0, abs=1e-7)
    assert res.internal[1, 2] == pytest.approx(-20.0, abs=1e-7)
    assert {"arm1.internal.force[2]", "arm2.internal.force[2]"} <= set(res.active_limits)
    # the analytic allocation at alpha = 1 breaks the bound, and says by how much
    ana = Allocator(arms, method="analytic", internal_limit=((np.inf, np.inf, 20.0), (np.inf,) * 3))
    out = ana.allocate(np.zeros(6), R, [[0, 0, 25.0, 0, 0, 0], [0] * 6])
    assert out.violations[0]["name"] == "arm1.internal.force[2]"
    assert out.violations[0]["excess"] == pytest.approx(5.0, abs=1e-9)


def _random_slack_lps(count=200, seed=8):
    return _small_lps(count, seed, max_half=20)


def test_certified_daqp_diagnosis_is_as_good_as_highs():
    """The fast diagnosis reaches HiGHS's minimal total violation, or hands over to it."""
    from coopload.core.diagnose import _certified_daqp, _highs

    certified = 0
    for A, h, lb, ub in _random_slack_lps():
        want_s, _ = _highs(A, h, lb, ub)
        got = _certified_daqp(A, h, lb, ub)
        if got is None:
            continue
        certified += 1
        s, x = got
        assert abs(s.sum() - want_s.sum()) <= 1e-8 * max(1.0, want_s.sum())
        assert np.all(s >= 0) and np.all(A @ x - s <= h + 1e-8)
        assert np.all(x >= lb - 1e-9) and np.all(x <= ub + 1e-9)
    assert certified >= 180


def test_diagnosis_falls_back_to_highs(monkeypatch):
    import coopload.core.diagnose as diagnose

    A, h, lb, ub = next(_random_slack_lps(1, seed=3))
    want = diagnose.minimal_violation(A, h, lb, ub)

    def broken(*a, **k):
        raise ValueError("no")

    monkeypatch.setattr(diagnose, "daqp_solve", broken)  # the diagnosis' DAQP (core/solvers/direct.py)
    got = diagnose.minimal_violation(A, h, lb, ub)
    assert abs(got[0].sum() - want[0].sum()) <= 1e-8 * max(1.0, want[0].sum())

"""Limits: the QP keeps every torque (``limits``) and the internal wrench (``fragile``) within bounds."""

import numpy as np
import pytest

from coopload.sim.metrics import run_metrics
from coopload.sim.scenarios import get, shortened
from coopload.sim.scenarios.limits import LIMITS_JOINT

PUSH = (10.0, 14.0)


def _runs(name):
    sc = shortened(get(name), *PUSH, PUSH[1] + 0.2)
    out = {}
    for spec in sc.runs:
        r = sc.simulation(spec).execute()
        out[spec.name] = (r, run_metrics(sc, r, sc.torque_limits))
    return sc, out


@pytest.fixture(scope="module")
def limits_runs():
    return _runs("limits")


def test_qp_keeps_every_torque_within_its_limit(limits_runs):
    sc, runs = limits_runs
    r, m = runs["qp"]
    lim = np.concatenate([sc.torque_limits[0], sc.torque_limits[1]])
    assert np.max(np.abs(r.torque) / lim) <= 1 + 1e-6  # commanded, every tick of the run
    assert m["saturated_ticks"] == 0
    assert m["allocation_not_optimal_ticks"] == 0
    w = (r.t >= PUSH[0] + 1) & (r.t < PUSH[1])
    alpha = r.alpha[w]
    assert 0.2 < alpha.min() and alpha.max() < 0.8  # partial compensation, decided each tick
    # the derated joint is the one at its bound
    j = 7 + LIMITS_JOINT
    assert np.max(np.abs(r.torque[w, j])) == pytest.approx(lim[j], rel=1e-6)
    # settled: the last second of the window hardly moves
    tail = (r.t >= PUSH[1] - 1) & (r.t < PUSH[1])
    assert np.max(np.ptp(r.error[tail], axis=0)) < 1e-4


def test_analytic_saturates_the_derated_joint(limits_runs):
    sc, runs = limits_runs
    r, m = runs["analytic"]
    assert m["max_torque_ratio"]["arm2"] > 1.3  # commanded beyond the limit
    assert m["max_applied_torque_ratio"]["arm2"] <= 1 + 1e-9  # MuJoCo clips it
    assert m["saturated_ticks"] > 1000
    # and the QP's partial compensation beats the saturated full one on pitch
    assert runs["qp"][1]["max_abs_error"]["pitch"] < m["max_abs_error"]["pitch"]


def test_qp_keeps_the_internal_wrench_within_the_fragile_limit():
    sc, runs = _runs("fragile")
    fz_lim, my_lim = sc.internal_limit[0][2], sc.internal_limit[1][1]
    qp = runs["qp"][0]
    an = runs["analytic"][0]
    assert np.max(np.abs(qp.internal[:, :, 2])) <= fz_lim * (1 + 1e-6)
    assert np.max(np.abs(qp.internal[:, :, 4])) <= my_lim * (1 + 1e-6)
    assert np.max(np.abs(an.internal[:, :, 2])) > fz_lim * 1.2
    assert np.max(np.abs(an.internal[:, :, 4])) > my_lim * 1.2

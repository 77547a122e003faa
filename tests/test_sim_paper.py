"""A shortened ``paper`` scenario: the push is a real disturbance, compensation removes it."""

import numpy as np
import pytest

from coopload.sim.metrics import run_metrics
from coopload.sim.scenarios import get, shortened

PUSH = (10.0, 13.0)  # after the 8 s move has settled
DURATION = 13.2


@pytest.fixture(scope="module")
def paper_runs():
    sc = shortened(get("paper"), *PUSH, DURATION)
    out = {}
    for spec in sc.runs:
        r = sc.simulation(spec).execute()
        out[spec.name] = (r, run_metrics(sc, r, sc.torque_limits))
    return sc, out


def test_push_without_compensation_moves_the_rod(paper_runs):
    _, runs = paper_runs
    r, m = runs["none"]
    e = m["max_abs_error"]
    # 25 N against the 501 N/m object stiffness: ~5 cm in z; 6.25 N m against 50 N m/rad: ~0.125 rad pitch
    assert 0.04 < e["z"] < 0.06
    assert 0.1 < e["pitch"] < 0.15
    # before the push the rod sits on the goal
    before = (r.t > 9.0) & (r.t < PUSH[0])
    assert np.max(np.abs(r.error[before])) < 1e-4
    assert m["alpha"]["max"] == 0.0


@pytest.mark.parametrize("run", ["analytic", "qp"])
def test_compensation_keeps_the_rod_on_target(paper_runs, run):
    _, runs = paper_runs
    none = runs["none"][1]["max_abs_error"]
    m = runs[run][1]
    for axis in ("z", "pitch"):
        assert m["max_abs_error"][axis] <= 0.01 * none[axis]
    assert m["alpha"]["min"] == pytest.approx(1.0)  # nothing limits alpha here
    # arm-2 carries the compensation: the internal wrench of arm-2 is the paper's eqs. 13/16
    assert m["max_internal"]["arm2"]["force"][2] == pytest.approx(25.0, rel=1e-3)
    assert m["max_torque_ratio"]["arm2"] < 1.0


def test_rod_settles_at_the_goal(paper_runs):
    sc, runs = paper_runs
    r, _ = runs["qp"]
    before = (r.t > 9.0) & (r.t < PUSH[0])
    assert np.max(np.abs(r.error[before, :3])) < 1e-4  # m
    assert np.max(np.abs(r.error[before, 3:])) < 1e-4  # rad

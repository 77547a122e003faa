"""The internal wrench measured in MuJoCo (the grasp welds' forces) against the allocator's prediction."""

import numpy as np
import pytest

from coopload.core.grasp import grasp_matrix, weighted_inverse
from coopload.sim.metrics import run_metrics
from coopload.sim.scenarios import get, shortened
from coopload.sim.weld import internal_object_axes

PUSH = (10.0, 13.0)  # after the 8 s move; steady state = the last second of the push


@pytest.fixture(scope="module")
def qp_runs():
    out = {}
    for name in ("paper", "fragile"):
        sc = shortened(get(name), *PUSH, PUSH[1] + 0.1)
        spec = next(r for r in sc.runs if r.name == "qp")
        r = sc.simulation(spec).execute()
        out[name] = (sc, r, run_metrics(sc, r, sc.torque_limits))
    return out


@pytest.mark.parametrize("name", ["paper", "fragile"])
def test_measured_internal_wrench_agrees_with_the_prediction(qp_runs, name):
    """The paper's claim, checked in the physics: the push becomes internal stress, as predicted."""
    sc, r, m = qp_runs[name]
    ss = m["internal_steady_state"]
    assert ss["window_s"] == [pytest.approx(PUSH[1] - 1.0), pytest.approx(PUSH[1])]
    assert ss["max_relative_difference"] < 0.02
    arm2 = ss["arms"]["arm2"]
    # the compensating arm carries real stress (f_z: 25 N full, 18 N at fragile's limit)
    assert abs(arm2["measured"]["force"][2]) > 15.0
    assert arm2["force_relative_difference"] < 0.02 and arm2["torque_relative_difference"] < 0.02


def test_before_the_push_the_rod_is_not_squeezed(qp_runs):
    """Holding the rod still is no internal stress: only the push loads it."""
    _, r, _ = qp_runs["paper"]
    before = (r.t > PUSH[0] - 1.0) & (r.t < PUSH[0])
    assert np.max(np.abs(r.internal_measured[before])) < 0.05  # N, N m


def test_projection_matches_allocator_grasp():
    """The batched (I - G^W G) of coopload/sim/weld.py is allocator.grasp's, tick by tick."""
    rng = np.random.default_rng(0)
    n = 25
    rots = np.array([pin_exp(rng.normal(scale=0.3, size=3)) for _ in range(n)])
    grasps = np.einsum("kb,nab->nka", np.array([[-0.25, 0, 0], [0.25, 0, 0]]), rots)
    grasps += rng.normal(scale=0.01, size=(n, 2, 3))
    wr = rng.normal(size=(n, 2, 6))
    w_diag = np.array([1.0] * 6 + [2.0] * 3 + [0.5] * 3)
    got = internal_object_axes(wr, grasps, rots, w_diag, chunk=7)  # several chunks
    checked = 0
    for j in range(n):
        g = grasp_matrix(grasps[j])
        p = np.eye(12) - weighted_inverse(g, w_diag) @ g
        world = (p @ wr[j].ravel()).reshape(2, 6)
        want = np.hstack([world[:, :3] @ rots[j], world[:, 3:] @ rots[j]])
        assert np.allclose(got[j], want, atol=1e-12)
        checked += 1
    assert checked == n


def pin_exp(v):
    import pinocchio as pin

    return pin.exp3(v)


def test_weld_wrenches_carry_the_rod(qp_runs):
    """At rest before the push the welds' forces sum to the rod's weight, and the torques at the
    COM (G W) cancel: the probe reads the whole grasp load, with the right sign."""
    _, r, _ = qp_runs["paper"]
    weight = 2700 * 0.8 * 0.04 * 0.04 * 9.81  # N
    before = (r.t > PUSH[0] - 1.0) & (r.t < PUSH[0])
    w = r.weld_wrench[before]  # (n, 2, 6) world axes, at the grasp points
    assert np.allclose(w[..., :3].sum(1).mean(0), [0, 0, weight], atol=1e-3)
    grasps = r.grasps[before]
    torque_com = (w[..., 3:] + np.cross(grasps, w[..., :3])).sum(1)
    assert np.max(np.abs(torque_com)) < 1e-3  # N m

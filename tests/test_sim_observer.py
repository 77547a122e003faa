"""The momentum observer (eqs. 3-4): convergence on a known torque, grasp-load rejection, link push
(the link scenario observes, detects and isolates through the streaming Session)."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coopload.robots.kinematics import base_model, model_path
from coopload.sim.metrics import run_metrics
from coopload.sim.observer import MomentumObserver
from coopload.sim.remote import SessionSimulation
from coopload.sim.scenarios import get, shortened


def test_observer_converges_on_a_known_injected_torque():
    """One arm, held by a joint PD + gravity compensation; a known tau_ext injected from t = 0.1 s."""
    m = mujoco.MjModel.from_xml_path(model_path("iiwa14"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    q_home = d.qpos.copy()
    pm = pin.Model(base_model("iiwa14"))
    pd = pm.createData()
    gain = 50.0
    obs = MomentumObserver(pm, gain, m.opt.timestep)
    tau_ext = np.array([3.0, -5.0, 2.0, 4.0, -1.0, 0.5, 0.3])
    tau_prev = None
    r_at = {}
    for k in range(600):
        t = k * m.opt.timestep
        q, dq = d.qpos.copy(), d.qvel.copy()
        r = obs.update(q, dq, tau_prev)
        r_at[k] = r.copy()
        d.qfrc_applied[:] = tau_ext if t >= 0.1 else 0.0
        d.ctrl[:] = pin.computeGeneralizedGravity(pm, pd, q) + 100 * (q_home - q) - 10 * dq
        mujoco.mj_step(m, d)
        tau_prev = d.qfrc_actuator.copy()
    assert np.max(np.abs(r_at[99])) < 2e-3  # no false alarm while the arm moves (discretisation only)
    # first-order response: 1 - exp(-1) after one time constant 1/K = 20 ms
    frac = r_at[100 + 20] / tau_ext
    assert np.allclose(frac, 1 - np.exp(-1), atol=0.03)
    # N m: 0.2 % of the largest component. C^T dq - g is taken at the new sample (eqs. 3-4 as written)
    # while MuJoCo integrates from the old one: a first-order error while the arm still moves
    assert np.allclose(r_at[599], tau_ext, atol=1e-2)


@pytest.fixture(scope="module")
def link_runs():
    sc = shortened(get("link"), 10.0, 13.0, 13.2)
    out = {}
    for spec in sc.runs:
        sim = sc.simulation(spec)
        r = sim.execute()
        r.nefc = sim.scene.data.nefc  # constraint rows at the end of the run
        r.hits = np.array(sim.hits)  # (n, K) the session's detection per tick
        r.session = isinstance(sim, SessionSimulation)
        out[spec.name] = (r, run_metrics(sc, r, sc.torque_limits))
    return sc, out


def test_observer_ignores_the_grasp_load(link_runs):
    """Before the push the grasp carries the rod's weight; the observer must report ~0."""
    _, runs = link_runs
    # the wrist sensor is qfrc_constraint: only the two welds' 12 rows, no joint limit active
    assert all(r.nefc == 12 for r, _ in runs.values())
    r, _ = runs["qp"]
    before = (r.t > 9.0) & (r.t < 10.0)
    assert np.max(np.abs(r.tau_ext_est[before])) < 0.02  # N m


def test_observer_tracks_the_link_push(link_runs):
    _, runs = link_runs
    for name in ("none", "qp"):
        obs = runs[name][1]["observer"]
        assert obs["max_abs_true_Nm"] > 2.0
        assert obs["relative_max_error"] < 1e-3
        assert obs["time_to_5pct_s"] < 0.1  # 3 time constants of 20 ms


def test_observer_driven_compensation_cuts_the_error(link_runs):
    _, runs = link_runs
    none = runs["none"][1]["max_abs_error"]
    assert none["z"] > 5e-3 and none["pitch"] > 0.01  # the elbow push is visible
    for name in ("analytic", "qp"):
        e = runs[name][1]["max_abs_error"]
        assert none["z"] / e["z"] >= 20 and none["pitch"] / e["pitch"] >= 20


def test_link_detects_through_the_session(link_runs):
    """The in-process link run is a Session run: arm 1 is hit from just after contact to the push's
    end (3000 ticks), never before it, and arm 2 never (noise below the threshold)."""
    sc, runs = link_runs
    checked = 0
    for name, (r, _) in runs.items():
        assert r.session, name
        on = (r.t >= sc.push_start) & (r.t < sc.push_end)
        assert not r.hits[r.t < sc.push_start].any() and not r.hits[:, 1].any()
        first = np.flatnonzero(r.hits[:, 0])[0]
        assert 0 <= r.t[first] - sc.push_start < 0.02  # within one observer time constant
        assert r.hits[first:, 0][on[first:]].all()  # held until the push ends
        # while hit, the allocation is given the isolated disturbance; otherwise none
        assert np.all(r.f_ext_used[~r.hits[:, 0]] == 0) and np.abs(r.f_ext_used[r.hits[:, 0], 2]).max() > 1.0
        checked += 1
    assert checked == len(sc.runs) == 3

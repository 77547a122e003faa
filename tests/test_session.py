"""allocator.session in process: the observer on a known static external wrench, detection with
hysteresis, isolation, the allocation as POST /v1/allocate gives it, bad ticks and skipped ticks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import orjson
import pinocchio as pin
import pytest

from coopload.service import allocate as service
from coopload.streaming.observer import MomentumObserver
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming.session import Session, SessionError

ROOT = Path(__file__).resolve().parents[1]
PAPER = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())
F_EXT = np.array([3.0, -2.0, 25.0, 0.4, -0.3, 0.2])  # on arm 1, at its grasp, world axes [N, N*m]
F_WRIST = [np.array([0.0, 0.0, 16.95, 0.0, 1.0, 0.0]), np.array([0.0, 0.0, 16.95, 0.0, -1.0, 0.0])]


def session_spec(**observer) -> dict:
    arms = [{"name": a["name"], "robot": a["robot"], "base": a["base"]} for a in PAPER["arms"]]
    return {"method": "qp", "solver": "daqp", "arms": arms, "observer": {"gain": 50.0, "threshold": 0.5, **observer}}


def _kinematics():
    req = AllocationRequest.model_validate(PAPER)
    return [service.arm_kinematics(a, i) for i, a in enumerate(req.arms)]


def static_ticks(n: int, dt: float, f_ext=F_EXT, wrist: bool = True, t0: float = 0.0) -> list[dict]:
    """Ticks at rest at the paper's pose: dq = 0 and tau = g(q) + J^T F_wrist - J^T F_ext (arm 1 only)."""
    kins = _kinematics()
    per_arm = []
    for i, (kin, a) in enumerate(zip(kins, PAPER["arms"])):
        st = kin.state(a["q"])
        tau = st.bias + st.jacobian.T @ F_WRIST[i] - (st.jacobian.T @ f_ext if i == 0 else 0.0)
        arm = {"q": a["q"], "dq": [0.0] * 7, "tau": tau.tolist()}
        if wrist:
            arm["wrist_wrench"] = {"force": F_WRIST[i][:3].tolist(), "torque": F_WRIST[i][3:].tolist()}
        per_arm.append(arm)
    return [{"seq": k, "t": t0 + k * dt, "desired_wrench": PAPER["desired_wrench"],
             "object_position": PAPER["object_position"], "arms": per_arm} for k in range(n)]


def allocate_request(disturbance) -> dict:
    """The paper's two-arm request with this disturbance on arm 1."""
    req = json.loads(json.dumps(PAPER))
    d = np.asarray(disturbance, dtype=float).tolist()
    req["arms"][0]["disturbance"] = {"force": d[:3], "torque": d[3:]}
    return req


def test_observer_converges_on_a_static_external_wrench_and_allocates_as_allocate_does():
    s = Session(session_spec())
    ticks = static_ticks(120, dt=0.005)  # K_I dt = 0.25: the error shrinks by 0.75 a tick
    for tick in ticks:
        r = s.step(tick)
    a1, a2 = r.arms
    assert a1.hit and not a2.hit
    np.testing.assert_allclose(a1.disturbance, F_EXT, atol=1e-9)
    np.testing.assert_allclose(a2.disturbance, 0.0)
    kin = _kinematics()[0]
    np.testing.assert_allclose(a1.tau_ext, kin.state(PAPER["arms"][0]["q"]).jacobian.T @ F_EXT, atol=1e-9)
    # the allocation: exactly POST /v1/allocate's for the session's own disturbances ...
    same = service.allocate(AllocationRequest.model_validate(s.allocation_request()))
    # ... and, to the observer's convergence, the one for the true external wrench
    true = service.allocate(AllocationRequest.model_validate(allocate_request(F_EXT)))
    assert r.status == same.status == true.status == "optimal"
    checked = 0
    for ref, tol in ((same, 1e-12), (true, 1e-6)):
        assert r.alpha == pytest.approx(ref.alpha, abs=tol)
        for arm, ra in zip(r.arms, ref.arms):
            np.testing.assert_allclose(arm.wrench, ra.wrench.force + ra.wrench.torque, atol=tol, rtol=0)
            np.testing.assert_allclose(arm.torque, ra.torque, atol=tol * 10, rtol=0)
            np.testing.assert_allclose(arm.internal_wrench, ra.internal_wrench.force + ra.internal_wrench.torque,
                                       atol=tol, rtol=0)
            checked += 1
        np.testing.assert_allclose(r.residual, ref.residual.force + ref.residual.torque, atol=tol)
    assert checked == 4
    # the compensation: arm 2 carries arm 1's disturbance as internal stress, the object feels none
    np.testing.assert_allclose(r.residual, 0.0, atol=1e-9)


def test_detection_hysteresis_and_no_compensation_below_the_threshold():
    # K_I dt = 1: a deadbeat observer, r equals tau_ext one tick after it changes (at rest)
    s = Session(session_spec(threshold=1.0, release=0.5))
    kin = _kinematics()[0]
    jac = kin.state(PAPER["arms"][0]["q"]).jacobian
    unit = np.linalg.lstsq(jac.T, np.eye(7)[3], rcond=None)[0]  # an F_ext whose J^T F peaks on joint 4
    peak = np.abs(jac.T @ unit).max()
    # (|tau_coll| peak [N*m], hit expected): below, above, between release and threshold, below release
    plan = [(0.0, False), (0.4, False), (1.2, True), (0.7, True), (0.8, True), (0.4, False), (0.9, False), (1.5, True)]
    t, checked = 0.0, 0
    s.step(static_ticks(1, 0.02, f_ext=np.zeros(6))[0])
    for level, hit in plan:
        f = unit * level / peak
        for tick in static_ticks(2, 0.02, f_ext=f, t0=t + 0.02):
            r = s.step(tick)
        t = tick["t"]
        a1 = r.arms[0]
        assert np.abs(a1.tau_ext).max() == pytest.approx(level, abs=1e-9)
        assert a1.hit is hit, (level, hit)
        if hit:
            np.testing.assert_allclose(a1.disturbance, f, atol=1e-9)
        else:
            assert not a1.disturbance.any() and r.alpha == 1.0
            np.testing.assert_allclose(r.arms[1].disturbance, 0.0)
        checked += 1
    assert checked == len(plan)


def test_a_loaded_grasp_and_new_commands_are_not_collisions():
    # no wrist wrench given: the grasp load is the previous tick's command, which the motors apply
    # (tau = g + J^T F_commanded at rest); the session starts loaded and the command changes on
    # the first ticks, and without a collision nothing is hit
    s = Session(session_spec())
    kins = _kinematics()
    wrench = [np.zeros(6), np.zeros(6)]
    hits, n = 0, 0
    for k in range(60):
        arms = []
        for i, (kin, a) in enumerate(zip(kins, PAPER["arms"])):
            st = kin.state(a["q"])
            arms.append({"q": a["q"], "dq": [0.0] * 7, "tau": (st.bias + st.jacobian.T @ wrench[i]).tolist()})
        r = s.step({"seq": k, "t": k * 0.005, "desired_wrench": PAPER["desired_wrench"],
                    "object_position": PAPER["object_position"], "arms": arms})
        wrench = [a.wrench for a in r.arms]
        hits += sum(a.hit for a in r.arms)
        n += 1
    assert n == 60 and hits == 0
    assert max(np.abs(a.tau_ext).max() for a in r.arms) < 1e-9


def test_a_bad_tick_names_the_field_and_changes_nothing():
    good = static_ticks(40, dt=0.005)
    twin, s = Session(session_spec()), Session(session_spec())
    for tick in good[:20]:
        twin.step(tick)
        s.step(tick)
    bad_cases = []
    short = json.loads(json.dumps(good[20]))
    short["arms"][1]["q"] = [0.0] * 5
    bad_cases.append((short, "arms.1.q"))
    late = dict(good[20], t=good[19]["t"])
    bad_cases.append((late, "t"))
    three = dict(good[20], arms=good[20]["arms"] * 2)
    bad_cases.append((three, "arms"))
    nan = json.dumps(good[20]).replace(str(good[20]["arms"][0]["tau"][2]), "NaN", 1)
    bad_cases.append((nan, "arms.0.tau.2"))
    extra = dict(good[20], velocity=1)
    bad_cases.append((extra, "velocity"))
    checked = 0
    for tick, field in bad_cases:
        with pytest.raises(SessionError) as err:
            s.step(tick)
        assert err.value.errors[0]["field"] == field, err.value.errors
        checked += 1
    assert checked == len(bad_cases)
    for tick in good[20:]:
        a, b = twin.step(tick), s.step(tick)
    np.testing.assert_array_equal(a.arms[0].disturbance, b.arms[0].disturbance)
    np.testing.assert_array_equal(a.arms[1].wrench, b.arms[1].wrench)


def test_skipped_ticks_integrate_over_the_whole_gap():
    """A transport that drops ticks steps the newest: the observer integrates over dt = t_new - t_last."""
    ticks = static_ticks(400, dt=0.001)
    s = Session(session_spec())
    for tick in ticks[:50]:
        s.step(tick)
    # the same observer by hand, fed only the ticks the session will see
    kin = _kinematics()[0]
    ref = MomentumObserver(kin.model, 50.0)
    grasp = kin.state(PAPER["arms"][0]["q"]).jacobian.T @ F_WRIST[0]  # J^T F_wrist
    fed = ticks[:50] + ticks[60:400:10]
    for k, tick in enumerate(fed):
        a = tick["arms"][0]
        dt = None if k == 0 else tick["t"] - fed[k - 1]["t"]
        r_ref = ref.update(a["q"], a["dq"], np.array(a["tau"]), -grasp, dt=dt)
        if k >= 50:
            r = s.step(tick, skipped=9)
            assert r.skipped == 9
            np.testing.assert_allclose(r.arms[0].tau_ext, r_ref, atol=1e-12)
    assert len(fed) - 50 == 34
    np.testing.assert_allclose(r.arms[0].disturbance, F_EXT, atol=1e-6)  # still converges


def test_bad_opens_name_the_field():
    cases = [({"arms": [{"robot": "no_such_robot"}]}, "arms.0.robot"),
             ({"arms": [{"robot": "iiwa14", "torque_limit": [1.0] * 3}]}, "arms.0.torque_limit"),
             ({"arms": [{"robot": "iiwa14"}], "observer": {"threshold": [1.0, 2.0]}}, "observer.threshold"),
             ({"arms": [{"robot": "iiwa14"}], "observer": {"gain": -1}}, "observer.gain"),
             ({"arms": [{"robot": "iiwa14"}], "solver": "nope"}, "solver"),
             ({"arms": []}, "arms")]
    checked = 0
    for spec, field in cases:
        with pytest.raises(SessionError) as err:
            Session(spec)
        assert err.value.errors[0]["field"] == field, err.value.errors
        checked += 1
    assert checked == len(cases)


def test_one_observer_in_the_product():
    import coopload.sim.observer
    assert coopload.sim.observer.MomentumObserver is MomentumObserver
    # r follows dr/dt = K_I (tau_ext - r) at rest: after one tick of K_I dt = 0.25, r = 0.25 tau_ext
    kin = _kinematics()[0]
    q = np.array(PAPER["arms"][0]["q"])
    g = pin.computeGeneralizedGravity(kin.model, kin.model.createData(), q)
    tau_ext = np.linspace(-1.0, 1.0, 7)
    obs = MomentumObserver(kin.model, 50.0, 0.005)
    obs.update(q, np.zeros(7), g - tau_ext)
    np.testing.assert_allclose(obs.update(q, np.zeros(7), g - tau_ext), 0.25 * tau_ext, atol=1e-12)


def test_a_long_gap_is_integrated_in_stable_sub_steps():
    """K_I dt = 5 in one sample: the same as five samples of K_I dt = 1 with the newest sample held."""
    kin = _kinematics()[0]
    q0 = np.array(PAPER["arms"][0]["q"])
    rng = np.random.default_rng(3)
    one, five = MomentumObserver(kin.model, 50.0), MomentumObserver(kin.model, 50.0)
    checked = 0
    for k in range(6):
        q, dq, tau = q0 + 0.01 * rng.standard_normal(7), 0.1 * rng.standard_normal(7), rng.standard_normal(7)
        r1 = one.update(q, dq, tau, dt=None if k == 0 else 0.1)
        for j in range(1 if k == 0 else 5):
            r5 = five.update(q, dq, tau, dt=None if k == 0 else 0.02)
        np.testing.assert_allclose(r1, r5, rtol=1e-9, atol=1e-9)
        checked += 1
    assert checked == 6 and np.all(np.isfinite(r1)) and np.abs(r1).max() < 1e3


def test_any_robot_the_service_knows_mixed_team():
    """A ur5 (6 joints) and an iiwa14 (7): the same lookup as /v1/allocate, per-arm joint counts."""
    from coopload.robots.kinematics import ArmKinematics, pose_matrix

    spec = {"arms": [{"name": "ur", "robot": "ur5", "base": {"position": [-0.6, 0.0, 0.0]}},
                     {"name": "kuka", "robot": "iiwa14", "base": {"position": [0.6, 0.0, 0.0]}}],
            "observer": {"gain": 50.0, "threshold": 0.3}}
    s = Session(spec)
    assert s.n_joints == [6, 7]
    qs = [[0.3, -1.2, 1.5, -0.3, 1.2, 0.2], PAPER["arms"][1]["q"]]
    kins = [ArmKinematics(a["robot"], pose_matrix(a["base"]["position"], [1, 0, 0, 0])) for a in spec["arms"]]
    f_ext = np.array([0.0, 5.0, 10.0, 0.0, 0.0, 0.0])
    states = [k.state(q) for k, q in zip(kins, qs)]
    obj = (0.5 * (states[0].position + states[1].position)).tolist()
    arms = [{"q": q, "dq": [0.0] * len(q), "tau": (st.bias - (st.jacobian.T @ f_ext if i == 0 else 0.0)).tolist(),
             "wrist_wrench": {"force": [0, 0, 0], "torque": [0, 0, 0]}} for i, (q, st) in enumerate(zip(qs, states))]
    for k in range(100):
        r = s.step({"seq": k, "t": 0.005 * k, "desired_wrench": {"force": [0, 0, 20.0]}, "object_position": obj,
                    "arms": arms})
    assert [a.name for a in r.arms] == ["ur", "kuka"] and r.arms[0].hit and not r.arms[1].hit
    np.testing.assert_allclose(r.arms[0].disturbance, f_ext, atol=1e-9)
    assert len(r.arms[0].torque) == 6 and len(r.arms[1].torque) == 7
    same = service.allocate(AllocationRequest.model_validate(s.allocation_request()))
    checked = 0
    for arm, ra in zip(r.arms, same.arms):
        np.testing.assert_allclose(arm.wrench, ra.wrench.force + ra.wrench.torque, atol=1e-12, rtol=0)
        np.testing.assert_allclose(arm.torque, ra.torque, atol=1e-11, rtol=0)
        checked += 1
    assert checked == 2


def _same(a, b) -> None:
    assert (a.seq, a.t, a.status, a.alpha, a.warnings) == (b.seq, b.t, b.status, b.alpha, b.warnings)
    for x, y in zip(a.arms, b.arms):
        assert x.hit == y.hit and x.name == y.name
        for f in ("wrench", "torque", "tau_ext", "disturbance", "internal_wrench"):
            assert np.array_equal(getattr(x, f), getattr(y, f)), f
    assert np.array_equal(a.object_wrench, b.object_wrench) and np.array_equal(a.residual, b.residual)


def test_the_typed_decoder_gives_the_models_numbers():
    """Dicts and JSON bytes take the typed decoder (msgspec); SessionTick models are taken as
    validated: the same answers bit for bit (a constant non-unit quaternion included), and the same
    allocation_request. Strings and bools for numbers: refused, naming every bad field."""
    from coopload.streaming import ticks as decoder
    from coopload.streaming.session import SessionTick

    ticks = static_ticks(80, dt=0.005)
    odd = json.loads(json.dumps(ticks[30]))
    odd["arms"][0]["q"] = [str(v) for v in odd["arms"][0]["q"]]
    odd["arms"][1]["wrist_wrench"]["force"][0] = False
    odd["arms"][1]["tau"][0] = True  # numpy would read it as 1.0
    for k in range(40, 80):  # a constant non-unit orientation: normalised as the model does
        ticks[k] = dict(ticks[k], object_orientation=[2.0, 0.0, 0.0, 0.2])
    fast, json_in, model = Session(session_spec()), Session(session_spec()), Session(session_spec())
    taken = 0
    for k, tick in enumerate(ticks):
        for s, bad in ((fast, odd), (json_in, orjson.dumps(odd))) if k == 30 else ():
            with pytest.raises(SessionError) as refused:
                s.step(bad)
            assert {e["field"] for e in refused.value.errors} == {
                *(f"arms.0.q.{j}" for j in range(7)), "arms.1.tau.0", "arms.1.wrist_wrench.force.0"}
        taken += type(decoder.decode(tick)) is decoder.TickFrame
        a = fast.step(tick)
        b = json_in.step(orjson.dumps(tick))
        c = model.step(SessionTick.model_validate(tick))
        _same(a, b)
        _same(a, c)
    assert taken == len(ticks)
    assert fast.allocation_request() == model.allocation_request()
    assert a.arms[0].hit and not a.arms[1].hit


def test_bad_numbers_in_a_dict_tick_name_the_field():
    """Python dicts may carry what JSON cannot (NaN, inf, None): the fast parse passes them to the model."""
    good = static_ticks(3, dt=0.005)
    s = Session(session_spec())
    s.step(good[0])
    cases = []
    for path, value in ((("arms", 0, "wrist_wrench", "force", 1), float("nan")), (("arms", 1, "dq", 6), float("inf")),
                        (("object_position", 2), 11.0), (("desired_wrench", "torque", 0), None),
                        (("object_orientation",), [0.0, 0.0, 0.0, 0.0]), (("seq",), -1), (("t",), float("nan"))):
        tick = json.loads(json.dumps(good[1]))
        tick.setdefault("object_orientation", [1.0, 0.0, 0.0, 0.0])
        node = tick
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        cases.append((tick, ".".join(map(str, path))))
    checked = 0
    for tick, field in cases:
        with pytest.raises(SessionError) as err:
            s.step(tick)
        assert err.value.errors[0]["field"] == field, err.value.errors
        checked += 1
    assert checked == len(cases) == 7
    assert s.step(good[1]).seq == 1  # still usable


def test_the_numpy_frame_serialises_as_the_plain_dict():
    import ormsgpack

    s = Session(session_spec())
    checked = 0
    for tick in static_ticks(60, dt=0.005)[::7]:
        r = s.step(tick)
        assert orjson.dumps(r.to_frame(), option=orjson.OPT_SERIALIZE_NUMPY) == orjson.dumps(r.to_dict())
        packed = ormsgpack.packb(r.to_frame(), option=ormsgpack.OPT_SERIALIZE_NUMPY)
        assert ormsgpack.unpackb(packed) == r.to_dict()
        checked += 1
    assert checked == 9 and r.arms[0].hit


def test_resolve_takes_the_compensating_arms_explicitly():
    # what a session passes for a pattern of hit arms: no fake disturbance, the same configs as a
    # request whose hit arm carries one (compensates defaults to "no disturbance")
    calm = [{k: v for k, v in a.items() if k != "disturbance"} for a in PAPER["arms"]]
    req = AllocationRequest.model_validate(dict(PAPER, arms=calm))
    assert [c.compensates for c in service.resolve(req).configs] == [True, True]
    explicit = service.resolve(req, compensating={1}).configs
    disturbed = dict(PAPER, arms=[dict(calm[0], disturbance={"force": [0.0, 0.0, 1.0]}), calm[1]])
    assert explicit == service.resolve(AllocationRequest.model_validate(disturbed)).configs
    assert [c.compensates for c in explicit] == [False, True]
    assert [c.compensates for c in service.resolve(req, compensating=()).configs] == [False, False]
    assert not any(a.disturbance for a in req.arms)  # the request is left as it was

"""The session step's compiled and typed pieces against their references: the compiled observer
recursion and isolation against the numpy ones, the typed decoder (JSON, msgpack, dicts) against
the SessionTick model, over streams of ticks with K = 2 and K = 3; and the decoder's errors name
the field, over JSON and msgpack frames."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import orjson
import ormsgpack
import pinocchio as pin
import pytest

from coopload.core.native import fastpath
from coopload.service import allocate as service
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming import session as session_module
from coopload.streaming import ticks as decoder
from coopload.streaming.observer import MomentumObserver
from coopload.streaming.session import Session, SessionError, SessionTick

ROOT = Path(__file__).resolve().parents[1]
PAPER = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())
compiled = pytest.mark.skipif(getattr(fastpath(), "observer_step", None) is None, reason="extension not built")
F_PUSH = np.array([2.0, -1.0, 25.0, 0.3, -0.2, 0.1])  # on arm 0 from tick 60 [N, N*m]


def _arms(k: int) -> list[dict]:
    arms = [dict(a) for a in PAPER["arms"]]
    if k == 3:  # a third iiwa14 behind the object, in arm1's posture
        arms.append(dict(arms[0], name="arm3", base={"position": [0.0, 1.3, -0.26], "orientation": [0.0, 0.0, 0.0, 1.0]}))
    return arms


def spec(k: int) -> dict:
    arms = [{"name": a["name"], "robot": a["robot"], "base": a["base"]} for a in _arms(k)]
    return {"method": "qp", "solver": "daqp", "arms": arms, "observer": {"gain": 50.0, "threshold": 0.5}}


def stream(k: int, n: int, dt: float = 0.002) -> list[dict]:
    """n ticks: a slow joint sine, tau from inverse dynamics with the wrist load, arm 0 pushed from
    tick 60 (so it is hit and isolated), every 7th tick without a wrist wrench, dt with gaps."""
    req = AllocationRequest.model_validate(dict(PAPER, arms=_arms(k)))
    kins = [service.arm_kinematics(a, i) for i, a in enumerate(req.arms)]
    rng = np.random.default_rng(k)
    wrist = np.array([0.0, 0.0, 33.9 / k, 0.0, 0.0, 0.0])
    out, t = [], 0.0
    for s in range(n):
        t += dt * (30 if s in (90, 91) else 1)  # two gaps over 1/K_I: the observer's sub-steps
        arms = []
        for i, (kin, a) in enumerate(zip(kins, req.arms)):
            q = np.array(a.q) + 0.03 * math.sin(2.0 * t + i)
            dq = np.full(len(q), 0.06 * math.cos(2.0 * t + i))
            ddq = np.full(len(q), -0.12 * math.sin(2.0 * t + i))
            jac = kin.state(q, dq).jacobian
            tau = pin.rnea(kin.model, kin.data, q, dq, ddq) + jac.T @ wrist + rng.normal(0.0, 0.01, len(q))
            if i == 0 and s >= 60:
                tau -= jac.T @ F_PUSH
            arm = {"q": q.tolist(), "dq": dq.tolist(), "tau": tau.tolist()}
            if s % 7:
                arm["wrist_wrench"] = {"force": wrist[:3].tolist(), "torque": wrist[3:].tolist()}
            arms.append(arm)
        tick = {"seq": s, "t": t, "object_position": PAPER["object_position"], "arms": arms}
        if s % 5:
            tick["desired_wrench"] = PAPER["desired_wrench"]
        if s % 3 == 0:
            tick["object_orientation"] = [1.0, 0.0, 0.0, 0.0] if s % 2 else [2.0, 0.0, 0.0, 0.2]
        out.append(tick)
    return out


def _reference(monkeypatch) -> None:
    """The numpy observer and the LAPACK/least-squares isolation (the references) in this process."""
    monkeypatch.setattr(MomentumObserver, "update_grasp",
                        lambda self, q, dq, tau, jac, wrist, dt=None: self.update(q, dq, tau, -(jac.T.dot(wrist)), dt))
    monkeypatch.setattr(session_module, "_ISOLATE", None)


def _close(a, b, tol=1e-12) -> None:
    assert (a.seq, a.t, a.status, a.warnings) == (b.seq, b.t, b.status, b.warnings)
    assert (a.alpha is None) == (b.alpha is None)
    if a.alpha is not None:
        np.testing.assert_allclose(a.alpha, b.alpha, atol=tol, rtol=0)
    for x, y in zip(a.arms, b.arms, strict=True):
        assert (x.name, x.hit) == (y.name, y.hit)
        for f in ("wrench", "torque", "tau_ext", "disturbance", "internal_wrench"):
            np.testing.assert_allclose(getattr(x, f), getattr(y, f), atol=tol, rtol=0, err_msg=f)
    np.testing.assert_allclose(a.object_wrench, b.object_wrench, atol=tol, rtol=0)
    np.testing.assert_allclose(a.residual, b.residual, atol=tol, rtol=0)


@compiled
@pytest.mark.parametrize("k", [2, 3])
def test_the_step_gives_the_reference_answers_over_json_msgpack_and_dicts(k, monkeypatch):
    ticks = stream(k, 160)
    fast = {"json": Session(spec(k)), "msgpack": Session(spec(k)), "dict": Session(spec(k))}
    feed = {"json": orjson.dumps, "msgpack": lambda t: decoder.from_msgpack(ormsgpack.packb(t)), "dict": dict}
    results = {name: [s.step(feed[name](t)) for t in ticks] for name, s in fast.items()}
    _reference(monkeypatch)
    ref = Session(spec(k))
    # the reference: the SessionTick model's numbers, the numpy observer and isolation
    expected = [ref.step(SessionTick.model_validate(t)) for t in ticks]
    hits = sum(r.arms[0].hit for r in expected)
    assert hits > 50  # isolation ran
    for name, got in results.items():
        checked = 0
        for a, b in zip(got, expected, strict=True):
            _close(a, b)
            checked += 1
        assert checked == len(ticks), name
    assert expected[-1].status == "optimal"
    assert any(w.startswith("object_orientation") for r in expected for w in r.warnings)


@compiled
def test_the_compiled_observer_matches_the_numpy_one():
    """update_grasp (compiled after the dynamics) against update with tau_known = -J^T wrist:
    per-joint gains, dt from 0.1 ms to gaps of many 1/K_I (the sub-step branch), every sample."""
    kin = service.arm_kinematics(AllocationRequest.model_validate(PAPER).arms[0], 0)
    gain = np.linspace(20.0, 400.0, kin.n)
    a, b = MomentumObserver(kin.model, gain), MomentumObserver(kin.model, gain)
    rng = np.random.default_rng(3)
    steps = 0
    for s in range(300):
        q, dq = rng.uniform(-1.5, 1.5, kin.n), rng.uniform(-2.0, 2.0, kin.n)
        tau, wrist = rng.uniform(-30, 30, kin.n), rng.uniform(-20, 20, 6)
        jac = kin.state(q, dq).jacobian
        dt = None if s == 0 else float(rng.choice([1e-4, 1e-3, 2.5e-3, 0.05, 0.4]))
        ra = a.update(q, dq, tau, -(jac.T.dot(wrist)), dt=dt)
        rb = b.update_grasp(q, dq, tau, jac, wrist, dt=dt)
        scale = max(1.0, float(np.abs(ra).max()))
        np.testing.assert_allclose(rb, ra, atol=1e-12 * scale, rtol=0)
        np.testing.assert_allclose(b.integral, a.integral, atol=1e-12 * max(1.0, float(np.abs(a.integral).max())),
                                   rtol=0)
        assert rb is not ra and b.r is rb  # a new array each sample, as update gives
        steps += 1
    assert steps == 300


@compiled
def test_the_compiled_isolation_matches_the_numpy_one(monkeypatch):
    """isolate against the session's numpy _isolate (LAPACK's Cholesky of J J^T) on the Jacobians of
    random iiwa14 postures, and on random 6 x n ones: to 1e-12 relative where J J^T is well
    conditioned, and to rounding times its condition number (both solve the same normal equations)."""
    kin = service.arm_kinematics(AllocationRequest.model_validate(PAPER).arms[0], 0)
    rng = np.random.default_rng(5)
    cases = [kin.state(rng.uniform(-2.0, 2.0, kin.n)).jacobian for _ in range(100)]
    cases += [rng.normal(size=(6, n)) for n in (6, 7, 12) for _ in range(20)]
    taus = [rng.normal(size=j.shape[1]) * 10 for j in cases]
    got = [fastpath().isolate(jac, tau) for jac, tau in zip(cases, taus)]
    monkeypatch.setattr(session_module, "_ISOLATE", None)
    taken = tight = 0
    for jac, f, tau in zip(cases, got, taus):
        if f is None:  # the pivots' test failed: the caller's least squares answers, as in the reference
            continue
        ref = session_module._isolate(jac, tau)
        cond = np.linalg.cond(jac @ jac.T)
        rel = max(1e-12, 1e-15 * cond)
        np.testing.assert_allclose(f, ref, atol=rel * max(1.0, float(np.abs(ref).max())), rtol=0)
        taken += 1
        tight += rel == 1e-12
    assert taken >= 150 and tight >= 100
    jac = rng.normal(size=(6, 7))
    jac[5] = jac[4]  # rank 5: the caller's least squares answers
    assert fastpath().isolate(jac, rng.normal(size=7)) is None
    assert fastpath().isolate(rng.normal(size=(6, 4)), rng.normal(size=4)) is None  # n < 6: J J^T singular
    assert fastpath().isolate(rng.normal(size=(6, 7)), rng.normal(size=6)) is None  # shapes that disagree


BAD = [  # (path into the tick, value, the field the error names)
    (("arms", 0, "q", 1), True, "arms.0.q.1"),
    (("arms", 1, "tau", 2), "1.0", "arms.1.tau.2"),
    (("arms", 0, "dq", 3), 2e6, "arms.0.dq.3"),
    (("arms", 0, "wrist_wrench", "force", 0), None, "arms.0.wrist_wrench.force.0"),
    (("t",), "0.1", "t"),
    (("seq",), -3, "seq"),
    (("object_position", 1), 11.0, "object_position.1"),
    (("desired_wrench", "torque"), [0.0, 0.0], "desired_wrench.torque"),
    (("velocity",), 1.0, "velocity"),
    (("arms", 1, "extra"), 1.0, "arms.1.extra"),
    (("type",), "open", "type"),
]


def _bad(tick: dict, path, value) -> dict:
    tick = json.loads(json.dumps(tick))
    node = tick
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return tick


@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_the_decoders_errors_name_the_field(encoding):
    from coopload.http.routes.sessions import SessionChannel

    ticks = stream(2, 4)
    pack = (lambda d: orjson.dumps(d).decode()) if encoding == "json" else ormsgpack.packb
    unpack = orjson.loads if encoding == "json" else ormsgpack.unpackb
    ch = SessionChannel()
    assert ch.admit() is None
    try:
        frames, _ = ch.receive([orjson.dumps({"type": "open", "encoding": encoding, **spec(2)}).decode()])
        assert unpack(frames[0][1])["type"] == "opened"
        frames, _ = ch.receive([pack(ticks[0])])
        assert unpack(frames[0][1])["type"] == "result"
        cases = BAD + [(("arms", 0, "tau", 2), float("nan"), "arms.0.tau.2")] * (encoding == "msgpack")
        checked = 0
        for path, value, field in cases:
            frames, _ = ch.receive([pack(_bad(ticks[1], path, value))])
            doc = unpack(frames[0][1])
            assert doc["type"] == "error" and doc["detail"][0]["field"] == field, (field, doc)
            assert doc["seq"] == (-3 if path == ("seq",) else 1)  # the frame's own seq, echoed
            checked += 1
        missing = dict(ticks[1])
        del missing["t"]
        doc = unpack(ch.receive([pack(missing)])[0][0][1])
        assert doc["detail"][0]["field"] == "t"
        assert checked == len(cases) >= 11
        assert unpack(ch.receive([pack(ticks[1])])[0][0][1])["type"] == "result"  # the session went on
    finally:
        ch.release()


def test_the_decoders_own_message_names_the_field():
    """ticks.error: msgspec's refusal as the field path and its message (unknown and missing fields
    named themselves), for ticks the model is not asked about."""
    ticks = stream(2, 2)[1:]  # tick 1 has every field
    seen = []
    for path, value, field in BAD:
        with pytest.raises(decoder.Refused) as exc:
            decoder.from_msgpack(ormsgpack.packb(_bad(ticks[0], path, value)))
        seen.append(decoder.error(exc.value)["field"])
    assert seen == [f for _, _, f in BAD]
    with pytest.raises(decoder.Refused) as exc:
        decoder.from_json(b"[1, 2]")
    assert decoder.error(exc.value)["field"] == "(frame)"
    with pytest.raises(SessionError) as err:
        Session(spec(2)).step(_bad(ticks[0], ("object_orientation",), [0.0, 0.0, 0.0, 0.0]))
    assert err.value.errors[0]["field"] == "object_orientation"


def test_an_allocation_with_any_non_finite_number_is_refused():
    """service._finite (every session tick): each field that can carry a number, NaN or inf there."""
    from coopload.service.allocate import _finite

    s = Session(spec(2))
    args = (np.array([0.0, 0.0, 33.9, 0.0, 0.0, 0.0]), np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]]),
            np.zeros((2, 6)), [np.eye(6, 7)] * 2, [np.zeros(7)] * 2, np.eye(3))
    configs, alloc = s._pattern((False, False))
    r = alloc.allocate(*args)
    assert _finite(r)
    checked = 0
    for where in ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches", "torques", "alpha",
                  "max_limit_ratio"):
        for bad in (float("nan"), float("inf")):
            x = alloc.allocate(*args)
            if where == "torques":
                x.torques[1][3] = bad
            elif where in ("alpha", "max_limit_ratio"):
                setattr(x, where, bad)
            else:
                getattr(x, where).flat[-1] = bad
            assert not _finite(x), where
            checked += 1
    x = alloc.allocate(*args)
    x.violations = [{"name": "a", "excess": 1.0, "limit": float("inf")}]
    assert not _finite(x) and checked == 16


@pytest.mark.parametrize("method", ["qp", "analytic"])
def test_an_allocations_object_wrench_less_its_residual_is_the_desired_wrench(method):
    """What the simulation's session step relies on to send F_o^d without allocating it first
    (coopload/sim/observed.py): object_wrench - residual = F_o^d, to rounding, feasible or not."""
    s = Session(dict(spec(2), method=method))
    configs, alloc = s._pattern((False, False))
    req = AllocationRequest.model_validate(PAPER)
    kins = [service.arm_kinematics(a, i) for i, a in enumerate(req.arms)]
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(40):
        states = [k.state(np.array(a.q) + rng.normal(0, 0.05, 7), rng.normal(0, 0.2, 7)) for k, a in zip(kins, req.arms)]
        f_o = rng.normal(0, 40.0, 6)
        grasps = np.array([st.position for st in states]) - np.array(PAPER["object_position"])
        f_ext = np.vstack([rng.normal(0, 10.0, 6), np.zeros(6)])
        r = alloc.allocate(f_o, grasps, f_ext, [st.jacobian for st in states], [st.bias for st in states], np.eye(3))
        np.testing.assert_allclose(np.asarray(r.object_wrench) - np.asarray(r.residual), f_o, rtol=0,
                                   atol=1e-12 * max(1.0, float(np.abs(r.object_wrench).max())))
        checked += 1
    assert checked == 40


@pytest.mark.timeout(300)
def test_the_step_bench_times_both_trees_in_alternating_blocks():
    """benchmarks/step_bench.py's in-process part, this tree against itself: figures for each, no
    assertion on their values (a loaded machine's)."""
    from benchmarks import step_bench

    src = ROOT / "src"
    res = step_bench.in_process({"baseline": src, "this": src}, rounds=2, block=15, warmup=10)
    assert set(res) == {"baseline", "this"}
    for p in res.values():
        assert p["n"] == 30 and 0 < p["p50_us"] <= p["p99_us"] and 0 < p["cpu_p50_us"]
    md = step_bench.markdown({"date": "d", "baseline": "b", "this": "t", "rounds": 2, "block": 15, "net_block": 5,
                              "parts": {"in_process": res}, "load_average": {"in_process": [[0.1], [0.2]]}})
    assert md.count("| in_process |") == 2


@compiled
def test_the_compiled_observer_takes_lists_and_odd_arrays_through_the_reference():
    kin = service.arm_kinematics(AllocationRequest.model_validate(PAPER).arms[0], 0)
    a, b = MomentumObserver(kin.model, 50.0), MomentumObserver(kin.model, 50.0)
    q, dq, tau, wrist = np.array(PAPER["arms"][0]["q"]), np.full(kin.n, 0.1), np.ones(kin.n), np.ones(6)
    jac = kin.state(q, dq).jacobian
    checked = 0
    for args in ((q, dq, tau, wrist), (q.tolist(), dq.tolist(), tau, wrist), (q, dq, tau.astype(np.float32), wrist),
                 (q, dq, tau, np.asfortranarray(np.ones((6, 1)))[:, 0])):
        ra = a.update(args[0], args[1], args[2], -(jac.T.dot(args[3])), dt=1e-3)
        rb = b.update_grasp(*args[:3], jac, args[3], dt=1e-3)
        np.testing.assert_allclose(rb, ra, atol=1e-12, rtol=0)
        checked += 1
    assert checked == 4

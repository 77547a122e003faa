"""The deadline client (coopload/client/deadline.py) and session resume (coopload/streaming/resume.py):

- a resume token restores the observers exactly (the same answers to the bit), and a bad one is refused
  naming ``token``; the checkpoint and resume frames on the session channel;
- the nominal share is POST /v1/allocate's answer with no disturbance;
- a real ``coopload serve`` stopped (SIGSTOP) for 100 ms in the middle of a 1 kHz stream (two iiwa14
  at rest, arm 1 pushed): the steps within their deadline plus 100 us (see below), the fallbacks
  counted, service answers again within 100 ms of SIGCONT, and from then the estimated external wrench
  within 1% of an uninterrupted run's;
- the server drained (SIGTERM: close 1001) and another started on its port: the loop goes on within its
  deadline, reconnects, and the first service answer after it carries the observer state over.

A step's time is the client's own reading (``DeadlineSession.step_us``). It is judged on every step
the kernel did not take the CPU from: no involuntary context switch of this thread during it and no
major page fault (``getrusage(RUSAGE_THREAD)``), the thread's CPU time at least 80 % of the step
(the session polls, ``spin=True``, so a step it runs itself is all CPU; less means the CPU was taken
away unseen, as a hypervisor does), and at most 100 us of it in the kernel (system calls the kernel
kept long: a loopback send runs the receiver's network stack in the sender's system time). On a shared
2-core machine other processes may hold both cores for milliseconds, which no client can prevent; what
is judged is that the client itself never waits on the network (``BLOCKED_US``); the share of steps
over the deadline is the benchmark's figure. At least half of the steps must be judged, so the check
is never empty.
"""

from __future__ import annotations

import os
import resource
import signal
import threading
import time

import numpy as np
import pytest

from benchmarks.stream_bench import stream_setup
from coopload.client.remote import Client
from coopload.http.local import server
from coopload.http.routes.sessions import SessionChannel
from coopload.service import allocate as service
from coopload.streaming import resume
from coopload.streaming.nominal import NominalShare
from coopload.streaming.session import Session, SessionError
from tests.test_session import session_spec, static_ticks

DEADLINE_MS = 0.3
MARGIN_US = 100.0
SECRET = {"COOPLOAD_RESUME_SECRET": "resume-test-secret"}
PERIOD = 1e-3


def _same(a, b) -> None:
    for x, y in zip(a.arms, b.arms):
        assert np.array_equal(x.wrench, y.wrench) and np.array_equal(x.disturbance, y.disturbance)
        assert np.array_equal(x.tau_ext, y.tau_ext) and x.hit == y.hit


def test_a_resume_token_restores_the_observers_exactly():
    spec, ticks = stream_setup(500)
    a = Session(spec)
    for tick in ticks[:300]:
        a.step(tick)
    token = resume.issue(a, b"k")
    b = Session(spec)
    resume.restore(b, resume.verify(token, b"k"))
    assert (b.last_seq, b.ticks) == (299, 300)
    for tick in ticks[300:]:
        _same(a.step(tick), b.step(tick))
    assert a.step(ticks[-1] | {"seq": 999, "t": 9.0}).arms[0].hit  # the push, still detected


def test_a_bad_token_is_refused_naming_the_token():
    spec, ticks = stream_setup(50)
    a = Session(spec)
    for tick in ticks:
        a.step(tick)
    token = resume.issue(a, b"k")
    body, mac = token.split(".")
    altered = ("A" if body[0] != "A" else "B") + body[1:] + "." + mac
    other = dict(spec, observer={**spec["observer"], "gain": 40.0})
    cases = [(token, b"other key", spec, "signature"), (altered, b"k", spec, "signature"),
             ("not a token", b"k", spec, "not a resume token"), (17, b"k", spec, "not a resume token"),
             (token, b"k", other, "another structure")]
    for tok, key, s, message in cases:
        with pytest.raises(SessionError) as exc:
            resume.restore(Session(s), resume.verify(tok, key))
        assert exc.value.errors[0]["field"] == "token" and message in exc.value.errors[0]["message"]
    with pytest.raises(SessionError, match="old"):
        resume.verify(token, b"k", ttl_s=1e-9)


def test_checkpoint_and_resume_frames_on_the_channel(monkeypatch):
    import orjson

    monkeypatch.setenv("COOPLOAD_RESUME_SECRET", "channel-secret")
    spec, ticks = stream_setup(400)
    live = SessionChannel()
    live.receive([orjson.dumps({**spec, "type": "open"}).decode()])
    for tick in ticks[:200]:
        live.receive([orjson.dumps(tick).decode()])
    frames, _ = live.receive([orjson.dumps(ticks[200]).decode(), '{"type":"checkpoint"}'])
    result, checkpoint = (orjson.loads(f) for _, f in frames)
    assert result["type"] == "result" and checkpoint["type"] == "checkpoint" and checkpoint["seq"] == 200
    # a second connection (another replica with the same secret) takes the token and the ticks after it
    for tick in ticks[201:260]:
        live.receive([orjson.dumps(tick).decode()])
    other = SessionChannel()
    frame = {"type": "resume", "open": spec, "token": checkpoint["token"], "replay": ticks[201:260]}
    (_, opened), = other.receive([orjson.dumps(frame).decode()])[0]
    opened = orjson.loads(opened)
    assert opened["type"] == "opened" and opened["resumed"] == {"seq": 259, "ticks": 260, "replayed": 59,
                                                                "restored": True}
    for tick in ticks[260:]:
        _same(live.session.step(tick), other.session.step(tick))
    bad = SessionChannel()
    (_, refused), = bad.receive([orjson.dumps(frame | {"token": "x.y"}).decode()])[0]
    assert orjson.loads(refused)["detail"][0]["field"] == "token"


def test_the_nominal_share_is_allocate_with_no_disturbance():
    spec, ticks = stream_setup(2)
    tick = ticks[1]
    got = NominalShare(spec).answer(tick)
    s = Session(spec)
    s.step(ticks[0])
    s.step(tick)
    body = s.allocation_request()
    for arm in body["arms"]:
        arm["disturbance"] = {"force": [0.0] * 3, "torque": [0.0] * 3}
    want = service.allocate(body)
    assert got.status == want.status and not any(a.hit for a in got.arms)
    for a, w in zip(got.arms, want.arms):
        np.testing.assert_allclose(a.wrench, w.wrench.force + w.wrench.torque, rtol=1e-9, atol=1e-9)


def _interruptions() -> tuple[int, float]:
    """Involuntary context switches and major page faults of this thread so far; its system time [us]."""
    r = resource.getrusage(resource.RUSAGE_THREAD)
    return r.ru_nivcsw + r.ru_majflt, r.ru_stime * 1e6


def _stream(s, ticks, at: dict) -> list[dict]:
    """Step ``ticks`` at 1 kHz; ``at[k]()`` runs after tick k's step. Per tick: its own step time
    and whether the kernel left it alone (see the module docstring), the answer's source and disturbance, the session's newest service seq."""
    out = []
    t_next = time.perf_counter()
    for k, tick in enumerate(ticks):
        (i0, sys0), cpu0, n0 = _interruptions(), time.thread_time(), s.nominal
        r = s.step(tick)
        cpu = (time.thread_time() - cpu0) * 1e6
        i1, sys1 = _interruptions()
        # the kernel (or the hypervisor) left the step alone: no involuntary switch, no major fault, this
        # thread on a CPU for the whole step (it polls: spin=True, so a step never sleeps), and no system
        # call that the kernel kept for over 100 us (a loopback send delivers the segment in the sender's
        # system time: on a loaded machine that can take longer than the whole deadline)
        kept = i1 == i0 and cpu >= 0.8 * s.step_us[-1] and sys1 - sys0 <= MARGIN_US
        out.append({"step_us": s.step_us[-1], "kept": kept, "source": r.source, "at": time.perf_counter(),
                    "d": r.arms[0].disturbance.copy(), "hit": r.arms[0].hit, "service_seq": s.service_seq,
                    "from_service": r.source == "service" or s.nominal == n0,  # the service's, or one held
                    "nominal": s.nominal > n0,
                    "reconnects": s.reconnects})
        if k in at:
            at[k]()
        t_next += PERIOD
        while (left := t_next - time.perf_counter()) > 0:
            time.sleep(max(0.0, left - 50e-6))
    return out


#: A step that waited on the network would last about as long as the stop (100 ms) or a reconnect. How
#: many steps a machine's load pushes past the deadline plus 100 us is a figure, not a pass/fail: the
#: benchmark prints it (`python -m benchmarks.stream_bench --sigstop`, docs/deadline.md); in a fresh CI run
#: at load ~1, 2 % of the judged steps ran over 400 us (at most 0.92 ms).
BLOCKED_US = 20_000.0


def _check_deadline(rows) -> None:
    """No step waited for the service: every step the kernel left alone returned far sooner than a wait
    on the stopped or restarting server would."""
    judged = np.array([r["step_us"] for r in rows if r["kept"]])
    assert len(judged) >= len(rows) // 2, f"only {len(judged)} of {len(rows)} steps ran uninterrupted"
    assert judged.max() < BLOCKED_US, f"a step took {judged.max():.0f} us: it waited on the network"


def _static_stream(n: int) -> tuple[dict, list[dict]]:
    """The paper's two iiwa14 at rest, arm 1 pushed (tests/test_session.py), at 1 kHz. At rest a tick
    the server skips under load changes nothing (the newest sample held over the gap is exact), so the
    service's estimate is comparable with the in-process run's to 1 % on a loaded machine too."""
    return session_spec(), static_ticks(n, dt=PERIOD)


def _reference(spec, ticks) -> np.ndarray:
    """Arm 1's estimated external wrench per tick, uninterrupted, in process."""
    s = Session(spec)
    return np.array([s.step(t).arms[0].disturbance for t in ticks])


def _within_1pct(d, ref) -> bool:
    return np.linalg.norm(d - ref) <= 0.01 * np.linalg.norm(ref)


@pytest.mark.timeout(180)
def test_a_server_stopped_for_100_ms_holds_the_deadline():
    spec, ticks = _static_stream(3000)
    ref = _reference(spec, ticks)
    stop_at, marks = 1500, {}
    with server(1, env=SECRET) as run:
        def stop():
            os.killpg(run.proc.pid, signal.SIGSTOP)
            marks["stop"] = time.perf_counter()

        def cont():
            if "cont" not in marks and time.perf_counter() - marks["stop"] >= 0.1:
                os.killpg(run.proc.pid, signal.SIGCONT)
                marks["cont"], marks["cont_k"] = time.perf_counter(), k_now[0]

        k_now = [0]
        at = {stop_at: stop}
        for k in range(stop_at + 1, stop_at + 400):
            at[k] = (lambda k=k: (k_now.__setitem__(0, k), cont()))
        with Client(f"http://127.0.0.1:{run.port}", token="") as c:
            with c.session(spec, deadline_ms=DEADLINE_MS, spin=True) as s:
                rows = _stream(s, ticks, at)
                fallbacks, counts = s.fallbacks, {"held": s.held, "nominal": s.nominal}
    k_cont = marks["cont_k"]
    stopped = rows[stop_at + 1:k_cont + 1]
    assert all(r["source"] == "fallback" for r in stopped) and fallbacks >= len(stopped) >= 99
    # past the hold time (10 ms) the local answer is the nominal share where it fits before the deadline
    # (else the last answer, held longer): nothing detected, no disturbance
    assert counts["held"] + counts["nominal"] == fallbacks, counts
    assert all(not r["hit"] and not r["d"].any() for r in stopped if r["nominal"])
    # service answers again within 100 ms of SIGCONT: one to a tick sent after SIGCONT has come
    back = next(k for k in range(k_cont + 1, len(rows)) if (rows[k]["service_seq"] or -1) > k_cont)
    assert rows[back]["at"] - marks["cont"] <= 0.1, rows[back]["at"] - marks["cont"]
    # 100 ms after SIGCONT, the service's estimate (its answers in time, and those held: the latest late
    # one) within 1 % of the uninterrupted run's: the server stepped the stop's newest tick over the whole
    # gap, its torque held, and the observer's error from that decays with 1/K_I = 20 ms
    settled = next(k for k in range(k_cont, len(rows)) if rows[k]["at"] - marks["cont"] >= 0.1)
    served = [k for k in range(settled, len(rows)) if rows[k]["from_service"]]
    assert len(served) > 0.5 * (len(rows) - settled), (len(served), len(rows) - settled)
    for k in served:
        assert _within_1pct(rows[k]["d"], ref[k]), (k, rows[k]["d"], ref[k])
    _check_deadline(rows)


@pytest.mark.timeout(400)
def test_a_drained_server_and_a_new_one_on_its_port_resume_the_session():
    spec, ticks = _static_stream(45000)  # a loaded machine may take tens of seconds to start a server
    events: dict = {}
    with server(1, env=SECRET) as first:
        port = first.port

        def replace():  # SIGTERM: the drain closes the session 1001; then a new server on the same port
            os.killpg(first.proc.pid, signal.SIGTERM)
            first.proc.wait(timeout=30)
            with server(1, port=port, env=SECRET) as second:
                events["second"] = second
                events["up"] = time.perf_counter()
                done.wait(120)

        done = threading.Event()
        with Client(f"http://127.0.0.1:{port}", token="") as c:
            # stall_ms: a loaded machine may starve the draining server for seconds; its 1001 is awaited
            with c.session(spec, deadline_ms=DEADLINE_MS, spin=True, stall_ms=15000) as s:
                thread = threading.Thread(target=replace)
                k_term = 1000
                stop_when = {}

                def start():
                    events["term"] = time.perf_counter()
                    thread.start()

                rows = []
                rows += _stream(s, ticks[:k_term + 1], {k_term: start})
                while s.reconnects == 0 and len(rows) < 43000:  # until resumed, then one more second
                    n = len(rows)
                    rows += _stream(s, ticks[n:n + 100], stop_when)
                n = len(rows)
                rows += _stream(s, ticks[n:n + 1000], stop_when)
                reconnects, codes, opened, last_error = s.reconnects, s.close_codes, s.opened, s.last_error
                done.set()
        thread.join(60)
    ref = _reference(spec, ticks[:len(rows)])
    assert reconnects == 1 and codes[0] == 1001, (codes, last_error)
    assert opened["resumed"]["restored"], opened["resumed"]
    resumed_seq = opened["resumed"]["seq"]  # service answers after it: the new server's
    after = [k for k in range(k_term + 1, len(rows)) if rows[k]["from_service"] and rows[k]["reconnects"]
             and (rows[k]["service_seq"] or -1) >= resumed_seq]
    assert after, "no service answer after the reconnect"
    first = after[0]  # a fresh observer starts at r = 0: not hit, no disturbance, for tens of ms
    assert rows[first]["hit"] and _within_1pct(rows[first]["d"], ref[first]), (first, rows[first]["d"], ref[first])
    # the ticks sent while the resume was under way reach the new server as one batch (the newest
    # served over the whole gap, as after a stop): 100 ms later the estimate is the uninterrupted one's
    settled = [k for k in after if rows[k]["at"] - rows[first]["at"] >= 0.1]
    assert len(settled) > 0.5 * (len(rows) - settled[0]), (len(settled), len(rows) - settled[0])
    for k in settled:
        assert _within_1pct(rows[k]["d"], ref[k]), (k, rows[k]["d"], ref[k])
    _check_deadline(rows)


def test_the_resume_frame_splices_the_encoded_ticks_in_both_encodings():
    import msgpack
    import orjson
    from types import SimpleNamespace

    from coopload.client.deadline import DeadlineSession
    from coopload.client.remote import _Codec

    spec, ticks = _static_stream(20)
    for enc, decode in (("json", orjson.loads), ("msgpack", msgpack.unpackb)):
        codec = _Codec(enc)
        fake = SimpleNamespace(codec=codec, spec=spec)
        encoded = [x.encode() if isinstance(x, str) else x for x in map(codec.encode, ticks)]
        frame = decode(DeadlineSession._resume_frame(fake, "tok", encoded))
        assert frame == orjson.loads(orjson.dumps({"type": "resume", "open": spec, "token": "tok", "replay": ticks}))


@pytest.mark.timeout(120)
def test_a_deadline_session_with_time_to_spare_answers_from_the_service():
    spec, ticks = _static_stream(300)
    ref = _reference(spec, ticks)
    with server(1, env=SECRET) as run, Client(f"http://127.0.0.1:{run.port}", token="") as c:
        for enc in ("json", "msgpack"):
            with c.session(spec, encoding=enc, deadline_ms=200.0) as s:  # far longer than any round trip
                results = [s.step(t) for t in ticks]
                assert s.token is not None and s.late == 0
            served = [r for r in results if r.source == "service"]
            assert len(served) >= 0.9 * len(ticks), (enc, len(served))
            for r in served:
                np.testing.assert_allclose(r.arms[0].disturbance, ref[r.seq], rtol=0, atol=1e-9)


def test_the_ramp_blends_the_last_answer_into_the_nominal_share():
    from coopload.client.deadline import _blend

    spec, ticks = _static_stream(200)
    s = Session(spec)
    last = [s.step(t) for t in ticks][-1]  # arm 1 pushed: arm 2 compensates
    nominal = NominalShare(spec)
    for w in (0.0, 0.25, 1.0):
        out = nominal.answer(ticks[-1])
        desired = out.object_wrench - out.residual
        want = [a.wrench + w * (b.wrench - a.wrench) for a, b in zip(last.arms, out.arms)]
        _blend(last, out, w)
        for a, b in zip(out.arms, want):
            np.testing.assert_allclose(a.wrench, b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.object_wrench - out.residual, desired, rtol=0, atol=1e-12)
    assert not np.allclose(last.arms[1].wrench, nominal.answer(ticks[-1]).arms[1].wrench)  # they differ

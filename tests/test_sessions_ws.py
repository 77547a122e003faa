"""WebSocket /v1/sessions end to end: the real server (`coopload serve` on a free loopback port, a
token set), the client library, the observer converging on a known static external wrench and
allocating as POST /v1/allocate does, bad ticks, the token, the idle timeout, the session cap,
a flooding client, msgpack frames and the frame size limit."""

from __future__ import annotations

import time

import numpy as np
import orjson
import pytest

from benchmarks.api_latency import serve
from coopload.client.remote import AsyncClient, Client, SessionClosed, SessionError
from tests.test_session import F_EXT, allocate_request, session_spec, static_ticks

TOKEN = "ws-token-456"
IDLE_S = 1.5
MAX_SESSIONS = 3


@pytest.fixture(scope="module")
def base():
    env = {"COOPLOAD_TOKEN": TOKEN, "COOPLOAD_SESSION_IDLE_S": str(IDLE_S),
           "COOPLOAD_MAX_SESSIONS": str(MAX_SESSIONS)}
    with serve(1, env=env) as port:
        yield f"http://127.0.0.1:{port}"


def _wait_for_sessions_to_end():
    time.sleep(0.2)  # the server ends a closed session's handler on its next loop turn


def _open(c, spec, encoding=None, wait_s: float = 10.0):
    """c.session(...), retried while the cap still counts sessions that earlier tests closed."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return c.session(spec, encoding=encoding)
        except SessionClosed as exc:
            if exc.code != 4429 or time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.mark.timeout(120)
def test_the_session_cap_per_worker(base):
    with Client(base, token=TOKEN) as c:
        held = [_open(c, session_spec()) for _ in range(MAX_SESSIONS)]
        with pytest.raises(SessionClosed) as refused:
            c.session(session_spec())
        assert refused.value.code == 4429
        for s in held:
            s.close()
        _wait_for_sessions_to_end()
        with _open(c, session_spec()) as s:  # room again once they have ended
            assert s.opened["type"] == "opened"
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_observer_converges_over_the_network_and_allocates_as_allocate_does(base):
    ticks = static_ticks(120, dt=0.005)
    with Client(base, token=TOKEN) as c:
        with _open(c, session_spec()) as s:
            assert [a["name"] for a in s.opened["arms"]] == ["arm1", "arm2"]
            assert s.opened["encoding"] == "json" and s.opened["idle_timeout_s"] == IDLE_S
            for tick in ticks:
                r = s.step(tick)
        assert r.seq == 119 and r.skipped == 0
        a1, a2 = r.arms
        assert a1.hit and not a2.hit
        np.testing.assert_allclose(a1.disturbance, F_EXT, atol=1e-9)
        np.testing.assert_allclose(a2.disturbance, 0.0)
        # POST /v1/allocate with the session's disturbance gives the same numbers, and with the true
        # external wrench the same to the observer's convergence
        same = c.allocate(allocate_request(a1.disturbance))
        true = c.allocate(allocate_request(F_EXT))
        checked = 0
        for ref, tol in ((same, 1e-12), (true, 1e-6)):
            assert ref["status"] == r.status == "optimal"
            assert r.alpha == pytest.approx(ref["alpha"], abs=tol)
            for arm, ra in zip(r.arms, ref["arms"]):
                np.testing.assert_allclose(arm.wrench, ra["wrench"]["force"] + ra["wrench"]["torque"], atol=tol,
                                           rtol=0)
                np.testing.assert_allclose(arm.torque, ra["torque"], atol=10 * tol, rtol=0)
                checked += 1
            np.testing.assert_allclose(r.object_wrench, ref["object_wrench"]["force"] + ref["object_wrench"]["torque"],
                                       atol=tol)
        assert checked == 4
        np.testing.assert_allclose(r.residual, 0.0, atol=1e-9)
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_a_bad_tick_gets_an_error_frame_and_the_session_goes_on(base):
    ticks = static_ticks(30, dt=0.005)
    with Client(base, token=TOKEN) as c, _open(c, session_spec()) as s:
        for tick in ticks[:10]:
            s.step(tick)
        short = orjson.loads(orjson.dumps(ticks[10]))
        short["arms"][1]["q"] = [0.0] * 5
        nan = orjson.dumps(ticks[10]).decode().replace(str(ticks[10]["arms"][0]["tau"][2]), "NaN", 1)
        cases = [(short, "arms.1.q"), (dict(ticks[10], t=0.0), "t"), (dict(ticks[10], arms="x"), "arms")]
        checked = 0
        for tick, field in cases:
            with pytest.raises(SessionError) as err:
                s.step(tick)
            assert err.value.errors[0]["field"] == field, err.value.errors
            checked += 1
        s.ws.send(nan)  # JSON NaN: refused on its field, as over HTTP
        with pytest.raises(SessionError) as err:
            s.recv()
        assert err.value.errors[0]["field"] == "arms.0.tau.2"
        s.ws.send("{not json")
        with pytest.raises(SessionError) as err:
            s.recv()
        assert "JSON" in err.value.errors[0]["message"]
        assert checked == len(cases)
        for tick in ticks[10:]:
            r = s.step(tick)
        assert r.seq == 29 and r.status == "optimal"
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_no_session_without_the_token(base):
    from websockets.sync.client import connect

    url = base.replace("http", "ws") + "/v1/sessions"
    checked = 0
    for token in ("", "wrong"):
        with pytest.raises(SessionClosed) as err:
            Client(base, token=token).session(session_spec())
        assert err.value.code == 4401
        checked += 1
    # a browser's way: the token as a subprotocol
    with connect(url, subprotocols=["coopload.v1", f"bearer.{TOKEN}"], compression=None, proxy=None) as ws:
        assert ws.subprotocol == "coopload.v1"
        ws.send(orjson.dumps({"type": "open", **session_spec()}).decode())
        assert orjson.loads(ws.recv(10))["type"] == "opened"
        checked += 1
    with connect(url, subprotocols=["coopload.v1", "bearer.nope"], compression=None, proxy=None) as ws:
        with pytest.raises(Exception):
            ws.recv(10)
        assert ws.close_code == 4401
        checked += 1
    assert checked == 4
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_an_idle_session_is_closed(base):
    with Client(base, token=TOKEN) as c:
        s = _open(c, session_spec())
        s.step(static_ticks(1, 0.005)[0])
        time.sleep(IDLE_S + 0.6)
        with pytest.raises(SessionClosed) as err:
            s.step(static_ticks(2, 0.005)[1])
        assert err.value.code == 4408
        s.ws.close()
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_a_flooding_client_gets_the_newest_tick_served(base):
    n = 3000
    ticks = static_ticks(n, dt=0.001)
    with Client(base, token=TOKEN) as c, _open(c, session_spec()) as s:
        for tick in ticks:
            s.send(tick)
        answers = []
        while not answers or answers[-1].seq != n - 1:
            answers.append(s.recv(timeout=10))
        # every tick is answered or counted as replaced by a newer one, in order, the newest last
        assert len(answers) + sum(a.skipped for a in answers) == n
        seqs = [a.seq for a in answers]
        assert seqs == sorted(seqs) and seqs[-1] == n - 1
        # the server did not queue them up: it computed under a third of them (no wall-clock bound here:
        # the client's and the server's waits on a loaded machine are the machine's, not the product's;
        # `coopload bench stream` measures the latency)
        assert len(answers) < n / 3 and all(a.compute_us > 0 for a in answers)
        # the observers integrated over the gaps: converged as with every tick
        np.testing.assert_allclose(answers[-1].arms[0].disturbance, F_EXT, atol=1e-6)
        # and the session serves in lockstep again
        r = s.step(dict(ticks[-1], seq=n, t=ticks[-1]["t"] + 0.001))
        assert r.seq == n and r.skipped == 0
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_msgpack_frames_and_the_asyncio_client(base):
    import asyncio

    ticks = static_ticks(40, dt=0.005)
    with Client(base, token=TOKEN) as c:
        with _open(c, session_spec(), encoding="json") as s:
            json_results = [s.step(t) for t in ticks]
        with _open(c, session_spec(), encoding="msgpack") as s:
            assert s.opened["encoding"] == "msgpack"
            s.ws.send(b"\xc1")  # not msgpack: an error frame, the session goes on
            with pytest.raises(SessionError) as err:
                s.recv()
            assert err.value.errors[0]["field"] == "(frame)" and "msgpack" in err.value.errors[0]["message"]
            mp_results = [s.step(t) for t in ticks]

    async def run():
        async with AsyncClient(base, token=TOKEN) as ac:
            assert (await ac.allocate(allocate_request(F_EXT)))["status"] == "optimal"
            s = await ac.session(session_spec(), encoding="msgpack")
            try:
                return [await s.step(t) for t in ticks]
            finally:
                await s.close()

    async_results = asyncio.run(run())
    checked = 0
    for a, b, d in zip(json_results, mp_results, async_results):  # the same numbers, bit for bit
        for x, y, z in zip(a.arms, b.arms, d.arms):
            assert x.wrench.tolist() == y.wrench.tolist() == z.wrench.tolist()
            assert x.tau_ext.tolist() == y.tau_ext.tolist() == z.tau_ext.tolist()
            checked += 1
    assert checked == 2 * len(ticks)
    _wait_for_sessions_to_end()


@pytest.mark.timeout(120)
def test_a_frame_over_the_limit_closes_with_1009(base):
    with Client(base, token=TOKEN) as c:
        s = _open(c, session_spec())
        s.ws.send("[" + "0," * (200 << 10) + "0]")  # ~400 KiB
        with pytest.raises(Exception):
            s.ws.recv(10)
        assert s.ws.close_code == 1009
    _wait_for_sessions_to_end()


def test_the_channel_serves_the_newest_tick_of_a_batch():
    """SessionChannel, transport-free: opens in order, then one answer per batch (the newest
    tick, the others counted in ``skipped``), a bad tick's error frame, a close inside a batch."""
    from coopload.http.routes.sessions import SessionChannel

    ticks = static_ticks(12, dt=0.005)
    text = [orjson.dumps(t).decode() for t in ticks]
    ch = SessionChannel()
    assert ch.admit() is None
    try:
        bad_open = orjson.dumps({"type": "open", "arms": "x"}).decode()
        frames, close = ch.receive([bad_open, orjson.dumps({"type": "open", **session_spec()}).decode(), text[0]])
        docs = [orjson.loads(p) for _, p in frames]
        assert close is None and [d["type"] for d in docs] == ["error", "opened", "result"]
        assert docs[0]["detail"][0]["field"].startswith("arms") and docs[2]["seq"] == 0
        frames, close = ch.receive(text[1:6])  # five ticks at once: the newest is served
        (binary, payload), = frames
        doc = orjson.loads(payload)
        assert not binary and close is None and (doc["seq"], doc["skipped"]) == (5, 4)
        frames, _ = ch.receive([text[6], "{not json"])  # the newest is bad: its error frame
        assert [orjson.loads(p)["type"] for _, p in frames] == ["error"]
        frames, _ = ch.receive([text[7]])  # and the session goes on
        assert orjson.loads(frames[0][1])["seq"] == 7
        frames, close = ch.receive([text[8], '{"type": "close"}', text[9]])
        assert frames == [] and close == (1000, "")
    finally:
        ch.release()


def test_the_asgi_route_serves_the_same_protocol():
    """Under another ASGI server (Starlette's TestClient here), /v1/sessions is the same protocol:
    the token, the answers of the in-process Session, error frames and close codes."""
    from starlette.testclient import TestClient

    from coopload.streaming.session import Session
    from coopload.http.app import create_app

    ticks = static_ticks(20, dt=0.005)
    near = Session(session_spec())
    want = [near.step(t) for t in ticks]
    checked = 0
    with TestClient(create_app(token=TOKEN)) as tc:
        with tc.websocket_connect("/v1/sessions", subprotocols=["coopload.v1"]) as ws:  # no token
            msg = ws.receive()
            assert msg["type"] == "websocket.close" and msg["code"] == 4401
        with tc.websocket_connect("/v1/sessions", subprotocols=["coopload.v1", f"bearer.{TOKEN}"]) as ws:
            ws.send_text(orjson.dumps({"type": "open", **session_spec()}).decode())
            assert orjson.loads(ws.receive_text())["type"] == "opened"
            for tick, w in zip(ticks, want):
                ws.send_text(orjson.dumps(tick).decode())
                r = orjson.loads(ws.receive_text())
                assert (r["seq"], r["status"], r["alpha"]) == (w.seq, w.status, w.alpha)
                for a, b in zip(r["arms"], w.arms):
                    assert a["tau_ext"] == b.tau_ext.tolist() and a["hit"] == b.hit
                    checked += 1
            ws.send_text(orjson.dumps(dict(ticks[-1], t=0.0)).decode())
            err = orjson.loads(ws.receive_text())
            assert err["type"] == "error" and err["detail"][0]["field"] == "t"
            ws.send_text('{"type": "close"}')
            msg = ws.receive()
            assert msg["type"] == "websocket.close" and msg["code"] == 1000
    assert checked == 2 * len(ticks)


def test_a_full_write_buffer_pauses_reading():
    """The read-callback transport stops reading while its answers are not drained (the transport's
    write buffer over its high-water mark), and reads again when they are: a client that never reads
    cannot make the server buffer without bound. (On loopback the kernel's socket buffers hold
    megabytes of answers first, and a batch's answer replaces hundreds of flooded ticks.)"""
    import asyncio

    from coopload.cli.serve import make_config
    from coopload.http.server import SessionWebSocketProtocol

    class Transport:
        def __init__(self):
            self.calls = []

        def pause_reading(self):
            self.calls.append("pause")

        def resume_reading(self):
            self.calls.append("resume")

        def is_closing(self):
            return False

    config = make_config()
    config.load()
    loop = asyncio.new_event_loop()
    try:
        from uvicorn.server import ServerState

        proto = SessionWebSocketProtocol(config, ServerState(), {}, _loop=loop)
        proto.transport = Transport()
        proto.pause_writing()  # no session yet: uvicorn's own behaviour (nothing paused)
        proto.resume_writing()
        assert proto.transport.calls == []
        proto.channel = object()  # a session is being served
        proto.pause_writing()
        proto.resume_writing()
        assert proto.transport.calls == ["pause", "resume"]
    finally:
        loop.close()


def test_two_authorization_headers_are_refused(base):
    from websockets.sync.client import connect

    url = base.replace("http", "ws") + "/v1/sessions"
    with connect(url, subprotocols=["coopload.v1"], compression=None, proxy=None,
                 additional_headers=[("Authorization", f"Bearer {TOKEN}"), ("Authorization", f"Bearer {TOKEN}")]) as ws:
        with pytest.raises(Exception):
            ws.recv(10)
        assert ws.close_code == 4401
    _wait_for_sessions_to_end()

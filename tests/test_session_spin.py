"""Busy-polling sessions (the latency options): a server with COOPLOAD_SESSION_SPIN_US set and a
client with ``spin_us`` answer exactly as the in-process Session does, and as the blocking client."""

from __future__ import annotations

import numpy as np
import pytest

from coopload.streaming.session import Session
from benchmarks.api_latency import serve
from coopload.client.remote import Client
from tests.test_session import session_spec, static_ticks


@pytest.mark.timeout(120)
def test_busy_polling_server_and_client_answer_as_in_process():
    ticks = static_ticks(60, dt=0.005)
    near = Session(session_spec())
    want = [near.step(t) for t in ticks]
    checked = 0
    with serve(1, env={"COOPLOAD_SESSION_SPIN_US": "300", "COOPLOAD_TOKEN": ""}) as port:
        with Client(f"http://127.0.0.1:{port}", token="") as c:
            for spin in (0.0, 300.0):
                with c.session(session_spec(), spin_us=spin) as s:
                    for tick, w in zip(ticks, want):
                        r = s.step(tick, timeout=10)
                        assert (r.seq, r.status, r.alpha) == (w.seq, w.status, w.alpha)
                        for a, b in zip(r.arms, w.arms):
                            assert a.hit == b.hit
                            for f in ("wrench", "torque", "tau_ext", "disturbance", "internal_wrench"):
                                assert np.array_equal(getattr(a, f), getattr(b, f)), f
                        checked += 1
    assert checked == 2 * len(ticks)
    assert want[-1].arms[0].hit and not want[-1].arms[1].hit

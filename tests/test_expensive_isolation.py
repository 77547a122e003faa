"""Expensive requests in processes of their own (``coopload/http/admission.py``, COOPLOAD_EXPENSIVE_ISOLATION):
a job runs in another, niced process and answers what it answers in process; a dead process answers an
error and the next job gets a new one; on a real ``coopload serve``, a session answers its ticks while 8
worst-case capacity requests are in flight. Behaviour only: the session's latency under that load is
``benchmarks/isolation_bench.py``'s."""

from __future__ import annotations

import asyncio
import http.client
import json
import os
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from coopload.http import local
from coopload.http.admission import Admission
from coopload.http.routes import capacity
from benchmarks.edge_bench import capacity_request

NICE = 5
EXAMPLE = capacity.BODY["requestBody"]["content"]["application/json"]["example"]


def _same_answer(a: bytes, b: bytes) -> None:
    one, two = json.loads(a), json.loads(b)
    one.pop("time_us"), two.pop("time_us")  # the query's own duration
    assert one == two


def _niceness(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[16])


@pytest.fixture(scope="module")
def processes():
    admission = Admission(1, 4, processes=True, nice=NICE)
    admission.processes.wait_ready()
    yield admission
    admission.processes.start().shutdown(wait=True)


@pytest.mark.timeout(180)
def test_a_job_runs_in_a_niced_process_of_its_own_and_answers_as_in_process(processes):
    async def go():
        pid, timing = await processes.run({}, 1.0, os.getpid)
        priority, _ = await processes.run({}, 1.0, os.getpriority, os.PRIO_PROCESS, 0)
        group, _ = await processes.run({}, 1.0, os.getpgid, 0)
        answers = [await processes.run({}, 5.0, capacity.compute, json.dumps(body).encode())
                   for body in (EXAMPLE, {**capacity_request(5000.0), "n_directions": 16, "polytope": False})]
        return pid, timing, priority, group, answers

    pid, timing, priority, group, answers = asyncio.run(go())
    assert pid != os.getpid() and group == pid  # another process, in a group of its own
    assert priority == min(19, os.getpriority(os.PRIO_PROCESS, 0) + NICE)
    assert timing[0] == b"server-timing" and b"queue;dur=" in timing[1]
    for body, ((status, payload), _) in zip((EXAMPLE, None), answers):
        assert status == 200
        if body is EXAMPLE:
            want_status, want = capacity.compute(json.dumps(EXAMPLE).encode())
            assert want_status == 200
            _same_answer(payload, want)
    bad = json.dumps({**EXAMPLE, "n_directions": 0}).encode()
    (status, payload), _ = asyncio.run(processes.run({}, 1.0, capacity.compute, bad))
    assert (status, payload) == capacity.compute(bad) and status == 422  # the same field-naming error


@pytest.mark.timeout(180)
def test_a_dead_process_fails_its_job_and_the_next_job_gets_a_new_one(processes):
    first = asyncio.run(processes.run({}, 1.0, os.getpid))[0]
    with pytest.raises(BrokenProcessPool):
        asyncio.run(processes.run({}, 1.0, os._exit, 3))
    assert processes.pending == 0  # its place is free again
    second = asyncio.run(processes.run({}, 1.0, os.getpid))[0]
    assert second not in (first, os.getpid())


def _post(port: int, body: bytes) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    try:
        conn.request("POST", "/v1/capacity", body, {"Content-Type": "application/json"})
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read())
    finally:
        conn.close()


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rpartition(")")[2].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError):
            continue
    return out


@pytest.mark.timeout(300)
def test_a_session_answers_its_ticks_while_8_capacity_requests_are_in_flight(tmp_path):
    from benchmarks.stream_bench import stream_setup
    from coopload.client.remote import Client

    spec, ticks = stream_setup(400)
    env = {"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TOKEN": ""}
    args = ("--expensive-queue", "8", "--worker-timeout", "60")
    with local.server(1, env=env, args=args, timeout=90) as running:
        (worker,) = running.workers()
        assert _post(running.port, json.dumps(EXAMPLE).encode())[0] == 200  # the process is up and warm
        # one niced process (besides multiprocessing's resource tracker) under the worker
        assert [_niceness(c) for c in _children(worker)].count(min(19, _niceness(worker) + 19)) == 1
        heavy = json.dumps(capacity_request(1500.0)).encode()
        results: list = [None] * 8

        def one(i):
            results[i] = _post(running.port, heavy)

        loaders = [threading.Thread(target=one, args=(i,)) for i in range(8)]
        with Client(f"http://127.0.0.1:{running.port}") as c, c.session(spec) as s:
            for t in loaders:
                t.start()
            time.sleep(0.5)  # all 8 sent: 1 running, 7 queued, for 8 x 1.5 s
            answered = [s.step(tick) for tick in ticks]
            in_flight = sum(r is None for r in results)
        for t in loaders:
            t.join()
    assert in_flight >= 4  # the ticks were answered while the capacity requests were being served
    assert [r.seq for r in answered] == [t["seq"] for t in ticks]
    assert all(r.status == "optimal" for r in answered[-100:])
    assert [status for status, _ in results] == [200] * 8
    assert all(body["status"] == "timeout" for _, body in results)  # each ran to its time limit, as in process

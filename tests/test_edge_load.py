"""Safe at the edges, on a real ``coopload serve`` (coopload/http/local.py): admission of expensive requests,
connection and body-in-flight caps, settings validated at start. Behaviour only: the figures (round
trips, memory) are ``benchmarks/edge_bench.py``'s."""

from __future__ import annotations

import http.client
import json
import os
import socket
import subprocess
import threading
import time

import pytest

from coopload import settings
from coopload.http import local
from coopload.http.local import _coopload
from benchmarks.api_latency import k2_request
from benchmarks.edge_bench import capacity_request, queue_wait_ms, server_timing

from .test_robot_descriptions import chain_urdf

LIMIT_MS = 2000.0  # each capacity query runs to this time limit
WORKER_TIMEOUT = 5.0  # under the second queued query's wait plus work (3 x LIMIT_MS)
THREADS, QUEUE = 1, 2


def _post(port, path, payload, source=None, timeout=120):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout,
                                      source_address=(source, 0) if source else None)
    t0 = time.monotonic()
    try:
        body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        conn.request("POST", path, body, {"Content-Type": "application/json"})
        resp = conn.getresponse()
        data = resp.read()
        return {"status": resp.status, "json": json.loads(data), "headers": resp.headers,
                "round_trip_ms": (time.monotonic() - t0) * 1e3}
    finally:
        conn.close()


@pytest.fixture()
def data_env(tmp_path):
    return {"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TOKEN": ""}


@pytest.mark.timeout(240)
def test_a_full_expensive_queue_answers_503_with_retry_after_and_no_worker_is_killed(data_env):
    """8 capacity queries at once on one worker (1 thread, queue 2): 3 admitted and answered one after
    another (the last waits twice LIMIT_MS, more than --worker-timeout with its work: the queue is not
    working time), the rest 503 with Retry-After; meanwhile a plain allocation is answered, and every
    other expensive route (an allocation with a long time limit, a robot registration) is refused too."""
    args = ("--worker-timeout", str(WORKER_TIMEOUT), "--expensive-threads", str(THREADS),
            "--expensive-queue", str(QUEUE))
    with local.server(1, env=data_env, args=args, timeout=60) as running:
        before = running.workers()
        body = json.dumps(capacity_request(LIMIT_MS)).encode()
        results, barrier = [None] * 8, threading.Barrier(8)

        def one(i):
            barrier.wait()
            results[i] = _post(running.port, "/v1/capacity", body)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 60
        while not any(r and r["status"] == 503 for r in results):  # the queue is full now
            assert time.monotonic() < deadline
            time.sleep(0.02)
        plain = _post(running.port, "/v1/allocate", k2_request())
        timed = _post(running.port, "/v1/allocate", {**k2_request(), "time_limit_ms": 500})
        robot = _post(running.port, "/v1/robots", {"name": "chain", "format": "urdf", "description": chain_urdf(),
                                                   "end_effector": "tip"})
        for t in threads:
            t.join()

        assert plain["status"] == 200 and plain["json"]["status"] == "optimal"
        assert "server-timing" not in plain["headers"]  # a plain allocation is not queued
        answered = [r for r in results if r["status"] == 200]
        refused = [r for r in results if r["status"] != 200]
        assert len(answered) == THREADS + QUEUE and len(refused) == 8 - THREADS - QUEUE
        for r in [*refused, timed, robot]:
            assert r["status"] == 503, r
            assert int(r["headers"]["retry-after"]) >= 1
            (error,) = r["json"]["detail"]
            assert error["field"] == "(server)" and f"--expensive-queue {QUEUE}" in error["message"]
        for r in answered:
            timing = server_timing(r["headers"])
            wait, work = timing["queue"], timing["work"]
            assert wait >= 0 and work > 0
            assert work + 1e-3 >= r["json"]["time_us"] / 1e3  # the query's own clock runs inside the work (3 decimals)
            assert wait + work <= r["round_trip_ms"]  # the server's interval lies inside the client's (one clock)
        assert running.workers() == before  # not killed
        assert "watchdog:" not in running.log()
        # the queue has drained: the same routes are served again, with their wait reported
        again = _post(running.port, "/v1/allocate", {**k2_request(), "time_limit_ms": 500})
        assert again["status"] == 200 and queue_wait_ms(again["headers"]) is not None
        robot = _post(running.port, "/v1/robots", {"name": "chain", "format": "urdf", "description": chain_urdf(),
                                                   "end_effector": "tip"})
        assert robot["status"] == 201 and queue_wait_ms(robot["headers"]) is not None


def _partial(port: int, length: int, sent: int) -> socket.socket:
    """A connection that sends the head of a ``length``-byte body and ``sent`` bytes of it, then stalls."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(b"POST /v1/allocate HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
              b"Content-Length: %d\r\n\r\n" % length + b" " * sent)
    return s


def _answer(s: socket.socket) -> tuple[int, dict, dict] | None:
    """The response a refused connection got before its close, or None (no answer within 1 s)."""
    s.settimeout(1.0)
    raw = b""
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            raw += chunk
    except socket.timeout:
        if not raw:
            return None
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, json.loads(body)


@pytest.mark.timeout(180)
def test_partial_bodies_are_capped_per_client_and_per_worker_and_a_normal_client_is_served(data_env):
    args = ("--max-connections", "12", "--max-client-connections", "6", "--max-body-in-flight", "2500000",
            "--body-timeout", "30")
    with local.server(1, env=data_env, args=args, timeout=60) as running:
        before = running.workers()
        # 1 MB bodies that stall: two fit the budget, the next ones are refused from their head, unread
        held = [_partial(running.port, 1_000_000, 1 << 16) for _ in range(2)]
        time.sleep(0.3)
        over_budget = [_partial(running.port, 1_000_000, 1 << 16) for _ in range(2)]
        for s in over_budget:
            status, headers, body = _answer(s)
            assert status == 503 and int(headers["retry-after"]) >= 1
            assert "--max-body-in-flight 2500000" in body["detail"][0]["message"]
            s.close()
        # a small body still passes the full budget
        small = _post(running.port, "/v1/allocate", k2_request(), source="127.0.0.2")
        assert small["status"] == 200
        # connections from one address: 2 held and 4 more idle make 6; the 7th is refused
        idle = [socket.create_connection(("127.0.0.1", running.port), source_address=("127.0.0.1", 0))
                for _ in range(4)]
        time.sleep(0.3)
        status, headers, body = _answer(socket.create_connection(("127.0.0.1", running.port)))
        assert status == 429 and "--max-client-connections 6" in body["detail"][0]["message"]
        assert int(headers["retry-after"]) >= 1
        # others fill the worker to 12 connections; the 13th (from anywhere) gets 503
        others = [socket.create_connection(("127.0.0.1", running.port), source_address=("127.0.0.3", 0))
                  for _ in range(6)]
        time.sleep(0.3)
        status, _, body = _answer(socket.create_connection(("127.0.0.1", running.port),
                                                           source_address=("127.0.0.4", 0)))
        assert status == 503 and "--max-connections 12" in body["detail"][0]["message"]
        for s in held + idle + others:
            s.close()
        time.sleep(0.3)  # the counts come back down once the connections are gone
        assert _post(running.port, "/v1/allocate", k2_request())["status"] == 200
        assert running.workers() == before


@pytest.mark.timeout(120)
def test_a_chunked_body_over_the_budget_is_cut_off_and_one_within_it_is_served(data_env):
    with local.server(1, env=data_env, args=("--max-body-in-flight", "200000"), timeout=60) as running:
        before = running.workers()
        with socket.create_connection(("127.0.0.1", running.port), timeout=10) as s:
            s.sendall(b"POST /v1/allocate HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n")
            chunk = b"%x\r\n%s\r\n" % (1 << 16, b" " * (1 << 16))
            try:  # closed once past the budget, long before the 8 MiB are sent
                for _ in range(128):
                    s.sendall(chunk)
                s.sendall(b"0\r\n\r\n")
                got = s.recv(65536)
            except TimeoutError:
                raise AssertionError("neither answered nor closed") from None
            except OSError:  # reset while sending
                got = b""
            assert got == b"", "answered: the whole body was read"
        assert "--max-body-in-flight 200000 bytes: connection closed" in running.log()
        # a 150 kB body fits the budget: read and answered (422: spaces are not a request)
        answered = _post(running.port, "/v1/allocate", b" " * 150_000)
        assert answered["status"] == 422
        assert running.workers() == before


def _serve_error(env: dict, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_coopload() + ["serve", "--port", str(local.free_port()), *args], capture_output=True,
                          text=True, timeout=60, env={**os.environ, **env})


BAD = {settings.SESSION_IDLE_S: "abc", settings.MAX_SESSIONS: "0", settings.SESSION_SPIN_US: "-5",
       settings.NO_KERNEL: "maybe", settings.WORKER_TIMEOUT: "nan", settings.EXPENSIVE_THREADS: "1.5",
       settings.EXPENSIVE_QUEUE: "-1", settings.TEST_SLOW_MS: "soon"}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", sorted(BAD))
def test_a_bad_setting_stops_the_service_with_one_line_naming_it(name, data_env):
    done = _serve_error({**data_env, name: BAD[name]})
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {name}=") and "Traceback" not in done.stderr


@pytest.mark.timeout(60)
def test_a_bad_log_level_is_a_usage_error_not_a_traceback(data_env):
    done = _serve_error(data_env, "--log-level", "bogus")
    assert done.returncode == 2
    assert "--log-level" in done.stderr and "Traceback" not in done.stderr


def test_every_coopload_variable_read_in_the_source_is_a_checked_setting():
    from pathlib import Path
    import re

    root = Path(__file__).resolve().parents[1]
    found = set()
    for package in ("src/coopload", "benchmarks"):
        for path in (root / package).rglob("*.py"):
            found |= set(re.findall(r"\"(COOPLOAD_[A-Z0-9_]+)\"", path.read_text()))
    from coopload.http import settings as service

    declared = set(settings.SETTINGS) | {service.env_name(f) for f in service.fields()} | {service.CONFIG_ENV}
    assert found <= declared, found - declared


def test_the_settings_reader_types_ranges_and_defaults(monkeypatch):
    monkeypatch.delenv(settings.SESSION_IDLE_S, raising=False)
    assert settings.get(settings.SESSION_IDLE_S) == 30.0
    monkeypatch.setenv(settings.SESSION_IDLE_S, "2.5")
    assert settings.get(settings.SESSION_IDLE_S) == 2.5
    monkeypatch.setenv(settings.SESSION_IDLE_S, "")  # empty is unset
    assert settings.get(settings.SESSION_IDLE_S) == 30.0
    monkeypatch.setenv(settings.MAX_SESSIONS, "7")
    assert settings.get(settings.MAX_SESSIONS) == 7
    monkeypatch.setenv(settings.NO_KERNEL, "yes")
    assert settings.get(settings.NO_KERNEL) is True
    for name, value in BAD.items():
        monkeypatch.setenv(name, value)
        with pytest.raises(settings.SettingError, match=f"^{name}="):
            settings.get(name)


@pytest.mark.timeout(180)
def test_a_worker_is_not_killed_while_it_starts_slower_than_the_worker_timeout(data_env):
    """--worker-timeout 1 s: shorter than a worker's start-up (spawn, imports, the app) on a loaded machine, which the
    supervisor does not judge by the ping deadline; once serving, the same worker answers on."""
    with local.server(1, env=data_env, args=("--worker-timeout", "1", "--log-level", "info"), timeout=150) as running:
        (worker,) = running.workers()
        assert _post(running.port, "/v1/allocate", k2_request())["status"] == 200
        assert running.workers() == {worker}
        assert "died" not in running.log()  # uvicorn logs each replaced worker at info

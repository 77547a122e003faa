"""Running it as a service (issue 23): /metrics, /livez, /readyz, JSON logs with request ids, and the
drain on SIGTERM (sessions closed 1001), against a real ``coopload serve``."""

from __future__ import annotations

import http.client
import json
import os
import signal
import threading
import time
from pathlib import Path

import orjson
import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from coopload.http import local, readiness
from coopload.http.app import create_app
from tests.test_session import session_spec, static_ticks

ROOT = Path(__file__).resolve().parents[1]
BODY = (ROOT / "examples" / "paper.json").read_bytes()
JSON = {"Content-Type": "application/json"}


def _get(port: int, path: str, method: str = "GET", body: bytes | None = None, headers=None):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request(method, path, body=body, headers=headers or {})
    r = conn.getresponse()
    out = r.status, dict(r.getheaders()), r.read()
    conn.close()
    return out


def _samples(text: str) -> dict:
    """name -> [(labels, value)] of a scrape, read by prometheus-client's own parser."""
    out: dict = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out.setdefault(s.name, []).append((s.labels, s.value))
    return out


def _value(samples: dict, name: str, **labels) -> float:
    return sum(v for lab, v in samples.get(name, []) if all(lab.get(k) == w for k, w in labels.items()))


def _ws_url(port: int) -> str:
    return f"ws://127.0.0.1:{port}/v1/sessions"


def _open_session(port: int):
    from websockets.sync.client import connect

    ws = connect(_ws_url(port), compression=None, proxy=None, open_timeout=30).__enter__()  # closed by the test
    ws.send(orjson.dumps({"type": "open", **session_spec()}).decode())
    opened = orjson.loads(ws.recv(30))
    assert opened["type"] == "opened", opened
    return ws


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    env = {"COOPLOAD_DATA_DIR": str(tmp_path_factory.mktemp("data")), "COOPLOAD_LOG_FORMAT": "json"}
    with local.server(2, env=env, cwd=ROOT, timeout=120) as running:
        _wait_ready(running.port)
        yield running


def _wait_ready(port: int, timeout: float = 120) -> None:
    """Until /readyz says 200 (every worker serving, as the supervisor has seen)."""
    deadline = time.monotonic() + timeout
    while _get(port, "/readyz")[0] != 200 and time.monotonic() < deadline:
        time.sleep(0.1)


@pytest.mark.timeout(300)
def test_one_scrape_counts_the_requests_of_every_worker(service):
    status, _, _ = _get(service.port, "/readyz")
    assert status == 200
    before = _samples(_get(service.port, "/metrics")[2].decode())
    n = 40
    for _ in range(n):  # new connections: the kernel spreads them over both workers
        assert _get(service.port, "/v1/allocate", "POST", BODY, JSON)[0] == 200
    status, headers, text = _get(service.port, "/metrics")
    assert status == 200 and headers["content-type"].startswith("text/plain")
    after = _samples(text.decode())
    name = "coopload_http_request_duration_seconds_count"
    assert _value(after, name, route="/v1/allocate", status="200") - \
        _value(before, name, route="/v1/allocate", status="200") == n
    allocations = "coopload_allocations_total"
    assert _value(after, allocations, endpoint="allocate", method="qp", status="optimal") - \
        _value(before, allocations, endpoint="allocate", method="qp", status="optimal") == n
    assert _value(after, "coopload_solve_seconds_count", method="qp") >= n
    assert _value(after, "coopload_registry_up") == 1 and _value(after, "coopload_registry_robots") == 0
    assert "coopload_worker_restarts_total" in after


@pytest.mark.timeout(300)
def test_sessions_are_counted_and_logged_open_and_closed(service):
    ws = _open_session(service.port)
    try:
        for tick in static_ticks(5, 0.005):
            ws.send(orjson.dumps({"type": "tick", **tick}).decode())
            assert orjson.loads(ws.recv(30))["type"] == "result"
        samples = _samples(_get(service.port, "/metrics")[2].decode())
        assert _value(samples, "coopload_sessions_open") == 1
        assert _value(samples, "coopload_session_ticks_total") >= 5
    finally:
        ws.close()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        closed = [r for r in _records(service) if r.get("event") == "session closed"]
        if closed:
            break
        time.sleep(0.1)
    assert closed and closed[-1]["close_code"] == 1000 and closed[-1]["ticks"] == 5
    assert any(r.get("event") == "session opened" for r in _records(service))
    samples = _samples(_get(service.port, "/metrics")[2].decode())
    assert _value(samples, "coopload_sessions_open") == 0
    assert _value(samples, "coopload_sessions_closed_total", code="1000") >= 1


def _records(running) -> list[dict]:
    """The server's stderr, every line one JSON object (a line that is not fails the test)."""
    return [json.loads(line) for line in running.log().splitlines() if line.strip()]


@pytest.mark.timeout(300)
def test_json_logs_carry_the_request_id(service):
    status, headers, _ = _get(service.port, "/v1/allocate", "POST", BODY, {**JSON, "X-Request-ID": "lab-42.a:b"})
    assert status == 200 and headers["x-request-id"] == "lab-42.a:b"
    bad = "x" * 200  # too long: replaced by one the server makes
    _, headers, _ = _get(service.port, "/livez", headers={"X-Request-ID": bad})
    made = headers["x-request-id"]
    assert made != bad and 0 < len(made) <= 128
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        records = _records(service)
        mine = [r for r in records if r.get("request_id") == "lab-42.a:b"]
        if mine and any(r.get("request_id") == made for r in records):
            break
        time.sleep(0.1)
    (line,) = mine
    assert {"timestamp", "level", "event", "request_id", "route", "status", "latency_ms"} <= set(line)
    assert (line["level"], line["event"], line["route"], line["status"]) == ("info", "request", "/v1/allocate", 200)
    assert line["latency_ms"] > 0 and line["timestamp"].endswith("Z")


@pytest.mark.timeout(300)
def test_a_worker_that_dies_is_counted_and_readiness_waits_for_its_replacement(service):
    before = _value(_samples(_get(service.port, "/metrics")[2].decode()), "coopload_worker_restarts_total")
    victim = min(service.workers())
    os.kill(victim, signal.SIGKILL)
    seen, deadline = set(), time.monotonic() + 180
    while time.monotonic() < deadline:
        status, _, body = _get(service.port, "/readyz")
        seen.add((status, json.loads(body).get("reason")))
        if status == 200 and victim not in service.workers() and len(service.workers()) == 2:
            break
        time.sleep(0.05)
    assert status == 200, seen
    after = _value(_samples(_get(service.port, "/metrics")[2].decode()), "coopload_worker_restarts_total")
    assert after - before == 1
    # while the replacement started, a probe that reached the other worker was told why (when it came then)
    assert seen <= {(200, None), (503, "1 of 2 workers serving")}, seen


@pytest.mark.timeout(300)
@pytest.mark.parametrize("transport", ["callback", "asgi"])
def test_sigterm_drains_requests_and_closes_sessions_with_1001(tmp_path, transport):
    env = {"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TEST_SLOW_MS": "1500"}
    args = ("--graceful-timeout", "20", "--session-transport", transport)
    with local.server(1, env=env, cwd=ROOT, timeout=120, args=args) as running:
        sessions = [_open_session(running.port) for _ in range(3)]
        slow: dict = {}

        def in_flight():
            slow["answer"] = _get(running.port, "/_test/slow")

        thread = threading.Thread(target=in_flight)
        thread.start()
        time.sleep(0.5)  # the slow request is being served
        t0 = time.monotonic()
        os.kill(running.proc.pid, signal.SIGTERM)  # the supervisor, as systemd stops a service
        codes = []
        for ws in sessions:
            with pytest.raises(Exception):
                while True:  # the close frame ends the iteration with ConnectionClosed
                    ws.recv(30)
            codes.append((ws.close_code, ws.close_reason))
        closed_after = time.monotonic() - t0
        thread.join(30)
        assert slow["answer"][0] == 200  # in flight at the signal: finished, not cut
        assert codes == [(1001, "the server is shutting down: reconnect")] * 3, codes
        assert running.proc.wait(30) == 0
        with pytest.raises(OSError):
            _get(running.port, "/livez")
        print(f"drain ({transport}): 3 sessions closed 1001 within {closed_after:.2f} s of SIGTERM; the request "
              "in flight answered 200")


def test_readyz_names_an_unreachable_registry(monkeypatch):
    def down():
        raise ConnectionRefusedError("nope")

    monkeypatch.setattr(readiness, "_count", down)
    monkeypatch.setattr(readiness.state, "checked", -float("inf"))
    with TestClient(create_app(token=None)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        assert r.json()["reason"] == ("the robot registry is unreachable (ConnectionRefusedError): registering and "
                                      "removing robots answer 503; registered robots are served from the catalog")
        assert c.get("/livez").status_code == 200 and c.get("/healthz").status_code == 200
        up = _samples(c.get("/metrics").text)
        assert _value(up, "coopload_registry_up") == 0
    monkeypatch.setattr(readiness.state, "checked", -float("inf"))


def test_readyz_waits_for_every_worker(monkeypatch, tmp_path):
    monkeypatch.setenv("PROMETHEUS_MULTIPROC_DIR", str(tmp_path))
    monkeypatch.setattr(readiness, "_count", lambda: 0)
    monkeypatch.setattr(readiness.state, "checked", -float("inf"))
    readiness.write_workers(str(tmp_path), 3, 2)
    with TestClient(create_app(token=None)) as c:
        r = c.get("/readyz")
        assert (r.status_code, r.json()["reasons"]) == (503, ["2 of 3 workers serving"])
        readiness.write_workers(str(tmp_path), 3, 3)
        assert c.get("/readyz").status_code == 200
    monkeypatch.setattr(readiness.state, "checked", -float("inf"))


def test_text_and_json_lines_carry_a_timestamp_level_and_fields():
    import logging

    from coopload.http import logs

    record = logging.LogRecord("coopload.request", logging.INFO, __file__, 1, "request", (), None)
    record.route, record.status = "/v1/allocate", 200
    token = logs.request_id.set("r-1")
    try:
        doc = json.loads(logs.JsonFormatter().format(record))
        text = logs.TextFormatter().format(record)
    finally:
        logs.request_id.reset(token)
    assert (doc["level"], doc["event"], doc["route"], doc["status"], doc["request_id"]) == \
        ("info", "request", "/v1/allocate", 200, "r-1")
    assert text.startswith(doc["timestamp"] + " INFO ") and "route=/v1/allocate status=200" in text


@pytest.mark.timeout(300)
def test_a_sighup_roll_closes_the_old_workers_sessions_with_1001(tmp_path):
    with local.server(1, env={"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_LOG_FORMAT": "json",
                              "COOPLOAD_NOT_A_SETTING": "1"}, cwd=ROOT, timeout=120) as running:
        _wait_ready(running.port)
        ws = _open_session(running.port)
        old = running.workers()
        os.kill(running.proc.pid, signal.SIGHUP)  # the new worker serves first, then the old one drains
        with pytest.raises(Exception):
            while True:
                ws.recv(120)
        assert (ws.close_code, ws.close_reason) == (1001, "the server is shutting down: reconnect")
        ready = _get(running.port, "/readyz")
        assert ready[0] == 200, ready  # the new worker serves
        deadline = time.monotonic() + 30
        while old & running.workers() and time.monotonic() < deadline:  # the old one exits once drained
            time.sleep(0.1)
        assert not old & running.workers()
        records = _records(running)  # every stderr line an object, the start's warning too
        assert any(r["event"].startswith("COOPLOAD_NOT_A_SETTING is not a setting") and r["level"] == "warning"
                   for r in records)
        assert any(r.get("event") == "session closed" and r.get("close_code") == 1001 for r in records)


def test_a_request_that_raises_is_counted_as_a_500_of_its_route():
    app = create_app(token=None)

    async def broken():
        raise RuntimeError("boom")

    app.add_api_route("/_test/broken", broken)
    with TestClient(app, raise_server_exceptions=False) as c:
        before = _value(_samples(c.get("/metrics").text), "coopload_http_request_duration_seconds_count",
                        route="/_test/broken", status="500")
        assert c.get("/_test/broken").status_code == 500
        after = _value(_samples(c.get("/metrics").text), "coopload_http_request_duration_seconds_count",
                       route="/_test/broken", status="500")
    assert after - before == 1

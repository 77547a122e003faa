"""End to end: the real server, started with `coopload serve` on a free loopback port,
over real HTTP, stopped by its PID."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from coopload.http.local import worker_pids
from benchmarks.api_latency import free_port, k2_request

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "e2e-token-123"


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from coopload.cli.main import main; main()"]


@pytest.fixture(scope="module")
def server():
    port = free_port()
    proc = subprocess.Popen(_coopload() + ["serve", "--port", str(port)], cwd=ROOT,
                            env={**os.environ, "COOPLOAD_TOKEN": TOKEN},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, f"server exited: {proc.stderr.read()}"
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                break
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, "no /healthz within 60 s"
        time.sleep(0.1)
    yield base, proc
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=15)


@pytest.mark.timeout(120)
def test_real_server_over_http(server):
    base, proc = server
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=base, timeout=10) as c:  # one keep-alive connection
        health = c.get("/healthz").json()
        assert health["status"] == "ok" and health["auth"] is True
        assert c.get("/v1/solvers").status_code == 401  # token enforced for real
        assert c.get("/v1/solvers", headers={"Authorization": "Bearer nope"}).status_code == 401

        paper = json.loads((ROOT / "examples" / "paper.json").read_text())
        r = c.post("/v1/allocate", json=paper, headers=auth)
        assert r.status_code == 200 and r.headers["content-type"] == "application/json"
        assert r.json()["status"] == "optimal" and r.json()["alpha"] == pytest.approx(1.0)
        assert "server" not in r.headers  # no server banner

        body = c.post("/v1/allocate", json=k2_request(), headers=auth).json()
        assert body["status"] == "optimal" and 0 < body["alpha"] < 1
        cmp = c.post("/v1/compare", json=k2_request(), headers=auth).json()
        assert cmp["differences"]["alpha"]["qp"] == pytest.approx(body["alpha"])
        assert [s["name"] for s in c.get("/v1/robots", headers=auth).json()["robots"]][0] == "iiwa14"

        json_body = {**auth, "content-type": "application/json"}
        bad = c.post("/v1/allocate", content=b'{"arms": [{"grasp": [NaN, 0, 0]}]}', headers=json_body)
        assert bad.status_code == 422
        assert bad.json() == {"detail": [{"field": "arms.0.grasp.0", "message": "Input should be a finite number"}]}
        big = c.post("/v1/allocate", content=b" " * (2 << 20), headers=json_body)
        assert big.status_code == 413
        assert c.get("/openapi.json").json()["paths"]["/v1/allocate"]
        assert c.get("/docs").status_code == 200
        assert c.get("/_test/slow").status_code == 404  # the test-only route needs COOPLOAD_TEST_SLOW_MS

    os.kill(proc.pid, signal.SIGTERM)  # stop it by its PID
    # uvicorn shuts down gracefully, then re-raises the captured signal: exit by SIGTERM
    assert proc.wait(timeout=15) in (0, -signal.SIGTERM)
    out = proc.stdout.read()
    assert f"{base}/docs" in out
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{base}/healthz", timeout=1)


# -- nothing stalls the service: head cap, read deadlines, worker watchdog ----------------

HEADER_TIMEOUT, BODY_TIMEOUT, KEEP_ALIVE, WORKER_TIMEOUT = 1.0, 4.0, 1.0, 1.5


_workers = worker_pids


def _wait_served(base: str, proc, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, "server exited"
        try:
            if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"no /healthz within {timeout} s"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def bounded(tmp_path_factory):
    """One worker with short deadlines and the test-only slow route mounted."""
    port = free_port()
    log = tmp_path_factory.mktemp("serve") / "stderr.txt"
    with open(log, "wb") as err:
        proc = subprocess.Popen(_coopload() + [
            "serve", "--port", str(port), "--worker-timeout", str(WORKER_TIMEOUT), "--header-timeout",
            str(HEADER_TIMEOUT), "--body-timeout", str(BODY_TIMEOUT), "--keep-alive-timeout", str(KEEP_ALIVE)],
            cwd=ROOT, env={**os.environ, "COOPLOAD_TEST_SLOW_MS": "60000", "COOPLOAD_TOKEN": ""},
            stdout=subprocess.DEVNULL, stderr=err)
    base = f"http://127.0.0.1:{port}"
    try:
        _wait_served(base, proc)
        yield base, port, proc, log
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


def _connect(port: int, timeout: float = 10) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=timeout)


def _read_all(s: socket.socket) -> bytes:
    """Everything until the server closes the connection."""
    chunks = []
    while True:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks)


def _read_response(s: socket.socket) -> bytes:
    """One response with a Content-Length, leaving the connection open."""
    def more() -> bytes:
        chunk = s.recv(65536)
        assert chunk, "the server closed the connection"
        return chunk

    raw = b""
    while b"\r\n\r\n" not in raw:
        raw += more()
    head, _, body = raw.partition(b"\r\n\r\n")
    length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                      if line.lower().startswith(b"content-length:")))
    while len(body) < length:
        body += more()
    return head + b"\r\n\r\n" + body


def _error_of(raw: bytes) -> tuple[int, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


@pytest.mark.timeout(120)
def test_request_head_over_16_kib_is_refused_and_the_worker_lives_on(bounded):
    base, port, proc, log = bounded
    _wait_served(base, proc)
    workers = _workers(proc.pid)
    assert len(workers) == 1
    line = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    checked = 0
    for size, expected in ((15 << 10, 200), (17 << 10, 431), (40 << 10, 431)):  # one header near the cap
        with _connect(port) as s:
            s.sendall(line + b"X-Pad: " + b"a" * (size - len(line) - 11) + b"\r\n\r\n")
            if expected == 200:
                assert _read_response(s).startswith(b"HTTP/1.1 200")
            else:
                status, body = _error_of(_read_all(s))  # answered, then closed
                assert status == 431
                assert body["detail"][0]["field"] == "(headers)" and "16384-byte" in body["detail"][0]["message"]
        checked += 1
    with _connect(port) as s:  # many small headers add up too
        s.sendall(line + b"".join(b"X-H%d: %s\r\n" % (i, b"v" * 100) for i in range(200)) + b"\r\n")
        assert _error_of(_read_all(s))[0] == 431
        checked += 1
    # 64 MiB of one header: refused after the first reads, not buffered and parsed
    with _connect(port) as s:
        t0 = time.monotonic()
        s.sendall(line + b"X-Big: ")
        chunk, sent = b"a" * (1 << 20), 0
        try:
            while sent < 64 << 20:
                s.sendall(chunk)
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        assert sent < 64 << 20, "the server read all 64 MiB"
        assert time.monotonic() - t0 < 60  # a hang guard only: the byte count above is the check
        checked += 1
    assert checked == 5
    assert httpx.get(f"{base}/healthz", timeout=5).status_code == 200
    assert _workers(proc.pid) == workers  # the same worker: refused, not crashed


@pytest.mark.timeout(120)
def test_slow_or_idle_connections_are_closed_after_their_timeouts(bounded):
    base, port, proc, log = bounded
    _wait_served(base, proc)
    workers = _workers(proc.pid)
    cases = [
        # (what the client sends, then stalls; the deadline; what the server answers before closing)
        (b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow", HEADER_TIMEOUT, 408),  # slowloris
        (b"", HEADER_TIMEOUT, None),  # a connection that never sends anything
        (b"POST /v1/allocate HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
         b"Content-Length: 1000\r\n\r\n{\"arms\": ", BODY_TIMEOUT, None),  # a body that stops
    ]
    checked = 0
    for sent, deadline, status in cases:
        with _connect(port, timeout=deadline + 10) as s:
            t0 = time.monotonic()
            s.sendall(sent)
            raw = _read_all(s)
            elapsed = time.monotonic() - t0
        # closed no sooner than its timeout; no later than the socket's timeout (deadline + 10 s, a hang
        # guard: the server's timer firing late on a loaded machine is the machine's, not the product's)
        assert deadline * 0.9 <= elapsed, (sent[:20], elapsed)
        if status is None:
            assert raw == b""
        else:
            code, body = _error_of(raw)
            assert code == status and "not complete within" in body["detail"][0]["message"]
        checked += 1
    # an idle keep-alive connection, after one answered request
    with _connect(port, timeout=KEEP_ALIVE + 10) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
        assert _read_response(s).startswith(b"HTTP/1.1 200")
        t0 = time.monotonic()
        assert _read_all(s) == b""
        assert KEEP_ALIVE * 0.9 <= time.monotonic() - t0  # the socket's timeout is the hang guard
        checked += 1
    assert checked == 4
    assert _workers(proc.pid) == workers


@pytest.mark.timeout(120)
def test_a_slow_client_does_not_trip_the_watchdog(bounded):
    """Waiting on the client is not the worker's time: a body that takes longer than
    --worker-timeout to arrive (within --body-timeout) is answered by the same worker."""
    base, port, proc, log = bounded
    _wait_served(base, proc)
    workers = _workers(proc.pid)
    body = json.dumps(k2_request()).encode()
    with _connect(port, timeout=30) as s:
        s.sendall(b"POST /v1/allocate HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Content-Length: %d\r\n\r\n" % len(body))
        pieces = [body[i:i + len(body) // 5 + 1] for i in range(0, len(body), len(body) // 5 + 1)]
        t0 = time.monotonic()
        for piece in pieces:
            s.sendall(piece)
            time.sleep((WORKER_TIMEOUT + 1) / len(pieces))
        assert time.monotonic() - t0 > WORKER_TIMEOUT
        head, _, rest = _read_response(s).partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 200") and json.loads(rest)["status"] == "optimal"
    assert _workers(proc.pid) == workers


@pytest.mark.timeout(180)
def test_watchdog_replaces_a_worker_stuck_in_a_request(bounded):
    """GET /_test/slow computes in Python for 60 s: the supervisor's ping is answered by another
    thread all along, so only the worker's watchdog can end it."""
    base, port, proc, log = bounded
    _wait_served(base, proc)
    before = _workers(proc.pid)
    t0 = time.monotonic()
    with pytest.raises(httpx.TransportError):  # the worker dies under the request
        httpx.get(f"{base}/_test/slow", timeout=60)
    elapsed = time.monotonic() - t0
    assert WORKER_TIMEOUT <= elapsed < 45  # well before the 60 s the request would take unwatched
    _wait_served(base, proc)  # a new worker answers
    after = _workers(proc.pid)
    assert len(after) == 1 and after != before
    paper = json.loads((ROOT / "examples" / "paper.json").read_text())
    assert httpx.post(f"{base}/v1/allocate", json=paper, timeout=10).json()["status"] == "optimal"
    text = log.read_text(errors="replace")
    assert "watchdog: GET /_test/slow has been working for" in text
    assert f"killing worker process {before.pop()}" in text



@pytest.mark.timeout(180)
def test_stall_benchmark_runs_and_writes_its_section(tmp_path):
    """The machinery of `benchmarks/api_latency.py --stall` on one small row (figures not judged)."""
    from benchmarks import api_latency

    res = api_latency.measure_stall(["daqp"], ["binding"], seconds=0.5, alone=2)
    assert len(res["rows"]) == 1
    row = res["rows"][0]
    assert row["solver"] == "daqp" and row["time_limit_ms"] == 1.0
    assert set(row["status"]) <= {"optimal", "infeasible", "timeout", "solver_failed"}
    assert row["alone"]["requests"] == 2 and row["alone"]["errors"] == 0
    assert row["second_client"]["requests"] > 0 and row["second_client"]["errors"] == 0
    assert row["loop"]["requests"] > 0 and row["loop"]["errors"] == 0
    (tmp_path / "api.md").write_text("# HTTP service\n\nkept\n")
    (tmp_path / "api.json").write_text(json.dumps({"runs": ["kept"]}))
    for _ in range(2):  # the second write replaces the section
        api_latency.write_stall(res, tmp_path)
    md = (tmp_path / "api.md").read_text()
    assert "kept" in md and md.count("## One client cannot stall another") == 1
    data = json.loads((tmp_path / "api.json").read_text())
    assert data["runs"] == ["kept"] and data["stall"]["rows"][0]["solver"] == "daqp"

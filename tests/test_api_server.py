"""End to end: the real server, started with `coopload serve` on a free loopback port,
over real HTTP, stopped by its PID."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from benchmarks.api_latency import free_port, k2_request

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "e2e-token-123"


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from coopload.cli import main; main()"]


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
        assert [s["name"] for s in c.get("/v1/robots", headers=auth).json()["robots"]] == ["iiwa14"]

        bad = c.post("/v1/allocate", content=b'{"arms": [{"grasp": [NaN, 0, 0]}]}', headers=auth)
        assert bad.status_code == 422
        assert bad.json() == {"detail": [{"field": "arms.0.grasp.0", "message": "Input should be a finite number"}]}
        big = c.post("/v1/allocate", content=b" " * (2 << 20), headers=auth)
        assert big.status_code == 413
        assert c.get("/openapi.json").json()["paths"]["/v1/allocate"]
        assert c.get("/docs").status_code == 200

    os.kill(proc.pid, signal.SIGTERM)  # stop it by its PID
    # uvicorn shuts down gracefully, then re-raises the captured signal: exit by SIGTERM
    assert proc.wait(timeout=15) in (0, -signal.SIGTERM)
    out = proc.stdout.read()
    assert f"{base}/docs" in out
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{base}/healthz", timeout=1)

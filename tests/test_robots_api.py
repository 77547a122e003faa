"""/v1/robots over HTTP and `coopload robots` (issue 10, item 1): register, list, show, remove, 409,
403, 404, the token on writes, the CLI's errors; and the real server: register -> restart ->
allocate with the registered robot, and two workers sharing the store."""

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
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from coopload.robots import store as registry
from coopload.http.app import create_app
from benchmarks.api_latency import free_port

from .test_robot_descriptions import MJCF_ARM, chain_urdf

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "robots-token-1"


def _body(name="chain", **over):
    return {"name": name, "format": "urdf", "description": chain_urdf(), "end_effector": "tip", **over}


def _request(robot: str, n: int = 2) -> dict:
    q = [0.3, -0.4, 0.2, 0.5, -0.1, 0.2, 0.1][:n]
    return {"object_position": [0.0, 0.0, 0.6], "desired_wrench": {"force": [0, 0, 5.0], "torque": [0, 0, 0]},
            "arms": [{"robot": robot, "q": q, "base": {"position": [-0.3, 0, 0]}},
                     {"robot": robot, "q": q, "base": {"position": [0.3, 0, 0], "orientation": [0, 0, 0, 1]}}]}


@pytest.fixture()
def client(tmp_path):
    registry.configure(tmp_path)
    with TestClient(create_app(token=None)) as c:
        yield c
    registry.configure()  # back to the session's store


def test_register_list_show_allocate_remove(client):
    r = client.post("/v1/robots", json=_body(torque_limit=[30.0, 20.0]))
    assert r.status_code == 201, r.text
    entry = r.json()
    assert entry["name"] == "chain" and entry["source"] == "user" and entry["n_joints"] == 2
    assert [j["name"] for j in entry["joints"]] == ["j1", "j2"]
    assert [j["torque_limit"] for j in entry["joints"]] == [30, 20]
    assert entry["joints"][0]["position_limit"] == [-2, 2] and entry["mass_kg"] == pytest.approx(2.0)
    assert entry["end_effector"] == "tip" and "flange" in entry["frames"]

    listed = client.get("/v1/robots").json()["robots"]
    assert [e["source"] for e in listed].count("user") == 1 and listed[0]["name"] == "iiwa14"
    assert [e["name"] for e in client.get("/v1/robots", params={"source": "user"}).json()["robots"]] == ["chain"]
    assert "chain" not in [e["name"] for e in client.get("/v1/robots?source=bundled").json()["robots"]]
    assert client.get("/v1/robots?source=other").status_code == 422
    assert client.get("/v1/robots/chain").json() == entry
    assert client.get("/v1/robots/panda").json()["source"] == "bundled"
    assert client.get("/v1/robots/nope").status_code == 404

    res = client.post("/v1/allocate", json=_request("chain"))
    assert res.status_code == 200 and res.json()["status"] in ("optimal", "infeasible")
    assert len(res.json()["arms"][0]["torque"]) == 2
    bad = client.post("/v1/allocate", json=_request("chain", 3))
    assert bad.status_code == 422
    assert bad.json()["detail"][0] == {"field": "arms.0.q",
                                       "message": "chain has 2 joints; 'q' needs 2 entries (got 3)"}

    assert client.delete("/v1/robots/chain").status_code == 204
    assert client.delete("/v1/robots/chain").status_code == 404
    gone = client.post("/v1/allocate", json=_request("chain"))
    assert gone.status_code == 422 and gone.json()["detail"][0]["field"] == "arms.0.robot"
    assert "unknown robot 'chain'; available: iiwa14, panda" in gone.json()["detail"][0]["message"]


def test_taken_names_and_bundled_robots(client):
    assert client.post("/v1/robots", json=_body()).status_code == 201
    dup = client.post("/v1/robots", json=_body())
    assert dup.status_code == 409 and dup.json()["detail"][0]["field"] == "name"
    bundled_name = client.post("/v1/robots", json=_body("panda"))
    assert bundled_name.status_code == 409 and "bundled" in bundled_name.json()["detail"][0]["message"]
    assert client.delete("/v1/robots/iiwa14").status_code == 403
    assert client.get("/v1/robots/iiwa14").status_code == 200


def test_an_mjcf_robot(client):
    r = client.post("/v1/robots", json=_body("marm", format="mjcf", description=MJCF_ARM))
    assert r.status_code == 201, r.text
    assert [j["torque_limit"] for j in r.json()["joints"]] == [30, 20]
    assert client.post("/v1/allocate", json=_request("marm")).status_code == 200


def test_writes_need_the_token(tmp_path):
    registry.configure(tmp_path)
    with TestClient(create_app(token=TOKEN)) as c:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert c.post("/v1/robots", json=_body()).status_code == 401
        assert c.post("/v1/robots", json=_body(), headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.post("/v1/robots", json=_body(), headers=auth).status_code == 201
        assert c.delete("/v1/robots/chain").status_code == 401
        assert c.get("/v1/robots").status_code == 401
        assert c.delete("/v1/robots/chain", headers=auth).status_code == 204
    registry.configure()


def test_the_cli(tmp_path):
    from coopload.cli.main import app

    runner = CliRunner()
    urdf = tmp_path / "chain.urdf"
    urdf.write_text(chain_urdf(3, effort=False))
    dd = ["--data-dir", str(tmp_path / "data")]
    add = ["robots", "add", str(urdf), "--name", "c3", "--end-effector", "tip", *dd]
    r = runner.invoke(app, add)
    assert r.exit_code == 2 and "error: torque_limit: <joint name='j1'> has no effort limit" in r.stderr
    r = runner.invoke(app, add + ["--torque-limit", "10,10,5", "--lock", "j3=0.5"])
    assert r.exit_code == 2 and r.stderr.startswith("error: torque_limit: 3 entries; the model has 2")
    r = runner.invoke(app, add + ["--torque-limit", "10,5", "--lock", "j3=0.5"])
    assert r.exit_code == 0, r.stderr
    entry = json.loads(r.stdout)
    assert entry["n_joints"] == 2 and entry["locked_joints"] == {"j3": 0.5}
    r = runner.invoke(app, add + ["--torque-limit", "10,5", "--lock", "j3=0.5"])
    assert r.exit_code == 2 and r.stderr.strip() == "error: name: 'c3' is already registered"
    r = runner.invoke(app, ["robots", "add", str(urdf), "--name", "x", "--end-effector", "tip", "--lock", "zz=1",
                            "--torque-limit", "1,1,1", *dd])
    assert r.exit_code == 2 and r.stderr.startswith("error: locked_joints.zz: ")
    r = runner.invoke(app, ["robots", "add", str(tmp_path / "none.urdf"), "--name", "x", "--end-effector", "t", *dd])
    assert r.exit_code == 2 and r.stderr.startswith("error: ")
    listed = runner.invoke(app, ["robots", "list", *dd]).stdout.splitlines()
    assert listed[0].startswith("iiwa14") and listed[-1].split()[:3] == ["c3", "user", "2"]
    assert json.loads(runner.invoke(app, ["robots", "show", "c3", *dd]).stdout)["name"] == "c3"
    r = runner.invoke(app, ["robots", "show", "zz", *dd])
    assert r.exit_code == 2 and r.stderr.startswith("error: name: unknown robot 'zz'")
    r = runner.invoke(app, ["robots", "remove", "panda", *dd])
    assert r.exit_code == 2 and r.stderr.startswith("error: name: 'panda' is a bundled robot")
    assert runner.invoke(app, ["robots", "remove", "c3", *dd]).exit_code == 0
    assert runner.invoke(app, ["robots", "remove", "c3", *dd]).exit_code == 2


def test_the_cli_reads_only_utf8_text_under_the_cap(tmp_path):
    """A non-UTF-8 file, a file over the cap (read no further than the cap) and a device (not a
    regular file: refused before any read) are refused as ``error: description: ...`` with exit 2;
    a UTF-8 BOM is allowed."""
    from coopload.robots.description import MAX_DESCRIPTION_BYTES
    from coopload.cli.main import app

    runner = CliRunner()
    latin = tmp_path / "latin.urdf"
    latin.write_bytes(chain_urdf().replace('name="chain"', 'name="caf\xe9"').encode("latin-1"))
    huge = tmp_path / "huge.urdf"
    with open(huge, "wb") as f:  # sparse: 1 GB that is never read
        f.truncate(1 << 30)
    bom = tmp_path / "bom.urdf"
    bom.write_bytes(b"\xef\xbb\xbf" + chain_urdf().encode())
    dd = ["--data-dir", str(tmp_path / "data")]
    cases = [(latin, "error: description: ", "not UTF-8 text (byte 0xe9"),
             (huge, "error: description: ", f"over {MAX_DESCRIPTION_BYTES} bytes"),
             (Path("/dev/zero"), "error: description: ", "not a regular file")]
    checked = 0
    for path, start, word in cases:
        t0 = time.process_time()  # CPU time: reading stops at the size limit (wall time would judge the load)
        r = runner.invoke(app, ["robots", "add", str(path), "--name", "x", "--end-effector", "tip", *dd])
        assert r.exit_code == 2 and r.stderr.startswith(start) and word in r.stderr, (path, r.stderr)
        assert time.process_time() - t0 < 1.0
        checked += 1
    assert checked == len(cases) == 3
    r = runner.invoke(app, ["robots", "add", str(bom), "--name", "bom", "--end-effector", "tip", *dd])
    assert r.exit_code == 0, r.stderr


def test_a_huge_field_path_is_cut_short(client):
    r = client.post("/v1/robots", json=_body(locked_joints={"J" * 100000: 0.0}))
    assert r.status_code == 422 and len(r.content) < 2000
    assert r.json()["detail"][0]["field"].startswith("locked_joints.JJJ")


# -- the real server ----------------------------------------------------------------------------


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from coopload.cli.main import main; main()"]


def _serve(data_dir: Path, workers: int = 1):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in (registry.DATA_DIR_ENV, registry.DATABASE_URL_ENV)}
    env["COOPLOAD_TOKEN"] = TOKEN
    proc = subprocess.Popen(_coopload() + ["serve", "--port", str(port), "--workers", str(workers),
                                           "--data-dir", str(data_dir)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, f"server exited: {proc.stderr.read()}"
        try:
            if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                return base, proc
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, "no /healthz within 60 s"
        time.sleep(0.1)


def _stop(proc) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=15)


AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.mark.timeout(120)
def test_register_restart_allocate(tmp_path):
    base, proc = _serve(tmp_path)
    try:
        r = httpx.post(f"{base}/v1/robots", json=_body("kept"), headers=AUTH, timeout=10)
        assert r.status_code == 201, r.text
    finally:
        _stop(proc)
    assert (tmp_path / "robots.db").exists()
    base, proc = _serve(tmp_path)
    try:
        r = httpx.post(f"{base}/v1/allocate", json=_request("kept"), headers=AUTH, timeout=10)
        assert r.status_code == 200 and len(r.json()["arms"][1]["torque"]) == 2
        assert httpx.get(f"{base}/v1/robots/kept", headers=AUTH, timeout=10).json()["source"] == "user"
    finally:
        _stop(proc)


#: CPU ticks (10 ms) a worker gains by serving allocations; an idle one gains ~0 (the watchdog's pings).
BUSY_TICKS = 3


def _cpu_ticks(pid: int) -> int:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


@pytest.mark.timeout(180)
def test_two_workers_share_the_store(tmp_path):
    """Register through whichever worker takes the connection, then new connections (spread over
    both workers) allocate with it at once; every one succeeds, and both workers did work."""
    from .test_api_server import _workers

    base, proc = _serve(tmp_path, workers=2)
    try:
        deadline = time.monotonic() + 30
        while len(_workers(proc.pid)) < 2:
            assert time.monotonic() < deadline, "two workers expected"
            time.sleep(0.1)
        workers = sorted(_workers(proc.pid))
        before = {p: _cpu_ticks(p) for p in workers}
        r = httpx.post(f"{base}/v1/robots", json=_body("shared"), headers=AUTH, timeout=10)
        assert r.status_code == 201, r.text
        statuses, rounds = [], 0
        while rounds < 5:
            for _ in range(40):  # a new connection each time: the kernel hands them to either worker
                statuses.append(httpx.post(f"{base}/v1/allocate", json=_request("shared"), headers=AUTH,
                                           timeout=10).status_code)
            rounds += 1
            if all(_cpu_ticks(p) - before[p] >= BUSY_TICKS for p in workers):
                break
        assert statuses == [200] * len(statuses) and len(statuses) >= 40
        gained = {p: _cpu_ticks(p) - before[p] for p in workers}
        assert all(g >= BUSY_TICKS for g in gained.values()), f"only one worker served: {gained}"
        assert httpx.delete(f"{base}/v1/robots/shared", headers=AUTH, timeout=10).status_code == 204
        gone = [httpx.post(f"{base}/v1/allocate", json=_request("shared"), headers=AUTH, timeout=10).status_code
                for _ in range(10)]
        assert gone == [422] * 10
    finally:
        _stop(proc)

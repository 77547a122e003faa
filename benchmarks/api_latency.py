"""HTTP service latency and throughput (prints figures; not a timed test).

    .venv/bin/python benchmarks/api_latency.py [--requests 3000] [--workers 2] [--clients 16]

Starts ``coopload serve`` on a free loopback port, then measures

1. latency: one keep-alive client (stdlib ``http.client``, one connection),
   sequential POST /v1/allocate of a K = 2 QP request with explicit 7-joint
   Jacobians, torque limits and internal-wrench limits; p50/p99 of the
   client-side round trip, and the allocator's own time (``solve_time_us``);
2. throughput: ``--clients`` concurrent keep-alive connections for
   ``--seconds`` against a server with ``--workers`` processes, with wrk
   when installed (``apt-get install wrk``), else an async httpx client.

``measure_api(...)`` returns the figures as a dict (for ``coopload bench api``).
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from allocator.solvers import DEFAULT_SOLVER

ROOT = Path(__file__).resolve().parents[1]

#: iiwa14 joint ratings [N*m]
IIWA_LIMITS = [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]


def k2_request(solver: str = DEFAULT_SOLVER) -> dict:
    """A K = 2 QP request: two iiwa14 arms facing each other, explicit Jacobians and
    biases (from the bundled model at a fixed pose), torque and internal limits;
    arm 1 is hit, and an internal-torque limit binds (alpha ~ 0.3)."""
    import numpy as np

    from allocator.robot import ArmKinematics, pose_matrix

    q = [0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0]
    arms = []
    for i, (x, yaw) in enumerate([(-0.8, 0.0), (0.8, np.pi)]):
        kin = ArmKinematics("iiwa14", base=pose_matrix([x, 0.0, 0.0], [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
        st = kin.state(q)
        arms.append({"name": f"arm{i + 1}", "grasp": st.position,
                     "jacobian": st.jacobian.round(6).tolist(), "bias": st.bias.round(6).tolist(),
                     "torque_limit": IIWA_LIMITS})
    com = (arms[0]["grasp"] + arms[1]["grasp"]) / 2
    for a in arms:
        a["grasp"] = [round(float(v), 6) for v in a["grasp"] - com]
    arms[0]["disturbance"] = {"force": [0.0, 0.0, 60.0], "torque": [0.0, 5.0, 0.0]}
    return {"method": "qp", "solver": solver,
            "desired_wrench": {"force": [0.0, 0.0, 80.0], "torque": [0.0, 0.0, 0.0]},
            "internal_limit": {"force": [40.0, 40.0, 40.0], "torque": [10.0, 10.0, 10.0]},
            "arms": arms}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "coopload.cli"]


def wait_healthy(port: int, timeout: float = 30.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
            conn.request("GET", "/healthz")
            if conn.getresponse().status == 200:
                conn.close()
                return
        except OSError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"no /healthz on port {port} after {timeout} s")


@contextmanager
def serve(workers: int = 1, port: int | None = None, env: dict | None = None):
    """``coopload serve`` on a free loopback port; yields the port, stops it by PID."""
    port = port or free_port()
    proc = subprocess.Popen(_coopload() + ["serve", "--port", str(port), "--workers", str(workers)],
                            cwd=ROOT, env={**os.environ, **(env or {})},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        wait_healthy(port, proc=proc)
        yield port
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the server's process group: its PID
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def latency(port: int, body: bytes, n: int = 3000, warmup: int = 300) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port)
    headers = {"Content-Type": "application/json"}
    token = os.environ.get("COOPLOAD_TOKEN")
    if token:
        headers["Authorization"] = f"Bearer {token}"
    times, solve, errors = [], [], 0
    for i in range(warmup + n):
        t0 = time.perf_counter()
        conn.request("POST", "/v1/allocate", body, headers)
        resp = conn.getresponse()
        data = resp.read()
        dt = time.perf_counter() - t0
        if i >= warmup:
            if resp.status != 200:
                errors += 1
                continue
            times.append(dt * 1e3)
            solve.append(json.loads(data)["solve_time_us"])
    conn.close()
    return {"requests": n, "errors": errors, "p50_ms": _pct(times, 50), "p90_ms": _pct(times, 90),
            "p99_ms": _pct(times, 99), "mean_ms": statistics.fmean(times),
            "allocator_p50_us": _pct(solve, 50), "allocator_p99_us": _pct(solve, 99)}


_WRK_LUA = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
{auth}
wrk.body = [==[{body}]==]
done = function(summary, latency, requests)
  local e = summary.errors
  io.write(string.format("COOPLOAD %d %d %d %d %d %d %d %f %f %f\\n", summary.requests, summary.duration,
    e.connect, e.read, e.write, e.status, e.timeout,
    latency:percentile(50), latency:percentile(99), latency.mean))
end
"""


def throughput_wrk(port: int, body: bytes, clients: int, seconds: float, threads: int = 2) -> dict:
    token = os.environ.get("COOPLOAD_TOKEN")
    auth = f'wrk.headers["Authorization"] = "Bearer {token}"' if token else ""
    with tempfile.NamedTemporaryFile("w", suffix=".lua", delete=False) as f:
        f.write(_WRK_LUA.format(body=body.decode(), auth=auth))
        script = f.name
    try:
        out = subprocess.run(["wrk", f"-t{min(threads, clients)}", f"-c{clients}", f"-d{seconds:g}s",
                              "-s", script, f"http://127.0.0.1:{port}/v1/allocate"],
                             capture_output=True, text=True, check=True).stdout
    finally:
        os.unlink(script)
    line = next(l for l in out.splitlines() if l.startswith("COOPLOAD "))
    req, dur_us, e_conn, e_read, e_write, e_status, e_timeout, p50, p99, mean = line.split()[1:]
    duration = int(dur_us) / 1e6
    return {"tool": "wrk", "clients": clients, "seconds": duration, "requests": int(req),
            "req_per_s": int(req) / duration,
            "errors": sum(int(x) for x in (e_conn, e_read, e_write, e_status, e_timeout)),
            "p50_ms": float(p50) / 1e3, "p99_ms": float(p99) / 1e3}


def throughput_httpx(port: int, body: bytes, clients: int, seconds: float) -> dict:
    import httpx

    headers = {"Content-Type": "application/json"}
    token = os.environ.get("COOPLOAD_TOKEN")
    if token:
        headers["Authorization"] = f"Bearer {token}"

    async def run():
        limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", limits=limits, timeout=10) as c:
            stop = time.perf_counter() + seconds
            counts, errors, lat = [0], [0], []

            async def worker():
                while time.perf_counter() < stop:
                    t0 = time.perf_counter()
                    try:
                        r = await c.post("/v1/allocate", content=body, headers=headers)
                        ok = r.status_code == 200
                    except httpx.HTTPError:
                        ok = False
                    lat.append((time.perf_counter() - t0) * 1e3)
                    counts[0] += ok
                    errors[0] += not ok

            t0 = time.perf_counter()
            await asyncio.gather(*(worker() for _ in range(clients)))
            return counts[0], errors[0], time.perf_counter() - t0, lat

    ok, errors, duration, lat = asyncio.run(run())
    return {"tool": "httpx.AsyncClient", "clients": clients, "seconds": duration, "requests": ok + errors,
            "req_per_s": ok / duration, "errors": errors, "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99)}


def measure_api(requests: int = 3000, workers: int = 2, clients: int = 16, seconds: float = 10.0,
                solver: str = DEFAULT_SOLVER, tool: str = "auto", latency_workers: int = 1) -> dict:
    """Latency (one keep-alive client, ``latency_workers`` server process) and throughput
    (``clients`` connections, ``workers`` processes) of POST /v1/allocate; figures in a dict."""
    body = json.dumps(k2_request(solver)).encode()
    out = {"request": f"K=2 QP, explicit 7-joint Jacobians, torque + internal limits, solver {solver}, "
                      f"{len(body)} B body", "cpus": os.cpu_count(),
           "load_before": os.getloadavg()[0]}
    with serve(workers=latency_workers) as port:
        out["latency"] = {"server_workers": latency_workers, "client": "http.client, one keep-alive connection",
                          **latency(port, body, requests)}
        if tool in ("auto", "wrk") and shutil.which("wrk"):  # the same with a C client: less client time
            out["latency_wrk"] = throughput_wrk(port, body, 1, min(seconds, 5.0), threads=1)
    if tool == "auto":
        tool = "wrk" if shutil.which("wrk") else "httpx"
    with serve(workers=workers) as port:
        latency(port, body, 200, warmup=0)  # warm both workers' caches a little
        fn = throughput_wrk if tool == "wrk" else throughput_httpx
        out["throughput"] = {"server_workers": workers, **fn(port, body, clients, seconds)}
    return out


def report(res: dict) -> str:
    lat, thr = res["latency"], res["throughput"]
    return "\n".join([
        f"request: {res['request']}; {res['cpus']} CPUs, load before {res['load_before']:.2f}",
        f"latency ({lat['client']}, {lat['server_workers']} worker, {lat['requests']} requests): "
        f"p50 {lat['p50_ms']:.3f} ms, p90 {lat['p90_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms "
        f"(target p50 <= 1, p99 <= 3); allocator itself p50 {lat['allocator_p50_us']:.0f} us; "
        f"errors {lat['errors']}",
        *([f"latency (wrk, one connection, {res['latency_wrk']['requests']} requests): "
           f"p50 {res['latency_wrk']['p50_ms']:.3f} ms, p99 {res['latency_wrk']['p99_ms']:.3f} ms"]
          if "latency_wrk" in res else []),
        f"throughput ({thr['tool']}, {thr['clients']} clients, {thr['server_workers']} workers, "
        f"{thr['seconds']:.1f} s): {thr['req_per_s']:.0f} req/s (target >= 1500), errors {thr['errors']}, "
        f"p50 {thr['p50_ms']:.2f} ms, p99 {thr['p99_ms']:.2f} ms",
    ])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=3000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--solver", default=DEFAULT_SOLVER)
    ap.add_argument("--tool", choices=["auto", "wrk", "httpx"], default="auto")
    ap.add_argument("--json", action="store_true", help="print the dict as JSON too")
    a = ap.parse_args(argv)
    res = measure_api(a.requests, a.workers, a.clients, a.seconds, a.solver, a.tool)
    print(report(res))
    if a.json:
        print(json.dumps(res, indent=2))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()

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

    .venv/bin/python benchmarks/api_latency.py --stall [--stall-seconds 3] [--out results]

measures instead whether one client can stall another: for each solver and each
variant of the worst legal request (``worst_request``: the schema's most arms and
joints, tight torque limits, internal limits, per-axis alpha), that request alone
(round trip and the allocator's own time), then one client posting it in a loop
while a second client posts the small K = 2 request; p50/p99/max of the second
client's round trip, against one worker (both connections on it: the worst case).
The figures go into ``results/api.json`` (key ``stall``) and a section of
``results/api.md``.
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from coopload import settings
from coopload.core.solvers import DEFAULT_SOLVER
from coopload.http import local
from coopload.http.local import free_port, wait_healthy  # noqa: F401  (the benchmarks' and tests' names)

ROOT = Path(__file__).resolve().parents[1]

#: iiwa14 joint ratings [N*m]
IIWA_LIMITS = [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0]


def k2_request(solver: str = DEFAULT_SOLVER) -> dict:
    """A K = 2 QP request: two iiwa14 arms facing each other, explicit Jacobians and
    biases (from the bundled model at a fixed pose), torque and internal limits;
    arm 1 is hit, and an internal-torque limit binds (alpha ~ 0.3)."""
    import numpy as np

    from coopload.robots.kinematics import ArmKinematics, pose_matrix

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


#: variants of the worst legal request: (name, torque-limit rule, time_limit_ms)
WORST_VARIANTS = (("infeasible", "below gravity", 1.0), ("binding", "gravity + 10 N*m", 1.0),
                  ("binding, no time limit", "gravity + 10 N*m", None))


def worst_request(solver: str = DEFAULT_SOLVER, variant: str = "infeasible", seed: int = 0) -> dict:
    """The heaviest legal request: ``MAX_ARMS`` arms of ``MAX_JOINTS`` joints (explicit random
    Jacobians and gravity torques, seeded), two of them hit, torque limits on every joint,
    internal-wrench limits, per-axis alpha. ``variant`` (see ``WORST_VARIANTS``):
    'infeasible' puts the torque limits below the gravity torques (the slack-LP diagnosis
    runs); 'binding' 10 N*m above them, where an internal-force limit holds alpha_z below 1
    and torque limits bind (both stages do the work)."""
    import numpy as np

    from coopload.service.schemas.allocation import MAX_ARMS, MAX_JOINTS

    rule = {name: (r, t) for name, r, t in WORST_VARIANTS}
    torque_rule, time_limit_ms = rule[variant]
    rng = np.random.default_rng(seed)
    arms = []
    for i in range(MAX_ARMS):
        angle = 2 * np.pi * i / MAX_ARMS
        jac = rng.normal(scale=0.5, size=(6, MAX_JOINTS))
        bias = rng.normal(scale=5.0, size=MAX_JOINTS)
        limit = 0.2 * np.abs(bias) + 0.01 if torque_rule == "below gravity" else np.abs(bias) + 10.0
        grasp = [round(0.5 * float(np.cos(angle)), 6), round(0.5 * float(np.sin(angle)), 6), 0.0]
        arms.append({"name": f"arm{i + 1}", "grasp": grasp,
                     "jacobian": jac.round(6).tolist(), "bias": bias.round(6).tolist(),
                     "torque_limit": limit.round(6).tolist()})
    arms[0]["disturbance"] = {"force": [0.0, 0.0, 60.0], "torque": [0.0, 5.0, 0.0]}
    arms[1]["disturbance"] = {"force": [20.0, 0.0, 0.0], "torque": [0.0, 0.0, 3.0]}
    req = {"method": "qp", "solver": solver, "alpha_mode": "per_axis",
           "desired_wrench": {"force": [0.0, 0.0, 80.0], "torque": [0.0, 0.0, 0.0]},
           "internal_limit": {"force": [56.0, 56.0, 56.0], "torque": [15.0, 15.0, 15.0]}, "arms": arms}
    if time_limit_ms is not None:
        req["time_limit_ms"] = time_limit_ms
    return req


@contextmanager
def serve(workers: int = 1, port: int | None = None, env: dict | None = None, args: tuple = ()):
    """``coopload.http.local.serve`` from the source tree's root (GET /v1/examples reads its examples/)."""
    with local.serve(workers, port, env, args, cwd=ROOT) as p:
        yield p


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def latency(port: int, body: bytes, n: int = 3000, warmup: int = 300) -> dict:
    conn = http.client.HTTPConnection("127.0.0.1", port)
    headers = {"Content-Type": "application/json"}
    token = settings.get(settings.TOKEN)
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
    token = settings.get(settings.TOKEN)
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
    token = settings.get(settings.TOKEN)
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


def _headers() -> dict:
    headers = {"Content-Type": "application/json"}
    token = settings.get(settings.TOKEN)
    if token:
        headers["Authorization"] = f"Bearer {token}"
    return headers


def _posts(port: int, body: bytes, n: int | None = None, stop: threading.Event | None = None,
           seconds: float | None = None) -> list[tuple[float, int, bytes]]:
    """(round trip [ms], status, body) of sequential POSTs on one keep-alive connection:
    ``n`` of them, or until ``stop`` is set or ``seconds`` have passed."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    headers, out = _headers(), []
    end = math.inf if seconds is None else time.perf_counter() + seconds
    while (n is None or len(out) < n) and not (stop is not None and stop.is_set()) and time.perf_counter() < end:
        t0 = time.perf_counter()
        conn.request("POST", "/v1/allocate", body, headers)
        resp = conn.getresponse()
        data = resp.read()
        out.append(((time.perf_counter() - t0) * 1e3, resp.status, data))
    conn.close()
    return out


def _summary(posts: list[tuple[float, int, bytes]]) -> dict:
    ms = [p[0] for p in posts]
    return {"requests": len(ms), "errors": sum(p[1] != 200 for p in posts),
            "p50_ms": _pct(ms, 50), "p99_ms": _pct(ms, 99), "max_ms": max(ms)}


def measure_stall(solvers=None, variants=None, seconds: float = 3.0, alone: int = 20, workers: int = 1) -> dict:
    """For each solver and variant of ``worst_request``: that request alone (``alone`` times,
    after one warm-up), then a loop of it from one client while a second client posts the
    small ``k2_request`` for ``seconds``; figures in a dict (see the module docstring)."""
    from coopload.core.solvers import SOLVER_NAMES

    solvers = list(solvers or SOLVER_NAMES)
    variants = [v for v in WORST_VARIANTS if variants is None or v[0] in variants]
    small = json.dumps(k2_request()).encode()
    example = worst_request()
    res = {"worst_request": f"the schema's most arms and joints ({len(example['arms'])} arms x "
                            f"{len(example['arms'][0]['bias'])} joints), explicit random Jacobians, two arms hit, "
                            "torque limits on every joint, internal limits, per-axis alpha, "
                            f"{len(json.dumps(example))} B body",
           "small_request": f"K=2 QP ({len(small)} B), solver {DEFAULT_SOLVER}", "server_workers": workers,
           "client": "http.client, one keep-alive connection each; the looping client runs in a thread",
           "seconds": seconds, "load_before": list(os.getloadavg()), "rows": []}
    with serve(workers=workers) as port:
        _posts(port, small, 50)  # warm the small request's allocator
        for solver in solvers:
            for variant, torque_rule, time_limit_ms in variants:
                body = json.dumps(worst_request(solver, variant)).encode()
                first = _posts(port, body, 1)[0]
                posts = _posts(port, body, alone)
                statuses = sorted({json.loads(p[2]).get("status", "?") if p[1] == 200 else f"HTTP {p[1]}"
                                   for p in [first] + posts})
                solve_us = [json.loads(p[2])["solve_time_us"] for p in posts if p[1] == 200]
                stop, loop = threading.Event(), []
                looper = threading.Thread(target=lambda: loop.extend(_posts(port, body, stop=stop)), daemon=True)
                load = os.getloadavg()[0]
                looper.start()
                time.sleep(0.05)  # the loop is under way
                second = _posts(port, small, seconds=seconds)
                stop.set()
                looper.join(timeout=120)
                row = {"solver": solver, "variant": variant, "torque_limits": torque_rule,
                       "time_limit_ms": time_limit_ms, "status": statuses, "load": load,
                       "alone": {"first_ms": first[0], **_summary(posts),
                                 "allocator_p50_us": _pct(solve_us, 50) if solve_us else None,
                                 "allocator_max_us": max(solve_us) if solve_us else None},
                       "loop": _summary(loop) if loop else {"requests": 0},
                       "second_client": _summary(second)}
                res["rows"].append(row)
                print(stall_line(row), file=sys.stderr, flush=True)
    res["load_after"] = list(os.getloadavg())
    res["worst_second_client_p99_ms"] = max(r["second_client"]["p99_ms"] for r in res["rows"])
    return res


def stall_line(row: dict) -> str:
    a, s = row["alone"], row["second_client"]
    return (f"{row['solver']:>9} {row['variant']:<24} {'/'.join(row['status']):<20} alone p50 {a['p50_ms']:7.2f} "
            f"max {a['max_ms']:7.2f} ms (allocator p50 {a['allocator_p50_us'] or 0:8.0f} us); second client "
            f"p50 {s['p50_ms']:6.2f} p99 {s['p99_ms']:6.2f} max {s['max_ms']:7.2f} ms over {s['requests']} "
            f"requests ({s['errors']} errors, {row['loop']['requests']} looped); load {row['load']:.2f}")


def stall_markdown(res: dict) -> str:
    out = ["## One client cannot stall another", "",
           f"Worst legal request: {res['worst_request']}. Small request: {res['small_request']}. "
           f"{res['server_workers']} server worker; {res['client']}; {res['seconds']:g} s per row. "
           f"Load average before {', '.join(f'{x:.2f}' for x in res['load_before'])}, after "
           f"{', '.join(f'{x:.2f}' for x in res['load_after'])} (benchmarks/api_latency.py --stall, "
           f"{res.get('date', '')}).", "",
           "| solver | variant | time_limit_ms | status | worst alone p50 / max [ms] | allocator p50 [us] | "
           "second client p50 / p99 / max [ms] | second client requests (errors) | load |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        a, s = r["alone"], r["second_client"]
        out.append(f"| {r['solver']} | {r['variant']} | {r['time_limit_ms'] if r['time_limit_ms'] else '-'} | "
                   f"{', '.join(r['status'])} | {a['p50_ms']:.2f} / {a['max_ms']:.2f} | "
                   f"{a['allocator_p50_us'] or 0:.0f} | {s['p50_ms']:.2f} / {s['p99_ms']:.2f} / {s['max_ms']:.2f} | "
                   f"{s['requests']} ({s['errors']}) | {r['load']:.2f} |")
    out += ["", f"Target: the second client's p99 under 50 ms; worst here "
            f"{res['worst_second_client_p99_ms']:.2f} ms.", ""]
    return "\n".join(out)


_STALL_BEGIN, _STALL_END = "<!-- stall -->", "<!-- /stall -->"


def write_stall(res: dict, out: Path = ROOT / "results") -> None:
    """Put the figures into ``out/api.json`` (key ``stall``) and ``out/api.md`` (its own section,
    replaced on each run), keeping what ``coopload bench api`` wrote there."""
    from benchmarks import report

    out.mkdir(parents=True, exist_ok=True)
    res = {"date": report.now(), "machine": report.machine(), **res}
    path = out / "api.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data["stall"] = res
    report.write_json(path, data)
    md = out / "api.md"
    text = md.read_text() if md.exists() else "# HTTP service\n"
    section = f"{_STALL_BEGIN}\n{stall_markdown(res)}{_STALL_END}\n"
    if _STALL_BEGIN in text and _STALL_END in text:
        head, rest = text.split(_STALL_BEGIN, 1)
        text = head + section + rest.split(_STALL_END, 1)[1].lstrip("\n")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    md.write_text(text)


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
    ap.add_argument("--stall", action="store_true", help="measure one client stalling another instead "
                    "(see above) and write it into OUT/api.json and OUT/api.md")
    ap.add_argument("--stall-seconds", type=float, default=3.0, help="second client's time per row")
    ap.add_argument("--solvers", default=None, help="comma-separated solvers for --stall (default: all)")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    a = ap.parse_args(argv)
    if a.stall:
        res = measure_stall(a.solvers.split(",") if a.solvers else None, seconds=a.stall_seconds)
        print(f"stall: load average before {res['load_before']}, after {res['load_after']}; worst second-client "
              f"p99 {res['worst_second_client_p99_ms']:.2f} ms (target < 50)")
        write_stall(res, a.out)
        print(f"wrote {a.out / 'api.json'} (stall), {a.out / 'api.md'}")
        if a.json:
            print(json.dumps(res, indent=2))
        return
    res = measure_api(a.requests, a.workers, a.clients, a.seconds, a.solver, a.tool)
    print(report(res))
    if a.json:
        print(json.dumps(res, indent=2))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()

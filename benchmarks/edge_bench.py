"""The service at its edges: expensive work under concurrency and partial bodies (prints figures).

    coopload bench edge [--baseline DIR] [--quick]
    .venv/bin/python -m benchmarks.edge_bench [--concurrent 16 40] [--connections 1000] [--baseline DIR]

``--baseline DIR``: the same scenarios against DIR/.venv/bin/coopload first (e.g. a checkout of the
previous version), so both columns are measured in one run.

Starts ``coopload serve`` (one worker, a temporary COOPLOAD_DATA_DIR) on a free loopback port, then:

1. ``capacity alone``: one worst-case capacity request (the schema's most arms and joints, 4096
   directions, the polytope, time_limit_ms 5000) and its round trip;
2. ``capacity flood``: ``--concurrent`` of them at once, one connection each, while a second client
   posts the small K = 2 allocation in a loop: the second client's p50/p99/max, how many capacity
   requests were answered (200), refused (503, with Retry-After) or dropped, the largest round trip,
   the largest round trip past its own time limit plus its reported queue wait (``Server-Timing:
   queue;dur=``), and whether the worker was replaced (its PID) or the watchdog fired (its log);
3. ``partial bodies``: ``--connections`` connections from 127.0.0.1 that each send 999,999 bytes of a
   1,000,000-byte body and stall, then a normal client from 127.0.0.2 posts the small allocation:
   the worker's resident memory before and after, and that client's answer.

The load average is printed with each figure: the development machine is shared.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

from coopload.http import local

from .api_latency import _pct, k2_request, worst_request

ROOT = Path(__file__).resolve().parents[1]
CAPACITY_LIMIT_MS = 5000.0


def capacity_request(time_limit_ms: float = CAPACITY_LIMIT_MS) -> dict:
    """The worst legal capacity query: ``worst_request``'s arms (8 x 12 joints), arm 1 disturbed,
    4096 Fibonacci directions, s_any and the polytope: it runs to its time limit."""
    req = worst_request("daqp", "binding")
    for key in ("alpha_mode", "time_limit_ms"):
        req.pop(key, None)
    req["arms"][1].pop("disturbance")
    req.update({"disturbed": 0, "n_directions": 4096, "polytope": True, "time_limit_ms": time_limit_ms})
    return req


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def server_timing(headers) -> dict[str, float]:
    """A response's ``Server-Timing`` entries: name -> dur [ms]."""
    out = {}
    for entry in (headers.get("server-timing") or "").split(","):
        name, *params = [p.strip() for p in entry.split(";")]
        for p in params:
            if p.startswith("dur="):
                out[name] = float(p[4:])
    return out


def queue_wait_ms(headers) -> float | None:
    """The queue wait a response reports (``Server-Timing: queue;dur=<ms>``), or None."""
    return server_timing(headers).get("queue")


def _post(port: int, path: str, body: bytes, timeout: float = 120, source: str | None = None) -> dict:
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout,
                                      source_address=(source, 0) if source else None)
    try:
        conn.request("POST", path, body, {"Content-Type": "application/json"})
        resp = conn.getresponse()
        data = resp.read()
        timing = server_timing(resp.headers)
        return {"ms": (time.perf_counter() - t0) * 1e3, "status": resp.status, "body": data,
                "queue_ms": timing.get("queue"), "work_ms": timing.get("work"),
                "retry_after": resp.headers.get("retry-after")}
    except (OSError, http.client.HTTPException) as exc:
        return {"ms": (time.perf_counter() - t0) * 1e3, "status": None, "error": type(exc).__name__}
    finally:
        conn.close()


def _loop(port: int, body: bytes, stop: threading.Event, out: list) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            conn.request("POST", "/v1/allocate", body, {"Content-Type": "application/json"})
            resp = conn.getresponse()
            resp.read()
            out.append(((time.perf_counter() - t0) * 1e3, resp.status))
        except (OSError, http.client.HTTPException):
            out.append(((time.perf_counter() - t0) * 1e3, None))
            conn.close()
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    conn.close()


def flood(running, n: int) -> dict:
    """``n`` concurrent worst-case capacity requests and a second client's allocations meanwhile."""
    body, small = json.dumps(capacity_request()).encode(), json.dumps(k2_request()).encode()
    before, load = running.workers(), _load()
    results: list = [None] * n
    barrier = threading.Barrier(n)

    def one(i):
        barrier.wait()
        results[i] = _post(running.port, "/v1/capacity", body)

    stop, second = threading.Event(), []
    looper = threading.Thread(target=_loop, args=(running.port, small, stop, second), daemon=True)
    looper.start()
    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    time.sleep(0.5)
    stop.set()
    looper.join(timeout=60)
    answered = [r for r in results if r and r["status"] == 200]
    over = [r["ms"] - CAPACITY_LIMIT_MS - (r["queue_ms"] or 0.0) for r in answered]
    ms = [s[0] for s in second]
    log = running.log()
    return {"concurrent": n, "load": load, "load_after": _load(), "body_bytes": len(body),
            "answered": len(answered), "refused_503": sum(bool(r and r["status"] == 503) for r in results),
            "refused_with_retry_after": sum(bool(r and r["status"] == 503 and r["retry_after"]) for r in results),
            "dropped": sum(bool(r is None or r["status"] is None) for r in results),
            "other": sorted({r["status"] for r in results if r and r["status"] not in (200, 503, None)}),
            "max_ms": max((r["ms"] for r in results if r), default=None),
            "queue_wait_reported": sum(r["queue_ms"] is not None for r in answered),
            "max_queue_ms": max((r["queue_ms"] or 0.0 for r in answered), default=None),
            "max_past_limit_plus_wait_ms": max(over, default=None),
            "max_work_past_limit_ms": max((r["work_ms"] - CAPACITY_LIMIT_MS for r in answered if r["work_ms"]),
                                          default=None),
            "max_query_past_limit_ms": max((json.loads(r["body"])["time_us"] / 1e3 - CAPACITY_LIMIT_MS
                                            for r in answered), default=None),
            "second": {"requests": len(ms), "errors": sum(s[1] != 200 for s in second),
                       "p50_ms": _pct(ms, 50), "p99_ms": _pct(ms, 99), "max_ms": max(ms)} if ms else None,
            "worker_replaced": running.workers() != before, "watchdog_kills": log.count("watchdog: ")}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def partial_bodies(running, n: int, length: int = 1_000_000) -> dict:
    """``n`` connections that send all of a ``length``-byte body but its last byte, then stall."""
    (worker,) = running.workers()
    small = json.dumps(k2_request()).encode()
    _post(running.port, "/v1/allocate", small)
    load, rss0 = _load(), rss_mb(worker)
    head = (b"POST /v1/allocate HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: %d\r\n\r\n" % length)
    chunk = b" " * (length - 1)
    socks, opened, refused = [], 0, 0
    for _ in range(n):
        try:
            s = socket.create_connection(("127.0.0.1", running.port), timeout=5)
            s.setblocking(False)
            socks.append([s, memoryview(head + chunk)])
            opened += 1
        except OSError:
            refused += 1
    end = time.monotonic() + 60
    while any(v for _, v in socks) and time.monotonic() < end:  # send what the server takes
        progress = False
        for entry in socks:
            s, view = entry
            if not view:
                continue
            try:
                sent = s.send(view[:1 << 20])
                entry[1] = view[sent:]
                progress = progress or sent > 0
            except BlockingIOError:
                pass
            except OSError:
                entry[1] = b""  # answered and closed
        if not progress:
            time.sleep(0.01)
    time.sleep(1.0)
    rss1 = rss_mb(worker) if worker in running.workers() else None
    normal = _post(running.port, "/v1/allocate", small, timeout=60, source="127.0.0.2")
    unsent = sum(len(v) for _, v in socks)
    for s, _ in socks:
        s.close()
    return {"connections": n, "opened": opened, "refused_at_connect": refused, "load": load,
            "load_after": _load(), "rss_before_mb": round(rss0, 1),
            "rss_after_mb": None if rss1 is None else round(rss1, 1),
            "growth_mb": None if rss1 is None else round(rss1 - rss0, 1),
            "body_mb_not_taken": round(unsent / 1e6, 1),
            "normal_client": {"status": normal["status"], "ms": round(normal["ms"], 1)}}


def measure_server(concurrent=(16, 40), connections: int = 1000, server_root: Path | None = None) -> dict:
    """Every scenario against one server (this tree's, or ``server_root``'s own .venv)."""
    exe = [str(server_root / ".venv" / "bin" / "coopload")] if server_root else None
    cwd = server_root or ROOT
    res = {"server": str(cwd), "rows": {}}
    with tempfile.TemporaryDirectory() as data:
        env = {"COOPLOAD_DATA_DIR": data, "COOPLOAD_TOKEN": ""}
        with local.server(1, env=env, cwd=cwd, exe=exe, timeout=60) as running:
            body = json.dumps(capacity_request()).encode()
            load = _load()
            one = _post(running.port, "/v1/capacity", body)
            res["rows"]["capacity alone"] = {"load": load, "ms": round(one["ms"], 1), "status": one["status"]}
            print("capacity alone", res["rows"]["capacity alone"], file=sys.stderr, flush=True)
            for n in concurrent:
                res["rows"][f"capacity flood {n}"] = row = flood(running, n)
                print(f"capacity flood {n}", row, file=sys.stderr, flush=True)
        with local.server(1, env=env, cwd=cwd, exe=exe, timeout=60) as running:
            res["rows"]["partial bodies"] = row = partial_bodies(running, connections)
            print("partial bodies", row, file=sys.stderr, flush=True)
    return res


def measure(concurrent=(16, 40), connections: int = 1000, baseline: Path | None = None) -> dict:
    """``measure_server`` for the baseline (if given), then this tree; with the machine and the date."""
    from .report import machine, now

    res = {"machine": machine(), "date": now(), "capacity_request": f"{len(json.dumps(capacity_request()))} B, "
           f"8 arms x 12 joints, 4096 directions, polytope, time_limit_ms {CAPACITY_LIMIT_MS:g}",
           "servers": {}}
    if baseline is not None:
        res["servers"]["baseline"] = measure_server(concurrent, connections, baseline)
    res["servers"]["this"] = measure_server(concurrent, connections)
    return res


def _f(x, unit="") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.0f}{unit}" if isinstance(x, float) else f"{x}{unit}"


def _figures(rows: dict) -> dict[str, str]:
    out = {}
    alone = rows["capacity alone"]
    out["capacity alone: round trip [ms] (load)"] = f"{_f(alone['ms'])} ({alone['load']})"
    for key, r in rows.items():
        if not key.startswith("capacity flood"):
            continue
        n, sec = r["concurrent"], r["second"] or {}
        out[f"{n} at once: second client p50 / p99 / max [ms] (load)"] = (
            f"{sec.get('p50_ms', 0):.1f} / {sec.get('p99_ms', 0):.1f} / {sec.get('max_ms', 0):.1f} ({r['load']})")
        out[f"{n} at once: answered / 503 with Retry-After / dropped"] = (
            f"{r['answered']} / {r['refused_with_retry_after']} / {r['dropped']}")
        out[f"{n} at once: worker killed (watchdog)"] = _f(r["worker_replaced"]) + f" ({r['watchdog_kills']})"
        out[f"{n} at once: slowest answer [ms]"] = _f(r["max_ms"])
        out[f"{n} at once: answers reporting their queue wait"] = f"{r['queue_wait_reported']} of {r['answered']}"
        out[f"{n} at once: most past time limit + queue wait [ms]"] = _f(r["max_past_limit_plus_wait_ms"])
        out[f"{n} at once: most past time limit by the query's own clock [ms]"] = _f(r.get("max_query_past_limit_ms"))
    pb = rows["partial bodies"]
    out[f"{pb['connections']} partial 1 MB bodies: worker RSS before -> after [MB] (load)"] = (
        f"{_f(pb['rss_before_mb'])} -> {_f(pb['rss_after_mb'])} ({pb['load']})")
    out[f"{pb['connections']} partial 1 MB bodies: growth [MB]"] = _f(pb["growth_mb"])
    nc = pb["normal_client"]
    out[f"{pb['connections']} partial 1 MB bodies: normal client (127.0.0.2)"] = f"HTTP {nc['status']}, {nc['ms']} ms"
    return out


def markdown(res: dict) -> str:
    names = list(res["servers"])
    figures = {name: _figures(res["servers"][name]["rows"]) for name in names}
    lines = ["# The service at its edges", "",
             f"One worker per server; capacity request: {res['capacity_request']}. {res['date']}, "
             f"{res['machine'].get('cpu', '')} ({res['machine'].get('cores', '?')} cores, shared: the load "
             "average is given with each figure). benchmarks/edge_bench.py.", "",
             "| figure | " + " | ".join(f"{n} ({res['servers'][n]['server']})" for n in names) + " |",
             "|---|" + "---|" * len(names)]
    for key in figures[names[-1]]:
        lines.append(f"| {key} | " + " | ".join(figures[n].get(key, "-") for n in names) + " |")
    lines += ["", "Targets (40 at once): second client p99 < 50 ms, no worker killed, every answer within its time "
              "limit plus its queue wait; partial bodies: growth < 100 MB, the normal client served."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--concurrent", type=int, nargs="+", default=[16, 40])
    p.add_argument("--connections", type=int, default=1000)
    p.add_argument("--baseline", type=Path, default=None)
    args = p.parse_args(argv)
    res = measure(args.concurrent, args.connections, args.baseline)
    print(json.dumps(res, indent=1))
    print(markdown(res))


if __name__ == "__main__":
    main()

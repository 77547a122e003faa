"""A session's round trip with and without expensive work on the same service (prints figures; not a
timed test): ``coopload bench isolation``.

    .venv/bin/python -m benchmarks.isolation_bench [--duration 20] [--load 8] [--rounds 4] [--nice 19] [--out results]

``stream_bench``'s session (K = 2 iiwa14 with observers, JSON frames paced at 1 kHz) on one
``coopload serve`` worker (``--expensive-queue`` = ``--load``, so every request is admitted), once with
``--expensive-isolation process`` (the default: expensive requests in a niced process of their own)
and once with ``thread`` (on the worker's thread, as before). On each server, in ``--rounds``
alternating stretches of ``duration / rounds`` seconds: the session alone (``quiet``), then the session
while ``--load`` clients each keep one worst-case capacity request in flight (``edge_bench``'s
8 arms x 12 joints, 4096 directions and the polytope, to its 1 s time limit; a client re-sends as soon
as it is answered). Round trips at the client: p50, p99, p99.9 and the share over 1 ms, with the load
average before and after; ``p99 ratio`` is loaded / quiet on the same server. Writes isolation.md and
isolation.json under ``--out``.
"""

from __future__ import annotations

import argparse
import gc
import http.client
import json
import threading
import time
from pathlib import Path

from .edge_bench import capacity_request
from .stream_bench import PERIOD, ROOT, _load, _stats, _wait_until, stream_setup

LIMIT_MS = 1000.0  # each capacity request's time limit


class _Load:
    """``n`` clients, each with one capacity request in flight until ``stop``."""

    def __init__(self, port: int, n: int, body: bytes):
        self.port, self.body = port, body
        self.statuses: list[int] = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._client, daemon=True) for _ in range(n)]

    def _client(self) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=120)
        while not self._stop.is_set():
            conn.request("POST", "/v1/capacity", self.body, {"Content-Type": "application/json"})
            resp = conn.getresponse()
            resp.read()
            self.statuses.append(resp.status)
        conn.close()

    def __enter__(self):
        for t in self._threads:
            t.start()
        time.sleep(0.5)  # every request sent and admitted
        return self

    def __exit__(self, *exc):
        self._stop.set()
        for t in self._threads:
            t.join()


def _part(runs: list[dict], loads: list, statuses: list[int] | None = None) -> dict:
    rtt = [x for r in runs for x in r.pop("_rtt")]
    out = _stats(rtt, {"load_average": [loads[0], loads[-1]]})
    if statuses is not None:
        out["capacity_answers"] = {str(s): statuses.count(s) for s in sorted(set(statuses))}
    return out


def measure(duration: float = 20.0, load: int = 8, rounds: int = 4, nice: tuple[int, ...] = ()) -> dict:
    from coopload.http.local import serve

    from .report import machine, now

    stretch = max(1.0, duration / rounds)
    n = int(round(stretch / PERIOD)) + 200
    spec, ticks = stream_setup(n)
    gc.collect()
    gc.freeze()  # the prepared ticks are the harness's: out of the collector
    body = json.dumps(capacity_request(LIMIT_MS)).encode()
    res = {"machine": machine(), "date": now(), "duration_s": duration, "rounds": rounds, "load": load,
           "capacity_time_limit_ms": LIMIT_MS, "parts": {}}
    # the default (process, its default niceness), each niceness of ``nice``, then on the worker's thread
    configs = [("process", "process", ())] + [(f"process_nice{n}", "process", ("--expensive-nice", str(n)))
                                              for n in nice] + [("thread", "thread", ())]
    for isolation, where, extra in configs:
        args = ("--expensive-isolation", where, "--expensive-queue", str(load), "--worker-timeout", "60", *extra)
        with serve(1, env={"COOPLOAD_SESSION_SPIN_US": "0", "COOPLOAD_TOKEN": ""}, args=args, cwd=ROOT,
                   timeout=90) as port:
            _warm(port, body)
            quiet, loaded, statuses, lq, ll = [], [], [], [_load()], [_load()]
            for _ in range(rounds):
                quiet.append(_rtts(port, spec, ticks))
                lq.append(_load())
                with _Load(port, load, body) as running:
                    loaded.append(_rtts(port, spec, ticks))
                statuses += running.statuses
                ll.append(_load())
            parts = res["parts"]
            parts[f"{isolation}_quiet"] = _part(quiet, lq)
            parts[f"{isolation}_capacity{load}"] = _part(loaded, ll, statuses)
            parts[f"{isolation}_capacity{load}"]["p99_ratio"] = (parts[f"{isolation}_capacity{load}"]["p99_us"]
                                                                 / parts[f"{isolation}_quiet"]["p99_us"])
    return res


def _warm(port: int, body: bytes) -> None:
    """One capacity request answered first: the expensive process is up, the solvers are warm."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=120)
    conn.request("POST", "/v1/capacity", body, {"Content-Type": "application/json"})
    conn.getresponse().read()
    conn.close()


def _rtts(port: int, spec, ticks) -> dict:
    """One paced session over ``ticks``; its round trips [us] under ``_rtt``."""
    from coopload.client.remote import Client

    rtt = []
    with Client(f"http://127.0.0.1:{port}") as c, c.session(spec) as s:
        for tick in ticks[:200]:  # warm-up (not paced)
            s.step(tick)
        t_slot = time.perf_counter()
        for tick in ticks[200:]:
            t_slot += PERIOD
            _wait_until(t_slot)
            t0 = time.perf_counter()
            s.step(tick)
            t1 = time.perf_counter()
            rtt.append((t1 - t0) * 1e6)
            if t1 > t_slot + PERIOD:  # late: the next tick goes now, not in a burst
                t_slot = t1 - PERIOD
    return {"_rtt": rtt}


def markdown(res: dict) -> str:
    lines = [f"# A session beside expensive requests ({res['date']})", "",
             f"K = 2 iiwa14 session, JSON at 1 kHz, {res['duration_s']:g} s per part in {res['rounds']} alternating "
             f"stretches; load: {res['load']} clients each keeping one worst-case capacity request "
             f"({res['capacity_time_limit_ms']:g} ms time limit) in flight; one worker; machine: "
             f"{res['machine'].get('cpu', '')}, {res['machine'].get('cores', '')} cores. process: "
             "`--expensive-isolation process` (the default); thread: on the worker's thread.", "",
             "| part | ticks | p50 [µs] | p99 [µs] | p99.9 [µs] | over 1 ms | p99 loaded / quiet | capacity answers | "
             "load average (before → after) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, p in res["parts"].items():
        ratio = p.get("p99_ratio")
        lines.append(f"| {name} | {p['n']} | {p['p50_us']:.0f} | {p['p99_us']:.0f} | {p['p99_9_us']:.0f} | "
                     f"{p['over_1ms']} ({100 * p['over_1ms_fraction']:.2f} %) | "
                     f"{'' if ratio is None else f'{ratio:.2f}'} | {p.get('capacity_answers', '')} | "
                     f"{p['load_average'][0]} → {p['load_average'][1]} |")
    lines += ["", f"Target: process_capacity{res['load']} p99 ≤ 1.2 × process_quiet p99.", ""]
    return "\n".join(lines)


def write(res: dict, out: Path) -> None:
    from .report import write_json

    out.mkdir(parents=True, exist_ok=True)
    (out / "isolation.md").write_text(markdown(res))
    write_json(out / "isolation.json", res)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="Seconds of session per part (default 20).")
    ap.add_argument("--load", type=int, default=8, help="Capacity requests kept in flight (default 8).")
    ap.add_argument("--rounds", type=int, default=4, help="Alternating quiet/loaded stretches (default 4).")
    ap.add_argument("--nice", type=int, nargs="*", default=[],
                    help="Also with the expensive process at these niceness values (--expensive-nice).")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    a = ap.parse_args(argv)
    res = measure(a.duration, a.load, a.rounds, tuple(a.nice))
    write(res, a.out)
    print(markdown(res))


if __name__ == "__main__":
    main()

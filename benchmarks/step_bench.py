"""A session step, this tree against a baseline source tree, side by side in one run (prints figures;
not a timed test): ``Session.step`` in process and the WebSocket round trip at 1 kHz.

    .venv/bin/python -m benchmarks.step_bench --baseline /path/to/other/checkout [--rounds 10]

The baseline is another checkout of coopload with its extensions built in place (``setup.py
build_ext --inplace``); its ``src`` goes first on PYTHONPATH of its processes. The ticks are
stream_bench's (K = 2 iiwa14, observers, arm 1 pushed from 0.2 s, qp/daqp).

1. In process: one worker process per tree, each with its own Session on the same ticks given as
   JSON bytes (what a transport hands the session); blocks of ``--block`` ticks alternate between
   the two, ``--rounds`` times, so both see the same machine load. Per step: the wall time around
   ``Session.step``, and its thread CPU time (time.thread_time: what the step itself costs on a
   loaded machine, without the time the process waited for a core).
2. Network: one ``coopload serve`` worker per tree, both running; this process's client
   (``coopload.client``, JSON and then msgpack frames) alternates blocks of paced 1 kHz ticks
   between the two sessions. Per tick: the round trip at the client.

The load average is read before and after. Writes step.md and step.json under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .stream_bench import ROOT, _load, _stats, _wait_until, stream_setup, PERIOD

_WORKER = r"""
import gc, json, sys, time
import orjson
from benchmarks.stream_bench import stream_setup
from coopload.streaming.session import Session
n = int(sys.argv[1])
spec, ticks = stream_setup(n)
frames = [orjson.dumps(t) for t in ticks]
s = Session(spec)
k = 0
gc.collect(); gc.freeze()
print("ready", flush=True)
for line in sys.stdin:
    m = int(line)
    out = []
    for f in frames[k:k + m]:
        c0, t0 = time.thread_time(), time.perf_counter()
        s.step(f)
        t1, c1 = time.perf_counter(), time.thread_time()
        out.append(((t1 - t0) * 1e6, (c1 - c0) * 1e6))
    k += m
    print(json.dumps(out), flush=True)
"""


def _env(src: Path) -> dict:
    # the tree's package first; benchmarks/ (stream_setup) from this checkout
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(src), str(ROOT)])}


def in_process(trees: dict, rounds: int, block: int, warmup: int = 500) -> dict:
    n = warmup + rounds * block
    procs = {name: subprocess.Popen([sys.executable, "-c", _WORKER, str(n)], env=_env(src), cwd=ROOT,
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for name, src in trees.items()}
    try:
        for p in procs.values():
            assert p.stdout.readline().strip() == "ready"
        times = {name: [] for name in trees}
        cpu = {name: [] for name in trees}
        for r in range(rounds + 1):
            for name, p in procs.items():
                p.stdin.write(f"{warmup if r == 0 else block}\n")
                p.stdin.flush()
                got = json.loads(p.stdout.readline())
                if r:  # round 0: the warm-up
                    times[name] += [w for w, _ in got]
                    cpu[name] += [c for _, c in got]
        return {name: _stats(t, {"cpu_p50_us": float(np.percentile(cpu[name], 50)),
                                 "cpu_p99_us": float(np.percentile(cpu[name], 99))}) for name, t in times.items()}
    finally:
        for p in procs.values():
            p.stdin.close()
            p.wait(timeout=30)


def network(trees: dict, rounds: int, block: int, encoding: str, warmup: int = 300) -> dict:
    from contextlib import ExitStack

    from coopload.client.remote import Client
    from coopload.http import local

    n = warmup + rounds * block
    spec, ticks = stream_setup(n)
    with ExitStack() as stack:
        sessions = {}
        for name, src in trees.items():
            port = stack.enter_context(local.serve(1, env={"PYTHONPATH": _env(src)["PYTHONPATH"],
                                                           "COOPLOAD_SESSION_SPIN_US": "0"}, cwd=src.parent))
            client = stack.enter_context(Client(f"http://127.0.0.1:{port}"))
            sessions[name] = stack.enter_context(client.session(spec, encoding=encoding))
        rtt = {name: [] for name in trees}
        server = {name: [] for name in trees}
        for s in sessions.values():
            for tick in ticks[:warmup]:
                s.step(tick)
        for r in range(rounds):
            for name, s in sessions.items():
                t_slot = time.perf_counter()
                for tick in ticks[warmup + r * block: warmup + (r + 1) * block]:
                    t_slot += PERIOD
                    _wait_until(t_slot)
                    t0 = time.perf_counter()
                    res = s.step(tick)
                    t1 = time.perf_counter()
                    rtt[name].append((t1 - t0) * 1e6)
                    server[name].append(res.compute_us)
                    if t1 > t_slot + PERIOD:
                        t_slot = t1 - PERIOD
    return {name: _stats(rtt[name], {"server_compute_p50_us": float(np.percentile(server[name], 50))})
            for name in trees}


def markdown(res: dict) -> str:
    lines = [f"# A session step side by side ({res['date']})", "",
             f"baseline: {res['baseline']}; this tree: {res['this']}. K = 2 iiwa14, observers, qp/daqp. In process: "
             f"{res['rounds']} alternating blocks of {res['block']} ticks (JSON bytes into Session.step); network: "
             f"{res['rounds']} alternating blocks of {res['net_block']} ticks paced at 1 kHz per encoding.", "",
             "| part | tree | ticks | p50 [µs] | p99 [µs] | p99.9 [µs] | over 1 ms | server compute p50 [µs] | "
             "CPU p50 / p99 [µs] | load average (before → after) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for part, by_tree in res["parts"].items():
        la = res["load_average"][part]
        for tree, p in by_tree.items():
            server = p.get("server_compute_p50_us")
            cpu = f"{p['cpu_p50_us']:.1f} / {p['cpu_p99_us']:.1f}" if "cpu_p50_us" in p else ""
            lines.append(f"| {part} | {tree} | {p['n']} | {p['p50_us']:.1f} | {p['p99_us']:.1f} | {p['p99_9_us']:.1f} | "
                         f"{p['over_1ms']} | {'' if server is None else f'{server:.1f}'} | {cpu} | {la[0]} → {la[1]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="Root of the other checkout (extensions built).")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--block", type=int, default=1000, help="In-process ticks per block (default 1000).")
    ap.add_argument("--net-block", type=int, default=500, help="Network ticks per block (default 500).")
    ap.add_argument("--no-network", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    a = ap.parse_args(argv)
    from .report import now

    trees = {"baseline": a.baseline.resolve() / "src", "this": ROOT / "src"}
    res = {"date": now(), "baseline": str(a.baseline), "this": str(ROOT), "rounds": a.rounds, "block": a.block,
           "net_block": a.net_block, "parts": {}, "load_average": {}}
    load0 = _load()
    res["parts"]["in_process"] = in_process(trees, a.rounds, a.block)
    res["load_average"]["in_process"] = [load0, _load()]
    for enc in () if a.no_network else ("json", "msgpack"):
        load0 = _load()
        res["parts"][f"websocket_{enc}"] = network(trees, a.rounds, a.net_block, enc)
        res["load_average"][f"websocket_{enc}"] = [load0, _load()]
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "step.json").write_text(json.dumps(res, indent=1))
    (a.out / "step.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()

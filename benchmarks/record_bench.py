"""What recording costs a session's step (prints figures; not a timed test): ``coopload bench record``.

    .venv/bin/python -m benchmarks.record_bench [--ticks 20000] [--out results]

The ticks of ``coopload bench stream`` (K = 2 iiwa14, observers, a push on arm 1; stream_bench.py's
``stream_setup``) stepped by two in-process Sessions side by side, one recorded
(coopload/streaming/record.py: the step queues its arrays, a background thread encodes and writes
the MCAP file) and one not, in alternating blocks of 250 ticks so that the machine's load falls on
both alike:

1. back to back (no pause: the writer competes with the steps for the interpreter);
2. paced at 1 kHz (each tick at its slot: the writer works in the gaps, as in a control loop).

Per mode: the step's wall time (p50, p99, p99.9) with and without the recorder, their difference,
the step thread's own CPU time per step (``time.thread_time``: what the hook adds, without the
time the thread waited for a core or the interpreter), and the writer's figures: its thread's CPU
time per tick, ticks recorded, bytes per tick in the file, the time ``close`` waited for the
writer to catch up. The load average is read before and after. Writes record.md and
record.json under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from .stream_bench import PERIOD, _load, stream_setup

BLOCK = 250


def _pcts(us) -> dict:
    us = np.asarray(us, dtype=float)
    return {"n": int(us.size), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "p99_9_us": float(np.percentile(us, 99.9)), "mean_us": float(us.mean())}


def _run(spec, ticks, paced: bool, folder: str) -> dict:
    from coopload.streaming import record
    from coopload.streaming.session import Session

    plain, recorded = Session(spec), Session(spec)
    rec = record.record_session(recorded, os.path.join(folder, f"bench-{'paced' if paced else 'tight'}.mcap"))
    times = {"plain": [], "recorded": []}
    cpu = {"plain": 0.0, "recorded": 0.0}  # the step thread's own CPU time per tick [us]
    load0 = _load()
    for start in range(0, len(ticks), BLOCK):
        for name, s in (("plain", plain), ("recorded", recorded)):
            t_next = time.perf_counter()
            for tick in ticks[start:start + BLOCK]:
                if paced:
                    while time.perf_counter() < t_next:
                        time.sleep(max(0.0, t_next - time.perf_counter() - 50e-6))
                    t_next += PERIOD
                c0, t0 = time.thread_time(), time.perf_counter()
                s.step(tick)
                times[name].append((time.perf_counter() - t0) * 1e6)
                cpu[name] += time.thread_time() - c0
    cpu = {k: v / len(ticks) * 1e6 for k, v in cpu.items()}
    t0 = time.perf_counter()
    summary = rec.close()
    wait = time.perf_counter() - t0
    size = os.path.getsize(summary["path"])
    p, r = _pcts(times["plain"]), _pcts(times["recorded"])
    return {"paced_1khz": paced, "plain": p, "recorded": r,
            "cost_p50_us": r["p50_us"] - p["p50_us"], "cost_mean_us": r["mean_us"] - p["mean_us"],
            "ticks_recorded": summary["ticks"], "not_recorded": summary["not_recorded"],
            "file_bytes_per_tick": size / max(1, summary["ticks"]),
            "message_bytes_per_tick": summary["message_bytes"] / max(1, summary["ticks"]),
            "writer_cpu_us_per_tick": summary["writer_cpu_s"] / max(1, summary["ticks"]) * 1e6,
            "step_thread_cpu_us_per_tick": cpu,
            "close_wait_s": wait, "load_before": load0, "load_after": _load()}


def measure(n_ticks: int = 20000) -> dict:
    spec, ticks = stream_setup(n_ticks)
    with tempfile.TemporaryDirectory() as folder:
        modes = [_run(spec, ticks, False, folder), _run(spec, ticks[: max(BLOCK * 2, n_ticks // 4)], True, folder)]
    return {"ticks": n_ticks, "block": BLOCK, "modes": modes}


def markdown(res: dict) -> str:
    lines = ["| mode | step p50 plain / recorded [µs] | p99 | p99.9 | cost p50 [µs] | mean cost [µs] | "
             "step thread CPU/tick plain / recorded [µs] | writer CPU/tick [µs] | recorded | file B/tick | "
             "close wait [s] | load |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in res["modes"]:
        p, r = m["plain"], m["recorded"]
        lines.append(f"| {'paced 1 kHz' if m['paced_1khz'] else 'back to back'} ({p['n']} ticks each) | "
                     f"{p['p50_us']:.1f} / {r['p50_us']:.1f} | {p['p99_us']:.1f} / {r['p99_us']:.1f} | "
                     f"{p['p99_9_us']:.1f} / {r['p99_9_us']:.1f} | {m['cost_p50_us']:+.1f} | {m['cost_mean_us']:+.1f} | "
                     f"{m['step_thread_cpu_us_per_tick']['plain']:.1f} / {m['step_thread_cpu_us_per_tick']['recorded']:.1f}"
                     f" | {m['writer_cpu_us_per_tick']:.1f} | "
                     f"{m['ticks_recorded']} ({m['not_recorded']} not) | {m['file_bytes_per_tick']:.0f} | "
                     f"{m['close_wait_s']:.2f} | {m['load_before'][0]:.2f} -> {m['load_after'][0]:.2f} |")
    return "\n".join(lines)


def write(res: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "record.json").write_text(json.dumps(res, indent=2))
    (out / "record.md").write_text("# What recording costs a session step\n\n" + markdown(res) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20000)
    ap.add_argument("--out", type=Path, default=Path("results"))
    args = ap.parse_args()
    res = measure(args.ticks)
    write(res, args.out)
    print(markdown(res))


if __name__ == "__main__":
    main()

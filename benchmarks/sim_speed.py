"""Speed of the MuJoCo validation loop: the ``paper`` scenario (120 s at 1 kHz) with the QP
deciding alpha every tick (``Allocator.allocate`` each tick). Target: >= 30x real time on a quiet
machine; the load average is printed with every figure.

    .venv/bin/python benchmarks/sim_speed.py [--duration 120] [--repeats 3] [--solver daqp]
                                             [--run qp] [--controller auto] [--json]
    .venv/bin/python benchmarks/sim_speed.py --parts [--json]
    .venv/bin/python benchmarks/sim_speed.py --split [--json]
    .venv/bin/python benchmarks/sim_speed.py --baseline DIR [--rounds 3] [--duration 120] [--run qp]

Prints the wall time, real-time factor and microseconds per tick, and which path the allocator
and the controller's law run (COOPLOAD_NO_KERNEL=1: both numpy; ``--controller numpy``: the
controller's numpy law and weld probe, the allocator unchanged, for an A/B against the compiled one).
``--parts``: the two compiled pieces alone (the law's tick, the weld probe's read), each against its
numpy twin in one run, microseconds per call (``sim.bench.measure_controller_parts``).
``--split``: where a tick goes, every part of the loop timed alone as the loop calls it, next to the loop's
CPU time per tick; what the parts leave is the loop's own Python and what the parts cost more in the run
(``sim.bench.measure_tick_split``).
``--baseline DIR``: this tree's loop against DIR's (a checkout with its own ``.venv``, e.g. today's main),
the trees alternating run by run in fresh interpreters (``side_by_side``); wall and CPU time of the loop.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from coopload.sim.bench import measure_controller_parts, measure_real_time_factor, measure_tick_split  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# runs in the measured tree (cwd = its root), with that tree's own package: the loop's wall time (as the
# run reports it) and its CPU time (thread_time around Simulation._loop: what other processes on the
# cores take from it does not count)
PROBE = r"""
import json, sys, time
from coopload.sim.scenarios import get, shortened
run, duration = sys.argv[1], float(sys.argv[2])
sc = get("paper")
if duration != sc.duration:
    sc = shortened(sc, sc.push_start, min(sc.push_end, duration), duration)
sim = sc.simulation(next(r for r in sc.runs if r.name == run))
loop, cpu = sim._loop, []
def timed(*a):
    c0 = time.thread_time()
    wall = loop(*a)
    cpu.append(time.thread_time() - c0)
    return wall
sim._loop = timed
res = sim.execute()
n = len(res.t)
print(json.dumps({"sim_time_s": sc.duration, "wall_time_s": res.wall_time_s, "cpu_time_s": cpu[0],
                  "real_time_factor": sc.duration / res.wall_time_s, "cpu_real_time_factor": sc.duration / cpu[0],
                  "us_per_tick": res.wall_time_s / n * 1e6, "cpu_us_per_tick": cpu[0] / n * 1e6}))
"""


def _probe(tree: Path, run: str, duration: float) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "COOPLOAD_NO_KERNEL")}
    res = subprocess.run([str(tree / ".venv" / "bin" / "python"), "-c", PROBE, run, repr(duration)], cwd=tree,
                         env=env, capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"{tree}: paper/{run}: {res.stderr.strip()[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def side_by_side(baseline: Path, run: str = "qp", duration: float = 120.0, rounds: int = 3) -> dict:
    """paper/``run`` in this tree and in ``baseline`` (a checkout with its own .venv), alternating, ``rounds``
    runs each, every run in a fresh interpreter of its tree's venv (a change in the machine's load falls on
    both). Returns {trees: {baseline, this: {runs: [...], best: ...}}, speedup (best wall RTF, this over
    baseline), cpu_speedup, load_average (1 min, before and after each round), measured_at}."""
    trees = {"baseline": Path(baseline).resolve(), "this": ROOT}
    got = {name: [] for name in trees}
    loads = [os.getloadavg()[0]]
    for i in range(rounds):
        order = list(trees.items()) if i % 2 == 0 else list(trees.items())[::-1]
        for name, tree in order:
            got[name].append(_probe(tree, run, duration))
        loads.append(os.getloadavg()[0])
    out = {}
    for name, runs in got.items():
        best = max(runs, key=lambda r: r["real_time_factor"])
        best_cpu = max(r["cpu_real_time_factor"] for r in runs)
        out[name] = {"tree": str(trees[name]), "runs": runs, "best_real_time_factor": best["real_time_factor"],
                     "best_us_per_tick": best["us_per_tick"], "best_cpu_real_time_factor": best_cpu}
    b, t = out["baseline"], out["this"]
    return {"scenario": "paper", "run": run, "duration_s": duration, "rounds": rounds, "trees": out,
            "speedup": t["best_real_time_factor"] / b["best_real_time_factor"],
            "cpu_speedup": t["best_cpu_real_time_factor"] / b["best_cpu_real_time_factor"],
            "cpu_count": os.cpu_count(), "load_average": loads,
            "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def side_by_side_markdown(res: dict) -> str:
    lines = [f"paper/{res['run']}, {res['duration_s']:.0f} s simulated, this tree against {res['trees']['baseline']['tree']}, "
             f"{res['rounds']} alternating runs each ({res['measured_at']}, {res['cpu_count']} cores, load average "
             f"{' -> '.join(f'{x:.2f}' for x in res['load_average'])}).", "",
             "| tree | real-time factor (best, wall) | us per tick (best) | real-time factor (best, loop CPU time) "
             "| every run's wall RTF |", "|---|---|---|---|---|"]
    for name in ("baseline", "this"):
        r = res["trees"][name]
        runs = ", ".join(f"{x['real_time_factor']:.1f}" for x in r["runs"])
        lines.append(f"| {name} | {r['best_real_time_factor']:.1f}x | {r['best_us_per_tick']:.1f} | "
                     f"{r['best_cpu_real_time_factor']:.1f}x | {runs} |")
    lines += ["", f"this / baseline: {res['speedup']:.3f}x (wall), {res['cpu_speedup']:.3f}x (CPU time)"]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds (default 120)")
    ap.add_argument("--repeats", type=int, default=3, help="runs; the best is reported (default 3)")
    ap.add_argument("--solver", default="daqp")
    ap.add_argument("--run", default="qp", choices=("none", "analytic", "qp"))
    ap.add_argument("--controller", default="auto", choices=("auto", "compiled", "numpy"),
                    help="the controller's law: compiled when built (auto), or forced")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--parts", action="store_true", help="time the compiled law and weld read against numpy")
    ap.add_argument("--split", action="store_true", help="time every part of a tick alone, next to a whole tick")
    ap.add_argument("--baseline", type=Path, help="also run DIR's loop (a checkout with its own .venv), alternating")
    ap.add_argument("--rounds", type=int, default=3, help="with --baseline: runs of each tree (default 3)")
    a = ap.parse_args(argv)
    if a.parts:
        return _parts(a.json)
    if a.split:
        return _split(a.json)
    if a.duration <= 0 or a.repeats < 1 or a.rounds < 1:
        ap.error("--duration must be > 0, --repeats and --rounds >= 1")
    if a.baseline is not None:
        if not (a.baseline / ".venv" / "bin" / "python").exists():
            ap.error(f"--baseline: no {a.baseline / '.venv' / 'bin' / 'python'}")
        r = side_by_side(a.baseline, a.run, a.duration, a.rounds)
        print(json.dumps(r, indent=2) if a.json else side_by_side_markdown(r))
        return 0
    compiled = {"auto": None, "compiled": True, "numpy": False}[a.controller]
    try:
        r = measure_real_time_factor("paper", a.run, a.duration, a.solver, repeats=a.repeats, compiled=compiled)
    except RuntimeError as exc:  # --controller compiled without the built extension
        ap.error(str(exc))
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"paper/{a.run} (allocator {r['allocator_path']}, controller {r['controller_path']}, solver "
              f"{a.solver}): {r['sim_time_s']:.0f} s "
              f"simulated in {r['wall_time_s']:.2f} s (best of {a.repeats}) -> {r['real_time_factor']:.1f}x real "
              f"time, {r['us_per_tick']:.1f} us/tick on {r['cpu_count']} cores (load average "
              f"{r['load_average_1min']:.2f} before, {r['load_average_end']:.2f} after)")
    return 0


def _parts(as_json: bool) -> int:
    try:
        r = measure_controller_parts()
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    for part in ("law_tick", "weld_read"):
        c, n = r[f"{part}_compiled_us"], r[f"{part}_numpy_us"]
        print(f"{part:9s} compiled {c:7.2f} us  numpy {n:7.2f} us  ({n / c:.0f}x, {n - c:.1f} us a tick)")
    print(f"best of {r['rounds']} rounds of {r['calls']} calls on {r['cpu_count']} cores (load average "
          f"{r['load_average_1min']:.2f} before, {r['load_average_end']:.2f} after)")
    return 0


def _split(as_json: bool) -> int:
    r = measure_tick_split()
    if as_json:
        print(json.dumps(r, indent=2))
        return 0
    print(split_markdown(r))
    return 0


def split_markdown(r: dict) -> str:
    """``measure_tick_split``'s result as a table: us per call and the share of a tick."""
    tick = r["tick_cpu_us"]
    lines = [f"paper/qp: a tick {tick:.1f} us of CPU (best of {r['rounds'] // 2 + 1} runs of {r['duration_s']:.0f} s); "
             f"each part alone, best of {r['rounds']} rounds of {r['calls']} calls ({r['measured_at']}, "
             f"{r['cpu_count']} cores, load average {r['load_average_1min']:.2f} -> {r['load_average_end']:.2f}).", "",
             "| part | us per call | share of the tick |", "|---|---|---|"]
    for name, us in r["parts_us"].items():
        share = us / 2 if name == "push_us" else us  # the push acts on half the run's ticks
        lines.append(f"| {name[:-3]} | {us:.2f} | {100 * share / tick:.0f} % |")
    lines.append(f"| the rest (the loop's own Python; what the parts cost more on the run's states, with caches "
                 f"the other parts evicted) | {r['rest_us']:.2f} | {100 * r['rest_us'] / tick:.0f} % |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())

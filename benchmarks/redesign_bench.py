"""This tree against another checkout, side by side in one run (prints figures; not a timed test):
the hot path per regime, the session step in process, and the simulation's real-time factor.

    coopload bench baseline --baseline DIR [--rounds 3] [--quick]
    .venv/bin/python -m benchmarks.redesign_bench --baseline DIR

DIR is a checkout with its own ``.venv`` (e.g. ``git worktree add /tmp/base main`` and its
``bash scripts/setup.sh``). Each measurement runs in a fresh interpreter of that tree's venv, with
that tree's own benchmarks/ (the same seeded problems, whatever the package layout), and the trees
alternate round by round so that a change in the machine's load falls on both.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("hot", "session", "sim")

# runs in the measured tree (cwd = its root), whichever layout it has
PROBE = r"""
import gc, json, sys, time
sys.path.insert(0, ".")
part, quick = sys.argv[1], sys.argv[2] == "1"

from benchmarks.breakdown import _best_us as best_us  # both layouts have it

out = {}
if part == "hot":
    from benchmarks import family
    fam = family.generate(per_regime=4 if quick else 12, seed=0, regimes=family.FEASIBLE_REGIMES)
    by = {}
    for p in fam["problems"]:
        by.setdefault(p["id"].rsplit("-", 1)[0], []).append(p)
    gc.disable()
    for regime, probs in by.items():
        times = []
        for p in probs:
            alloc = family.make_allocator(p)
            arrays = family.tick_arrays(p)
            family.call(alloc, p, arrays)
            times.append(best_us(lambda: family.call(alloc, p, arrays), 50 if quick else 200))
        out[regime] = sorted(times)[len(times) // 2]
elif part == "session":
    from benchmarks import stream_bench
    spec, ticks = stream_bench.stream_setup(1200 if quick else 4000)
    stats, _ = stream_bench.in_process(spec, ticks)
    out["p50"] = stats["p50_us"]
elif part == "sim":
    try:
        from coopload.sim.bench import measure_real_time_factor
    except ImportError:
        from sim.bench import measure_real_time_factor
    r = measure_real_time_factor("paper", "qp", duration=5.0 if quick else 20.0)
    out["rtf"] = r["real_time_factor"]
print(json.dumps(out))
"""


def _probe(tree: Path, part: str, quick: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "COOPLOAD_NO_KERNEL")}
    env.setdefault("MUJOCO_GL", "egl")
    res = subprocess.run([str(tree / ".venv" / "bin" / "python"), "-c", PROBE, part, "1" if quick else "0"],
                         cwd=tree, env=env, capture_output=True, text=True, timeout=1800)
    if res.returncode != 0:
        raise RuntimeError(f"{tree}: {part}: {res.stderr.strip()[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def measure(baseline: Path, rounds: int = 3, quick: bool = False, parts=PARTS) -> dict:
    trees = {"baseline": baseline.resolve(), "this": ROOT}
    got = {name: {part: [] for part in parts} for name in trees}
    loads = [os.getloadavg()[0]]
    for _ in range(rounds):
        for part in parts:
            for name, tree in trees.items():
                got[name][part].append(_probe(tree, part, quick))
        loads.append(os.getloadavg()[0])
    rows = []
    for part in parts:
        keys = got["this"][part][0].keys()
        for key in keys:
            base = statistics.median(r[key] for r in got["baseline"][part])
            this = statistics.median(r[key] for r in got["this"][part])
            unit = {"hot": "us", "session": "us", "sim": "x real time"}[part]
            # time: this/baseline (lower is better); real-time factor: baseline/this
            ratio = this / base if part != "sim" else base / this
            rows.append({"part": part, "what": key, "unit": unit, "baseline": base, "this": this,
                         "cost_ratio": ratio})
    return {"baseline": str(trees["baseline"]), "this": str(ROOT), "rounds": rounds, "quick": quick,
            "load_average": loads, "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "rows": rows}


def markdown(res: dict) -> str:
    lines = [f"This tree against {res['baseline']}, median of {res['rounds']} alternating rounds "
             f"({res['measured_at']}, load average {' → '.join(f'{x:.1f}' for x in res['load_average'])}).", "",
             "| part | what | baseline | this | cost ratio (this/baseline) |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['part']} | {r['what']} | {r['baseline']:.2f} {r['unit']} | {r['this']:.2f} {r['unit']} "
                     f"| {r['cost_ratio']:.3f} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    args = ap.parse_args(argv)
    print(markdown(measure(args.baseline, args.rounds, args.quick, tuple(args.parts))))


if __name__ == "__main__":
    main(sys.argv[1:])

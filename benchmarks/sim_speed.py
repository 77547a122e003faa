"""Speed of the MuJoCo validation loop: the ``paper`` scenario (120 s at 1 kHz) with the QP
deciding alpha every tick (``Allocator.allocate`` each tick). Target: >= 30x real time on a quiet
machine; the load average is printed with every figure.

    .venv/bin/python benchmarks/sim_speed.py [--duration 120] [--repeats 3] [--solver daqp]
                                             [--run qp] [--controller auto] [--json]
    .venv/bin/python benchmarks/sim_speed.py --parts [--json]

Prints the wall time, real-time factor and microseconds per tick, and which path the allocator
and the controller's law run (COOPLOAD_NO_KERNEL=1: both numpy; ``--controller numpy``: the
controller's numpy law and weld probe, the allocator unchanged, for an A/B against the compiled one).
``--parts``: the two compiled pieces alone (the law's tick, the weld probe's read), each against its
numpy twin in one run, microseconds per call (``sim.bench.measure_controller_parts``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from coopload.sim.bench import measure_controller_parts, measure_real_time_factor  # noqa: E402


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
    a = ap.parse_args(argv)
    if a.parts:
        return _parts(a.json)
    if a.duration <= 0 or a.repeats < 1:
        ap.error("--duration must be > 0 and --repeats >= 1")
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


if __name__ == "__main__":
    sys.exit(main())

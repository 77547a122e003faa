"""Cost of a capacity query (allocator/capacity.py), per path: prints a table.

    .venv/bin/python -m benchmarks.capacity_bench [--directions N]

Cases: the paper's iiwa14 pair with its limits (K = 2: s_full by the ratio test) and a K = 3
explicit-Jacobian set-up with torque and internal limits (internal-wrench freedom y: s_full from
the polytope for force directions, LPs for 6-D ones). Each figure is the median of 5 runs; the load
average is printed with them, since the development machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from allocator.capacity import CapacityModel, fibonacci_directions, force_polytope, highs_version
from allocator.schema import AllocationRequest

ROOT = Path(__file__).resolve().parents[1]


def three_arms(seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    arms = []
    for i, grasp in enumerate(([-0.3, 0.0, 0.0], [0.3, 0.1, 0.0], [0.0, -0.25, 0.05])):
        arms.append({"name": f"arm{i + 1}", "grasp": grasp, "jacobian": rng.normal(scale=0.4, size=(6, 7)).tolist(),
                     "bias": rng.uniform(-3, 3, 7).tolist(), "torque_limit": rng.uniform(40, 80, 7).tolist()})
    arms[0]["internal_limit"] = {"force": 1e5, "torque": 1e5}
    return {"desired_wrench": {"force": [0.0, 0.0, 30.0], "torque": [0.0, 0.5, 0.0]},
            "internal_limit": {"force": [60.0, 60.0, 40.0], "torque": [None, 12.0, 15.0]}, "arms": arms}


def _median(fn, runs: int = 5) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(n_directions: int = 256) -> list[dict]:
    cases = {"iiwa14 pair, K = 2": json.loads((ROOT / "examples" / "paper_iiwa_limits.json").read_text()),
             "explicit, K = 3": three_arms()}
    force = fibonacci_directions(n_directions)
    rng = np.random.default_rng(0)
    six = rng.normal(size=(min(n_directions, 64), 6))
    rows = []
    for name, req in cases.items():
        request = AllocationRequest.model_validate(req)
        build = _median(lambda: CapacityModel(request, 0))
        model = CapacityModel(request, 0)
        poly_t = _median(lambda: force_polytope(model), 3)
        poly = force_polytope(model)
        model.polytope()  # s_full's polytope path, built once per model
        full = _median(lambda: model.evaluate(force, s_any=False)) / len(force)
        lp_full = _median(lambda: model.evaluate(six, s_any=False, method="lp"), 3) / len(six)
        any_ = _median(lambda: model.evaluate(six, method="lp"), 3) / len(six)
        alpha = _median(lambda: model.alpha(force[:64], 25.0)) / 64
        rows.append({"case": name, "rows": len(model.row_names), "y": model.ny, "build_ms": build * 1e3,
                     "polytope_ms": poly_t * 1e3, "vertices": len(poly.vertices), "faces": len(poly.b),
                     "support_lps": poly.lps, "s_full_force_us": full * 1e6,
                     "s_full_method": model.evaluate(force[:1], s_any=False)[0].method,
                     "s_full_lp_us": lp_full * 1e6, "s_full_and_any_lp_us": any_ * 1e6, "alpha_us": alpha * 1e6})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--directions", type=int, default=256)
    args = ap.parse_args()
    before = os.getloadavg()
    rows = measure(args.directions)
    after = os.getloadavg()
    print(f"HiGHS {highs_version()}; load average {before[0]:.2f} {before[1]:.2f} {before[2]:.2f} -> "
          f"{after[0]:.2f} {after[1]:.2f} {after[2]:.2f}")
    print("| case | rows | y | model build [ms] | polytope [ms] (vertices, faces, LPs) | s_full per force "
          "direction [us] | s_full by LP [us] | s_full + s_any by LP [us] | alpha* (QP) [us] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['rows']} | {r['y']} | {r['build_ms']:.1f} | {r['polytope_ms']:.1f} "
              f"({r['vertices']}, {r['faces']}, {r['support_lps']}) | {r['s_full_force_us']:.1f} "
              f"({r['s_full_method']}) | {r['s_full_lp_us']:.0f} | {r['s_full_and_any_lp_us']:.0f} | "
              f"{r['alpha_us']:.1f} |")


if __name__ == "__main__":
    main()

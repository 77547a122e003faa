"""Per-tick cost of the object_rotation input (issue 18: it must be a rotation).

``Allocator.allocate`` on the paper's two iiwa14 arms (examples/paper_iiwa_limits.json, the QP with
its limits), the compiled kernel and the numpy path, each tick given a rotation matrix or None
(identity: no matrix to copy or check). The two are interleaved tick by tick in one run, so the
difference is the cost of taking a matrix (copy and check) on the same machine state.

    .venv/bin/python -m benchmarks.rotation_check [--ticks 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from allocator import service
from allocator.grasp import rotation_from_quaternion
from allocator.schema import AllocationRequest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "paper_iiwa_limits.json"


def _ticks(alloc, args_rot, args_none, n: int) -> tuple[list[float], list[float]]:
    with_rot, without = [], []
    clock = time.perf_counter
    for _ in range(n):
        t0 = clock()
        alloc.allocate(*args_rot)
        t1 = clock()
        alloc.allocate(*args_none)
        t2 = clock()
        with_rot.append((t1 - t0) * 1e6)
        without.append((t2 - t1) * 1e6)
    return with_rot, without


def run(n: int) -> list[dict]:
    req = AllocationRequest.model_validate(json.loads(EXAMPLE.read_text()))
    configs, grasps, jacobians, biases, disturbances = service.resolve(req)
    rot = rotation_from_quaternion([1.0, 0.0, 0.0, 0.0])  # the example's orientation, as a matrix
    desired = service._wrench_vec(req.desired_wrench)
    out = []
    for path in ("compiled", "numpy"):
        alloc = _allocator(req, configs)
        if path == "numpy":
            alloc._kernel = None
        elif alloc._kernel is None:
            continue
        base = (desired, grasps, disturbances, jacobians, biases)
        r = alloc.allocate(*base, rot)
        assert r.status == "optimal", r.status
        _ticks(alloc, (*base, rot), (*base, None), max(n // 10, 100))  # warm-up
        with_rot, without = _ticks(alloc, (*base, rot), (*base, None), n)
        out.append({"path": path, "ticks": n, "median_rotation_us": statistics.median(with_rot),
                    "median_identity_us": statistics.median(without),
                    "difference_us": statistics.median(np.subtract(with_rot, without).tolist())})
    return out


def _allocator(req, configs):
    # a fresh Allocator (not the service's cached one), so that one path's kernel can be switched off
    from allocator.core import Allocator

    il = req.internal_limit
    internal = None if il is None else (tuple(service._limit3(il.force)), tuple(service._limit3(il.torque)))
    return Allocator(configs, method=req.method, solver=req.solver, internal_limit=internal)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")
    for row in run(args.ticks):
        print(f"{row['path']:<9} {row['ticks']} ticks: median {row['median_rotation_us']:.2f} us with a rotation "
              f"matrix, {row['median_identity_us']:.2f} us with None; per-tick difference (median) "
              f"{row['difference_us']:.2f} us")
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f}")


if __name__ == "__main__":
    main()

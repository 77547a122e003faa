"""Per-tick cost of the input checks of issue 18, measured side by side in one run.

1. ``Allocator.allocate`` on the paper's two iiwa14 arms (examples/paper_iiwa_limits.json: the QP
   with its limits), compiled kernel and numpy path, each tick given the object rotation as a
   matrix (copied and checked: orthonormal, det +1) or None (identity: nothing to copy or check),
   interleaved tick by tick.
2. ``service.allocate_json`` on that request (the robot arms' kinematics and q check included).
3. ``Session.step`` at rest at the paper's pose (two iiwa14, a push on arm 1, wrist wrenches
   given), and in the same run the checks it now makes per tick, each timed alone: the joints
   against their position limits (both arms), the grasp-distance warnings, the grasp-load trap's
   and the tick quaternion's warnings.

Run it on two trees (before / after a change) on one machine to compare whole ticks; within one
run, the parts show what each check costs.

    .venv/bin/python -m benchmarks.input_checks [--ticks 20000]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from coopload.service import allocate as service
from coopload.core.allocator import Allocator
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming.session import Session

ROOT = Path(__file__).resolve().parents[1]
LIMITS = ROOT / "examples" / "paper_iiwa_limits.json"
PAPER = ROOT / "examples" / "paper_iiwa.json"
PUSH = np.array([3.0, -2.0, 25.0, 0.4, -0.3, 0.2])  # on arm 1 [N, N*m]
WRIST = [np.array([0.0, 0.0, 16.95, 0.0, 1.0, 0.0]), np.array([0.0, 0.0, 16.95, 0.0, -1.0, 0.0])]


def _median_us(fn, n: int) -> float:
    clock, out = time.perf_counter, []
    for _ in range(n):
        t0 = clock()
        fn()
        out.append((clock() - t0) * 1e6)
    return statistics.median(out)


def allocate_rows(n: int) -> list[dict]:
    req = AllocationRequest.model_validate(json.loads(LIMITS.read_text()))
    r = service.resolve(req)
    configs, grasps, jacobians, biases, dist = r.configs, r.grasps, r.jacobians, r.biases, r.disturbances
    il = req.internal_limit
    internal = (tuple(service._limit3(il.force)), tuple(service._limit3(il.torque)))
    base = (service.wrench_vector(req.desired_wrench), grasps, dist, jacobians, biases)
    rows = []
    for path in ("compiled", "numpy"):
        alloc = Allocator(configs, solver=req.solver, internal_limit=internal)  # fresh: its kernel can go
        if path == "numpy":
            alloc._kernel = None
        elif alloc._kernel is None:
            continue
        with_rot, without, clock = [], [], time.perf_counter
        rot = np.eye(3)  # the example's orientation, as a matrix (made once: not timed)
        for i in range(n + n // 10):  # the first tenth warms up
            t0 = clock()
            alloc.allocate(*base, rot)
            t1 = clock()
            alloc.allocate(*base, None)
            t2 = clock()
            if i >= n // 10:
                with_rot.append((t1 - t0) * 1e6)
                without.append((t2 - t1) * 1e6)
        rows.append({"what": f"allocate, {path}", "matrix_us": statistics.median(with_rot),
                     "none_us": statistics.median(without),
                     "difference_us": statistics.median(np.subtract(with_rot, without).tolist())})
    return rows


def service_rows(n: int) -> list[dict]:
    """``service.allocate_json`` on the validated robot-arm request (POST /v1/allocate's work after
    parsing: kinematics, the q check, the allocation, the warnings, the JSON)."""
    req = AllocationRequest.model_validate(json.loads(LIMITS.read_text()))
    service.allocate_json(req)
    return [{"what": "service.allocate_json", "median_us": _median_us(lambda: service.allocate_json(req), n)}]


def _ticks(n: int, dt: float = 0.001) -> tuple[dict, list[dict]]:
    paper = json.loads(PAPER.read_text())
    spec = {"method": "qp", "solver": "daqp", "observer": {"gain": 50.0, "threshold": 0.5},
            "arms": [{"name": a["name"], "robot": a["robot"], "base": a["base"]} for a in paper["arms"]]}
    req = AllocationRequest.model_validate(paper)
    arms = []
    for i, a in enumerate(req.arms):
        st = service.arm_kinematics(a, i).state(a.q)
        tau = st.bias + st.jacobian.T @ WRIST[i] - (st.jacobian.T @ PUSH if i == 0 else 0.0)
        arms.append({"q": list(a.q), "dq": [0.0] * 7, "tau": tau.tolist(),
                     "wrist_wrench": {"force": WRIST[i][:3].tolist(), "torque": WRIST[i][3:].tolist()}})
    return spec, [{"seq": k, "t": k * dt, "desired_wrench": paper["desired_wrench"],
                   "object_position": paper["object_position"], "arms": arms} for k in range(n)]


def session_rows(n: int) -> list[dict]:
    spec, ticks = _ticks(n + n // 10)
    s = Session(spec)
    times, clock = [], time.perf_counter
    for i, tick in enumerate(ticks):
        t0 = clock()
        r = s.step(tick)
        if i >= n // 10:
            times.append((clock() - t0) * 1e6)
    assert r.status == "optimal" and r.arms[0].hit, (r.status, r.warnings)
    rows = [{"what": "Session.step (whole tick)", "median_us": statistics.median(times)}]
    # the checks the tick now makes, alone (absent on a tree without them)
    arms = getattr(s, "_arms", [])
    q = [np.array(t["q"], dtype=float) for t in ticks[0]["arms"]]
    parts = {
        "joints_past_limits, both arms": (lambda: [a.kin.joints_past_limits(qi) for a, qi in zip(arms, q)])
        if arms and hasattr(arms[0].kin, "joints_past_limits") else None,
        "grasp-distance warnings": (lambda: service._grasp_warnings(s.request, s._pattern((True, False))[0],
                                                                    np.array([[-0.25, 0, 0], [0.25, 0, 0]])))
        if hasattr(service, "_grasp_warnings") else None,
        "grasp-load trap warnings": (lambda: s._tick_warnings(s._quat, [(None, None)] * len(arms)))
        if hasattr(s, "_tick_warnings") else None,
    }
    for name, fn in parts.items():
        if fn is not None:
            fn()
            rows.append({"what": name, "median_us": _median_us(fn, n)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=20000)
    args = parser.parse_args()
    load = lambda: " ".join(f"{x:.2f}" for x in os.getloadavg())  # noqa: E731
    print(f"load average {load()}; allocator from {Path(service.__file__).parent}")
    for row in allocate_rows(args.ticks):
        print(f"{row['what']:<32} median {row['matrix_us']:8.2f} us with a rotation matrix, {row['none_us']:8.2f} us "
              f"with None; per-tick difference (median) {row['difference_us']:.2f} us")
    for row in service_rows(args.ticks) + session_rows(args.ticks):
        print(f"{row['what']:<32} median {row['median_us']:8.2f} us")
    print(f"load average {load()}")


if __name__ == "__main__":
    main()

"""Cost of a capacity query (coopload/capacity/polytope.py), per path, and the force polytope beside
pycapacity's: prints the tables (``coopload bench capacity`` also writes them to results/).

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
from dataclasses import replace
from pathlib import Path

import numpy as np

from coopload.capacity.polytope import CapacityModel, fibonacci_directions, force_polytope, highs_version
from coopload.service.schemas.allocation import AllocationRequest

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


# -- the force polytope against pycapacity (K = 2, one compensating arm, torque limits only) ------------


def iiwa_pair() -> dict:
    """The paper's iiwa14 pair at its rated torques, no internal limit: arm 1 disturbed, arm 2 compensates."""
    return json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())


def random_pair(seed: int = 0) -> dict:
    """Two explicit 6 x 7 Jacobians (seeded), torque limits only: arm 1 disturbed, arm 2 compensates."""
    rng = np.random.default_rng(seed)
    arms = [{"name": f"arm{i + 1}", "grasp": grasp, "jacobian": rng.normal(scale=0.4, size=(6, 7)).tolist(),
             "bias": rng.uniform(-3, 3, 7).tolist(), "torque_limit": rng.uniform(40, 80, 7).tolist()}
            for i, grasp in enumerate(([-0.3, 0.0, 0.0], [0.3, 0.1, 0.0]))]
    arms[0]["disturbance"] = {"force": [0.0, 0.0, 10.0], "torque": [0.0, 0.0, 0.0]}
    return {"desired_wrench": {"force": [0.0, 0.0, 30.0], "torque": [0.0, 0.5, 0.0]}, "arms": arms}


def pycapacity_problem(request: AllocationRequest, d: int = 0):
    """pycapacity's force_polytope inputs for the same set, from the request's physics alone (not the
    capacity model's rows): the compensating arm c cancels F_d^ext = [f; 0] on the object, so
    N_c = -[f; (r_d - r_c) x f] and tau_c = tau_c0 + J_c^T N_c, tau_c0 its torques at the nominal share.
    Returns (Jacobian (3, n), t_max, t_min, t_bias)."""
    from coopload.service.allocate import allocator_for, resolve

    r = resolve(request)
    configs, grasps, jacobians, biases = r.configs, r.grasps, r.jacobians, r.biases
    c = next(i for i in range(len(configs)) if i != d)
    r = np.asarray(grasps[d]) - np.asarray(grasps[c])
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    jac = -(np.asarray(jacobians[c]).T @ np.vstack([np.eye(3), skew])).T
    configs[d] = replace(configs[d], compensates=False)
    nominal = allocator_for(request, configs).allocate(
        np.r_[request.desired_wrench.force, request.desired_wrench.torque], grasps, None, jacobians, biases)
    limit = np.asarray(configs[c].torque_limit, dtype=float)
    return jac, limit, -limit, np.asarray(nominal.torques[c])


def _planes(vertices: np.ndarray, tol: float):
    """The distinct facet planes (unit normal, offset) of the hull of ``vertices``."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(vertices).equations
    planes: list = []
    for e in eq:
        if not any(np.abs(e[:3] - p[:3]).max() < 1e-6 and abs(e[3] - p[3]) <= tol for p in planes):
            planes.append(e)
    return np.array(planes)


def _vertex_error(vertices: np.ndarray, jac, t_max, t_min, t_bias) -> float:
    """Largest distance [N] of a vertex from the exact vertex of the torque planes through it (its
    least-squares point): the rows tau = t_bias + J^T f at a bound within 1e-9 (of the largest offset) of it."""
    a = np.vstack([jac.T, -jac.T])
    b = np.concatenate([t_max - t_bias, t_bias - t_min])
    norm = np.linalg.norm(a, axis=1)
    a, b = a / norm[:, None], b / norm
    worst = 0.0
    for v in vertices:
        on = np.abs(a @ v - b) <= 1e-9 * max(1.0, float(np.abs(b).max()))
        worst = max(worst, float(np.linalg.norm(np.linalg.lstsq(a[on], b[on], rcond=None)[0] - v)))
    return worst


def against_pycapacity(runs: int = 21) -> list[dict]:
    """coopload's force polytope and pycapacity's (faces included) on the same set, timed side by side
    (interleaved, median of ``runs``): vertex gap (Hausdorff) [N], faces, each one's vertex error [N]."""
    from pycapacity.robot import force_polytope as pyc_polytope

    rows = []
    for name, req in (("iiwa14 pair", iiwa_pair()), ("random 6x7 pair", random_pair())):
        request = AllocationRequest.model_validate(req)
        model = CapacityModel(request, 0)
        args = pycapacity_problem(request, 0)
        ours_t, theirs_t = [], []
        for _ in range(runs):
            t0 = time.perf_counter()
            ours = force_polytope(model)
            t1 = time.perf_counter()
            theirs = pyc_polytope(*args, options={"calculate_faces": True})
            t2 = time.perf_counter()
            ours_t.append(t1 - t0)
            theirs_t.append(t2 - t1)
        pv = np.asarray(theirs.vertices, dtype=float).T
        gap = max(max(np.linalg.norm(pv - v, axis=1).min() for v in ours.vertices),
                  max(np.linalg.norm(ours.vertices - v, axis=1).min() for v in pv))
        tol = 1e-6 * max(1.0, float(np.abs(pv).max()))
        rows.append({"case": name, "coopload_ms": statistics.median(ours_t) * 1e3,
                     "pycapacity_ms": statistics.median(theirs_t) * 1e3,
                     "ratio": statistics.median(ours_t) / statistics.median(theirs_t),
                     "vertices": len(ours.vertices), "pycapacity_vertices": len(_unique_rows(pv, tol)),
                     "faces": len(ours.b), "pycapacity_faces": len(_planes(pv, tol)), "vertex_gap_n": gap,
                     "coopload_vertex_error_n": _vertex_error(ours.vertices, *args),
                     "pycapacity_vertex_error_n": _vertex_error(pv, *args), "method": ours.status})
    return rows


def _unique_rows(pts: np.ndarray, tol: float) -> np.ndarray:
    keep: list = []
    for p in pts:
        if not any(np.abs(p - q).max() <= tol for q in keep):
            keep.append(p)
    return np.array(keep)


def pycapacity_markdown(rows: list[dict]) -> str:
    out = ["| case | coopload [ms] | pycapacity [ms] | ratio | vertices (pycapacity) | faces (pycapacity) | "
           "vertex gap [N] | vertex error coopload / pycapacity [N] |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['case']} | {r['coopload_ms']:.3f} | {r['pycapacity_ms']:.3f} | {r['ratio']:.2f}x | "
                   f"{r['vertices']} ({r['pycapacity_vertices']}) | {r['faces']} ({r['pycapacity_faces']}) | "
                   f"{r['vertex_gap_n']:.1e} | {r['coopload_vertex_error_n']:.1e} / "
                   f"{r['pycapacity_vertex_error_n']:.1e} |")
    return "\n".join(out)


def run(n_directions: int = 256, runs: int = 21) -> dict:
    """Both tables, with the load average before and after (``coopload bench capacity``)."""
    from .report import machine, now

    before = os.getloadavg()
    out = {"machine": machine(), "date": now(), "highs": highs_version(), "load_average_start": list(before),
           "paths": measure(n_directions), "runs": runs}
    try:
        import pycapacity  # noqa: F401 - the optional [bench] dependency
    except ImportError:
        out["pycapacity"] = None
    else:
        out["pycapacity"] = against_pycapacity(runs)
    out["load_average_end"] = list(os.getloadavg())
    return out


def markdown(res: dict) -> str:
    la, lb = res["load_average_start"], res["load_average_end"]
    out = [f"# Capacity ({res['date']}, HiGHS {res['highs']}; load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f} -> "
           f"{lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f})", "", _paths_markdown(res["paths"]), "",
           "## The force polytope beside pycapacity's", "",
           f"K = 2, one compensating arm, torque limits only: the same set, timed interleaved in this run (median "
           f"of {res['runs']}; pycapacity with its faces). Vertex gap: Hausdorff distance between the two vertex sets; "
           "vertex error: distance of each vertex from the exact intersection of the torque planes through it.", ""]
    out.append(pycapacity_markdown(res["pycapacity"]) if res["pycapacity"] is not None
               else "pycapacity is not installed (`pip install 'coopload[bench]'`): not compared.")
    return "\n".join(out) + "\n"


def _paths_markdown(rows: list[dict]) -> str:
    out = ["| case | rows | y | model build [ms] | polytope [ms] (vertices, faces, LPs) | s_full per force "
           "direction [us] | s_full by LP [us] | s_full + s_any by LP [us] | alpha* (QP) [us] |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['case']} | {r['rows']} | {r['y']} | {r['build_ms']:.1f} | {r['polytope_ms']:.1f} "
                   f"({r['vertices']}, {r['faces']}, {r['support_lps']}) | {r['s_full_force_us']:.1f} "
                   f"({r['s_full_method']}) | {r['s_full_lp_us']:.0f} | {r['s_full_and_any_lp_us']:.0f} | "
                   f"{r['alpha_us']:.1f} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--directions", type=int, default=256)
    args = ap.parse_args()
    print(markdown(run(args.directions)))


if __name__ == "__main__":
    main()

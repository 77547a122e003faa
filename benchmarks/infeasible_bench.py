"""The infeasible tick against a feasible tick of the same structure (``coopload bench solvers``).

Each problem of the family's ``infeasible`` regime runs ``repeats`` consecutive ticks on one
Allocator, as a control loop holding still at the edge of feasibility: the first tick is cold
(no diagnosis to start from), the rest warm. Its twin is the same problem with every torque
limit raised tenfold (the same arms, rows and variables; nothing binds): a feasible tick of the
same structure, timed the same way in the same run. Both run the default path (the compiled
kernel when it is built: ``kernel``). Garbage collection is off while timing.

Ticks held still flatter a warm start, so each problem also runs ``repeats`` drifting ticks (the
desired wrench and the disturbances move by ``family.DRIFT`` relative per tick, as a 1 kHz loop's do),
its twin the same drift; both figures are reported.
"""

from __future__ import annotations

import copy
import gc
import os
import time

import numpy as np

from coopload.core.native import kernel_state

from . import family as fam

#: the twin's torque limits: the problem's, times this (no limit binds)
TWIN_FACTOR = 10.0


def _twin(p: dict) -> dict:
    q = copy.deepcopy(p)
    q["torque_limit"] = [[TWIN_FACTOR * float(t) for t in row] for row in p["torque_limit"]]
    return q


def _ticks(p: dict, solver: str, repeats: int, drift: float = 0.0, seed: int = 0) -> tuple[list[float], str]:
    alloc = fam.make_allocator(p, solver=solver)
    times, status = [], ""
    for arrays in fam.drifting_ticks(p, repeats, drift, seed):
        t = time.perf_counter()
        res = alloc.allocate(*arrays)
        times.append((time.perf_counter() - t) * 1e6)
        status = res.status
    return times, status


def measure(family: dict, solver: str = "daqp", repeats: int = 20) -> dict:
    """Median infeasible tick (all, cold, warm) and feasible twin tick [us], and their ratio."""
    problems = fam.by_regime(family).get("infeasible", [])
    cold, warm, twin, drifting, drift_twin, statuses = [], [], [], [], [], {}
    load = os.getloadavg()
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for seed, p in enumerate(problems):
            times, status = _ticks(p, solver, repeats)
            statuses[status] = statuses.get(status, 0) + 1
            cold.append(times[0])
            warm += times[1:]
            twin += _ticks(_twin(p), solver, repeats)[0]
            drifting += _ticks(p, solver, repeats, fam.DRIFT, seed)[0][1:]
            drift_twin += _ticks(_twin(p), solver, repeats, fam.DRIFT, seed)[0][1:]
    finally:
        if gc_was:
            gc.enable()
    if not problems:
        return {}
    every = cold + warm
    out = {"solver": solver, "kernel": kernel_state(), "problems": len(problems), "repeats": repeats,
           "statuses": statuses, "infeasible_us": float(np.median(every)),
           "infeasible_p99_us": float(np.percentile(every, 99)), "cold_us": float(np.median(cold)),
           "warm_us": float(np.median(warm)) if warm else None, "feasible_twin_us": float(np.median(twin)),
           "load_average": [list(load), list(os.getloadavg())], "target": 5.0}
    out["drift_us"] = float(np.median(drifting)) if drifting else None
    out["drift_p99_us"] = float(np.percentile(drifting, 99)) if drifting else None
    out["drift_twin_us"] = float(np.median(drift_twin)) if drift_twin else None
    out["drift_ratio"] = out["drift_us"] / out["drift_twin_us"] if drifting else None
    out["ratio"] = out["infeasible_us"] / out["feasible_twin_us"]
    out["cold_ratio"] = out["cold_us"] / out["feasible_twin_us"]
    out["met"] = out["ratio"] <= out["target"]
    return out


def markdown(r: dict) -> str:
    if not r:
        return ""
    warm = "–" if r["warm_us"] is None else f"{r['warm_us']:.1f}"
    return "\n".join([
        "", "## The infeasible tick against a feasible tick of the same structure", "",
        f"{r['solver']}, {r['kernel']} path; {r['problems']} infeasible problems x {r['repeats']} ticks "
        f"(statuses {r['statuses']}); the twin: the same problem with torque limits x{TWIN_FACTOR:g}. "
        f"Load average {r['load_average'][0][0]:.2f} -> {r['load_average'][1][0]:.2f}.", "",
        "| infeasible tick median (p99) [µs] | cold (first tick) | warm | feasible twin | ratio (target) | "
        "cold ratio |",
        "|---|---|---|---|---|---|",
        f"| {r['infeasible_us']:.1f} ({r['infeasible_p99_us']:.0f}) | {r['cold_us']:.1f} | {warm} | "
        f"{r['feasible_twin_us']:.1f} | {r['ratio']:.1f}x (<= {r['target']:g}x: {'met' if r['met'] else 'not met'}) | "
        f"{r['cold_ratio']:.1f}x |", "",
        *([] if r.get("drift_us") is None else [
            f"Drifting ticks (desired wrench and disturbances moved by {fam.DRIFT:g} relative each tick, the "
            f"first of each problem left out): infeasible {r['drift_us']:.1f} µs median "
            f"(p99 {r['drift_p99_us']:.0f}), feasible twin {r['drift_twin_us']:.1f} µs, "
            f"ratio {r['drift_ratio']:.1f}x.", ""])])

"""Speed of the simulation loop (for benchmarks/sim_speed.py and ``coopload bench sim``)."""

from __future__ import annotations

import os
import platform
import time


def measure_real_time_factor(scenario: str = "paper", run: str = "qp", duration: float | None = None,
                             solver: str = "daqp", fast: bool = True, repeats: int = 1) -> dict:
    """Simulate ``scenario``'s ``run`` (default: the full 120 s of ``paper`` with the QP in the
    loop) ``repeats`` times; return the best wall time and the real-time factor.

    Returns {scenario, run, solver, sim_time_s, wall_time_s (best), wall_times_s, real_time_factor,
    us_per_tick, kernel (True: the compiled per-tick arithmetic was used), cpu_count, python}.
    Setup (scene build, IK) is not timed; the loop is: mj_step1, Pinocchio terms of both
    arms, controller + allocation (the LP in alpha through the allocator's backend), mj_step2,
    recording.
    """
    from .scenarios import Simulation, get, shortened

    sc = get(scenario)
    if duration is not None and duration != sc.duration:
        sc = shortened(sc, sc.push_start, min(sc.push_end, duration), duration)
    spec = next(r for r in sc.runs if r.name == run)
    walls, kernel = [], False
    for _ in range(repeats):
        sim = Simulation(sc, spec, solver=solver, fast=fast)
        res = sim.execute()
        walls.append(res.wall_time_s)
        kernel = sim.used_kernel
    best = min(walls)
    n = len(res.t)
    return {
        "scenario": scenario, "run": run, "solver": solver, "sim_time_s": sc.duration,
        "wall_time_s": best, "wall_times_s": walls, "real_time_factor": sc.duration / best,
        "us_per_tick": best / n * 1e6, "kernel": kernel, "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        # other processes share the cores: the load average says how contended the timing was
        "load_average_1min": os.getloadavg()[0], "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }

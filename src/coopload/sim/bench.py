"""Speed of the simulation loop (for benchmarks/sim_speed.py and ``coopload bench sim``)."""

from __future__ import annotations

import os
import platform
import time


def measure_real_time_factor(scenario: str = "paper", run: str = "qp", duration: float | None = None,
                             solver: str = "daqp", repeats: int = 1, compiled: bool | None = None) -> dict:
    """Simulate ``scenario``'s ``run`` (default: the full 120 s of ``paper`` with the QP in the
    loop) ``repeats`` times; return the best wall time and the real-time factor.

    Returns {scenario, run, solver, sim_time_s, wall_time_s (best), wall_times_s, real_time_factor,
    us_per_tick, allocator_path ("compiled" or "numpy: <why>", coopload.core.native), controller_path
    (the same for the controller's law, coopload/sim/controller.py; ``compiled=False`` runs its numpy law), cpu_count,
    python, load_average_1min (before) and load_average_end (after), measured_at}.
    Setup (scene build, IK) is not timed; the loop is: mj_step1, Pinocchio terms of both
    arms, controller, ``Allocator.allocate``, mj_step2, the weld-force probe, recording.
    """
    from coopload.sim.scenarios import get, shortened

    sc = get(scenario)
    if duration is not None and duration != sc.duration:
        sc = shortened(sc, sc.push_start, min(sc.push_end, duration), duration)
    spec = next(r for r in sc.runs if r.name == run)
    load0 = os.getloadavg()
    walls = []
    for _ in range(repeats):
        sim = sc.simulation(spec, solver=solver, compiled=compiled)
        res = sim.execute()
        walls.append(res.wall_time_s)
    best = min(walls)
    n = len(res.t)
    return {
        "scenario": scenario, "run": run, "solver": solver, "sim_time_s": sc.duration,
        "wall_time_s": best, "wall_times_s": walls, "real_time_factor": sc.duration / best,
        "us_per_tick": best / n * 1e6,
        "allocator_path": _allocator_path(), "controller_path": sim.ctrl.path,
        "cpu_count": os.cpu_count(), "python": platform.python_version(),
        # other processes share the cores: the load average says how contended the timing was
        "load_average_1min": load0[0], "load_average_end": os.getloadavg()[0],
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _allocator_path() -> str:
    try:
        from coopload.core.native import kernel_state
    except ImportError:
        return "unknown"
    return kernel_state()

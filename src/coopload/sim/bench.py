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


def measure_controller_parts(calls: int = 5000, rounds: int = 5) -> dict:
    """Per-call time [us] of the two pieces coopload/sim/_controller.c compiles, against their numpy
    twins, at the paper scene's start state: ``ControlLaw.tick`` (one tick of the law, both arms) and
    the weld probe's ``read``. Each round times ``calls`` calls of each path, the paths alternating;
    the best round of each is reported (the least disturbed by other processes), with the load."""
    import mujoco
    import numpy as np

    from coopload.sim.controller import Controller, kernel
    from coopload.sim.scene import Scene
    from coopload.sim.weld import WeldProbe

    if kernel() is None:
        raise RuntimeError("the compiled controller is not built: nothing to compare")
    scene = Scene()
    scene.reset()
    m, d = scene.model, scene.data
    mujoco.mj_step1(m, d)
    ctrl = Controller(scene, compiled=True)
    arms = scene.arms
    qs = [d.qpos[a.qadr : a.qadr + a.model.nv] for a in arms]
    dqs = [d.qvel[a.dadr : a.dadr + a.model.nv] for a in arms]
    rb, rd = scene.rod_body, scene.rod_dadr
    pos, rot, vel6 = d.xpos[rb], d.xmat[rb].reshape(3, 3), d.qvel[rd : rd + 6]
    flanges = np.array([d.site_xpos[m.site(f"{a.name}/flange").id] for a in arms])
    ctrl.compute6(0.5, qs, dqs, pos, rot, vel6, flanges)  # this tick's Jacobians and C dq + g
    jacs, nles = list(ctrl.jacobians), list(ctrl.nles)
    mujoco.mj_step2(m, d)
    probe = WeldProbe(m, d, scene.weld, rb, rd)
    out = np.zeros((len(arms), 6))
    laws = {"compiled": ctrl.law.tick, "numpy": ctrl.law_numpy.tick}
    readers = {"compiled": probe.reader(compiled=True), "numpy": probe.reader(compiled=False)}
    best = {f"{part}_{path}_us": float("inf") for part in ("law_tick", "weld_read") for path in laws}
    load0 = os.getloadavg()[0]
    for _ in range(rounds):
        for path in ("compiled", "numpy"):
            tick, read = laws[path], readers[path]
            t0 = time.perf_counter()
            for _ in range(calls):
                tick(9.0, pos, rot, vel6, jacs, nles, qs, dqs)
            t1 = time.perf_counter()
            for _ in range(calls):
                read(out)
            t2 = time.perf_counter()
            best[f"law_tick_{path}_us"] = min(best[f"law_tick_{path}_us"], (t1 - t0) / calls * 1e6)
            best[f"weld_read_{path}_us"] = min(best[f"weld_read_{path}_us"], (t2 - t1) / calls * 1e6)
    return best | {"calls": calls, "rounds": rounds, "cpu_count": os.cpu_count(),
                   "load_average_1min": load0, "load_average_end": os.getloadavg()[0],
                   "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

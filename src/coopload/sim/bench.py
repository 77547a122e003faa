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


def measure_tick_split(calls: int = 2000, rounds: int = 5, duration: float = 4.0) -> dict:
    """Where a ``paper``/``qp`` tick goes: each part of the loop timed alone at the scene's start state, as the
    loop calls it (``calls`` calls, ``rounds`` rounds with the parts interleaved; each part's best round), next
    to a whole tick (CPU time per tick of a ``duration`` s run with the push in its second half, best of
    ``rounds`` // 2 + 1 runs). What the parts leave is the loop's own Python and what the parts cost more on
    the run's states (the QP's active rows, the constraint solver's iterations) and with cold caches than
    alone at the start state. Microseconds per call.

    Parts: mj_step1; Pinocchio's J and C dq + g of every arm; the controller's law; r_i = flange_i - COM;
    ``Allocator.allocate`` (a told push); mj_step2 (a step1 + step2 pair less step1); the weld probe's read;
    the push's xfrc_applied; the tick's records and motor commands (``put_rows``, where compiled)."""
    import copy

    import mujoco
    import numpy as np

    from coopload.sim.scenarios import get, shortened
    from coopload.sim.simulation import _Views

    sc = get("paper")
    sc = shortened(sc, duration / 2, duration, duration)
    spec = next(r for r in sc.runs if r.name == "qp")
    sim = sc.simulation(spec)
    scene, ctrl = sim.scene, sim.ctrl
    scene.reset()
    m, d = scene.model, scene.data
    mujoco.mj_step1(m, d)
    v = _Views(scene)
    k = len(scene.arms)
    grasps, f_told = np.zeros((k, 3)), np.zeros((k, 6))
    sim._observed_dofs = slice(0, 0)
    push = sim.push_applier(d, f_told)
    push(sc.push_start, 0)  # the told push's F^ext, as in the loop
    res, *_ = ctrl.compute6(0.0, v.qs, v.dqs, v.pos, v.rot, v.vel6, v.flanges, f_ext=f_told, grasps_out=grasps)
    jacs, nles, biases = ctrl.jacobians, ctrl.nles, ctrl._bias_views
    f_o, _ = ctrl._tick(0.0, v.pos, v.rot, v.vel6, jacs, nles, v.qs, v.dqs)
    d2 = copy.copy(d)  # the stepped copy (step2 moves the state on)
    read = sim.grasp_reader(1)
    weld = np.zeros((k, 6))
    put = sim._put_rows(v.ctrl_all, v.applied_all)
    rec = [np.zeros((1,) + np.shape(x)) for x in (v.rot, res.internal, v.ctrl_all, v.applied_all)]
    ctrl_views = tuple(v.ctrl_views)

    def pinocchio():
        for i, (model, data, frame) in enumerate(ctrl._pin):
            jacs[i] = ctrl._cfj(model, data, v.qs[i], frame, ctrl._lwa)
            nles[i] = ctrl._nle_fn(model, data, v.qs[i], v.dqs[i])

    def records():
        put(0, res.torques, ctrl_views)
        put(0, (v.rot, res.internal, v.ctrl_all, v.applied_all), rec)

    parts = {
        "mj_step1": lambda: mujoco.mj_step1(m, d),
        "pinocchio": pinocchio,
        "law": lambda: ctrl._tick(9.0, v.pos, v.rot, v.vel6, jacs, nles, v.qs, v.dqs),
        "grasps": lambda: ctrl._rows_minus(v.flanges, v.pos, grasps),
        "allocate": lambda: ctrl._allocate(f_o, grasps, f_told, jacs, biases, v.rot, alpha=ctrl.alpha_fixed),
        "mj_step1_step2": lambda: (mujoco.mj_step1(m, d2), mujoco.mj_step2(m, d2)),
        "weld_read": lambda: read(weld),
        "push": lambda: push(sc.push_start, 0),
    }
    if put is not None and ctrl._rows_minus is not None:
        parts["records"] = records
    best = dict.fromkeys(parts, float("inf"))
    load0 = os.getloadavg()[0]
    for _ in range(rounds):
        for name, fn in parts.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / calls * 1e6)
    tick = float("inf")
    for _ in range(rounds // 2 + 1):
        tick = min(tick, _loop_cpu_us(sc.simulation(spec)))
    split = {f"{name}_us": best[name] for name in parts if name != "mj_step1_step2"}
    split["mj_step2_us"] = best["mj_step1_step2"] - best["mj_step1"]
    # the push acts on half the run's ticks
    parts_sum = sum(x for name, x in split.items() if name != "push_us") + split["push_us"] / 2
    return {"parts_us": split, "tick_cpu_us": tick, "rest_us": tick - parts_sum, "calls": calls,
            "rounds": rounds, "duration_s": duration, "cpu_count": os.cpu_count(), "load_average_1min": load0,
            "load_average_end": os.getloadavg()[0], "measured_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def _loop_cpu_us(sim) -> float:
    """CPU time per tick [us] of ``sim``'s loop alone (thread_time around ``Simulation._loop``)."""
    loop, cpu = sim._loop, []

    def timed(n, *args):
        c0 = time.thread_time()
        wall = loop(n, *args)
        cpu.append((time.thread_time() - c0) / n * 1e6)
        return wall

    sim._loop = timed
    sim.execute()
    return cpu[0]

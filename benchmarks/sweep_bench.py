"""``coopload bench sweep``: what a capacity sweep costs, in process and on Ray.

An "LP" is one s_full(u) evaluation: one cell and one direction (for K = 2 with one compensating
arm coopload.capacity.polytope solves it in closed form, a ratio test over the rows; otherwise by HiGHS).
Measured on the same cells (the paper's iiwa14 pair with the derated arm 2 and internal limits,
the object moved over an x-z grid, each arm disturbed in turn):

- hot path: the capacity computations of every cell (CapacityModel, s_full over the directions,
  s_any and alpha* along the least one) on requests built beforehand, in this process;
- capacity alone: CapacityModel.evaluate(s_full) over the directions on warm models (the floor);
- the sweep: ``run_sweep`` with --engine local, and on Ray with 1 and 2 actors (IK, requests,
  Parquet parts and the driver's bookkeeping included; Ray's start-up reported apart);
- Ray per task: empty remote functions and empty actor calls, one at a time (round trip) and
  many in flight (throughput).
The cost model for 1e8 LPs is written from these numbers (``cost_model``).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from .report import machine, now

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "paper_iiwa_limits.json"


def bench_spec(nx: int, nz: int, directions: int) -> dict:
    return {"request": str(EXAMPLE),
            "grid": {"object_position": {"x": {"start": -0.12, "stop": 0.12, "num": nx},
                                         "z": {"start": -0.05, "stop": 0.15, "num": nz}},
                     "disturbed": ["arm1", "arm2"]},
            "directions": {"fibonacci": directions}, "disturbance_magnitude": 25.0}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def hot_path(sweep) -> dict:
    """The cells' capacity computations in process, on requests built beforehand; and where a
    cell's time goes (each piece timed over all cells on its own) [ms per cell]."""
    from coopload.capacity.polytope import CapacityModel
    from coopload.sweep.grid import CellBuilder, cell_count

    n_cells = cell_count(sweep)
    builder = CellBuilder(sweep)
    builder.build(n_cells - 1)
    t0 = time.perf_counter()
    built = [builder.build(c) for c in range(n_cells)]
    t_build = time.perf_counter() - t0
    built = [b for b in built if b.request is not None]
    dirs = sweep.directions[:, :3]
    mag = sweep.spec.disturbance_magnitude
    for b in built[:10]:  # one-time costs (imports, the first Allocator of the structure) off the clock
        CapacityModel(b.request, b.disturbed).evaluate(dirs[:1], s_any=True)
    t0, c0 = time.perf_counter(), time.process_time()
    best = []
    for b in built:
        m = CapacityModel(b.request, b.disturbed)
        caps = m.evaluate(dirs, s_any=False)
        s = np.array([c.s_full for c in caps])
        k = int(np.nanargmin(s))
        m.evaluate(dirs[k][None, :], s_any=True)
        m.alpha(dirs[k][None, :], mag)
        best.append(k)
    full, full_cpu = time.perf_counter() - t0, time.process_time() - c0
    pieces = {}
    t0 = time.perf_counter()
    models = [CapacityModel(b.request, b.disturbed) for b in built]
    pieces["capacity_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m in models:
        m.evaluate(dirs, s_any=False)
    pieces["s_full_all_directions"] = floor = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m, k in zip(models, best):
        m.evaluate(dirs[k][None, :], s_any=True)
    pieces["s_any_lp"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for m, k in zip(models, best):
        m.alpha(dirs[k][None, :], mag)
    pieces["alpha_qp"] = time.perf_counter() - t0
    lps = len(built) * len(dirs)
    ms = {"ik_and_request": 1e3 * t_build / n_cells, **{k: 1e3 * v / len(built) for k, v in pieces.items()}}
    return {"cells": len(built), "lps": lps, "seconds": full, "us_per_lp": 1e6 * full / lps,
            "cpu_us_per_lp": 1e6 * full_cpu / lps,
            "capacity_only_seconds": floor, "capacity_only_us_per_lp": 1e6 * floor / lps, "ms_per_cell": ms}


def _sweep_run(sweep, engine: str, workers: int | None, chunk: int) -> dict:
    from coopload.sweep.engine import run_sweep

    out = Path(tempfile.mkdtemp(prefix="coopload-sweep-bench-"))
    try:
        load = _load()
        r = run_sweep(sweep, out, engine=engine, workers=workers, chunk_size=chunk, progress=False, plots=False)
        busy = r.seconds - r.startup_s
        worker_s = sum(s.seconds for s in r.stats)
        cpu_s = sum(s.cpu_seconds for s in r.stats)
        return {"cpu_us_per_lp": 1e6 * cpu_s / r.lps, "write_us_per_chunk": 1e6 * r.write_s / max(1, r.ran),
                "engine": engine, "workers": r.workers, "cells": r.cells, "chunks": r.chunks, "chunk_size": chunk,
                "lps": r.lps, "seconds": r.seconds, "startup_s": r.startup_s, "busy_s": busy,
                "lps_per_s": r.lps / busy, "us_per_lp": 1e6 * busy / r.lps,
                "us_per_lp_inside_workers": 1e6 * worker_s / r.lps,
                "pids": sorted({s.pid for s in r.stats}), "load_average_before": load, "load_average_after": _load()}
    finally:
        shutil.rmtree(out, ignore_errors=True)


def ray_overhead(n: int) -> dict:
    """Per-task cost of Ray itself: empty tasks and empty actor calls [us]."""
    import ray

    @ray.remote(num_cpus=1)
    def noop():
        return None

    @ray.remote(num_cpus=1)
    class Noop:
        def call(self):
            return None

    ray.get([noop.remote() for _ in range(20)])  # warm the worker pool
    actor = Noop.remote()
    ray.get(actor.call.remote())
    out = {}
    t0 = time.perf_counter()
    for _ in range(n):
        ray.get(noop.remote())
    out["task_round_trip_us"] = 1e6 * (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    ray.get([noop.remote() for _ in range(n)])
    out["task_throughput_us"] = 1e6 * (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        ray.get(actor.call.remote())
    out["actor_round_trip_us"] = 1e6 * (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    ray.get([actor.call.remote() for _ in range(n)])
    out["actor_throughput_us"] = 1e6 * (time.perf_counter() - t0) / n
    ray.kill(actor)
    return out


#: clusters of the cost model: (nodes, cores per node)
CLUSTERS = ((1, 2), (1, 64), (10, 32), (100, 64))


def cost_model(rate_per_core: float, efficiency: float, task_us: float, driver_us: float, lps_per_task: int,
               total: float = 1e8) -> dict:
    """Wall time for ``total`` LPs on clusters of nodes x cores: the larger of
    compute = total x (1 / rate_per_core + task_us / lps_per_task) / (workers x efficiency), and
    driver = tasks x driver_us (one driver receives and writes every task's part, in series)."""
    task_s = lps_per_task / rate_per_core + task_us * 1e-6
    per_lp = task_s / lps_per_task  # one core's seconds per LP, Ray's task cost included
    tasks = int(np.ceil(total / lps_per_task))
    driver_s = tasks * driver_us * 1e-6
    rows = []
    for nodes, cores in CLUSTERS:
        workers = nodes * cores
        compute = total * per_lp / (workers * efficiency)
        ideal = total * per_lp / workers
        # the chunk that brings the driver under the compute bound at efficiency 1
        need = int(np.ceil(lps_per_task * driver_s / ideal)) if driver_s > ideal else lps_per_task
        rows.append({"nodes": nodes, "cores": cores, "workers": workers, "tasks": tasks,
                     "compute_hours": compute / 3600, "ideal_hours": ideal / 3600, "driver_hours": driver_s / 3600,
                     "hours": max(compute, driver_s) / 3600, "lps_per_task_for_driver": need})
    return {"total_lps": total, "rate_per_core": rate_per_core, "efficiency": efficiency,
            "task_overhead_us": task_us, "driver_us_per_task": driver_us, "lps_per_task": lps_per_task,
            "task_overhead_fraction": task_us * 1e-6 / task_s, "core_hours": total * per_lp / 3600,
            "clusters": rows}


def run(quick: bool = False, progress=None) -> dict:
    import ray

    from coopload.sweep.spec import load_spec

    nx, nz, dirs, chunk = (6, 5, 64, 6) if quick else (20, 15, 64, 12)
    sweep = load_spec(bench_spec(nx, nz, dirs))
    meta = {"machine": machine(), "date": now(), "load_average_start": _load(),
            "spec": {"grid": f"{nx} x {nz} object positions x 2 disturbed arms", "directions": dirs,
                     "chunk_size": chunk}}
    res = {"meta": meta}
    res["hot_path"] = {**hot_path(sweep), "load_average_after": _load()}
    if progress:
        progress.update(1)
    res["local"] = _sweep_run(sweep, "local", None, chunk)
    if progress:
        progress.update(1)
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    res["ray_init_s"] = time.perf_counter() - t0
    try:
        res["ray_1"] = _sweep_run(sweep, "ray", 1, chunk)
        if progress:
            progress.update(1)
        res["ray_2"] = _sweep_run(sweep, "ray", 2, chunk)
        if progress:
            progress.update(1)
        res["ray_task"] = {**ray_overhead(200 if quick else 1000), "load_average_after": _load()}
    finally:
        ray.shutdown()
    if progress:
        progress.update(1)
    r1, r2 = res["ray_1"]["lps_per_s"], res["ray_2"]["lps_per_s"]
    res["parallel_efficiency"] = r2 / (2 * r1)
    res["sweep_over_hot_path"] = res["ray_1"]["us_per_lp"] / res["hot_path"]["us_per_lp"]
    res["local_over_hot_path"] = res["local"]["us_per_lp"] / res["hot_path"]["us_per_lp"]
    # CPU time per LP: what a busy machine's scheduling does not change
    res["sweep_over_hot_path_cpu"] = res["ray_1"]["cpu_us_per_lp"] / res["hot_path"]["cpu_us_per_lp"]
    driver_us = res["ray_2"]["write_us_per_chunk"] + res["ray_task"]["actor_throughput_us"]
    res["cost_model"] = cost_model(r1, res["parallel_efficiency"], res["ray_task"]["actor_round_trip_us"],
                                   driver_us, chunk * dirs)
    meta["load_average_end"] = _load()
    return res


STEPS = 5


def markdown(res: dict) -> str:
    m = res["meta"]
    mc = m["machine"]
    h, loc, r1, r2, t, cm = res["hot_path"], res["local"], res["ray_1"], res["ray_2"], res["ray_task"], res["cost_model"]
    eff = res["parallel_efficiency"]
    lines = [f"# Sweep benchmark ({m['date']}, {mc['cpu']}, {mc['cores']} cores; load average "
             f"{', '.join(map(str, m['load_average_start']))} → {', '.join(map(str, m['load_average_end']))})", "",
             f"Grid: {m['spec']['grid']}, {m['spec']['directions']} Fibonacci directions, chunks of "
             f"{m['spec']['chunk_size']} cells; {h['cells']} cells, {h['lps']} LPs (one LP = one s_full(u)). "
             "Other people's jobs share this machine: read the figures with the load averages beside them.", "",
             "| run | LPs/s | µs per LP (wall) | inside the workers: wall / CPU µs per LP | start-up [s] | "
             "load average before → after |",
             "|---|---|---|---|---|---|",
             f"| hot path (in process, requests prebuilt) | {1e6 / h['us_per_lp']:.0f} | {h['us_per_lp']:.1f} | "
             f"CPU {h['cpu_us_per_lp']:.1f} | – | "
             f"{m['load_average_start'][0]} → {h['load_average_after'][0]} |",
             f"| capacity alone (warm models, s_full only) | {1e6 / h['capacity_only_us_per_lp']:.0f} | "
             f"{h['capacity_only_us_per_lp']:.2f} | – | – | |"]
    for name, r in (("sweep, --engine local", loc), ("sweep, Ray, 1 worker", r1), ("sweep, Ray, 2 workers", r2)):
        lines.append(f"| {name} | {r['lps_per_s']:.0f} | {r['us_per_lp']:.1f} | {r['us_per_lp_inside_workers']:.1f} / "
                     f"{r['cpu_us_per_lp']:.1f} | {r['startup_s']:.1f} | "
                     f"{r['load_average_before'][0]} → {r['load_average_after'][0]} |")
    ms = h["ms_per_cell"]
    lines += ["", "Where a cell's time goes [ms per cell]: " + ", ".join(
        f"{k.replace('_', ' ')} {v:.2f}" for k, v in ms.items()) + ". The IK and request are the sweep's own "
        "work; the rest is coopload/capacity/polytope.py (the model's set-up builds the problem 7 times, s_full is "
        "one ratio test over every direction, s_any one HiGHS LP, alpha* one QP)."]
    lines += ["", f"- Parallel efficiency, 2 workers against 1: **{100 * eff:.0f}%** (target ≥ 80%: "
              f"{'met' if eff >= 0.8 else 'not met'}). The machine has 2 cores shared with other jobs and the driver: "
              "compare the workers' wall and CPU time per LP; where CPU stays and wall grows, the second worker "
              "waited for a core.",
              f"- Per-LP cost in the sweep (Ray, 1 worker) against the hot path: **{res['sweep_over_hot_path']:.2f}×** "
              f"(target ≤ 2×: {'met' if res['sweep_over_hot_path'] <= 2 else 'not met'}); --engine local: "
              f"{res['local_over_hot_path']:.2f}×; in CPU time per LP (what the other jobs' scheduling leaves "
              f"alone) {res['sweep_over_hot_path_cpu']:.2f}×. The difference is the cell's inverse kinematics and request, "
              "the Parquet part and Ray's transfer.",
              f"- Ray start-up: `ray.init` {res['ray_init_s']:.1f} s; building the actors (each imports the allocator) "
              "is the start-up column.",
              f"- What Ray adds per task: empty task {t['task_round_trip_us']:.0f} µs one at a time, "
              f"{t['task_throughput_us']:.0f} µs each with many in flight; empty actor call "
              f"{t['actor_round_trip_us']:.0f} µs / {t['actor_throughput_us']:.0f} µs "
              f"(load average after: {t['load_average_after'][0]}).", "",
              "## Cost model for 10⁸ LPs", "",
              f"Per core: {cm['rate_per_core']:.0f} LPs/s (Ray, 1 worker, above); a task of {cm['lps_per_task']} LPs "
              f"({m['spec']['chunk_size']} cells × {m['spec']['directions']} directions) pays Ray's "
              f"{cm['task_overhead_us']:.0f} µs actor round trip, {100 * cm['task_overhead_fraction']:.2f}% of the task; "
              f"parallel efficiency taken as measured here ({100 * cm['efficiency']:.0f}%). "
              f"Total work {cm['core_hours']:.1f} core-hours. Compute bound = 10⁸ × (s per LP per core) / "
              "(nodes × cores × efficiency); driver bound = tasks × the driver's cost per task "
              f"({cm['driver_us_per_task']:.0f} µs: receiving a result and writing its Parquet part, measured); "
              "the wall time is the larger:", "",
              "| nodes × cores | workers | tasks | compute (measured efficiency) | compute (efficiency 1) | driver | "
              "wall time | LPs per task to keep the driver off the critical path |", "|---|---|---|---|---|---|---|---|"]

    def t(hrs):
        return f"{hrs:.1f} h" if hrs >= 1 else f"{hrs * 60:.1f} min" if hrs >= 1 / 60 else f"{hrs * 3600:.1f} s"

    for c in cm["clusters"]:
        lines.append(f"| {c['nodes']} × {c['cores']} | {c['workers']} | {c['tasks']} | {t(c['compute_hours'])} | "
                     f"{t(c['ideal_hours'])} | {t(c['driver_hours'])} | {t(c['hours'])} | {c['lps_per_task_for_driver']} |")
    lines += ["", "Assumes the per-core rate measured here holds on the cluster's cores and one actor per core. On "
              "large clusters one driver writing every part is the limit at this chunk size: use chunks of the "
              "size in the last column (`--chunk-size` = that / directions). Cells that need an LP per direction "
              "(more than one compensating arm) cost more per LP: measure their rate with the same command on such a "
              "spec."]
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["hot path", "local", "Ray ×1", "Ray ×2", "ideal ×2"]
    r1 = res["ray_1"]["lps_per_s"]
    vals = [1e6 / res["hot_path"]["us_per_lp"], res["local"]["lps_per_s"], r1, res["ray_2"]["lps_per_s"], 2 * r1]
    fig, ax = plt.subplots(figsize=(6.5, 3.4), constrained_layout=True)
    bars = ax.bar(names, vals, color=["#4c72b0", "#55a868", "#c44e52", "#c44e52", "#cccccc"])
    for b, v in zip(bars, vals):
        ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.0f}", ha="center", va="bottom", fontsize=8)
    ax.set_ylabel("LPs per second")
    ax.set_title(f"capacity sweep throughput (parallel efficiency {100 * res['parallel_efficiency']:.0f}%, "
                 f"load {res['meta']['load_average_start'][0]})", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)

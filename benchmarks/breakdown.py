"""Where the hot path's time goes, piece by piece (best backend, stage-1 regimes).

On the first problem of a regime that needs stage 1 only, with warm objects, each piece is timed on
its own by repeating it (best of several batches, so other processes add as
little as possible): the compiled assembly (input checks, G, G^W, N(alpha), the
limits' rows and the scaled QP rows; of it, the limits' own ``compute_rows`` in
Python), the backend call and inside it the solver library's own call (raw), the
compiled finish (ratio test, residual check, torques, internal wrenches, limit
report, the Allocation), and the whole ``allocate``. The last column is not
measured: it is ``allocate`` minus the three pieces, each timed alone, so it holds
the Python around them plus any difference between timing pieces alone and
together, and can come out negative. share_k3 is left out: its ticks need stage 2 as well, where
the same pieces run twice.
"""

from __future__ import annotations

import gc
import time


from . import family as fam
from .native import native_clock

REGIMES = ("unbound", "torque", "internal", "per_axis")


def _best_us(fn, repeats: int, batches: int = 5) -> float:
    best = float("inf")
    for _ in range(batches):
        t = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - t) / repeats)
    return best * 1e6


def measure(problems_by_regime: dict, solver: str, repeats: int = 2000) -> list[dict]:
    rows = []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for regime in REGIMES:
            found = None
            for p in problems_by_regime.get(regime) or []:
                alloc = fam.make_allocator(p, solver=solver)
                if p["ref_status"] == "optimal" and alloc._kernel is not None and alloc.nx and not alloc.ny:
                    found = p, alloc
                    break
            if found is None:
                continue
            p, alloc = found
            kernel = alloc._kernel
            arrays = fam.tick_arrays(p)
            alloc.allocate(*arrays)
            stage1, q1, A1 = kernel.stage1, kernel.q1, kernel.A1
            tick = alloc.tick(*arrays)
            row_fns = [lim.compute_rows for lim in alloc.limits]

            def assemble():
                kernel.assemble(*arrays, None)

            def limit_rows():
                for fn in row_fns:
                    fn(tick)

            def solve():
                return stage1(None, q1, A1)

            def assemble_and_finish():
                kernel.assemble(*arrays, None)
                kernel.after_lp(x)
                kernel.finish(0.0, 0)

            assemble()
            x = solve().x
            total = _best_us(lambda: alloc.allocate(*arrays), repeats)
            t_assemble = _best_us(assemble, repeats)
            t_limits = _best_us(limit_rows, repeats)
            t_backend = _best_us(solve, repeats)
            t_finish = _best_us(assemble_and_finish, repeats) - t_assemble
            with native_clock() as clock:
                clock.reset()
                for _ in range(repeats):
                    solve()
                raw = clock.total / repeats * 1e6
            kernel.assemble(*arrays, None)  # leave the kernel in a clean state
            kernel.after_lp(x)
            kernel.finish(0.0, 0)
            rows.append({
                "regime": regime, "solver": solver, "total_us": total, "assemble_us": t_assemble,
                "limit_rows_us": t_limits,
                "backend_call_us": t_backend, "raw_solver_us": raw, "finish_us": t_finish,
                "python_us": total - t_assemble - t_backend - t_finish,
                "rows": int(alloc.m), "variables": int(alloc.nx),
            })
    finally:
        if gc_was:
            gc.enable()
    return rows


def table(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    out = ["| regime | rows × vars | allocate | compiled assembly (limits' rows) | backend call (raw solver) | "
           "compiled finish | remainder: allocate − the three (not timed) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        limits = f" ({r['limit_rows_us']:.2f})" if "limit_rows_us" in r else ""  # older results lack it
        out.append(f"| {r['regime']} | {r['rows']} × {r['variables']} | {r['total_us']:.2f} | "
                   f"{r['assemble_us']:.2f}{limits} | "
                   f"{r['backend_call_us']:.2f} ({r['raw_solver_us']:.2f}) | "
                   f"{r['finish_us']:.2f} | {r['python_us']:.2f} |")
    return out


__all__ = ["measure", "table", "REGIMES"]

"""The compiled per-tick kernel (coopload/core/_fastpath.c) for an Allocator.

``make_kernel(allocator)`` hands the kernel the Allocator's fixed structure once
(and, for contact structures, the pressing arms' lambda columns and the rest grip's
rows through ``Kernel.contact``):
the arms, the compensating sets, the load shares, the rows of every limit (bounds,
scales, names, and per limit its arm, its row count, whether it reads internal
wrenches, and its bound ``compute_rows``), the stage backends and the arrays
they read. The kernel knows no limit kind: each tick it fills one ``Tick`` (its
arrays are reused and read-only to the limits), calls every ``compute_rows`` and
substitutes F into the returned rows, exactly as ``Allocator.build`` does (a limit's
``joint_rows`` it reads from the tick's Jacobian and bias itself: the same rows without the call).
"""

from __future__ import annotations

import math
import time

import numpy as np

from coopload.core.limits import LimitRows, Tick
from coopload.core.native import fastpath
from coopload.core.result import Allocation
from coopload.core.solvers.crossover import finish


def _tick(k: int) -> Tick:
    """The Tick the kernel fills each tick: desired wrench, grasps, disturbances, rotation."""
    arrays = [np.zeros(6), np.zeros((k, 3)), np.zeros((k, 6)), np.eye(3)]
    for a in arrays:
        a.flags.writeable = False  # the limits read them; only the kernel writes
    return Tick(*arrays, [None] * k, [None] * k)


def make_kernel(allocator):
    """The compiled kernel for ``allocator``'s structure, or None when it was not built."""
    module = fastpath()
    if module is None:
        return None
    a = allocator
    qp = a.method == "qp"
    m, ny = a.m, a.ny
    h0_array = None
    arrays = {1: (None, a._q1, np.zeros((m, a.nx)), a._lb, a._ub), 2: (np.zeros((ny, ny)), a._q2, np.zeros((m, ny)),
                                                                   a._lb2, a._ub2)}
    # the solvers' own bound buffers where they offer them (Backend.bind): h needs no copy
    stage1 = a._backend(1) if qp and a.nx else None
    stage2 = a._backend(2) if qp and ny else None
    kernel = module.Kernel(
        k=a.k, p=a.p, ny=ny, n_alpha=a.n_alpha, analytic=not qp, w=a.w_diag, comp=a.comp_arms,
        sets=a.sets, n_joints=a.n_joints,
        limits=[(lim.compute_rows, lim.arm, lim.n_rows, lim.reads_internal, lim.constant_rows, lim.joint_rows)
                for lim in a.limits],
        n_var=a.n_var, lower=a.row_lower, upper=a.row_upper, scale=a.row_scale, names=a.row_names,
        tick=_tick(a.k), rows_type=LimitRows,
        A1=arrays[1][2], h1=stage1.bind(a._lb, a._ub) if stage1 else np.zeros(m),
        A2=arrays[2][2], h2=stage2.bind(a._lb2, a._ub2) if stage2 else np.zeros(m),
        H2=arrays[2][0],
        stage1=stage1.solve_bound if stage1 else None, stage2=stage2.solve_bound if stage2 else None,
        q1=a._q1, q2=a._q2, allocation=Allocation, method=a.method,
        solver=a.solver_name if qp else None,
        time_limit=math.inf if a.time_limit_s is None else float(a.time_limit_s),
        clock=time.perf_counter)
    if a.press or a.grip_limits or any(lim.object_rows is not None for lim in a.limits):
        # the lambda columns, the rest grip (Allocator.grip_problem), rows fixed to the object
        stage0 = a._backend(0) if a.grip_n else None
        a0, h0, hess0 = (np.zeros((a.grip_m, a.grip_n)), stage0.bind(a._grip_lb, a._grip_ub) if stage0
                         else np.zeros(a.grip_m), np.zeros((a.grip_n, a.grip_n)))
        arrays[0], h0_array = (hess0, a._grip_q, a0, a._grip_lb, a._grip_ub), h0
        kernel.contact(
            press_arms=[i for i, _ in a.press],
            press_dirs=np.array([d for _, d in a.press], dtype=float).reshape(-1),
            grip_src=a._grip_source.tolist(), grip_up=len(a._grip_up), grip_n=a.grip_n,
            A0=a0, h0=h0, H0=hess0, q0=a._grip_q,
            stage0=stage0.solve_bound if stage0 else None,
            object_rows=[lim.object_rows for lim in a.limits],
            specs=a._specs)  # Allocation.contact_data, set by the kernel
    h = {1: kernel.h1, 2: kernel.h2, 0: h0_array}
    kernel.exact(lb=a._lb, ub=a._ub, finisher=_finisher(a._backends, arrays, h))
    if qp:  # an infeasible tick: diagnosed on the working sets the Allocator's Diagnosis keeps
        kernel.diagnosis(memory=a._diagnose.memory)
    return kernel


def _finisher(backends: dict, arrays: dict, h: dict):
    """finisher(stage, x or None) for Kernel.exact: coopload.core.solvers.crossover.finish on the
    stage's arrays as the kernel wrote them; (x, certified), or None without an answer.
    It holds the Allocator's backends, not the Allocator (the Kernel is not garbage-collected:
    a cycle through it would never be freed)."""
    def finisher(stage: int, x):
        H, q, A, lb, ub = arrays[stage]
        backend = backends.get(stage)
        out, certified = finish(H, q, A, h[stage], lb, ub, x, None if backend is None else backend.deadline)
        return None if out is None else (out, certified)
    return finisher


__all__ = ["make_kernel"]

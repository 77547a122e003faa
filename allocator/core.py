"""The allocation problem and its warm hot path (no pydantic here).

Decision variables. Every feasible F can be written

    F = G^W F_o^d + B alpha + Z y

where B alpha = N(alpha) is the analytic compensation (allocator.compensation)
and Z spans the internal-wrench directions of the compensating arms C with the
other arms held at their nominal share: G Z = 0 and (Z y)_i = 0 for i not in C.
So G F + alpha w_comp = F_o^d and F_i = (G^W F_o^d)_i (i not in C) hold exactly
by construction, and the QP runs over x = (y, alpha) with inequality rows only.
Z is explicit: y_j is arm j's extra wrench (j in C after the first, c0), and
arm c0 takes -G_c0^-1 G_j y_j = -[[I, 0], [S(r_j - r_c0), I]] y_j.

Lexicographic objective, in two stages (each an exact solve):

1. an LP, max sum(alpha) over the limits (skipped when alpha is given);
2. a QP over y with alpha held at alpha*: min 1/2 (Zy)^T W^-1 (Zy), i.e.
   the F closest to F_a(alpha*) in the W^-1 metric, since F - F_a(alpha) = Z y.
   Skipped when y is empty (K = 2 with one compensator: F = F_a(alpha*)).
   For scalar alpha, stage 1's alpha is polished by an exact ratio test, so
   stage 2 is feasible by construction; should a backend still refuse it
   (per-axis alpha from a loose LP), alpha is backed off by 1e-7 once.

The reported alpha is therefore within 1e-7 of the largest feasible alpha.
Rows are divided by their limit, so every row reads "fraction of the limit".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .compensation import Compensation, CompensationPlan, compensator_sets
from .diagnose import FEASIBILITY_TOL, minimal_violation
from .grasp import (
    GraspMatrixBuilder,
    WrenchRotationBuffer,
    share_weights,
    weighted_inverse_cholesky,
)
from .limits import InternalLimit, LimitRows, TorqueLimit
from .native import fastpath
from .solvers import DEFAULT_SOLVER, make_backend

METHODS = ("qp", "analytic")
ALPHA_MODES = ("scalar", "per_axis")
ALPHA_BAND = 1e-7  # stage 2 may give back at most this much alpha
ACTIVE_TOL = 1e-6  # a row within this fraction of its limit is "active"
RESIDUAL_TOL = 1e-6  # a solution must meet every limit to this fraction


@dataclass(frozen=True)
class ArmConfig:
    """Structure of one arm (what stays fixed across control ticks).

    torque_limit: |tau_j| bound per joint [N*m]; inf (or None) for no limit.
    mass_share, inertia_share: load-share weights m_i, j_i (> 0).
    """

    name: str
    compensates: bool
    n_joints: int | None = None
    torque_limit: tuple[float, ...] | None = None
    mass_share: float = 1.0
    inertia_share: float = 1.0


@dataclass
class LimitRow:
    name: str
    bound: float


@dataclass
class Allocation:
    """Result of one allocation. Wrenches are (force, torque) rows, world axes,
    at each grasp point; ``internal`` is in object axes."""

    status: str  # optimal | infeasible | solver_failed | timeout
    method: str
    solver: str | None
    alpha: float | np.ndarray
    wrenches: np.ndarray  # K x 6
    torques: list  # per arm (n_i,) or None
    internal: np.ndarray  # K x 6, object axes
    object_wrench: np.ndarray  # 6, world axes, at the COM
    residual: np.ndarray  # object_wrench - desired
    active_limits: list[str] = field(default_factory=list)
    violations: list[dict] = field(default_factory=list)  # limits exceeded: name, value, limit, excess
    conflicts: list[dict] = field(default_factory=list)  # infeasible: limits that must give way
    analytic_wrenches: np.ndarray | None = None  # F_a(alpha), K x 6
    solve_time_us: float = 0.0
    iterations: int = 0
    max_limit_ratio: float = 0.0  # max |value| / limit over all limits


def _ratio_test(A: np.ndarray, h: np.ndarray, x: np.ndarray) -> float:
    """Exact largest scalar alpha (last variable) in [0, 1] with y = x[:-1] held.

    Polishes the LP's alpha to machine precision whatever the backend's
    tolerance; with K = 2 and one compensator (no y) it is the exact alpha*.
    """
    a = A[:, -1]
    slack = h - A[:, :-1] @ x[:-1] if len(x) > 1 else h
    up = a > 1e-12
    ratios = (slack[up] / a[up]).tolist()  # a handful of rows: Python's min is cheaper
    alpha = min(1.0, min(ratios)) if ratios else 1.0
    return alpha if alpha >= 0.0 else float(x[-1])


def _unit_interval(v: np.ndarray) -> np.ndarray:
    """np.clip(v, 0, 1), without np.clip's per-call overhead."""
    return np.minimum(np.maximum(v, 0.0), 1.0)


def _readonly(v: np.ndarray) -> np.ndarray:
    v.flags.writeable = False
    return v


class _Tick:
    """One tick's numbers shared by the assembly and the report (world axes).

    g: G (6 x 6K); g_w: G^W; L, c: every limit's value = L F + c (rows in the
    order of ``Allocator.rows`` then the fixed limits); f_ext: F^ext (6K,).
    """

    __slots__ = ("jacobians", "biases", "g", "g_w", "r6", "f_ext", "L", "c")

    def __init__(self, jacobians, biases, g, g_w, r6, f_ext, L, c):
        self.jacobians, self.biases, self.g, self.g_w = jacobians, biases, g, g_w
        self.r6, self.f_ext, self.L, self.c = r6, f_ext, L, c


class Allocator:
    """A fixed problem structure with a warm solver: call ``allocate`` each tick.

    Parameters are the structure (arms, which limits exist, alpha mode); the
    per-tick numbers (grasps, Jacobians, biases, disturbances, desired wrench,
    object orientation) go to ``allocate``. An Allocator reuses work arrays and
    solver objects between ticks: use one per thread.
    """

    def __init__(
        self,
        arms: list[ArmConfig],
        *,
        method: str = "qp",
        solver: str = DEFAULT_SOLVER,
        alpha_mode: str = "scalar",
        internal_limit: tuple | None = None,
        fixed_alpha: bool = False,
        warm_start: bool = True,
        time_limit_s: float | None = None,
    ):
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; available: {', '.join(METHODS)}")
        if alpha_mode not in ALPHA_MODES:
            raise ValueError(f"unknown alpha_mode {alpha_mode!r}; available: {', '.join(ALPHA_MODES)}")
        self.arms = list(arms)
        self.k = len(self.arms)
        self.method = method
        self.solver_name = solver
        self.per_axis = alpha_mode == "per_axis"
        self.p = 6 if self.per_axis else 1
        self.fixed_alpha = fixed_alpha
        self.compensating = np.array([a.compensates for a in self.arms], dtype=bool)
        self.comp_arms = [int(i) for i in np.flatnonzero(self.compensating)]
        self.sets = compensator_sets(self.compensating)
        self.w_diag = share_weights([a.mass_share for a in self.arms], [a.inertia_share for a in self.arms])
        self.ny = 6 * max(len(self.comp_arms) - 1, 0)

        # Limits that involve the variables, and fixed checks (torques of arms
        # that do not compensate: their wrench is fixed at the nominal share).
        self.limits, self.fixed_limits = [], []
        for i, arm in enumerate(self.arms):
            if arm.torque_limit is not None:
                lim = TorqueLimit(i, arm.name, np.array(arm.torque_limit, dtype=float))
                if len(lim.bound):
                    (self.limits if arm.compensates else self.fixed_limits).append(lim)
        if internal_limit is not None:
            force, torque = internal_limit
            for i, arm in enumerate(self.arms):
                lim = InternalLimit(i, arm.name, force, torque)
                if len(lim.bound):
                    self.limits.append(lim)
        self.rows = [LimitRow(n, b) for lim in self.limits for n, b in zip(lim.names, lim.bound)]
        self.m = 2 * len(self.rows)
        self.n_alpha = 0 if fixed_alpha else self.p
        self.nx = self.ny + self.n_alpha
        self._backends = {}
        self._q2 = np.zeros(self.ny)
        self._lb2, self._ub2 = np.full(self.ny, -np.inf), np.full(self.ny, np.inf)
        if method == "qp":
            make_backend(solver, 1, 1)  # fail early on an unknown or broken solver
        self.warm_start = warm_start
        self.time_limit_s = time_limit_s
        self._prepare()

    def _prepare(self):
        """Everything about the structure that the per-tick code reuses."""
        self._grasp_matrix = GraspMatrixBuilder(self.k)
        self._wrench_rotation = WrenchRotationBuffer()
        self._alpha_one = _readonly(np.ones(self.p))
        self._w_col = self.w_diag[:, None]
        self._compensation = CompensationPlan(self.compensating, self.w_diag, self.per_axis, self.sets)
        # variable limits first (they make the QP rows), then the fixed checks
        self._limit_rows = LimitRows(self.k, self.limits + self.fixed_limits)
        self._n_var = len(self.rows)
        self._bound_col = self._limit_rows.bound[: self._n_var, None]
        self._fixed_threshold = self._limit_rows.bound[self._n_var :] * (1 + RESIDUAL_TOL)
        # reused every tick: backends must not write into q, lb, ub (tests/test_hotpath.py checks)
        self._lb = np.concatenate([np.full(self.ny, -np.inf), np.zeros(self.n_alpha)])
        self._ub = np.concatenate([np.full(self.ny, np.inf), np.ones(self.n_alpha)])
        self._q1 = np.concatenate([np.zeros(self.ny), -np.ones(self.p)])
        self._identity_r6 = _readonly(np.eye(6))
        self._no_disturbance = _readonly(np.zeros((self.k, 6)))
        self._none = [None] * self.k
        self._z = np.zeros((6 * self.k, self.ny))
        for col, j in enumerate(self.comp_arms[1:]):
            self._z[6 * j : 6 * j + 6, 6 * col : 6 * col + 6] = np.eye(6)
        self._eye6 = np.eye(6)
        self._stage_backends = (None, None)
        self._kernel = self._make_kernel()

    def _make_kernel(self):
        """The compiled per-tick arithmetic (allocator/_fastpath.c) for this structure,
        with the arrays it writes the QP rows into; None without a C compiler."""
        module = fastpath()
        if module is None:
            return None
        rows = []
        for lim in self._limit_rows.limits:
            torque = isinstance(lim, TorqueLimit)
            index = lim.joints if torque else lim.components
            rows += [(0 if torque else 1, lim.arm, int(i), float(b)) for i, b in zip(index, lim.bound)]
        m, ny = self.m, self.ny
        # the solvers' own bound buffers where they offer them (Backend.bind): h needs no copy
        stage1 = self._backend(1) if self.method == "qp" and self.nx else None
        stage2 = self._backend(2) if self.method == "qp" and ny else None
        self._stage_backends = (stage1, stage2)
        self._A1 = np.zeros((m, self.nx))
        self._h1 = stage1.bind(self._lb, self._ub) if stage1 else np.zeros(m)
        self._A2, self._H2 = np.zeros((m, ny)), np.zeros((ny, ny))
        self._h2 = stage2.bind(self._lb2, self._ub2) if stage2 else np.zeros(m)
        kernel = module.Kernel(self.k, self.p, ny, self.n_alpha, int(self.method == "analytic"),
                               self.w_diag, self.comp_arms, self.sets, rows, self._n_var,
                               self._A1, self._h1, self._A2, self._h2, self._H2)
        kernel.bind(stage1.solve_bound if stage1 else None, stage2.solve_bound if stage2 else None,
                    self._q1, self._q2, Allocation, self.method,
                    self.solver_name if self.method == "qp" else None,
                    tuple(self._limit_rows.names), time.perf_counter)
        return kernel

    # -- per-tick assembly -------------------------------------------------

    def _backend(self, stage: int):
        """Stage 1 runs over x = (y, alpha); stage 2 over y alone (alpha held)."""
        if stage not in self._backends:
            n = self.nx if stage == 1 else self.ny
            self._backends[stage] = make_backend(
                self.solver_name, n, self.m, warm_start=self.warm_start,
                time_limit_s=self.time_limit_s)
        return self._backends[stage]

    def _null_basis(self, g: np.ndarray) -> np.ndarray:
        """Z (6K x ny); arm c0's block is -G_c0^-1 G_j = -(I + G_j - G_c0). Reused next tick."""
        z = self._z
        if not self.ny:
            return z
        c0 = self.comp_arms[0]
        g_c0 = g[:, 6 * c0 : 6 * c0 + 6]
        for col, j in enumerate(self.comp_arms[1:]):
            np.subtract(g_c0, self._eye6 + g[:, 6 * j : 6 * j + 6], out=z[6 * c0 : 6 * c0 + 6, 6 * col : 6 * col + 6])
        return z

    def allocate(
        self,
        desired_wrench,
        grasps,
        disturbances=None,
        jacobians=None,
        biases=None,
        object_rotation=None,
        alpha=None,
    ) -> Allocation:
        """Allocate the desired object wrench F_o^d (6, world axes, at the COM).

        grasps: K x 3 [m], COM to grasp point, world axes.
        disturbances: K x 6 F^ext at each grasp point (force N, torque N*m).
        jacobians: per arm 6 x n (LOCAL_WORLD_ALIGNED at the grasp point) or None.
        biases: per arm n [N*m] (gravity + Coriolis) or None.
        object_rotation: 3 x 3, object to world (identity by default).
        alpha: fixed alpha (scalar or 6) for method analytic or a fixed-alpha QP.
        """
        t0 = time.perf_counter()
        if self._kernel is not None:  # the compiled path; anything unusual goes the numpy way
            out = self._kernel.run(desired_wrench, grasps, disturbances, jacobians, biases,
                                   object_rotation, alpha, t0)
            if out is not None:
                return out
        return self._allocate_numpy(desired_wrench, grasps, disturbances, jacobians, biases,
                                    object_rotation, alpha, t0)

    def _allocate_numpy(self, desired_wrench, grasps, disturbances, jacobians, biases,
                        object_rotation, alpha, t0) -> Allocation:
        """The same allocation in numpy: the reference for the compiled path, and the
        path for input the kernel leaves alone and for infeasible or failed solves."""
        k = self.k
        f_o = np.asarray(desired_wrench, dtype=float).reshape(6)
        grasps = np.asarray(grasps, dtype=float).reshape(k, 3)
        f_ext = (self._no_disturbance if disturbances is None
                 else np.asarray(disturbances, dtype=float).reshape(k, 6))
        r6 = self._identity_r6 if object_rotation is None else \
            self._wrench_rotation(np.asarray(object_rotation, dtype=float))
        jacobians = jacobians if jacobians is not None else self._none
        biases = biases if biases is not None else self._none

        g = self._grasp_matrix(grasps)
        g_w = weighted_inverse_cholesky(g, self._w_col)
        comp = self._compensation(g, f_ext, r6 if self.per_axis else None)
        f0 = g_w @ f_o
        f_ext = f_ext.ravel()

        if self.method == "analytic" or alpha is not None:
            a_fixed = self._alpha_vector(alpha)  # None: alpha = 1
        else:
            a_fixed = None

        if self.method == "analytic":  # no rows needed: the report evaluates the limits
            f = f0 + comp.b @ a_fixed
            tick = _Tick(jacobians, biases, g, g_w, r6, f_ext, None, None)
            return self._report("optimal", f, a_fixed, comp, f_o, tick, f0, t0, 0, f_a=f)

        L, c = self._limit_rows.build(jacobians, biases, g, g_w, r6, f_ext)
        tick = _Tick(jacobians, biases, g, g_w, r6, f_ext, L, c)

        # y's scale (the problem's wrench magnitude); y is empty for K = 2 with one compensator
        y_scale = max(1.0, float(np.abs(f_o).max()), float(np.abs(comp.w_comp).max())) if self.ny else 1.0
        z = self._null_basis(g)
        if a_fixed is None:
            m_map = np.hstack([z * y_scale, comp.b]) if self.ny else comp.b
            offset = f0
        else:
            m_map = z * y_scale
            offset = f0 + comp.b @ a_fixed
        values = L @ offset + c  # every limit at the offset point
        A, h = self._rows(L, values, m_map)

        if self.fixed_limits:
            fixed_excess = self._fixed_excess(L, c, f0, values if a_fixed is None else None)
            if fixed_excess:
                return self._infeasible(fixed_excess, A, h, a_fixed, comp, f_o, tick, f0, t0, y_scale, z)

        lb, ub = self._lb, self._ub
        iterations = 0
        if self.nx == 0:
            x = np.zeros(0)
            if self.m and np.max(-h) > RESIDUAL_TOL:
                return self._infeasible([], A, h, a_fixed, comp, f_o, tick, f0, t0, y_scale, z)
        else:
            if self.n_alpha and not self.m:
                x = np.concatenate([np.zeros(self.ny), np.ones(self.p)])  # nothing limits alpha
            elif self.n_alpha:
                res = self._backend(1).solve(None, self._q1, A, h, lb, ub)
                iterations += res.iterations
                if res.status != "optimal":
                    return self._failure(res.status, A, h, lb, ub, a_fixed, comp, f_o, tick, f0, t0,
                                         y_scale, z)
                x = res.x
                if not self.per_axis:
                    x[self.ny] = _ratio_test(A, h, x)
            if self.ny:
                zw = z * (y_scale / np.sqrt(self.w_diag))[:, None]
                hy = zw.T @ zw
                hy /= float(np.max(np.diag(hy)))
                a_y = A[:, : self.ny]
                a_star = np.clip(x[self.ny :], 0.0, 1.0) if self.n_alpha else None
                for back_off in (0.0, ALPHA_BAND):  # the second try absorbs a looser stage 1
                    h2 = h if a_star is None else h - A[:, self.ny :] @ np.maximum(a_star - back_off, 0.0)
                    res = self._backend(2).solve(hy, self._q2, a_y, h2, self._lb2, self._ub2)
                    iterations += res.iterations
                    if res.status == "optimal" or a_star is None:
                        break
                if res.status != "optimal":
                    return self._failure(res.status, A, h, lb, ub, a_fixed, comp, f_o, tick, f0, t0,
                                         y_scale, z)
                x = res.x if a_star is None else np.concatenate([res.x, np.maximum(a_star - back_off, 0.0)])
            if self.m and np.max(A @ x - h) > RESIDUAL_TOL:
                return self._failure("failed", A, h, lb, ub, a_fixed, comp, f_o, tick, f0, t0,
                                     y_scale, z)
        alpha_v = a_fixed if a_fixed is not None else _unit_interval(x[self.ny :])
        f_a = f0 + comp.b @ alpha_v
        f = f_a + z @ (y_scale * x[: self.ny]) if self.ny else f_a
        return self._report("optimal", f, alpha_v, comp, f_o, tick, f0, t0, iterations, f_a=f_a)

    def _alpha_vector(self, alpha) -> np.ndarray:
        if alpha is None:
            return self._alpha_one
        if isinstance(alpha, (float, int)):
            return np.full(self.p, float(alpha))
        a = np.atleast_1d(np.asarray(alpha, dtype=float))
        if a.size == 1:
            return np.full(self.p, float(a[0]))
        if a.size != self.p:
            raise ValueError(f"alpha has {a.size} components; {self.p} expected for this alpha_mode")
        return a

    def _rows(self, L: np.ndarray, values: np.ndarray, m_map: np.ndarray):
        """Scaled rows A x <= h: +-(L M x + v0) <= bound, divided by bound.

        ``values`` is L offset + c for every limit; the first ``len(rows)`` are
        the variable limits'.
        """
        n = self._n_var
        A = np.empty((2 * n, m_map.shape[1]))
        h = np.empty(2 * n)
        if not n:
            return A, h
        np.divide(L[:n] @ m_map, self._bound_col, out=A[:n])
        np.negative(A[:n], out=A[n:])
        v = values[:n] / self._bound_col[:, 0]
        np.subtract(1.0, v, out=h[:n])
        np.add(1.0, v, out=h[n:])
        return A, h

    def _fixed_excess(self, L, c, f0: np.ndarray, values=None) -> list[dict]:
        """The fixed limits (torques of arms outside C) at the nominal share f0."""
        n = self._n_var
        value = (L[n:] @ f0 + c[n:]) if values is None else values[n:]
        bound = self._limit_rows.bound[n:]
        over = np.abs(value) > self._fixed_threshold
        if not over.any():
            return []
        over = over.nonzero()[0]
        names = self._limit_rows.names
        return [{"name": names[n + r], "value": float(value[r]), "limit": float(bound[r]),
                 "excess": float(abs(value[r]) - bound[r])} for r in over.tolist()]

    def _limit_report(self, torques: list, internal: np.ndarray):
        """(active names, violations, max |value| / limit) over every limit, from
        the reported torques and internal wrenches."""
        rows = self._limit_rows
        if not rows.n:
            return [], [], 0.0
        value = rows.values(torques, internal)
        ratio = np.abs(value) / rows.bound
        max_ratio = float(ratio.max())
        if max_ratio < 1 - ACTIVE_TOL:
            return [], [], max_ratio
        names = rows.names
        active = [names[r] for r in (ratio >= 1 - ACTIVE_TOL).nonzero()[0].tolist()]
        if max_ratio <= 1 + RESIDUAL_TOL:
            return active, [], max_ratio
        violations = [{"name": names[r], "value": float(value[r]), "limit": float(rows.bound[r]),
                       "excess": float(abs(value[r]) - rows.bound[r])}
                      for r in (ratio > 1 + RESIDUAL_TOL).nonzero()[0].tolist()]
        return active, violations, max_ratio

    # -- outcomes ------------------------------------------------------------

    def _failure(self, status, A, h, lb, ub, a_fixed, comp, f_o, tick, f0, t0, y_scale, z):
        """Solver did not return an acceptable point: is the problem infeasible?"""
        try:
            slack, x = minimal_violation(A, h, lb, ub)
        except RuntimeError:  # HiGHS refused the rows too (e.g. absurdly scaled input)
            slack, x = np.zeros(A.shape[0]), np.zeros(A.shape[1])
        if np.sum(slack) > FEASIBILITY_TOL:
            return self._infeasible([], A, h, a_fixed, comp, f_o, tick, f0, t0, y_scale, z,
                                    diagnosis=(slack, x))
        status = "timeout" if status == "timeout" else "solver_failed"
        alpha_v = a_fixed if a_fixed is not None else np.zeros(self.p)
        return self._report(status, f0 + comp.b @ alpha_v, alpha_v, comp, f_o, tick, f0, t0, 0)

    def _infeasible(self, fixed, A, h, a_fixed, comp, f_o, tick, f0, t0, y_scale, z,
                    diagnosis=None):
        if diagnosis is None:
            try:
                diagnosis = minimal_violation(A, h, self._lb, self._ub)
            except RuntimeError:  # name what is known (the fixed checks) rather than fail
                diagnosis = (np.zeros(A.shape[0]), np.zeros(A.shape[1]))
        slack, x = diagnosis
        conflicts = list(fixed)
        nrow = len(self.rows)
        seen = {c["name"] for c in conflicts}
        for r in range(A.shape[0]):
            if slack[r] > FEASIBILITY_TOL:
                row = self.rows[r % nrow]
                if row.name not in seen:
                    seen.add(row.name)
                    conflicts.append({"name": row.name, "limit": row.bound,
                                      "excess": float(slack[r] * row.bound)})
        alpha_v = a_fixed if a_fixed is not None else (
            np.clip(x[self.ny :], 0, 1) if len(x) else np.zeros(self.p))
        y = x[: self.ny] if len(x) else np.zeros(self.ny)
        f = f0 + comp.b @ alpha_v + z @ (y_scale * y)
        out = self._report("infeasible", f, alpha_v, comp, f_o, tick, f0, t0, 0)
        out.conflicts = conflicts
        out.active_limits = [c["name"] for c in conflicts]
        return out

    def _report(self, status, f, alpha_v, comp: Compensation, f_o, tick: _Tick, f0, t0,
                iterations, f_a=None) -> Allocation:
        """``f_a``: F_a(alpha) when the caller has it already (may be ``f`` itself)."""
        k = self.k
        if f_a is None:
            f_a = f0 + comp.b @ alpha_v
        elif f_a is f:
            f_a = f.copy()  # the reported arrays must not share memory
        wrenches = f.reshape(k, 6)
        torques = [None if tick.jacobians[i] is None
                   else tick.jacobians[i].T @ wrenches[i] + tick.biases[i] for i in range(k)]
        loaded = f + tick.f_ext
        object_wrench = tick.g @ loaded
        # (I - G^W G)(F + F^ext) without forming the 6K x 6K projector
        internal_world = (loaded - tick.g_w @ object_wrench).reshape(k, 6)
        internal = internal_world @ tick.r6  # row-wise R6^T
        active, violations, max_ratio = self._limit_report(torques, internal)
        alpha_out = alpha_v.copy() if self.per_axis else float(alpha_v[0])
        return Allocation(
            status=status, method=self.method,
            solver=self.solver_name if self.method == "qp" else None,
            alpha=alpha_out, wrenches=wrenches, torques=torques, internal=internal,
            object_wrench=object_wrench, residual=object_wrench - f_o,
            active_limits=active if status == "optimal" else [],
            violations=violations,
            analytic_wrenches=f_a.reshape(k, 6),
            solve_time_us=(time.perf_counter() - t0) * 1e6, iterations=iterations,
            max_limit_ratio=max_ratio,
        )


__all__ = ["Allocator", "ArmConfig", "Allocation", "METHODS", "ALPHA_MODES"]

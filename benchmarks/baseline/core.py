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
2. a QP over y with alpha held in [alpha* - 1e-7, alpha*]:
   min 1/2 (Zy)^T W^-1 (Zy) + rho/2 (alpha - alpha*)^2, i.e. the F closest
   to F_a(alpha*) in the W^-1 metric, since F - F_a(alpha) = Z y.
   Skipped when y is empty (K = 2 with one compensator: F = F_a(alpha*)).

The reported alpha is therefore within 1e-7 of the largest feasible alpha.
Rows are divided by their limit, so every row reads "fraction of the limit".
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .compensation import Compensation, compensation, compensator_sets
from allocator.diagnose import FEASIBILITY_TOL, minimal_violation
from .grasp import grasp_block, grasp_matrix, share_weights, wrench_rotation
from .limits import InternalLimit, TickData, TorqueLimit
from allocator.solvers import DEFAULT_SOLVER, make_backend, solver_info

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
    slack = h - A[:, :-1] @ x[:-1]
    up = a > 1e-12
    alpha = min(1.0, float(np.min(slack[up] / a[up]))) if np.any(up) else 1.0
    return alpha if alpha >= 0.0 else float(x[-1])


class Allocator:
    """A fixed problem structure with a warm solver: call ``allocate`` each tick.

    Parameters are the structure (arms, which limits exist, alpha mode); the
    per-tick numbers (grasps, Jacobians, biases, disturbances, desired wrench,
    object orientation) go to ``allocate``.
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

    # -- per-tick assembly -------------------------------------------------

    def _backend(self, stage: int):
        if stage not in self._backends:
            n = self.nx if stage == 1 else self.ny
            self._backends[stage] = make_backend(
                self.solver_name, n, self.m, warm_start=self.warm_start,
                time_limit_s=self.time_limit_s)
        return self._backends[stage]

    def _null_basis(self, grasps: np.ndarray) -> np.ndarray:
        z = np.zeros((6 * self.k, self.ny))
        if not self.ny:
            return z
        c0 = self.comp_arms[0]
        for col, j in enumerate(self.comp_arms[1:]):
            cs = slice(6 * col, 6 * col + 6)
            z[6 * j : 6 * j + 6, cs] = np.eye(6)
            z[6 * c0 : 6 * c0 + 6, cs] = -grasp_block(grasps[j] - grasps[c0])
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
        f_o = np.asarray(desired_wrench, dtype=float).reshape(6)
        grasps = np.asarray(grasps, dtype=float).reshape(self.k, 3)
        f_ext = (np.zeros((self.k, 6)) if disturbances is None
                 else np.asarray(disturbances, dtype=float).reshape(self.k, 6))
        rot = np.eye(3) if object_rotation is None else np.asarray(object_rotation, dtype=float)
        r6 = wrench_rotation(rot)
        jacobians = jacobians if jacobians is not None else [None] * self.k
        biases = biases if biases is not None else [None] * self.k

        g = grasp_matrix(grasps)
        wgt = self.w_diag[:, None] * g.T
        g_w = wgt @ np.linalg.inv(g @ wgt)
        comp = compensation(g, self.w_diag, grasps, f_ext, self.compensating,
                            r6 if self.per_axis else None, self.sets)
        f0 = g_w @ f_o
        tick = TickData(jacobians, biases, np.eye(6 * self.k) - g_w @ g, r6, f_ext.ravel())

        if self.method == "analytic" or alpha is not None:
            a_fixed = self._alpha_vector(1.0 if alpha is None else alpha)
        else:
            a_fixed = None

        if self.method == "analytic":
            f = f0 + comp.b @ a_fixed
            return self._report("optimal", f, a_fixed, comp, f_o, g, tick, f0, t0, 0)

        y_scale = max(1.0, float(np.max(np.abs(f_o))), float(np.max(np.abs(comp.w_comp))))
        z = self._null_basis(grasps)
        if a_fixed is None:
            m_map = np.hstack([z * y_scale, comp.b])
            offset = f0
        else:
            m_map = z * y_scale
            offset = f0 + comp.b @ a_fixed
        A, h = self._rows(tick, offset, m_map)

        fixed_excess = self._fixed_excess(tick, f0)
        if fixed_excess:
            return self._infeasible(fixed_excess, A, h, a_fixed, comp, f_o, g, tick, f0, t0, y_scale, z)

        lb = np.concatenate([np.full(self.ny, -np.inf), np.zeros(self.n_alpha)])
        ub = np.concatenate([np.full(self.ny, np.inf), np.ones(self.n_alpha)])
        iterations = 0
        if self.nx == 0:
            x = np.zeros(0)
            if self.m and np.max(-h) > RESIDUAL_TOL:
                return self._infeasible([], A, h, a_fixed, comp, f_o, g, tick, f0, t0, y_scale, z)
        else:
            if self.n_alpha and not self.m:
                x = np.concatenate([np.zeros(self.ny), np.ones(self.p)])  # nothing limits alpha
            elif self.n_alpha:
                q = np.concatenate([np.zeros(self.ny), -np.ones(self.p)])
                res = self._backend(1).solve(None, q, A, h, lb, ub)
                iterations += res.iterations
                if res.status != "optimal":
                    return self._failure(res.status, A, h, lb, ub, a_fixed, comp, f_o, g, tick, f0, t0,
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
                    return self._failure(res.status, A, h, lb, ub, a_fixed, comp, f_o, g, tick, f0, t0,
                                         y_scale, z)
                x = res.x if a_star is None else np.concatenate([res.x, np.maximum(a_star - back_off, 0.0)])
                if self.n_alpha and not self.per_axis:
                    x[self.ny] = min(float(a_star[0]), _ratio_test(A, h, x))
            if self.m and np.max(A @ x - h) > RESIDUAL_TOL:
                return self._failure("failed", A, h, lb, ub, a_fixed, comp, f_o, g, tick, f0, t0,
                                     y_scale, z)
        alpha_v = a_fixed if a_fixed is not None else np.clip(x[self.ny :], 0.0, 1.0)
        f = f0 + comp.b @ alpha_v + z @ (y_scale * x[: self.ny])
        return self._report("optimal", f, alpha_v, comp, f_o, g, tick, f0, t0, iterations)

    def _alpha_vector(self, alpha) -> np.ndarray:
        a = np.atleast_1d(np.asarray(alpha, dtype=float))
        if a.size == 1:
            return np.full(self.p, float(a[0]))
        if a.size != self.p:
            raise ValueError(f"alpha has {a.size} components; {self.p} expected for this alpha_mode")
        return a

    def _rows(self, tick: TickData, offset: np.ndarray, m_map: np.ndarray):
        """Scaled rows A x <= h: +-(L M x + v0) <= bound, divided by bound."""
        if not self.limits:
            return np.zeros((0, m_map.shape[1])), np.zeros(0)
        coeffs, values, bounds = [], [], []
        for lim in self.limits:
            lm, v0 = lim.affine(tick, offset, m_map)
            coeffs.append(lm / lim.bound[:, None])
            values.append(v0 / lim.bound)
        c = np.vstack(coeffs)
        v = np.concatenate(values)
        return np.vstack([c, -c]), np.concatenate([1.0 - v, 1.0 + v])

    def _fixed_excess(self, tick: TickData, f0: np.ndarray) -> list[dict]:
        out = []
        for lim in self.fixed_limits:
            _, value = lim.affine(tick, f0, np.zeros((6 * self.k, 0)))
            for name, v, b in zip(lim.names, value, lim.bound):
                if abs(v) > b * (1 + RESIDUAL_TOL):
                    out.append({"name": name, "value": float(v), "limit": float(b),
                                "excess": float(abs(v) - b)})
        return out

    # -- outcomes ------------------------------------------------------------

    def _failure(self, status, A, h, lb, ub, a_fixed, comp, f_o, g, tick, f0, t0, y_scale, z):
        """Solver did not return an acceptable point: is the problem infeasible?"""
        slack, x = minimal_violation(A, h, lb, ub)
        if np.sum(slack) > FEASIBILITY_TOL:
            return self._infeasible([], A, h, a_fixed, comp, f_o, g, tick, f0, t0, y_scale, z,
                                    diagnosis=(slack, x))
        status = "timeout" if status == "timeout" else "solver_failed"
        alpha_v = a_fixed if a_fixed is not None else np.zeros(self.p)
        return self._report(status, f0 + comp.b @ alpha_v, alpha_v, comp, f_o, g, tick, f0, t0, 0)

    def _infeasible(self, fixed, A, h, a_fixed, comp, f_o, g, tick, f0, t0, y_scale, z,
                    diagnosis=None):
        if diagnosis is None:
            lb = np.concatenate([np.full(self.ny, -np.inf), np.zeros(self.n_alpha)])
            ub = np.concatenate([np.full(self.ny, np.inf), np.ones(self.n_alpha)])
            diagnosis = minimal_violation(A, h, lb, ub)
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
        out = self._report("infeasible", f, alpha_v, comp, f_o, g, tick, f0, t0, 0)
        out.conflicts = conflicts
        out.active_limits = [c["name"] for c in conflicts]
        return out

    def _report(self, status, f, alpha_v, comp: Compensation, f_o, g, tick: TickData, f0, t0,
                iterations) -> Allocation:
        k = self.k
        wrenches = f.reshape(k, 6)
        torques = [None if tick.jacobians[i] is None
                   else tick.jacobians[i].T @ wrenches[i] + tick.biases[i] for i in range(k)]
        internal_world = (tick.projector @ (f + tick.f_ext)).reshape(k, 6)
        internal = internal_world @ tick.r6  # row-wise R6^T
        object_wrench = g @ (f + tick.f_ext)
        active, violations, max_ratio = [], [], 0.0
        for lim in self.limits + self.fixed_limits:
            _, value = lim.affine(tick, f, np.zeros((6 * k, 0)))
            for name, v, b in zip(lim.names, value, lim.bound):
                ratio = abs(v) / b
                max_ratio = max(max_ratio, ratio)
                if ratio >= 1 - ACTIVE_TOL and name not in active:
                    active.append(name)
                if ratio > 1 + RESIDUAL_TOL:
                    violations.append({"name": name, "value": float(v), "limit": float(b),
                                       "excess": float(abs(v) - b)})
        alpha_out = alpha_v.copy() if self.per_axis else float(alpha_v[0])
        return Allocation(
            status=status, method=self.method,
            solver=self.solver_name if self.method == "qp" else None,
            alpha=alpha_out, wrenches=wrenches, torques=torques, internal=internal,
            object_wrench=object_wrench, residual=object_wrench - f_o,
            active_limits=active if status == "optimal" else [],
            violations=violations,
            analytic_wrenches=(f0 + comp.b @ alpha_v).reshape(k, 6),
            solve_time_us=(time.perf_counter() - t0) * 1e6, iterations=iterations,
            max_limit_ratio=max_ratio,
        )


__all__ = ["Allocator", "ArmConfig", "Allocation", "METHODS", "ALPHA_MODES", "solver_info"]

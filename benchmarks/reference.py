"""High-accuracy reference and solution checks, written from first principles.

Nothing here uses the allocator's reduced formulation or its row builder: the
stage-1 LP is posed in the full variables v = (F, alpha), unscaled, with

    G F + D alpha = F_o^d                 (D = w_comp, or R6 diag(R6^T w_comp) per axis)
    F_i = (G^W F_o^d)_i                   for arms i outside C
    |J_i^T F_i + b_i| <= tau_max_i        (finite entries)
    |R6^T [(I - G^W G)(F + F^ext)]_i| <= internal limit (object axes)
    0 <= alpha <= 1

and solved by SciPy's HiGHS with tight tolerances: max sum(alpha).
``check`` measures a returned solution against the same constraints.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

HIGHS_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def grasp_matrix(grasps) -> np.ndarray:
    return np.hstack([np.block([[np.eye(3), np.zeros((3, 3))], [_skew(r), np.eye(3)]])
                      for r in np.asarray(grasps, float)])


def weights(problem) -> np.ndarray:
    return np.concatenate([[m] * 3 + [j] * 3
                           for m, j in zip(problem["mass_share"], problem["inertia_share"])])


def _blockdiag_rot(rot):
    r6 = np.zeros((6, 6))
    r6[:3, :3] = r6[3:, 3:] = rot
    return r6


class Setup:
    """The quantities of one problem, computed once (first principles)."""

    def __init__(self, p: dict):
        self.k = int(p["k"])
        self.G = grasp_matrix(p["grasps"])
        w = weights(p)
        wg = np.diag(w) @ self.G.T
        self.GW = wg @ np.linalg.solve(self.G @ wg, np.eye(6))
        self.fo = np.asarray(p["desired"], float)
        self.fext = np.asarray(p["disturbances"], float).ravel()
        self.comp = np.asarray(p["compensates"], bool)
        self.rot = np.asarray(p["rotation"], float)
        self.r6 = _blockdiag_rot(self.rot)
        w_comp = self.G @ self.fext if self.comp.any() else np.zeros(6)
        self.w_comp = w_comp
        self.per_axis = p["alpha_mode"] == "per_axis"
        self.D = (self.r6 @ np.diag(self.r6.T @ w_comp)) if self.per_axis else w_comp[:, None]
        self.p = self.D.shape[1]
        self.f_nominal = self.GW @ self.fo
        self.P = np.eye(6 * self.k) - self.GW @ self.G
        self.J = [np.asarray(j, float) for j in p["jacobians"]]
        self.b = [np.asarray(b, float) for b in p["biases"]]
        self.tau_max = [np.asarray(t, float) for t in p["torque_limit"]]
        il = p.get("internal_limit")
        self.internal = None if il is None else np.concatenate([np.asarray(il[0], float),
                                                                np.asarray(il[1], float)])
        self.scale = max(1.0, float(np.max(np.abs(self.fo))), float(np.max(np.abs(w_comp))))

    # value = L F + c for every limited quantity, with its bound
    def limit_rows(self):
        n = 6 * self.k
        rows, consts, bounds = [], [], []
        for i in range(self.k):
            lim = self.tau_max[i]
            fin = np.isfinite(lim)
            L = np.zeros((7, n))
            L[:, 6 * i : 6 * i + 6] = self.J[i].T
            rows.append(L[fin]); consts.append(self.b[i][fin]); bounds.append(lim[fin])
        if self.internal is not None:
            fin = np.isfinite(self.internal)
            for i in range(self.k):
                L = self.r6.T @ self.P[6 * i : 6 * i + 6]
                rows.append(L[fin]); consts.append((L @ self.fext)[fin]); bounds.append(self.internal[fin])
        return np.vstack(rows), np.concatenate(consts), np.concatenate(bounds)


_SETUPS: dict[int, tuple[dict, Setup]] = {}


def setup_of(p: dict) -> Setup:
    """Setup(p), cached for the life of the problem dict (checks run per tick)."""
    hit = _SETUPS.get(id(p))
    if hit is not None and hit[0] is p:
        return hit[1]
    if len(_SETUPS) > 4096:
        _SETUPS.clear()
    s = Setup(p)
    _SETUPS[id(p)] = (p, s)
    return s


def solve_reference(p: dict):
    """(status, alpha (p,), F (6K,)) of max sum(alpha), by HiGHS on the full problem."""
    s = Setup(p)
    n = 6 * s.k
    nv = n + s.p
    a_eq = [np.hstack([s.G, s.D])]
    b_eq = [s.fo]
    for i in np.flatnonzero(~s.comp):
        e = np.zeros((6, nv))
        e[:, 6 * i : 6 * i + 6] = np.eye(6)
        a_eq.append(e)
        b_eq.append(s.f_nominal[6 * i : 6 * i + 6])
    L, c, bnd = s.limit_rows()
    Lv = np.hstack([L, np.zeros((len(L), s.p))])
    a_ub = np.vstack([Lv, -Lv])
    b_ub = np.concatenate([bnd - c, bnd + c])
    cost = np.concatenate([np.zeros(n), -np.ones(s.p)])
    bounds = [(None, None)] * n + [(0.0, 1.0)] * s.p
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, A_eq=np.vstack(a_eq), b_eq=np.concatenate(b_eq),
                  bounds=bounds, method="highs", options=HIGHS_OPTIONS)
    if res.status == 2:
        return "infeasible", None, None
    if res.status != 0:
        raise RuntimeError(f"reference LP failed: {res.message}")
    return "optimal", res.x[n:], res.x[:n]


def check(p: dict, wrenches, alpha) -> dict:
    """Residuals of a returned solution (K x 6 wrenches, alpha) against the problem.

    equality: |G F + D alpha - F_o^d|_inf and |F_i - (G^W F_o^d)_i|_inf (i outside C),
    relative to the problem's wrench scale; limits: max(|value| / bound - 1, 0).
    """
    s = setup_of(p)
    f = np.asarray(wrenches, float).ravel()
    a = np.atleast_1d(np.asarray(alpha, float))
    eq = np.max(np.abs(s.G @ f + s.D @ a - s.fo)) / s.scale
    fixed = 0.0
    for i in np.flatnonzero(~s.comp):
        fixed = max(fixed, np.max(np.abs(f[6 * i : 6 * i + 6] - s.f_nominal[6 * i : 6 * i + 6])) / s.scale)
    L, c, bnd = s.limit_rows()
    ratio = np.abs(L @ f + c) / bnd
    limit = max(float(np.max(ratio)) - 1.0, 0.0) if len(ratio) else 0.0
    bound = max(float(np.max(-a)), float(np.max(a - 1.0)), 0.0)
    return {"equality": float(max(eq, fixed)), "limits": limit, "alpha_bounds": bound,
            "primal": float(max(eq, fixed, limit, bound)),
            "max_ratio": float(np.max(ratio)) if len(ratio) else 0.0}


def limit_excess(p: dict, wrenches):
    """Per-limit-kind largest |value| / bound - 1 (torque, internal) for wrenches F."""
    s = Setup(p)
    f = np.asarray(wrenches, float).ravel()
    tau = max(float(np.max(np.abs(s.J[i].T @ f[6 * i : 6 * i + 6] + s.b[i]) / s.tau_max[i]))
              for i in range(s.k)) - 1.0
    internal = None
    if s.internal is not None:
        vals = (np.kron(np.eye(s.k), s.r6.T) @ (s.P @ (f + s.fext))).reshape(s.k, 6)
        fin = np.isfinite(s.internal)
        internal = float(np.max(np.abs(vals[:, fin]) / s.internal[fin])) - 1.0
    return tau, internal


def object_residual(p: dict, wrenches) -> float:
    """|G (F + F^ext) - F_o^d| (force part norm, N) and torque part norm (N*m)."""
    s = Setup(p)
    r = s.G @ (np.asarray(wrenches, float).ravel() + s.fext) - s.fo
    return float(np.linalg.norm(r[:3])), float(np.linalg.norm(r[3:]))

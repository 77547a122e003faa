"""Which limits conflict, when no alpha >= 0 satisfies them all.

An L1 slack LP over the same scaled rows: minimise sum(s) subject to
A x - s <= h, s >= 0. Rows are normalised by their bound, so a slack is the
excess as a fraction of that limit. The rows left with a positive slack are
the smallest set of limits (in that metric) that must give way: those are
reported. Off the hot path (only when a tick is infeasible or a solve failed),
but still inside the control loop's tick: DAQP solves it in tens of µs, and
its answer is kept only when it satisfies the LP's optimality conditions
(KKT, checked here); otherwise SciPy's HiGHS (about 1.5 ms, mostly overhead)
decides.
"""

from __future__ import annotations

import daqp
import numpy as np
from scipy.optimize import linprog

from .solvers.base import BIG

FEASIBILITY_TOL = 1e-7
KKT_TOL = 1e-9  # stationarity, activity and feasibility, relative to the data's scale


def minimal_violation(A, h, lb, ub):
    """Return (slack per row, x) of the L1-minimal violation of A x <= h."""
    m, n = A.shape
    if n == 0:
        return np.maximum(-h, 0.0), np.zeros(0)
    found = _certified_daqp(A, h, lb, ub)
    return found if found is not None else _highs(A, h, lb, ub)


def _certified_daqp(A, h, lb, ub):
    """The slack LP by DAQP over z = (x, s), or None unless its solution and
    multipliers satisfy the KKT conditions (which, for an LP, prove optimality)."""
    m, n = A.shape
    rows = np.hstack([A, -np.eye(m)])
    cost = np.concatenate([np.zeros(n), np.ones(m)])
    upper = np.concatenate([np.minimum(ub, BIG), np.full(m, BIG), h])
    lower = np.concatenate([np.maximum(lb, -BIG), np.zeros(m), np.full(m, -BIG)])
    try:
        z, _, flag, info = daqp.solve(np.zeros((n + m, n + m)), cost, rows, upper, lower,
                                      np.zeros(n + 2 * m, dtype=np.int32), eps_prox=1e-3)
    except Exception:  # noqa: BLE001 - HiGHS decides instead
        return None
    if flag not in (1, 2) or not isinstance(info, dict) or info.get("lam") is None:
        return None
    z, lam = np.asarray(z, float), np.asarray(info["lam"], float)
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(lam))):
        return None
    # constraints: the n + m simple bounds on z, then the m rows; lam > 0 at an upper
    # bound, < 0 at a lower one, 0 when inactive (an active-set method's multipliers)
    value = np.concatenate([z, rows @ z])
    scale = max(1.0, float(np.max(np.abs(h))) if m else 1.0, float(np.max(np.abs(A))) if A.size else 1.0)
    stationarity = cost + lam[: n + m] + rows.T @ lam[n + m :]
    tol = KKT_TOL * scale
    if np.max(np.abs(stationarity)) > tol * max(1.0, float(np.max(np.abs(lam)))):
        return None
    if np.any(value > upper + tol) or np.any(value < lower - tol):
        return None
    at_upper, at_lower = lam > 0, lam < 0
    if np.any(np.abs(value[at_upper] - upper[at_upper]) > tol) or \
            np.any(np.abs(value[at_lower] - lower[at_lower]) > tol):
        return None
    return np.maximum(z[n:], 0.0), z[:n]


def _highs(A, h, lb, ub):
    m, n = A.shape
    c = np.concatenate([np.zeros(n), np.ones(m)])
    a_ub = np.hstack([A, -np.eye(m)])
    bounds = [(None if not np.isfinite(l) else l, None if not np.isfinite(u) else u)
              for l, u in zip(lb, ub)] + [(0, None)] * m
    res = linprog(c, A_ub=a_ub, b_ub=h, bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"diagnosis LP failed: {res.message}")
    return res.x[n:], res.x[:n]

"""Which limits conflict, when no alpha >= 0 satisfies them all.

An L1 slack LP over the same scaled rows: minimise sum(s) subject to
A x - s <= h, s >= 0. Rows are normalised by their bound, so a slack is the
excess as a fraction of that limit. The rows left with a positive slack are
the smallest set of limits (in that metric) that must give way: those are
reported. Solved with SciPy's HiGHS, off the hot path (only on failure).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

FEASIBILITY_TOL = 1e-7


def minimal_violation(A, h, lb, ub):
    """Return (slack per row, x) of the L1-minimal violation of A x <= h."""
    m, n = A.shape
    if n == 0:
        return np.maximum(-h, 0.0), np.zeros(0)
    c = np.concatenate([np.zeros(n), np.ones(m)])
    a_ub = np.hstack([A, -np.eye(m)])
    bounds = [(None if not np.isfinite(l) else l, None if not np.isfinite(u) else u)
              for l, u in zip(lb, ub)] + [(0, None)] * m
    res = linprog(c, A_ub=a_ub, b_ub=h, bounds=bounds, method="highs")
    if res.status != 0:
        raise RuntimeError(f"diagnosis LP failed: {res.message}")
    return res.x[n:], res.x[:n]

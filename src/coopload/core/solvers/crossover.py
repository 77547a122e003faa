"""The exact finish every backend's answer goes through (issue 19): a crossover.

A stage is  minimise 1/2 x^T H x + q^T x  subject to  A x <= h, lb <= x <= ub
(H None: an LP). From a backend's x, the rows within ``tol`` of their bound are
taken as the active set W; the point is moved onto W exactly (an LP: the
least-norm step that makes W's rows tight; a QP: the equality-constrained
minimiser on W) and certified by the KKT conditions:

- primal: every row and bound met to ``PRIMAL_TOL`` (the rows are fractions of
  their limits, so this is a fraction of a limit; tight, since a near-degenerate
  vertex turns a 1e-11 misfit into a 1e-8 error in alpha);
- dual: multipliers mu >= 0 on W with q + H x + A_W^T mu = 0 to ``DUAL_TOL``
  (relative to |q| + |H x|), found by non-negative least squares, so that a
  degenerate W (more rows than variables, dependent rows) is fine;
- complementarity: every row with mu > 0 tight to ``PRIMAL_TOL``.

Those conditions make x optimal for the problem as posed to about those
tolerances. ``finish`` tries the thresholds of ``LADDER`` in turn (a looser
backend leaves its active rows further from their bounds); when none certifies,
it solves the stage again by an exact method (an LP: HiGHS' dual simplex, a
vertex; a QP: DAQP's active-set method) and certifies that answer the same way.
The caller learns whether the answer is certified: it reports ``accuracy``.
"""

from __future__ import annotations

from time import perf_counter

import daqp
import numpy as np
from scipy.optimize import linprog, nnls

from coopload.core.solvers.base import BIG

PRIMAL_TOL = 1e-11
DUAL_TOL = 1e-9
VALUE_TOL = 1e-11  # sum(mu |row - bound|) over the multipliers' rows, relative to max(1, |objective|)
#: active-set thresholds tried in turn (fractions of a limit)
LADDER = (1e-9, 1e-12, 1e-7, 1e-5, 1e-3)  # 1e-12: rows a near-degenerate vertex passes within 1e-11
HIGHS_OPTIONS = {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


def _rows(A, h, lb, ub):
    """A x <= h and the finite simple bounds as one row set R x <= r."""
    n = A.shape[1]
    eye = np.eye(n)
    up, lo = np.isfinite(ub), np.isfinite(lb)
    return np.vstack([A, eye[up], -eye[lo]]), np.concatenate([h, ub[up], -lb[lo]])


def certify(H, q, R, r, x, tol):
    """x moved onto the rows within ``tol`` of their bound and KKT-certified, or None."""
    slack = r - R @ x
    w = np.flatnonzero(slack <= tol)
    if H is None:  # the LP's gradient is q wherever x is: the multipliers first
        mu, res = nnls(R[w].T, -q) if len(w) else (np.zeros(0), float(np.linalg.norm(q)))
        if res > DUAL_TOL * max(1.0, float(np.abs(q).max(initial=0.0))):
            return None
        if _kkt_met(R, r, x, w[mu > 0], mu[mu > 0], float(q @ x)):
            return x  # as it is (a simplex vertex)
        for rows in (w, w[mu > 0]):  # every near-active row tight, else only the multipliers' rows
            x2 = x + np.linalg.lstsq(R[rows], slack[rows], rcond=None)[0] if len(rows) else x
            if _kkt_met(R, r, x2, w[mu > 0], mu[mu > 0], float(q @ x2)):
                return x2
        return None
    n, m = len(x), len(w)
    kkt = np.block([[H, R[w].T], [R[w], np.zeros((m, m))]])
    x_w = np.linalg.lstsq(kkt, np.concatenate([-q, r[w]]), rcond=None)[0][:n]
    for x2 in (x_w, x):  # the minimiser on W, else the point as it came
        grad = q + H @ x2
        mu, res = nnls(R[w].T, -grad) if m else (np.zeros(0), float(np.linalg.norm(grad)))
        if res > DUAL_TOL * max(1.0, float(np.abs(grad).max(initial=0.0)), float(np.abs(q).max(initial=0.0))):
            continue
        if _kkt_met(R, r, x2, w[mu > 0], mu[mu > 0], float(q @ x2 + 0.5 * x2 @ H @ x2)):
            return x2
    return None


def _kkt_met(R, r, x, support, mu, value) -> bool:
    """Primal feasibility; the rows carrying a multiplier tight (complementarity), and by so
    little that sum(mu |row - bound|), what their misfit can move the objective, is within
    VALUE_TOL of it (a sensitive vertex turns a 1e-11 misfit into a 1e-8 error in alpha)."""
    if not np.isfinite(x).all():
        return False
    viol = R @ x - r
    if len(viol) and viol.max() > PRIMAL_TOL:
        return False
    miss = np.abs(viol[support])
    return not np.any(miss > PRIMAL_TOL) and float(mu @ miss) <= VALUE_TOL * max(1.0, abs(value))


def finish(H, q, A, h, lb, ub, x, deadline=None):
    """(x, certified): the backend's x made exact where the KKT certificate allows, else the
    exact method's answer (certified False when even that does not certify), else x as it
    came (certified False)."""
    R, r = _rows(A, h, lb, ub)
    if x is not None and np.isfinite(x).all():
        for tol in LADDER:
            x2 = certify(H, q, R, r, x, tol)
            if x2 is not None:
                return x2, True
    x_exact = exact_solve(H, q, A, h, lb, ub, deadline)
    if x_exact is not None:
        for tol in LADDER[:3]:
            x2 = certify(H, q, R, r, x_exact, tol)
            if x2 is not None:
                return x2, True
        return x_exact, False  # uncertified, but the exact method's
    return x, False


def exact_solve(H, q, A, h, lb, ub, deadline=None):
    """The stage by an exact method: an LP by HiGHS (a simplex vertex), a QP by DAQP
    (active set, H positive definite); None when it fails or time is out."""
    left = None if deadline is None else deadline - perf_counter()
    if left is not None and left <= 0:
        return None
    if H is None:
        opts = dict(HIGHS_OPTIONS, **({} if left is None else {"time_limit": left}))
        res = linprog(q, A_ub=A, b_ub=h, bounds=list(zip(np.where(np.isfinite(lb), lb, None),
                                                         np.where(np.isfinite(ub), ub, None))),
                      method="highs-ds", options=opts)
        return res.x if res.status == 0 else None
    n = len(q)
    upper = np.concatenate([np.minimum(ub, BIG), h])
    lower = np.concatenate([np.maximum(lb, -BIG), np.full(len(h), -BIG)])
    settings = {} if left is None else {"time_limit": left}
    try:
        x, _, flag, _ = daqp.solve(np.ascontiguousarray(H), np.ascontiguousarray(q, dtype=float),
                                   np.ascontiguousarray(A), upper, lower, np.zeros(n + len(h), np.int32),
                                   **settings)
    except Exception:  # noqa: BLE001 - no exact answer: the caller reports the backend's
        return None
    return np.asarray(x) if flag in (1, 2) else None


def vertex_answer(H, q, A, h, lb, ub, x):
    """Stage 2's answer from stage 1's y without a solve, when it certifies: the rows tight at
    stage 1's vertex pin y (the stage-2 set is that point), or the minimiser on them is
    already optimal; None otherwise (the backend solves stage 2). The first threshold only, as
    the compiled kernel does (certify_fast), so that both paths give the same answer."""
    R, r = _rows(A, h, lb, ub)
    return certify(H, q, R, r, x, LADDER[0])

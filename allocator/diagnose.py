"""Which limits conflict, when no alpha >= 0 satisfies them all, and the safest
wrench to command then.

Stage 1, an L1 slack LP over the same scaled rows: s* = min sum(s) subject to
A x - s <= h, s >= 0, lb <= x <= ub. Rows are normalised by their bound, so a
slack is the excess as a fraction of that limit, and the rows left with a
positive slack are the smallest set of limits (in that metric) that must give
way. Stage 2 (when a Hessian is given): among the x with sum(s) <= s* (plus
``STAGE2_SLACK_TOL``), the one minimising 1/2 x^T H x + linear^T x (the
allocator: the wrench closest to the nominal share).

Off the hot path (only when a tick is infeasible or a solve failed), but still
inside the control loop's tick. Small problems go to DAQP over z = (x, s),
whose answer is kept only when it meets the optimality (KKT) conditions,
checked here; DAQP's dense formulation grows as (n + m)^2, so larger problems,
and any small one DAQP does not settle, go to HiGHS (stage 1, an exact simplex
vertex) and Clarabel (stage 2, an interior point, whose answer is checked the
same way), both with a time limit from ``deadline``.
"""

from __future__ import annotations

from time import perf_counter

import clarabel
import daqp
import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from .solvers.base import BIG

FEASIBILITY_TOL = 1e-7
KKT_TOL = 1e-9  # stationarity, activity and feasibility, relative to the data's scale
#: stage 2's budget on the total violation: s* (1 + tol) + tol
STAGE2_SLACK_TOL = 1e-9
#: Clarabel's stage-2 answer, checked: KKT residuals relative to the data's scale
CHECK_TOL = 1e-6
#: DAQP (dense, (n + m)^2) only below this many unknowns n + m; HiGHS / Clarabel above
DAQP_MAX_UNKNOWNS = 160
DAQP_TIME_LIMIT_FLAG = -7
STAGE2_EPS_PROX = 1e-6


class DiagnosisTimeout(TimeoutError):
    """The diagnosis did not finish before its deadline."""


def minimal_violation(A, h, lb, ub, *, hessian=None, linear=None, deadline=None):
    """Return (slack per row, x) of the L1-minimal violation of A x <= h, lb <= x <= ub.

    ``hessian`` ((n, n) symmetric positive semi-definite, possibly singular) and
    ``linear`` ((n,) or None): among the least-violation points, the x minimising
    1/2 x^T H x + linear^T x (then slack = max(A x - h, 0) at that x).
    ``deadline``: absolute ``time.perf_counter()`` seconds; ``DiagnosisTimeout``
    past it. ``RuntimeError`` when no solver settles the problem.
    """
    A, h, lb, ub, hessian, linear = _checked(A, h, lb, ub, hessian, linear)
    m, n = A.shape
    _check_time(deadline)
    if n == 0:
        return np.maximum(-h, 0.0), np.zeros(0)
    small = n + m <= DAQP_MAX_UNKNOWNS
    found = _certified_daqp(A, h, lb, ub, deadline=deadline) if small else None
    if found is None:
        found = _highs(A, h, lb, ub, deadline=deadline)
    slack, x = found
    if hessian is None:
        return slack, x
    _check_time(deadline)
    budget = float(np.sum(slack)) * (1 + STAGE2_SLACK_TOL) + STAGE2_SLACK_TOL
    lin = np.zeros(n) if linear is None else linear
    x2 = _stage2_daqp(A, h, lb, ub, hessian, lin, budget, deadline) if small else None
    if x2 is None:
        x2 = _stage2_clarabel(A, h, lb, ub, hessian, lin, budget, x, deadline)
    return np.maximum(A @ x2 - h, 0.0), x2


def _checked(A, h, lb, ub, hessian, linear):
    A = np.asarray(A, dtype=float)
    if A.ndim != 2:
        raise ValueError(f"A: shape {A.shape}; expected (m, n)")
    m, n = A.shape
    out = [A]
    for name, v, shape in (("h", h, (m,)), ("lb", lb, (n,)), ("ub", ub, (n,))):
        v = np.asarray(v, dtype=float)
        if v.shape != shape:
            raise ValueError(f"{name}: shape {v.shape}; expected {shape}")
        out.append(v)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(out[1]))):
        raise ValueError("A and h must be finite")
    if np.any(np.isnan(out[2])) or np.any(np.isnan(out[3])) or np.any(out[2] > out[3]):
        raise ValueError("lb, ub: need lb <= ub (infinite entries allowed)")
    if hessian is not None:
        hessian = np.asarray(hessian, dtype=float)
        if hessian.shape != (n, n) or not np.all(np.isfinite(hessian)):
            raise ValueError(f"hessian: shape {hessian.shape}; expected finite ({n}, {n})")
        hessian = 0.5 * (hessian + hessian.T)
    if linear is not None:
        linear = np.asarray(linear, dtype=float)
        if linear.shape != (n,) or not np.all(np.isfinite(linear)):
            raise ValueError(f"linear: shape {linear.shape}; expected finite ({n},)")
    return (*out, hessian, linear)


def _check_time(deadline):
    if deadline is not None and perf_counter() > deadline:
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")


def _time_left(deadline):
    if deadline is None:
        return None
    left = deadline - perf_counter()
    if left <= 0:
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")
    return left


# -- DAQP over z = (x, s), KKT-certified -----------------------------------------------------


def _daqp_kkt(hz, cost, rows, upper, lower, deadline, eps_prox=1e-3):
    """DAQP on min 1/2 z^T hz z + cost^T z, lower <= (z, rows z) <= upper (the first
    len(z) entries are simple bounds). Returns z, or None unless z and DAQP's
    multipliers meet the KKT conditions (which, for a convex QP, prove optimality)."""
    nz = len(cost)
    settings = {"eps_prox": eps_prox}
    left = _time_left(deadline)
    if left is not None:
        settings["time_limit"] = left
    try:
        z, _, flag, info = daqp.solve(hz, cost, rows, upper, lower,
                                      np.zeros(len(upper), dtype=np.int32), **settings)
    except Exception:  # noqa: BLE001 - the next solver decides instead
        return None
    if flag == DAQP_TIME_LIMIT_FLAG:
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")
    if flag not in (1, 2) or not isinstance(info, dict) or info.get("lam") is None:
        return None
    z, lam = np.asarray(z, float), np.asarray(info["lam"], float)
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(lam))):
        return None
    # lam > 0 at an upper bound, < 0 at a lower one, 0 when inactive (an active-set method's)
    value = np.concatenate([z, rows @ z])
    finite_upper = upper[np.abs(upper) < BIG]
    scale = max(1.0, float(np.max(np.abs(finite_upper))) if finite_upper.size else 1.0,
                float(np.max(np.abs(rows))) if rows.size else 1.0)
    stationarity = hz @ z + cost + lam[:nz] + rows.T @ lam[nz:]
    tol = KKT_TOL * scale
    if np.max(np.abs(stationarity)) > tol * max(1.0, float(np.max(np.abs(lam)))):
        return None
    if np.any(value > upper + tol) or np.any(value < lower - tol):
        return None
    at_upper, at_lower = lam > 0, lam < 0
    if np.any(np.abs(value[at_upper] - upper[at_upper]) > tol) or \
            np.any(np.abs(value[at_lower] - lower[at_lower]) > tol):
        return None
    return z


def _certified_daqp(A, h, lb, ub, deadline=None):
    """Stage 1 by DAQP over z = (x, s), or None unless KKT-certified."""
    m, n = A.shape
    rows = np.hstack([A, -np.eye(m)])
    cost = np.concatenate([np.zeros(n), np.ones(m)])
    upper = np.concatenate([np.minimum(ub, BIG), np.full(m, BIG), h])
    lower = np.concatenate([np.maximum(lb, -BIG), np.zeros(m), np.full(m, -BIG)])
    z = _daqp_kkt(np.zeros((n + m, n + m)), cost, rows, upper, lower, deadline)
    if z is None:
        return None
    return np.maximum(z[n:], 0.0), z[:n]


def _stage2_daqp(A, h, lb, ub, hessian, linear, budget, deadline):
    m, n = A.shape
    rows = np.vstack([np.hstack([A, -np.eye(m)]), np.concatenate([np.zeros(n), np.ones(m)])])
    hz = np.zeros((n + m, n + m))
    hz[:n, :n] = hessian
    cost = np.concatenate([linear, np.zeros(m)])
    upper = np.concatenate([np.minimum(ub, BIG), np.full(m, BIG), h, [budget]])
    lower = np.concatenate([np.maximum(lb, -BIG), np.zeros(m), np.full(m + 1, -BIG)])
    # DAQP ends its proximal iterations with a residual of about eps_prox * (last step):
    # a small eps_prox keeps that inside the certificate's tolerance
    z = _daqp_kkt(hz, cost, rows, upper, lower, deadline, eps_prox=STAGE2_EPS_PROX)
    return None if z is None else np.minimum(np.maximum(z[:n], lb), ub)


# -- HiGHS (stage 1) and Clarabel (stage 2), time-limited -------------------------------------


def _highs(A, h, lb, ub, deadline=None):
    m, n = A.shape
    c = np.concatenate([np.zeros(n), np.ones(m)])
    a_ub = sparse.hstack([sparse.csr_matrix(A), -sparse.eye(m, format="csr")], format="csr")
    bounds = np.column_stack([np.concatenate([np.where(np.isfinite(lb), lb, -np.inf), np.zeros(m)]),
                              np.concatenate([np.where(np.isfinite(ub), ub, np.inf), np.full(m, np.inf)])])
    options = {}
    left = _time_left(deadline)
    if left is not None:
        options["time_limit"] = left
    res = linprog(c, A_ub=a_ub, b_ub=h, bounds=bounds, method="highs", options=options)
    if res.status == 1 and deadline is not None and perf_counter() >= deadline - 1e-4:
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")
    if res.status != 0:
        raise RuntimeError(f"diagnosis LP failed: {res.message}")
    _check_time(deadline)
    return np.maximum(res.x[n:], 0.0), res.x[:n]


def _stage2_clarabel(A, h, lb, ub, hessian, linear, budget, x1, deadline):
    """Stage 2 by Clarabel over z = (x, s); its answer is checked (feasibility, KKT
    from its own multipliers, and no worse than the stage-1 point x1)."""
    m, n = A.shape
    fl, fu = np.isfinite(lb), np.isfinite(ub)
    eye_n = sparse.eye(n, format="csr")
    g = sparse.vstack([
        sparse.hstack([sparse.csr_matrix(A), -sparse.eye(m)]),  # A x - s <= h
        sparse.hstack([sparse.csr_matrix((m, n)), -sparse.eye(m)]),  # s >= 0
        sparse.hstack([sparse.csr_matrix((1, n)), sparse.csr_matrix(np.ones((1, m)))]),  # sum s <= budget
        sparse.hstack([-eye_n[fl], sparse.csr_matrix((int(fl.sum()), m))]),  # x >= lb
        sparse.hstack([eye_n[fu], sparse.csr_matrix((int(fu.sum()), m))]),  # x <= ub
    ], format="csc")
    b = np.concatenate([h, np.zeros(m), [budget], -lb[fl], ub[fu]])
    p = sparse.block_diag([sparse.csc_matrix(np.triu(hessian)), sparse.csc_matrix((m, m))], format="csc")
    c = np.concatenate([linear, np.zeros(m)])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-10
    settings.tol_feas = 1e-10
    left = _time_left(deadline)
    if left is not None:
        settings.time_limit = left
    sol = clarabel.DefaultSolver(p, c, g, b, [clarabel.NonnegativeConeT(g.shape[0])], settings).solve()
    status = str(sol.status)
    if status == "MaxTime":
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")
    if status not in ("Solved", "AlmostSolved"):
        raise RuntimeError(f"diagnosis QP failed: {status}")
    z, y = np.asarray(sol.x, float), np.asarray(sol.z, float)
    x = np.minimum(np.maximum(z[:n], lb), ub)
    scale = max(1.0, float(np.max(np.abs(A))) if A.size else 1.0, float(np.max(np.abs(h))) if m else 1.0,
                float(np.max(np.abs(hessian))), float(np.max(np.abs(linear))))
    tol = CHECK_TOL * scale
    full = p + sparse.triu(p, 1).T  # the symmetric P from its upper triangle
    residual = full @ z + c + g.T @ y
    gap = b - g @ z
    objective = 0.5 * x @ hessian @ x + linear @ x
    objective_1 = 0.5 * x1 @ hessian @ x1 + linear @ x1
    ok = (np.max(np.abs(residual)) <= tol * max(1.0, float(np.max(np.abs(y))))
          and np.min(gap) >= -tol and np.min(y) >= -tol
          and float(np.max(np.abs(y * gap))) <= tol * max(1.0, float(np.max(np.abs(y))))
          and np.sum(np.maximum(A @ x - h, 0.0)) <= budget + tol
          and objective <= objective_1 + tol * max(1.0, abs(objective_1)))
    if not ok:
        raise RuntimeError("diagnosis QP: the solver's answer fails its optimality check")
    _check_time(deadline)
    return x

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
checked here; where it does not, the exact optimum on DAQP's working set (one
linear KKT system) is tried and checked the same way. DAQP's dense formulation
grows as (n + m)^2, so larger problems, and any small one not settled so, go to
HiGHS (stage 1, an exact simplex vertex) and Clarabel (stage 2, an interior
point, whose answer is checked), both with a time limit from ``deadline``.

A loop on the edge of feasibility diagnoses tick after tick: ``Diagnosis`` keeps
each stage's working set (stage 1: which rows are tight or violated, which bounds
hold; stage 2: the constraints held) and solves the next tick exactly on it, kept
only when it passes the KKT check at ``EXACT_TOL``: stage 2 tries it first (it
spares DAQP and, where DAQP's answer fails its check, Clarabel), stage 1 after
DAQP (which is cheaper when it certifies) and before HiGHS. A changed working set
falls through to the solvers above. The compiled kernel (coopload/core/_fastpath.c) tries the same
working sets (``Diagnosis.memory``) on the tick's rows with the same check, in C, and hands the
tick to this module only when they fail.
"""

from __future__ import annotations

from time import perf_counter

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from coopload.core.solvers.base import BIG
from coopload.core.solvers.direct import clarabel_nonnegative_qp, daqp_solve

FEASIBILITY_TOL = 1e-7
KKT_TOL = 1e-9  # stationarity, activity and feasibility, relative to the data's scale
#: the same for an answer solved exactly on a guessed working set: a wrong guess shows (as a row past its
#: bound, or a multiplier of the wrong sign) far above rounding, and must not pass as a near-optimum
EXACT_TOL = 1e-11
#: stage 2's budget on the total violation: s* (1 + tol) + tol
STAGE2_SLACK_TOL = 1e-9
#: Clarabel's stage-2 answer, checked: KKT residuals relative to the data's scale
CHECK_TOL = 1e-6
#: DAQP (dense, (n + m)^2) only below this many unknowns n + m; HiGHS / Clarabel above
DAQP_MAX_UNKNOWNS = 160
#: a row is read as tight, a slack as zero (a guess, checked) within this, relative to the data's scale
CLASS_TOL = 1e-7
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
    return _minimal_violation(A, h, lb, ub, hessian, linear, deadline, None)


class Diagnosis:
    """``minimal_violation`` for a sequence of ticks of one structure (a control loop).

    It keeps each stage's certified working set (the constraints held at the optimum) and
    tries it on the next call (see the module doc): one KKT linear system whose solution is
    kept only when it meets the KKT conditions, as every answer here is; otherwise the stage
    is solved afresh. Not thread-safe (one per Allocator, as its backends).
    """

    def __init__(self):
        self._memory: dict = {}

    def __call__(self, A, h, lb, ub, *, hessian=None, linear=None, deadline=None):
        return _minimal_violation(A, h, lb, ub, hessian, linear, deadline, self._memory)

    @property
    def memory(self) -> dict:
        """The working sets kept, by (stage, m, n): ("lp", m, n) -> stage 1's classes (tight rows,
        violated rows, x at lb, x at ub; bool arrays), ("qp", m, n) -> stage 2's (indices into
        (x's bounds, s's bounds, the rows, the budget), at the upper side; arrays). An entry is
        replaced, never changed in place (the compiled kernel, coopload/core/_fastpath.c, tries the
        same working sets and rereads an entry only when it is another object)."""
        return self._memory

    def forget(self) -> None:
        self._memory.clear()


def _minimal_violation(A, h, lb, ub, hessian, linear, deadline, memory):
    A, h, lb, ub, hessian, linear = _checked(A, h, lb, ub, hessian, linear)
    m, n = A.shape
    _check_time(deadline)
    if n == 0:
        return np.maximum(-h, 0.0), np.zeros(0)
    stage1 = _stage1(A, h, lb, ub, memory, deadline)
    if stage1 is None:
        slack, x = _highs(A, h, lb, ub, deadline=deadline)
        remember(memory, ("lp", m, n), _classes(A, h, lb, ub, x))
    else:
        slack, x = np.maximum(stage1[0][n:], 0.0), stage1[0][:n]
    if hessian is None:
        return slack, x
    _check_time(deadline)
    budget = float(np.sum(slack)) * (1 + STAGE2_SLACK_TOL) + STAGE2_SLACK_TOL
    lin = np.zeros(n) if linear is None else linear
    x2 = _stage2(A, h, lb, ub, hessian, lin, budget, memory, deadline)
    if x2 is None:
        x2 = _stage2_clarabel(A, h, lb, ub, hessian, lin, budget, x, deadline)
        remember(memory, ("qp", m, n), None)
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
#
# A stage is the QP min 1/2 z^T hz z + cost^T z subject to lower <= (z, rows z) <= upper (the
# first len(z) entries are simple bounds), held as the tuple ``form``. Its answer is kept only
# when z and its multipliers meet the KKT conditions, which for a convex QP prove optimality.


def _stage1_form(A, h, lb, ub):
    m, n = A.shape
    rows = np.hstack([A, -np.eye(m)])
    cost = np.concatenate([np.zeros(n), np.ones(m)])
    upper = np.concatenate([np.minimum(ub, BIG), np.full(m, BIG), h])
    lower = np.concatenate([np.maximum(lb, -BIG), np.zeros(m), np.full(m, -BIG)])
    return np.zeros((n + m, n + m)), cost, rows, upper, lower


def _stage2_form(A, h, lb, ub, hessian, linear, budget):
    m, n = A.shape
    rows = np.vstack([np.hstack([A, -np.eye(m)]), np.concatenate([np.zeros(n), np.ones(m)])])
    hz = np.zeros((n + m, n + m))
    hz[:n, :n] = hessian
    cost = np.concatenate([linear, np.zeros(m)])
    upper = np.concatenate([np.minimum(ub, BIG), np.full(m, BIG), h, [budget]])
    lower = np.concatenate([np.maximum(lb, -BIG), np.zeros(m), np.full(m + 1, -BIG)])
    return hz, cost, rows, upper, lower


def _kkt_ok(form, z, lam, rel=KKT_TOL) -> bool:
    """z and lam (> 0 at an upper bound, < 0 at a lower one, 0 when inactive) meet the KKT
    conditions of ``form`` (stationarity, feasibility, activity where lam != 0) to ``rel``,
    relative to the data's scale; False on any NaN."""
    hz, cost, rows, upper, lower = form
    nz = len(cost)
    value = np.concatenate([z, rows @ z])
    bound = np.abs(upper)
    tol = rel * max(1.0, float(bound.max(where=bound < BIG, initial=0.0)), float(np.abs(rows).max(initial=0.0)))
    stationarity = hz @ z + cost + lam[:nz] + rows.T @ lam[nz:]
    big = max(1.0, float(np.abs(lam).max()))
    # a multiplier within tol of 0 may have either sign (dual feasibility to tol): no side to hold
    held = np.where(lam > tol * big, upper, np.where(lam < -tol * big, lower, value))
    worst = max(float(np.abs(stationarity).max()) / big, float((value - upper).max()),
                float((lower - value).max()), float(np.abs(value - held).max()))
    return worst <= tol  # False on NaN


def _daqp(form, deadline, eps_prox, sense=None):
    """DAQP's (z, lam) on ``form``, whether or not they are optimal; None when it fails."""
    hz, cost, rows, upper, lower = form
    settings = {"eps_prox": eps_prox}
    left = _time_left(deadline)
    if left is not None:
        settings["time_limit"] = left
    if sense is None:
        sense = np.zeros(len(upper), dtype=np.int32)
    try:
        z, _, flag, info = daqp_solve(hz, cost, rows, upper, lower, sense, **settings)
    except Exception:  # noqa: BLE001 - the next solver decides instead
        return None
    if flag == DAQP_TIME_LIMIT_FLAG:
        raise DiagnosisTimeout("the infeasibility diagnosis ran past its deadline")
    if flag not in (1, 2) or not isinstance(info, dict) or info.get("lam") is None:
        return None
    return np.asarray(z, float), np.asarray(info["lam"], float)


def _daqp_kkt(hz, cost, rows, upper, lower, deadline, eps_prox=1e-3):
    """DAQP on the stage (hz, cost, rows, upper, lower); z, or None unless KKT-certified."""
    form = (hz, cost, rows, upper, lower)
    found = _daqp(form, deadline, eps_prox)
    return found[0] if found is not None and _kkt_ok(form, *found) else None


# -- warm start: the optimum on a guessed set of active constraints ----------------------------
#
# Given which constraints hold with equality at the optimum, the optimum solves one linear
# KKT system; the solution, with every multiplier, is kept only if it passes _kkt_ok, so a
# wrong guess costs one small solve and never a wrong answer. The guess is the previous
# tick's (``memory``), else the one read off DAQP's answer.


def _classes(A, h, lb, ub, x):
    """Stage 1's guess read off a point x: (tight rows, violated rows, x at lb, x at ub)."""
    r = A @ x - h
    tol = CLASS_TOL * max(1.0, float(np.max(np.abs(h))) if len(h) else 1.0)
    at_lo = np.abs(x - lb) <= tol
    return np.abs(r) <= tol, r > tol, at_lo, (np.abs(x - ub) <= tol) & ~at_lo


def _stage1_on(A, h, lb, ub, classes):
    """Stage 1's (z, lam) at the vertex the guess names, or None unless KKT-certified: x solves
    a_i x = h_i (tight rows) and the bounds held, the tight rows' multipliers balance the
    violated rows' gradient."""
    tight, violated, at_lo, at_up = classes
    m, n = A.shape
    t_idx, b_idx = np.flatnonzero(tight), np.flatnonzero(at_lo | at_up)
    t, b = len(t_idx), len(b_idx)
    if t + b != n:
        return None
    c = np.zeros((n, n))  # the held constraints, one per row
    c[:t] = A[t_idx]
    c[np.arange(t, n), b_idx] = 1.0
    try:
        x = np.linalg.solve(c, np.concatenate([h[t_idx], np.where(at_lo, lb, ub)[b_idx]]))
        mult = np.linalg.solve(c.T, -A[violated].sum(axis=0))
    except np.linalg.LinAlgError:
        return None
    lam_row = violated.astype(float)
    lam_row[t_idx] = mult[:t]
    lam_x = np.zeros(n)
    lam_x[b_idx] = mult[t:]
    z = np.concatenate([x, np.where(violated & ~tight, A @ x - h, 0.0)])
    lam = np.concatenate([lam_x, lam_row - 1.0, lam_row])
    return (z, lam) if _kkt_ok(_stage1_form(A, h, lb, ub), z, lam, EXACT_TOL) else None


def _stage1(A, h, lb, ub, memory, deadline):
    """Stage 1's certified (z, lam), or None: DAQP's (small problems), else at the vertex read off
    DAQP's answer, else at the previous tick's vertex (``memory``)."""
    m, n = A.shape
    key = ("lp", m, n)
    found = None
    if n + m <= DAQP_MAX_UNKNOWNS:
        form = _stage1_form(A, h, lb, ub)
        found = _daqp(form, deadline, 1e-3)
        if found is not None and not _kkt_ok(form, *found):
            found = _stage1_on(A, h, lb, ub, _classes(A, h, lb, ub, found[0][:n]))
    guess = memory.get(key) if memory is not None and found is None else None
    if guess is not None:
        found = _stage1_on(A, h, lb, ub, guess)
        if found is not None:
            return found  # the guess holds: keep it
    remember(memory, key, None if found is None else _classes(A, h, lb, ub, found[0][:n]))
    return found


def remember(memory, key, guess):
    if memory is not None:
        if guess is None:
            memory.pop(key, None)
        else:
            memory[key] = guess


def _certified_daqp(A, h, lb, ub, deadline=None):
    """Stage 1 over z = (x, s), or None unless KKT-certified."""
    found = _stage1(A, h, lb, ub, None, deadline)
    if found is None:
        return None
    n = A.shape[1]
    return np.maximum(found[0][n:], 0.0), found[0][:n]


# -- stage 2, warm: the previous tick's working set ----------------------------------------------


def _working_set(found, n, m):
    """(indices, at the upper side) of the constraints a stage's (z, lam) holds: those with a
    multiplier, and, since an active-set method leaves some held constraints with a zero
    multiplier, each slack's row where s_i > 0 and its bound s_i >= 0 where s_i = 0 (a slack
    whose row has a multiplier is read as set by that row)."""
    z, lam = found
    held = lam != 0
    s, row_held = z[n:n + m], held[n + m:n + 2 * m]
    positive = s > CLASS_TOL * max(1.0, float(np.max(s, initial=0.0)))
    held[n:n + m] |= ~positive & ~row_held
    held[n + m:n + 2 * m] |= positive
    idx = np.flatnonzero(held)
    return idx, np.where(lam[idx] != 0, lam[idx] > 0, idx >= n + m)


def _on_working_set(form, working):
    """The optimum of ``form`` with the constraints of ``working`` held as equalities (one KKT
    linear system), as (x, lam) when it meets the KKT conditions; else None."""
    hz, cost, rows, upper, lower = form
    idx, at_upper = working
    nz, w = len(cost), len(idx)
    kkt = np.zeros((nz + w, nz + w))
    kkt[:nz, :nz] = hz
    simple = idx < nz
    c = np.zeros((w, nz))
    c[np.flatnonzero(simple), idx[simple]] = 1.0
    c[~simple] = rows[idx[~simple] - nz]
    kkt[nz:, :nz], kkt[:nz, nz:] = c, c.T
    rhs = np.concatenate([-cost, np.where(at_upper, upper[idx], lower[idx])])
    try:
        sol = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:
        return None
    lam = np.zeros(len(upper))
    lam[idx] = sol[nz:]
    return (sol[:nz], lam) if _kkt_ok(form, sol[:nz], lam, EXACT_TOL) else None


def _stage2(A, h, lb, ub, hessian, linear, budget, memory, deadline):
    """Stage 2's certified x, or None: the exact optimum on the previous tick's working set
    (``memory``), else DAQP's (small problems), else the exact optimum on DAQP's working set."""
    m, n = A.shape
    key = ("qp", m, n)
    guess = memory.get(key) if memory is not None else None
    if guess is None and n + m > DAQP_MAX_UNKNOWNS:
        return None
    form = _stage2_form(A, h, lb, ub, hessian, linear, budget)
    found = None if guess is None else _on_working_set(form, guess)
    if found is not None:
        return np.minimum(np.maximum(found[0][:n], lb), ub)  # the guess holds: keep it
    if n + m <= DAQP_MAX_UNKNOWNS:
        # DAQP ends its proximal iterations with a residual of about eps_prox * (last step):
        # a small eps_prox keeps that inside the certificate's tolerance
        found = _daqp(form, deadline, STAGE2_EPS_PROX)
        if found is not None and not _kkt_ok(form, *found):
            found = _on_working_set(form, _working_set(found, n, m))
    remember(memory, key, None if found is None else _working_set(found, n, m))
    return None if found is None else np.minimum(np.maximum(found[0][:n], lb), ub)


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
    settings = {"verbose": False, "tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
    left = _time_left(deadline)
    if left is not None:
        settings["time_limit"] = left
    sol = clarabel_nonnegative_qp(p, c, g, b, **settings)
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

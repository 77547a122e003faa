"""Independent references for the tests: the allocation problem written out in
full variables (F, alpha) from first principles, solved by SciPy HiGHS and by
qpsolvers, sharing no code with coopload/core/allocator.py's reduced formulation."""

from __future__ import annotations

import math

import numpy as np
import qpsolvers
from scipy.optimize import linprog


def S(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=float)


def G_of(grasps):
    return np.hstack([np.block([[np.eye(3), np.zeros((3, 3))], [S(r), np.eye(3)]]) for r in grasps])


def weighted_pinv(G, w):
    W = np.diag(w)
    return W @ G.T @ np.linalg.inv(G @ W @ G.T)


def analytic(fo, grasps, dist, comp, w=None, alpha=1.0):
    """F_a(alpha) and w_comp, written per the issue's definition."""
    k = len(grasps)
    w = np.ones(6 * k) if w is None else w
    G = G_of(grasps)
    F0 = weighted_pinv(G, w) @ fo
    C = [i for i in range(k) if comp[i]]
    N = np.zeros(6 * k)
    w_comp = np.zeros(6)
    for d in range(k):
        Cd = [i for i in C if i != d] or C
        if not Cd:
            continue
        cols = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in Cd])
        Gd = G[:, 6 * d : 6 * d + 6]
        inv = weighted_pinv(G[:, cols], w[cols])
        N[cols] -= inv @ Gd @ dist[d]
        w_comp += Gd @ dist[d]
    return F0 + alpha * N, F0, N, w_comp


def full_constraints(p):
    """Rows of the full problem in z = (F, alpha): A_eq z = b_eq, A_ub z <= b_ub."""
    k = len(p["grasps"])
    w = p.get("w", np.ones(6 * k))
    G = G_of(p["grasps"])
    _, F0, _, w_comp = analytic(p["fo"], p["grasps"], p["dist"], p["comp"], w)
    n = 6 * k + 1
    a_eq = [np.hstack([G, w_comp[:, None]])]
    b_eq = [p["fo"]]
    for i in range(k):
        if not p["comp"][i]:
            e = np.zeros((6, n)); e[:, 6 * i : 6 * i + 6] = np.eye(6)
            a_eq.append(e); b_eq.append(F0[6 * i : 6 * i + 6])
    a_ub, b_ub = [], []
    for i in range(k):
        if p["tau_max"][i] is None:
            continue
        # per joint: None or inf leaves that joint unlimited (the public API's null entries)
        lim = np.array([np.inf if v is None else v for v in p["tau_max"][i]], dtype=float)
        keep = np.isfinite(lim)
        row = np.zeros((int(keep.sum()), n)); row[:, 6 * i : 6 * i + 6] = np.asarray(p["J"][i]).T[keep]
        for sign in (1, -1):
            a_ub.append(sign * row); b_ub.append(lim[keep] - sign * np.asarray(p["b"][i])[keep])
    if p.get("internal") is not None:
        P = np.eye(6 * k) - weighted_pinv(G, w) @ G
        fext = np.concatenate(p["dist"])
        for i in range(k):
            rows = np.zeros((6, n)); rows[:, : 6 * k] = P[6 * i : 6 * i + 6]
            off = P[6 * i : 6 * i + 6] @ fext
            for sign in (1, -1):
                a_ub.append(sign * rows); b_ub.append(p["internal"] - sign * off)
    return (np.vstack(a_eq), np.concatenate(b_eq),
            np.vstack(a_ub) if a_ub else np.zeros((0, n)), np.concatenate(b_ub) if b_ub else np.zeros(0))


def reference_alpha(p):
    """Largest alpha by HiGHS on the full LP; None if infeasible."""
    a_eq, b_eq, a_ub, b_ub = full_constraints(p)
    n = a_eq.shape[1]
    c = np.zeros(n); c[-1] = -1
    res = linprog(c, A_ub=a_ub if len(b_ub) else None, b_ub=b_ub if len(b_ub) else None,
                  A_eq=a_eq, b_eq=b_eq, bounds=[(None, None)] * (n - 1) + [(0, 1)], method="highs",
                  options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    return None if res.status == 2 else float(res.x[-1])


def reference_wrenches(p, alpha):
    """Stage 2 on the full problem: min 1/2 (F - F_a)^T W^-1 (F - F_a) at fixed alpha."""
    k = len(p["grasps"])
    w = p.get("w", np.ones(6 * k))
    fa, *_ = analytic(p["fo"], p["grasps"], p["dist"], p["comp"], w, alpha)
    a_eq, b_eq, a_ub, b_ub = full_constraints(p)
    b_eq = b_eq - a_eq[:, -1] * alpha
    b_ub = b_ub - a_ub[:, -1] * alpha
    P = np.diag(1 / w)
    # at alpha* the feasible set can shrink to a point: try an active-set solver too
    for solver, opts in (("clarabel", dict(tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)),
                         ("quadprog", {})):
        x = qpsolvers.solve_qp(P, -P @ fa, a_ub[:, :-1] if len(b_ub) else None, b_ub if len(b_ub) else None,
                               a_eq[:, :-1], b_eq, solver=solver, **opts)
        if x is not None:
            return x
    raise AssertionError(f"reference QP found no solution at alpha = {alpha}")


def observer_reference(model, samples, gain):
    """The momentum residual written out (coopload/streaming/observer.py's docstring), one term per (sub-)step:
    r_k = K_I (p_k - p_0 - sum_j (tau_j + C_j^T dq_j - g_j + tau_known_j + r_{j-1}) h_j), p = M(q) dq with M
    from CRBA. A sample more than 1/K_I after the previous one is n = ceil(K_I dt) steps of dt / n, that
    sample held: a plain loop, no closed form. samples: (q, dq, tau, tau_known, dt) with dt None first.
    Returns r after each sample."""
    import pinocchio as pin

    data = model.createData()
    gain = np.broadcast_to(np.asarray(gain, dtype=float), (model.nv,))
    out, r, total, p0 = [], np.zeros(model.nv), np.zeros(model.nv), None
    for q, dq, tau, tau_known, dt in samples:
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T  # CRBA fills the upper triangle
        p = M @ dq
        if p0 is None:
            p0 = p
            out.append(r.copy())
            continue
        C = pin.computeCoriolisMatrix(model, data, q, dq)
        g = pin.computeGeneralizedGravity(model, data, q)
        base = C.T @ dq - g + tau + tau_known
        n = max(1, math.ceil(gain.max() * dt - 1e-12))
        for _ in range(n):
            total = total + (base + r) * (dt / n)
            r = gain * (p - p0 - total)
        out.append(r.copy())
    return out

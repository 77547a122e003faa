"""Reference and checks for the ``contact`` regime (issue 12), from first principles.

Written in full variables, sharing nothing with coopload/core/allocator.py's reduced form
or coopload/core/contact.py's sign-expanded rows: each pad's cone uses epigraph
variables t >= |.| for the yaw terms (Caron, Pham & Nakamura 2015).

- The rest grip: min 1/2 F_g^T W^-1 F_g over (F_g, t), G F_g = 0, every pad's cone
  at G^W F_o^d + F_g with no disturbance (Clarabel, tight tolerances).
- alpha*: max alpha over z = (F, alpha, lambda, t) (SciPy HiGHS): G F + alpha w_comp =
  F_o^d; arms outside C fixed at F_a(0) = G^W F_o^d + F_grip, a pad outside C at
  F_a(0) + lambda [R n; 0] with lambda >= 0; torque limits and every pad's cone on
  F_i + F_i^ext.
"""

from __future__ import annotations

import clarabel
import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from .reference import HIGHS_OPTIONS, grasp_matrix, weights


def _frame(c: dict, rot) -> np.ndarray:
    n, t = np.asarray(c["normal"], float), np.asarray(c["tangent"], float)
    return np.asarray(rot, float) @ np.column_stack([t, np.cross(n, t), n])


def cone_rows(c: dict, rot, n: int, col_f: int, cols_t) -> tuple[np.ndarray, np.ndarray]:
    """(A, b): A z <= b is the pad's cone on w_c = blockdiag(Rc^T, Rc^T) z[col_f:col_f + 6],
    the four |.| terms through z[cols_t] (epigraph form)."""
    rc = _frame(c, rot)
    t_map = np.block([[rc.T, np.zeros((3, 3))], [np.zeros((3, 3)), rc.T]])
    mu, (x, y), fmin = float(c["mu"]), c["half_size"], float(c.get("min_normal_force", 0.0))
    fx, fy, fz, tx, ty, tz = np.eye(6)
    t1, t2, t3, t4 = cols_t
    cons = [(-fz, (), -fmin)]
    for u, bound in ((fx, mu * fz), (fy, mu * fz), (tx, y * fz), (ty, x * fz)):
        cons += [(u - bound, (), 0.0), (-u - bound, (), 0.0)]
    for t, u in ((t1, y * fx - mu * tx), (t2, x * fy - mu * ty), (t3, y * fx + mu * tx), (t4, x * fy + mu * ty)):
        cons += [(u, ((t, -1.0),), 0.0), (-u, ((t, -1.0),), 0.0)]
    cons += [(-mu * (x + y) * fz - tz, ((t1, 1.0), (t2, 1.0)), 0.0),
             (tz - mu * (x + y) * fz, ((t3, 1.0), (t4, 1.0)), 0.0)]
    a, b = np.zeros((len(cons), n)), np.zeros(len(cons))
    for r, (coef, tc, bound) in enumerate(cons):
        a[r, col_f : col_f + 6] = coef @ t_map
        for col, v in tc:
            a[r, col] = v
        b[r] = bound
    return a, b


def _plain_share(p: dict) -> np.ndarray:
    G = grasp_matrix(p["grasps"])
    w = weights(p)
    return w * (G.T @ np.linalg.solve(G * w @ G.T, np.asarray(p["desired"], float)))


def rest_grip(p: dict) -> np.ndarray | None:
    """F_grip (6K,), or None when no internal wrench holds the object at rest."""
    k, rot = int(p["k"]), p["rotation"]
    G = grasp_matrix(p["grasps"])
    w = weights(p)
    f_plain = _plain_share(p)
    pads = [i for i in range(k) if p["contact"][i] is not None]
    n = 6 * k + 4 * len(pads)
    a_ub, b_ub = [], []
    for slot, i in enumerate(pads):
        a, b = cone_rows(p["contact"][i], rot, n, 6 * i, range(6 * k + 4 * slot, 6 * k + 4 * slot + 4))
        a_ub.append(a)
        b_ub.append(b - a[:, 6 * i : 6 * i + 6] @ f_plain[6 * i : 6 * i + 6])
    a_ub, b_ub = np.vstack(a_ub), np.concatenate(b_ub)
    a_eq = np.hstack([G, np.zeros((6, n - 6 * k))])
    P = sparse.diags(np.concatenate([1.0 / w, np.full(n - 6 * k, 1e-9)])).tocsc()
    A = sparse.csc_matrix(np.vstack([a_eq, a_ub]))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(P, np.zeros(n), A, np.concatenate([np.zeros(6), b_ub]),
                                    [clarabel.ZeroConeT(6), clarabel.NonnegativeConeT(len(b_ub))], settings)
    sol = solver.solve()
    status = str(sol.status)
    if "Infeasible" in status:
        return None
    if "Solved" not in status:
        raise RuntimeError(f"reference grip QP: {status}")
    return _polish(P.toarray(), a_eq, a_ub, b_ub, np.asarray(sol.x), 6 * k)[: 6 * k]


def _polish(P, a_eq, a_ub, b_ub, z, n_f):
    """The interior point's answer refined on its active set: the KKT system of min 1/2 z^T P z
    with those rows as equalities, solved exactly, for a few activity thresholds; the best
    feasible one is kept (else the interior point's). Each epigraph variable t (columns from
    n_f on) is pinned to |u| by the tighter of its two rows t >= +-u."""
    scale = max(1.0, float(np.max(np.abs(b_ub))))
    best, best_cost = z, 0.5 * z @ P @ z
    n = P.shape[0]
    slack = b_ub - a_ub @ z
    pin = np.zeros(len(b_ub), bool)
    for j in range(n_f, n):
        rows = np.flatnonzero(a_ub[:, j] == -1.0)
        pin[rows[np.argmin(slack[rows])]] = True
    for tol in (1e-4, 1e-5, 1e-6, 1e-7, 1e-8):
        act = (slack < tol * scale) | pin
        c = np.vstack([a_eq, a_ub[act]])
        d = np.concatenate([np.zeros(len(a_eq)), b_ub[act]])
        m = len(c)
        kkt = np.block([[P, c.T], [c, np.zeros((m, m))]])
        zp = np.linalg.lstsq(kkt, np.concatenate([np.zeros(n), d]), rcond=None)[0][:n]
        feasible = np.max(a_ub @ zp - b_ub) <= 1e-10 * scale and np.max(np.abs(a_eq @ zp)) <= 1e-10 * scale
        cost = 0.5 * zp @ P @ zp
        if feasible and cost <= best_cost + 1e-12 * max(1.0, abs(best_cost)):
            best, best_cost = zp, cost
    return best


def _compensation(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """(N (6K,), w_comp (6,)): N = -sum_d G^W_{C_d} G_d F_d^ext, w_comp = sum_d G_d F_d^ext."""
    k = int(p["k"])
    G = grasp_matrix(p["grasps"])
    w = weights(p)
    dist = np.asarray(p["disturbances"], float)
    comp = [i for i in range(k) if p["compensates"][i]]
    N, w_comp = np.zeros(6 * k), np.zeros(6)
    for d in range(k):
        cd = [i for i in comp if i != d] or comp
        if not cd or not np.any(dist[d]):
            continue
        cols = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in cd])
        gc, wc = G[:, cols], w[cols]
        wd = G[:, 6 * d : 6 * d + 6] @ dist[d]
        N[cols] -= wc * (gc.T @ np.linalg.solve(gc * wc @ gc.T, wd))
        w_comp += wd
    return N, w_comp


def solve_reference(p: dict, wrenches: bool = False):
    """(status, alpha (1,), F_grip (6K,) or None) of the contact problem; with ``wrenches``
    a fourth entry, F (6K,) at the LP's vertex (None unless optimal)."""
    grip = rest_grip(p)
    if grip is None:
        return ("infeasible", None, None) + ((None,) if wrenches else ())
    k, rot = int(p["k"]), np.asarray(p["rotation"], float)
    dist = np.asarray(p["disturbances"], float)
    comp = p["compensates"]
    G = grasp_matrix(p["grasps"])
    _, w_comp = _compensation(p)
    f_a0 = _plain_share(p) + grip
    press = [i for i in range(k) if not comp[i] and p["contact"][i] is not None and any(comp)]
    pads = [i for i in range(k) if p["contact"][i] is not None]
    ia, il = 6 * k, 6 * k + 1
    it = il + len(press)
    n = it + 4 * len(pads)
    a_eq, b_eq = [np.hstack([G, w_comp[:, None], np.zeros((6, n - ia - 1))])], [np.asarray(p["desired"], float)]
    for i in range(k):
        if comp[i]:
            continue
        e = np.zeros((6, n))
        e[:, 6 * i : 6 * i + 6] = np.eye(6)
        if i in press:
            e[:3, il + press.index(i)] = -(rot @ np.asarray(p["contact"][i]["normal"], float))
        a_eq.append(e)
        b_eq.append(f_a0[6 * i : 6 * i + 6])
    a_ub, b_ub = [], []
    for slot, i in enumerate(pads):
        a, b = cone_rows(p["contact"][i], rot, n, 6 * i, range(it + 4 * slot, it + 4 * slot + 4))
        a_ub.append(a)
        b_ub.append(b - a[:, 6 * i : 6 * i + 6] @ dist[i])
    for i in range(k):
        lim = np.asarray(p["torque_limit"][i], float)
        fin = np.isfinite(lim)
        row = np.zeros((int(fin.sum()), n))
        row[:, 6 * i : 6 * i + 6] = np.asarray(p["jacobians"][i], float).T[fin]
        bias = np.asarray(p["biases"][i], float)[fin]
        a_ub += [row, -row]
        b_ub += [lim[fin] - bias, lim[fin] + bias]
    cost = np.zeros(n)
    cost[ia] = -1.0
    bounds = [(None, None)] * (6 * k) + [(0.0, 1.0)] + [(0.0, None)] * len(press) + [(None, None)] * (4 * len(pads))
    res = linprog(cost, A_ub=np.vstack(a_ub), b_ub=np.concatenate(b_ub), A_eq=np.vstack(a_eq),
                  b_eq=np.concatenate(b_eq), bounds=bounds, method="highs", options=HIGHS_OPTIONS)
    if res.status == 2:
        return ("infeasible", None, grip) + ((None,) if wrenches else ())
    if res.status != 0:
        raise RuntimeError(f"reference LP failed: {res.message}")
    return ("optimal", np.array([res.x[ia]]), grip) + ((res.x[: 6 * k],) if wrenches else ())


def check(p: dict, wrenches, alpha) -> dict:
    """Residuals of a solution against the contact problem, relative to its wrench scale:
    G F + alpha w_comp = F_o^d; arms outside C at F_a(0) (a pad: plus lambda [R n; 0], lambda >= 0);
    torque limits (|value| / bound - 1) and every pad's cone (excess over each |.| form, N or N*m)."""
    k, rot = int(p["k"]), np.asarray(p["rotation"], float)
    f = np.asarray(wrenches, float).ravel()
    a = float(np.atleast_1d(np.asarray(alpha, float))[0])
    G = grasp_matrix(p["grasps"])
    _, w_comp = _compensation(p)
    fo = np.asarray(p["desired"], float)
    scale = max(1.0, float(np.max(np.abs(fo))), float(np.max(np.abs(w_comp))))
    grip = np.asarray(p["ref_grip"], float)
    f_a0 = _plain_share(p) + grip
    eq = float(np.max(np.abs(G @ f + a * w_comp - fo))) / scale
    fixed = 0.0
    for i in range(k):
        if p["compensates"][i]:
            continue
        d = f[6 * i : 6 * i + 6] - f_a0[6 * i : 6 * i + 6]
        c = p["contact"][i]
        if c is not None and any(p["compensates"]):
            rn = rot @ np.asarray(c["normal"], float)
            lam = float(d[:3] @ rn)
            d = d - np.concatenate([lam * rn, np.zeros(3)])
            fixed = max(fixed, max(-lam, 0.0) / scale)
        fixed = max(fixed, float(np.max(np.abs(d))) / scale)
    limit = 0.0
    dist = np.asarray(p["disturbances"], float)
    for i in range(k):
        lim = np.asarray(p["torque_limit"][i], float)
        tau = np.asarray(p["jacobians"][i], float).T @ f[6 * i : 6 * i + 6] + np.asarray(p["biases"][i], float)
        fin = np.isfinite(lim)
        limit = max(limit, float(np.max(np.abs(tau[fin]) / lim[fin])) - 1.0)
        c = p["contact"][i]
        if c is None:
            continue
        rc = _frame(c, rot)
        tot = f[6 * i : 6 * i + 6] + dist[i]
        fx, fy, fz = rc.T @ tot[:3]
        tx, ty, tz = rc.T @ tot[3:]
        mu, (x, y), fmin = float(c["mu"]), c["half_size"], float(c.get("min_normal_force", 0.0))
        lo = -mu * (x + y) * fz + abs(y * fx - mu * tx) + abs(x * fy - mu * ty)
        hi = mu * (x + y) * fz - abs(y * fx + mu * tx) - abs(x * fy + mu * ty)
        excess = max(fmin - fz, abs(fx) - mu * fz, abs(fy) - mu * fz, abs(ty) - x * fz, abs(tx) - y * fz,
                     lo - tz, tz - hi)
        limit = max(limit, excess / scale)
    bound = max(-a, a - 1.0, 0.0)
    return {"equality": max(eq, fixed), "limits": max(limit, 0.0), "alpha_bounds": bound,
            "primal": max(eq, fixed, limit, bound)}

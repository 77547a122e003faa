"""The allocation for this scene's structure, at control-loop speed.

``allocator.Allocator.allocate`` is general (K arms, per-axis alpha, a
null-space basis, diagnostics, a full report) and costs ~150-200 us a call in
Python, three times the whole 66 us tick budget of a 15x-real-time 1 kHz loop.
This module specialises the same math to the scene's structure -- K = 2,
W = I (G^+), arm-1 disturbed and not compensating, arm-2 the only compensator,
scalar alpha -- where the problem has no y and is one-dimensional in alpha:

    F(alpha) = G^+ F_o^d + alpha B,      B_2 = -G_2^-1 G_1 F_1^ext,  B_1 = 0   (eqs. 12-16)

Rows (divided by their bound, as in allocator.core): arm-2 torques
tau_2 = J_2^T F_2 + b_2, and each arm's internal wrench R6^T [(I - G^+ G)(F + F^ext)]_i.
The LP  max alpha s.t. A alpha <= h, 0 <= alpha <= 1  is solved each tick by
the allocator's own backend (``allocator.solvers.make_backend``, warm), then
polished by the allocator's exact ratio test (``allocator.core._ratio_test``),
exactly as ``Allocator.allocate`` does for this structure. A tick whose LP does
not come back optimal falls back to ``Allocator.allocate`` (which diagnoses).
tests/test_sim_hotpath.py checks it against ``Allocator.allocate``.

All wrenches world axes at the grasp points (force N, torque N*m); internal
wrenches in object axes.
"""

from __future__ import annotations

import numpy as np

from allocator.core import _ratio_test
from allocator.solvers import make_backend


def cross(a, b):
    """3-vector cross product without numpy's generic-axis overhead."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def grasp_gram(r1, r2) -> np.ndarray:
    """G G^T for two grasps r1, r2 (world axes, from the COM) [6 x 6]."""
    a = np.zeros((6, 6))
    a[0, 0] = a[1, 1] = a[2, 2] = 2.0
    s = r1 + r2
    # lower-left block S(r1) + S(r2), upper-right its transpose
    a[3, 1], a[3, 2] = -s[2], s[1]
    a[4, 0], a[4, 2] = s[2], -s[0]
    a[5, 0], a[5, 1] = -s[1], s[0]
    a[:3, 3:] = a[3:, :3].T
    # 2 I + S1 S1^T + S2 S2^T, with S S^T = |r|^2 I - r r^T
    a[3:, 3:] = (2.0 + r1 @ r1 + r2 @ r2) * np.eye(3) - np.outer(r1, r1) - np.outer(r2, r2)
    return a


class TwoArmAllocation:
    """Allocation for K = 2, arm-2 compensating, scalar alpha (see module doc).

    torque_limit2: arm-2's bounds (7) [N*m]; internal_limit ((fx, fy, fz), (tx, ty, tz))
    object axes (inf = none). method: "qp" or "analytic".
    """

    def __init__(self, torque_limit2, internal_limit=None, method="qp", solver="daqp"):
        self.method = method
        lim = np.asarray(torque_limit2, dtype=float)
        self.tq_idx = np.flatnonzero(np.isfinite(lim))
        self.tq_bound = lim[self.tq_idx]
        if internal_limit is not None:
            b = np.concatenate([np.asarray(internal_limit[0], float), np.asarray(internal_limit[1], float)])
            self.in_idx = np.flatnonzero(np.isfinite(b))
            self.in_bound = b[self.in_idx]
        else:
            self.in_idx = np.zeros(0, dtype=int)
            self.in_bound = np.zeros(0)
        self.bound = np.concatenate([self.tq_bound, self.in_bound, self.in_bound])
        self.n_rows = len(self.bound)
        self.backend = make_backend(solver, 1, 2 * self.n_rows) if method == "qp" else None
        self.q = np.array([-1.0])
        self.lb = np.zeros(1)
        self.ub = np.ones(1)

    def solve(self, f_o, r1, r2, f1_ext, j1, j2, b1, b2, rot, alpha=1.0):
        """One tick. Returns (alpha, F (2, 6), tau1, tau2, internal (2, 6) object axes, ok).

        ``ok`` is False when the LP did not return optimal (the caller falls back).
        """
        gram = grasp_gram(r1, r2)
        w_ext = np.empty(6)  # G_1 F_1^ext
        w_ext[:3] = f1_ext[:3]
        w_ext[3:] = f1_ext[3:] + cross(r1, f1_ext[:3])
        y = np.linalg.solve(gram, np.column_stack([f_o, w_ext]))
        yo, ye = y[:, 0], y[:, 1]
        # F0_i = G_i^T y = (y_f - r_i x y_m, y_m)
        f0 = np.empty((2, 6))
        f0[0, :3] = yo[:3] - cross(r1, yo[3:])
        f0[1, :3] = yo[:3] - cross(r2, yo[3:])
        f0[0, 3:] = f0[1, 3:] = yo[3:]
        b2v = np.empty(6)  # B_2 = -G_2^-1 w_ext
        b2v[:3] = -w_ext[:3]
        b2v[3:] = -(w_ext[3:] - cross(r2, w_ext[:3]))
        gy = np.empty((2, 6))  # G^T (GG^T)^-1 w_ext, per arm
        gy[0, :3] = ye[:3] - cross(r1, ye[3:])
        gy[1, :3] = ye[:3] - cross(r2, ye[3:])
        gy[0, 3:] = gy[1, 3:] = ye[3:]
        # internal(alpha) = P F^ext + alpha P B, P = I - G^+ G, and G(F^ext + alpha B) = (1 - alpha) w_ext
        i0 = -gy
        i0[0] += f1_ext
        ia = gy.copy()
        ia[1] += b2v
        i0o = np.hstack([i0[:, :3] @ rot, i0[:, 3:] @ rot])  # rows: R^T v, object axes
        iao = np.hstack([ia[:, :3] @ rot, ia[:, 3:] @ rot])
        tau2_0 = j2.T @ f0[1] + b2
        tau2_a = j2.T @ b2v
        if self.method == "qp" and self.n_rows:
            v0 = np.concatenate([tau2_0[self.tq_idx], i0o[0, self.in_idx], i0o[1, self.in_idx]])
            va = np.concatenate([tau2_a[self.tq_idx], iao[0, self.in_idx], iao[1, self.in_idx]])
            c = va / self.bound
            A = np.concatenate([c, -c])[:, None]
            v = v0 / self.bound
            h = np.concatenate([1.0 - v, 1.0 + v])
            res = self.backend.solve(None, self.q, A, h, self.lb, self.ub)
            if res.status != "optimal":
                return None, None, None, None, None, False
            alpha = _ratio_test(A, h, res.x)
        elif self.method == "qp":
            alpha = 1.0
        f = f0
        f[1] += alpha * b2v
        tau1 = j1.T @ f[0] + b1
        tau2 = tau2_0 + alpha * tau2_a
        internal = i0o + alpha * iao
        return alpha, f, tau1, tau2, internal, True

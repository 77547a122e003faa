"""The yardstick for the analytic path: a cached closed-form numpy evaluation.

For one problem structure everything that does not change per tick is cached
(index arrays for G, which arm compensates which, the limit rows). A tick then
evaluates eqs. 12-18 directly, F_a = G^W F_o^d + N with
N = -G^W_{C_d} G_d F_d^ext (G_c^-1 = 2 I - G_c for a single compensator), and
what the allocator reports for it: joint torques, object wrench and residual,
internal wrenches (object axes) and the largest limit ratio. No checks, no
general K machinery, no result object: the least numpy a caller could write.
``Allocator(method="analytic")`` is measured against it.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dposv


class ClosedFormAnalytic:
    def __init__(self, p: dict):
        k = self.k = p["k"]
        self.w_col = np.concatenate([[m] * 3 + [j] * 3 for m, j in
                                     zip(p["mass_share"], p["inertia_share"])])[:, None]
        comp = [i for i in range(k) if p["compensates"][i]]
        pairs = []
        for d in range(k):
            cd = [i for i in comp if i != d] or comp
            if cd:
                cols = np.concatenate([np.arange(6 * i, 6 * i + 6) for i in cd])
                pairs.append((d, cd[0] if len(cd) == 1 else None, cols))
        self.pairs = pairs
        g = np.zeros((6, 6 * k))
        for i in range(k):
            g[:3, 6 * i : 6 * i + 3] = g[3:, 6 * i + 3 : 6 * i + 6] = np.eye(3)
        self.g = g
        rows, cols, src, sign = [], [], [], []
        for i in range(k):
            for r, c, comp_i, s in ((0, 1, 2, -1), (0, 2, 1, 1), (1, 0, 2, 1), (1, 2, 0, -1),
                                    (2, 0, 1, -1), (2, 1, 0, 1)):
                rows.append(3 + r); cols.append(6 * i + c); src.append(3 * i + comp_i); sign.append(s)
        self.at = (np.array(rows), np.array(cols))
        self.src, self.sign = np.array(src), np.array(sign, float)
        self.inv_tau = [1.0 / np.asarray(t, float) for t in p["torque_limit"]]
        il = p.get("internal_limit")
        self.inv_internal = None if il is None else 1.0 / np.concatenate([il[0], il[1]])
        self.two_eye = 2.0 * np.eye(6)
        self.r6 = np.zeros((6, 6))

    def __call__(self, fo, grasps, fext, jacobians, biases, rot):
        g = self.g
        g[self.at] = grasps.ravel()[self.src] * self.sign
        wgt = self.w_col * g.T
        g_w = dposv(g @ wgt, wgt.T, overwrite_a=1)[1].T
        f = g_w @ fo
        for d, c, cols in self.pairs:
            if not fext[d].any():
                continue
            w = g[:, 6 * d : 6 * d + 6] @ fext[d]
            if c is not None:  # one compensator: G_c^-1 = 2 I - G_c
                f[6 * c : 6 * c + 6] -= (self.two_eye - g[:, 6 * c : 6 * c + 6]) @ w
            else:
                gs = g[:, cols]
                ws = self.w_col[cols] * gs.T
                f[cols] -= dposv(gs @ ws, ws.T, overwrite_a=1)[1].T @ w
        wrenches = f.reshape(self.k, 6)
        torques = [jacobians[i].T @ wrenches[i] + biases[i] for i in range(self.k)]
        loaded = f + fext.ravel()
        object_wrench = g @ loaded
        r6 = self.r6
        r6[:3, :3] = r6[3:, 3:] = rot
        internal = (loaded - g_w @ object_wrench).reshape(self.k, 6) @ r6
        ratio = max(float((np.abs(t) * s).max()) for t, s in zip(torques, self.inv_tau))
        if self.inv_internal is not None:
            ratio = max(ratio, float((np.abs(internal) * self.inv_internal).max()))
        return wrenches, torques, internal, object_wrench, object_wrench - fo, ratio

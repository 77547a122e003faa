"""DAQP, a dual active-set solver (called directly, not through qpsolvers).
A zero Hessian (stage 1) is handled by DAQP's own proximal iterations."""

import daqp
import numpy as np

from .base import BIG, Backend, RawResult


class DaqpBackend(Backend):
    name = "daqp"
    package = "daqp"

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._sense = np.zeros(n + m, dtype=np.int32)
        self._free_rows = np.full(m, -BIG)

    def _call(self, H, q, A, h, lb, ub, **settings):
        # simple bounds first, then the rows (fresh arrays: daqp owns them). Only +inf can
        # occur above and -inf below (ub >= lb, rows finite), so one clip side each.
        upper = np.minimum(np.concatenate((ub, h)), BIG)
        lower = np.maximum(np.concatenate((lb, self._free_rows)), -BIG)
        x, _, flag, info = daqp.solve(
            np.ascontiguousarray(H), q, np.ascontiguousarray(A), upper, lower,
            self._sense.copy(), **settings)
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if flag in (1, 2):  # 2: soft-optimal
            return RawResult(np.array(x), "optimal", iters)
        if flag == -1:
            return RawResult(None, "infeasible", iters)
        return RawResult(None, "failed", iters)

    def _solve_qp(self, H, q, A, h, lb, ub):
        return self._call(H, q, A, h, lb, ub)

    def _solve_lp(self, q, A, h, lb, ub):
        return self._call(np.zeros((self.n, self.n)), q, A, h, lb, ub, eps_prox=1e-3)

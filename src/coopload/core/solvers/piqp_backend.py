"""PIQP, a proximal interior-point solver (dense interface, kept between ticks)."""

import numpy as np
import piqp

from coopload.core.solvers.base import Backend, RawResult

MAX_ITER = 250  # PIQP's default


class PiqpBackend(Backend):
    name = "piqp"
    package = "piqp"

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._solver = None

    def _solve_qp(self, H, q, A, h, lb, ub):
        h_l = np.full(self.m, -np.inf)
        H = np.asfortranarray(H)
        A = np.asfortranarray(A)
        if self._solver is None or not self.warm_start:
            self._solver = piqp.DenseSolver()
            s = self._solver.settings
            s.verbose = False
            s.eps_abs = 1e-10
            s.eps_rel = 1e-10
            # PIQP has no time limit: the iteration cap bounds a call (benchmarks.solvers_bench
            # .worst_case measures it on the largest legal problem)
            s.max_iter = MAX_ITER
            self._solver.setup(H, q, None, None, A, h_l, h, lb, ub)
        else:
            self._solver.update(P=H, c=q, G=A, h_l=h_l, h_u=h, x_l=lb, x_u=ub)
        status = self._solver.solve()
        name = str(status)
        iters = int(self._solver.result.info.iter)
        if "SOLVED" in name.upper() and "UN" not in name.upper():
            return RawResult(np.array(self._solver.result.x), "optimal", iters)
        self._solver = None
        if "PRIMAL_INFEASIBLE" in name.upper():
            return RawResult(None, "infeasible", iters)
        return RawResult(None, "failed", iters)

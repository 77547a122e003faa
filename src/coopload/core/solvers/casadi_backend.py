"""CasADi's conic interface with its bundled HiGHS plugin (LP and convex QP).
The conic function is built once per structure (dense patterns) and reused."""

import time

import casadi
import numpy as np

from coopload.core.solvers.base import Backend, RawResult


class CasadiBackend(Backend):
    name = "casadi"
    native_time_limit = True  # the solver itself stops at its time limit
    package = "casadi"
    plugin = "highs"

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._funcs = {}
        self._spent = {}  # wall time used by each conic function since it was built [s]

    def _function(self, lp: bool):
        if lp not in self._funcs:
            h_sp = casadi.Sparsity(self.n, self.n) if lp else casadi.Sparsity.dense(self.n, self.n)
            opts = {"highs": {"output_flag": False, "primal_feasibility_tolerance": 1e-10,
                               "dual_feasibility_tolerance": 1e-10}, "error_on_fail": False}
            if self.time_limit_s is not None:
                opts["highs"]["time_limit"] = float(self.time_limit_s)
            self._funcs[lp] = casadi.conic("coopload", self.plugin,
                                           {"h": h_sp, "a": casadi.Sparsity.dense(self.m, self.n)}, opts)
        return self._funcs[lp]

    def _run(self, lp, H, q, A, h, lb, ub):
        f = self._function(lp)
        args = dict(g=q, a=A, lba=-np.inf, uba=h, lbx=lb, ubx=ub)
        if not lp:
            args["h"] = H
        if self.time_limit_s is None:
            out = f(**args)
        else:
            # The HiGHS instance inside a conic function keeps its run time across calls, so
            # "time_limit" is a lifetime budget there; rebuild the function (~0.2 ms) once half
            # of it is used, so that every call gets at least half of time_limit_s.
            t0 = time.perf_counter()
            out = f(**args)
            self._spent[lp] = self._spent.get(lp, 0.0) + time.perf_counter() - t0
            if self._spent[lp] > 0.5 * self.time_limit_s:
                self._funcs.pop(lp, None)
                self._spent[lp] = 0.0
        stats = f.stats()
        ok = stats.get("success", False)
        status = str(stats.get("return_status", ""))
        iters = int(stats.get("iter_count", 0) or 0)
        if ok:
            return RawResult(np.array(out["x"]).ravel(), "optimal", iters)
        if "nfeasible" in status:
            return RawResult(None, "infeasible", iters)
        if "ime limit" in status:
            return RawResult(None, "timeout", iters)
        return RawResult(None, "failed", iters)

    def _solve_qp(self, H, q, A, h, lb, ub):
        return self._run(False, H, q, A, h, lb, ub)

    def _solve_lp(self, q, A, h, lb, ub):
        return self._run(True, None, q, A, h, lb, ub)

"""DAQP, a dual active-set solver (called directly, not through qpsolvers).
A zero Hessian (stage 1) is handled by DAQP's own proximal iterations."""

from time import perf_counter

import daqp
import numpy as np

from coopload.core.solvers.base import BIG, Backend, RawResult

LP_EPS_PROX = 1e-3
LP_SETTINGS = {"eps_prox": LP_EPS_PROX}
TIME_LIMIT_FLAG = -7  # DAQP's exit flag for its time_limit setting


class DaqpBackend(Backend):
    name = "daqp"
    native_time_limit = True  # the solver itself stops at its time limit
    package = "daqp"

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._sense = np.zeros(n + m, dtype=np.int32)
        # DAQP's format: simple bounds first, then the rows (A x <= h: rows' lower side -BIG)
        self._upper, self._lower = np.zeros(n + m), np.full(n + m, -BIG)
        self._zero_hessian = np.zeros((n, n))

    def _fill(self, h, lb, ub):
        # only +inf can occur above and -inf below (ub >= lb, rows finite): one clip side each
        n = self.n
        np.minimum(ub, BIG, out=self._upper[:n])
        np.maximum(lb, -BIG, out=self._lower[:n])
        self._upper[n:] = h

    def _call(self, H, q, A, settings):
        # DAQP reads sense and leaves it as it is (tests/test_fastpath.py): no reset
        deadline = self.deadline
        if deadline is None and self.time_limit_s is None:  # the per-tick path: nothing to time
            try:
                x, _, flag, info = daqp.solve(H, q, A, self._upper, self._lower, self._sense, **settings)
            except Exception:  # noqa: BLE001 - uniform: the allocator then diagnoses
                return RawResult(None, "failed")
            return _result(x, flag, info)
        if deadline is not None and perf_counter() >= deadline:
            return RawResult(None, "timeout")
        try:
            x, _, flag, info = daqp.solve(H, q, A, self._upper, self._lower, self._sense,
                                          **settings, time_limit=self.call_limit())
        except Exception:  # noqa: BLE001 - uniform: the allocator then diagnoses
            return RawResult(None, "failed")
        if deadline is not None and perf_counter() > deadline:
            return RawResult(None, "timeout", _iterations(info))
        return _result(x, flag, info)

    def bind(self, lb, ub):
        self._fill(np.zeros(self.m), lb, ub)
        return self._upper[self.n :]  # the caller's h lives in DAQP's own bound array

    def solve_bound(self, H, q, A):
        """H (or None) and A C-contiguous float64, as the compiled kernel writes them."""
        if self.deadline is None and self.time_limit_s is None:  # the per-tick path: one frame
            try:
                if H is None:
                    x, _, flag, info = daqp.solve(self._zero_hessian, q, A, self._upper, self._lower,
                                                  self._sense, eps_prox=LP_EPS_PROX)
                else:
                    x, _, flag, info = daqp.solve(H, q, A, self._upper, self._lower, self._sense)
            except Exception:  # noqa: BLE001 - uniform: the allocator then diagnoses
                return RawResult(None, "failed")
            return _result(x, flag, info)
        if H is None:
            return self._call(self._zero_hessian, q, A, LP_SETTINGS)
        return self._call(H, q, A, {})

    def _solve_qp(self, H, q, A, h, lb, ub):
        self._fill(h, lb, ub)
        return self._call(np.ascontiguousarray(H), q, np.ascontiguousarray(A), {})

    def _solve_lp(self, q, A, h, lb, ub):
        self._fill(h, lb, ub)
        return self._call(self._zero_hessian, q, np.ascontiguousarray(A), LP_SETTINGS)


def _iterations(info) -> int:
    return info.get("iterations", 0) if isinstance(info, dict) else 0


def _result(x, flag, info) -> RawResult:
    """DAQP's exit flag as a RawResult (2: soft-optimal; x is a fresh array per call)."""
    if flag == 1 or flag == 2:
        return RawResult(x, "optimal", _iterations(info))
    if flag == TIME_LIMIT_FLAG:
        return RawResult(None, "timeout", _iterations(info))
    return RawResult(None, "infeasible" if flag == -1 else "failed", _iterations(info))

"""Clarabel, an interior-point conic solver (LP and QP natively)."""

import math

import clarabel
import numpy as np
from scipy import sparse

from coopload.core.solvers.base import Backend, RawResult

MAX_ITER = 200  # Clarabel's default, stated: with time_limit it bounds every call


class ClarabelBackend(Backend):
    name = "clarabel"
    native_time_limit = True  # the solver itself stops at its time limit
    package = "clarabel"

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._settings.tol_gap_abs = 1e-10
        self._settings.tol_gap_rel = 1e-10
        self._settings.tol_feas = 1e-10
        self._settings.max_iter = MAX_ITER

    def _solve_qp(self, H, q, A, h, lb, ub):
        limit = self.call_limit()
        self._settings.time_limit = math.inf if limit is None else limit
        finite_lb = np.isfinite(lb)
        finite_ub = np.isfinite(ub)
        eye = np.eye(self.n)
        a = np.vstack([A, -eye[finite_lb], eye[finite_ub]])
        b = np.concatenate([h, -lb[finite_lb], ub[finite_ub]])
        solver = clarabel.DefaultSolver(
            sparse.csc_matrix(np.triu(H)), q, sparse.csc_matrix(a), b,
            [clarabel.NonnegativeConeT(a.shape[0])], self._settings)
        sol = solver.solve()
        status = str(sol.status)
        if status == "Solved":
            return RawResult(np.asarray(sol.x), "optimal", sol.iterations)
        if status == "PrimalInfeasible":
            return RawResult(None, "infeasible", sol.iterations)
        if status == "MaxTime":
            return RawResult(None, "timeout", sol.iterations)
        return RawResult(None, "failed", sol.iterations)

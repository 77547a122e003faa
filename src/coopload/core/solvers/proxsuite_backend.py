"""proxsuite (ProxQP dense), warm-started from the previous tick's solution.

ProxQP's infeasibility test misfires on LPs (a zero Hessian lets the iterate
run off), so stage 1 goes through the shared proximal-point LP instead."""

from time import perf_counter

import numpy as np
import proxsuite

from coopload.core.solvers.base import Backend, RawResult, finite

# ProxQP has no time limit: these caps bound a call (outer x inner iterations; the
# allocator diagnoses a capped solve, so slow infeasibility detection is not needed)
MAX_ITER = 1000
MAX_ITER_IN = 30


class ProxsuiteBackend(Backend):
    name = "proxsuite"
    package = "proxsuite"
    tolerance = 1e-9
    native_lp = False
    prox_rho = 0.1

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._qp = None
        self._h_is_zero = None
        # seconds per inner iteration, the largest seen: under a deadline the caps shrink to fit
        self._sec_per_iter = 0.0

    def _make(self, H, q, A, h, lb, ub):
        qp = proxsuite.proxqp.dense.QP(self.n, 0, self.m, True)
        qp.settings.eps_abs = 1e-10
        qp.settings.eps_rel = 0.0
        qp.settings.verbose = False
        # the default 1e-4 declares some well-posed problems infeasible
        qp.settings.eps_primal_inf = 1e-9
        qp.settings.eps_dual_inf = 1e-9
        # these problems take tens of iterations; a cap keeps a badly scaled one from
        # holding the GIL for minutes (ProxQP has no time limit of its own)
        qp.settings.max_iter = MAX_ITER
        qp.settings.max_iter_in = MAX_ITER_IN
        qp.init(H, q, None, None, A, -np.full(self.m, 1e20), h, lb, ub)
        self._qp = qp

    def _prepare_rows(self, A, h, lb, ub):
        return A, finite(h), finite(lb), finite(ub)

    def _solve_qp(self, H, q, A, h, lb, ub):
        return self._solve_prepared(H, q, self._prepare_rows(A, h, lb, ub), True)

    def _solve_prepared(self, H, q, rows, first):
        # Every step passes the whole problem again: updating only q between proximal
        # steps was no faster and once left ProxQP at max_iter (benchmarks, share_k3).
        A, h, lb, ub = rows
        if self._qp is None or not self.warm_start:
            self._make(H, q, A, h, lb, ub)
        else:
            self._qp.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            self._qp.update(H, q, None, None, A, None, h, lb, ub)
        if not self._fit_caps():
            return RawResult(None, "timeout")
        t = perf_counter()
        self._qp.solve()
        info = self._qp.results.info
        self._sec_per_iter = max(self._sec_per_iter, (perf_counter() - t) / max(info.iter, 1))
        status = info.status
        S = proxsuite.proxqp.QPSolverOutput
        if status == S.PROXQP_SOLVED:
            return RawResult(self._qp.results.x.copy(), "optimal", info.iter)
        if status == S.PROXQP_PRIMAL_INFEASIBLE:
            self._qp = None
            return RawResult(None, "infeasible", info.iter)
        self._qp = None
        return RawResult(None, "failed", info.iter)

    def _fit_caps(self) -> bool:
        """ProxQP cannot be stopped mid-solve: under a deadline, cap its iterations to the time
        left at the cost per iteration seen so far (False: not even one iteration fits)."""
        settings = self._qp.settings
        left = self.call_limit() if self.deadline is not None else None
        if left is None or not self._sec_per_iter:
            settings.max_iter, settings.max_iter_in = MAX_ITER, MAX_ITER_IN
            return True
        total = int(left / self._sec_per_iter)
        if total < 1:
            return False
        settings.max_iter_in = min(MAX_ITER_IN, total)
        settings.max_iter = max(1, min(MAX_ITER, total // settings.max_iter_in))
        return True

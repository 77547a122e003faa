"""OSQP, a first-order ADMM solver. The allocation problem reaches it already
row-normalised by the limits (see allocator.problem), OSQP adds its own Ruiz
scaling, and solution polishing recovers the active set, so results reach
about 1e-7 (eps 1e-9 requested) instead of ADMM's usual 1e-3. Free bounds go
in as +-inf: OSQP treats 1e20 as a real bound, which stalls ADMM.

Silence: OSQP (1.x) prints "Polishing not needed - no active set detected at
optimal point" to Python's stdout, whatever ``verbose`` says, on every polished
solve that ends with no active constraint (a stage 2 that nothing binds). One
extra variable t, decoupled from the others (min 1/2 t^2 - t, t <= 0), is
active at every optimum, so that message never comes; x[:n] is the answer."""

import numpy as np
import osqp
from scipy import sparse

from coopload.core.solvers.base import Backend, RawResult

#: ADMM iterations at most (the time limit, when given, stops it sooner)
MAX_ITER = 20000
NO_LIMIT = 1e10  # OSQP's own default time_limit [s] (it refuses 0)


def _dense_csc(mat: np.ndarray) -> sparse.csc_matrix:
    """CSC with every entry stored, so later updates keep the same pattern."""
    rows, cols = mat.shape
    indptr = np.arange(0, rows * cols + 1, rows)
    indices = np.tile(np.arange(rows), cols)
    return sparse.csc_matrix((mat.T.ravel().copy(), indices, indptr), shape=mat.shape)


class OsqpBackend(Backend):
    name = "osqp"
    native_time_limit = True  # the solver itself stops at its time limit
    package = "osqp"
    tolerance = 1e-7
    #: eps_abs = eps_rel requested from OSQP (the benchmark also runs it looser)
    eps = 1e-9

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._solver = None
        self._limit = None  # the time_limit the solver object holds now
        nt = n + 1  # the variables and t
        self._triu = np.triu_indices(nt)
        self._p_order = _triu_order(nt)
        # constraint matrix [[A, 0], [I, 0], [0, 1]]: rows, bounds on x, the bound on t
        self._a_full = np.zeros((m + nt, nt))
        self._a_full[m:, :] = np.eye(nt)
        self._h_full = np.zeros((nt, nt))
        self._h_full[n, n] = 1.0
        self._q_full = np.zeros(nt)
        self._q_full[n] = -1.0
        self._lower = np.full(m + nt, -np.inf)
        self._upper = np.zeros(m + nt)

    def _solve_qp(self, H, q, A, h, lb, ub):
        n, m = self.n, self.m
        a_full, h_full, q_full = self._a_full, self._h_full, self._q_full
        a_full[:m, :n] = A
        h_full[:n, :n] = H
        q_full[:n] = q
        lower, upper = self._lower, self._upper
        lower[m : m + n] = lb
        upper[:m] = h
        upper[m : m + n] = ub
        limit = self.call_limit()
        limit = NO_LIMIT if limit is None else limit
        if self._solver is None or not self.warm_start:
            self._solver = osqp.OSQP()
            settings = dict(
                verbose=False, eps_abs=self.eps, eps_rel=self.eps, polishing=True,
                max_iter=MAX_ITER, warm_starting=self.warm_start, scaling=10,
                eps_prim_inf=1e-9, eps_dual_inf=1e-9, time_limit=limit,
            )
            self._solver.setup(P=_full_upper(h_full), q=q_full, A=_dense_csc(a_full),
                               l=lower, u=upper, **settings)
            self._limit = limit
        else:
            if limit != self._limit:
                self._solver.update_settings(time_limit=limit)
                self._limit = limit
            self._solver.update(q=q_full, l=lower, u=upper,
                                Px=h_full[self._triu[0], self._triu[1]][self._p_order],
                                Ax=a_full.T.ravel())
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        iters = res.info.iter
        if status in ("solved",):
            return RawResult(np.array(res.x[:n]), "optimal", iters)
        if "infeasible" in status and "inaccurate" not in status and "dual" not in status:
            self._solver = None
            return RawResult(None, "infeasible", iters)
        if "time limit" in status:
            self._solver = None
            return RawResult(None, "timeout", iters)
        self._solver = None
        # not converged (iteration cap, "solved inaccurate"): the iterate goes with "failed", for
        # the allocator's exact finish to certify or replace (coopload.core.solvers.crossover)
        x = None if res.x is None or not np.all(np.isfinite(res.x[:n])) else np.array(res.x[:n])
        return RawResult(x, "failed", iters)


def _full_upper(H: np.ndarray) -> sparse.csc_matrix:
    """Upper triangle of H in CSC, every upper entry stored."""
    n = H.shape[0]
    indptr = [0]
    indices, data = [], []
    for j in range(n):
        for i in range(j + 1):
            indices.append(i)
            data.append(H[i, j])
        indptr.append(len(indices))
    return sparse.csc_matrix((data, indices, indptr), shape=(n, n))


_ORDER_CACHE: dict[int, np.ndarray] = {}


def _triu_order(n: int) -> np.ndarray:
    """Permutation from numpy's row-major triu order to CSC column-major order."""
    if n not in _ORDER_CACHE:
        rows, cols = np.triu_indices(n)
        _ORDER_CACHE[n] = np.lexsort((rows, cols))
    return _ORDER_CACHE[n]

"""OSQP, a first-order ADMM solver. The allocation problem reaches it already
row-normalised by the limits (see allocator.problem), OSQP adds its own Ruiz
scaling, and solution polishing recovers the active set, so results reach
about 1e-7 (eps 1e-9 requested) instead of ADMM's usual 1e-3. Free bounds go
in as +-inf: OSQP treats 1e20 as a real bound, which stalls ADMM."""

import numpy as np
import osqp
from scipy import sparse

from .base import Backend, RawResult


def _dense_csc(mat: np.ndarray) -> sparse.csc_matrix:
    """CSC with every entry stored, so later updates keep the same pattern."""
    rows, cols = mat.shape
    indptr = np.arange(0, rows * cols + 1, rows)
    indices = np.tile(np.arange(rows), cols)
    return sparse.csc_matrix((mat.T.ravel().copy(), indices, indptr), shape=mat.shape)


class OsqpBackend(Backend):
    name = "osqp"
    package = "osqp"
    tolerance = 1e-7
    #: eps_abs = eps_rel requested from OSQP (the benchmark also runs it looser)
    eps = 1e-9

    def __init__(self, n, m, warm_start=True, time_limit_s=None):
        super().__init__(n, m, warm_start, time_limit_s)
        self._solver = None
        self._triu = np.triu_indices(n)

    def _stack(self, A):
        return np.vstack([A, np.eye(self.n)])

    def _solve_qp(self, H, q, A, h, lb, ub):
        a_full = self._stack(A)
        lower = np.concatenate([np.full(self.m, -np.inf), lb])
        upper = np.concatenate([h, ub])
        if self._solver is None or not self.warm_start:
            self._solver = osqp.OSQP()
            settings = dict(
                verbose=False, eps_abs=self.eps, eps_rel=self.eps, polishing=True,
                max_iter=20000, warm_starting=self.warm_start, scaling=10,
                eps_prim_inf=1e-9, eps_dual_inf=1e-9,
            )
            if self.time_limit_s is not None:
                settings["time_limit"] = self.time_limit_s
            self._solver.setup(P=_full_upper(H), q=q, A=_dense_csc(a_full),
                               l=lower, u=upper, **settings)
        else:
            self._solver.update(q=q, l=lower, u=upper,
                                Px=H[self._triu[0], self._triu[1]][_triu_order(self.n)],
                                Ax=a_full.T.ravel())
        res = self._solver.solve(raise_error=False)
        status = res.info.status
        iters = res.info.iter
        if status in ("solved",):
            return RawResult(np.array(res.x), "optimal", iters)
        if "infeasible" in status and "inaccurate" not in status and "dual" not in status:
            self._solver = None
            return RawResult(None, "infeasible", iters)
        if "time limit" in status:
            self._solver = None
            return RawResult(None, "timeout", iters)
        self._solver = None
        return RawResult(None, "failed", iters)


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

"""quadprog (Goldfarb-Idnani dual active set). It needs a positive-definite
Hessian, so stage 1 (an LP) runs as a short proximal-point sequence of QPs."""

import numpy as np
import quadprog

from coopload.core.solvers.base import Backend, RawResult


class QuadprogBackend(Backend):
    name = "quadprog"
    package = "quadprog"
    native_lp = False

    def _prepare_rows(self, A, h, lb, ub):
        # quadprog: min 1/2 x^T G x - a^T x  s.t.  C^T x >= b
        finite_lb = np.isfinite(lb)
        finite_ub = np.isfinite(ub)
        eye = np.eye(self.n)
        c = np.vstack([-A, eye[finite_lb], -eye[finite_ub]]).T
        b = np.concatenate([-h, lb[finite_lb], -ub[finite_ub]])
        return np.ascontiguousarray(c), b

    def _solve_qp(self, H, q, A, h, lb, ub):
        return self._solve_prepared(H, q, self._prepare_rows(A, h, lb, ub), True)

    def _solve_prepared(self, H, q, rows, first):
        c, b = rows
        try:
            x, *_rest, iters, _lagr, _act = quadprog.solve_qp(np.ascontiguousarray(H), -q, c, b, 0)
        except ValueError as exc:
            if "inconsistent" in str(exc):
                return RawResult(None, "infeasible")
            return RawResult(None, "failed")
        except Exception:  # noqa: BLE001 - e.g. IndexError on degenerate input seen in fuzzing
            return RawResult(None, "failed")
        return RawResult(np.asarray(x), "optimal", int(iters[0]))

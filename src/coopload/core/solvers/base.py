"""The common backend interface and the proximal-point LP used by QP-only solvers.

Standard form, in the scaled variables of the allocation problem:

    minimise    1/2 x^T H x + q^T x
    subject to  A x <= h,   lb <= x <= ub

H is None for a linear programme (stage 1: the largest alpha). A backend object
is made once per problem structure (n variables, m rows) and may keep warm
state between calls: that is the control-loop hot path.

Time: ``deadline`` (absolute ``time.perf_counter()`` seconds, or None) is set
by the caller before a tick. A solve asked for past it answers "timeout" at
once, a backend with a native limit gets the time left (and ``time_limit_s``
when that is shorter), one without gets iteration caps, and every answer that
comes back past the deadline becomes "timeout".
"""

from __future__ import annotations

from dataclasses import dataclass
from time import perf_counter

import numpy as np

BIG = 1e20  # stands for infinity where a solver wants finite numbers
#: the least time limit handed to a solver (several read 0 as "no limit")
MIN_LIMIT_S = 1e-6


@dataclass
class RawResult:
    x: np.ndarray | None
    status: str  # "optimal" | "infeasible" | "failed" | "timeout"
    iterations: int = 0


class Backend:
    """One QP/LP solver. Subclasses implement ``_solve_qp`` (and ``_solve_lp``
    when the solver takes a zero Hessian)."""

    name = "base"
    package = ""
    native_lp = True
    #: Whether the solver itself stops at ``time_limit_s`` / the deadline; the others are bounded by
    #: iteration caps and the allocator's checks between stages.
    native_time_limit = False
    #: Accuracy the backend is set to reach; all direct solvers reach ~1e-9.
    tolerance = 1e-9
    #: Proximal weight for the LP-as-QP sequence (backends with native_lp False).
    prox_rho = 1e-3

    def __init__(self, n: int, m: int, warm_start: bool = True, time_limit_s: float | None = None):
        self.n, self.m = n, m
        self.warm_start = warm_start
        self.time_limit_s = time_limit_s
        #: absolute perf_counter() time after which answers are "timeout"; None: no deadline
        self.deadline: float | None = None

    def solve(self, H, q, A, h, lb, ub) -> RawResult:
        """Solve; a backend that raises reports "failed" (errors are uniform)."""
        deadline = self.deadline
        if deadline is not None and perf_counter() >= deadline:
            return RawResult(None, "timeout")
        try:
            if H is None:
                if self.native_lp:
                    res = self._solve_lp(q, A, h, lb, ub)
                else:
                    res = self._proximal_lp(q, A, h, lb, ub)
            else:
                res = self._solve_qp(H, q, A, h, lb, ub)
        except Exception:  # noqa: BLE001 - the allocator then diagnoses with HiGHS
            res = RawResult(None, "failed")
        if deadline is not None and perf_counter() > deadline:
            return RawResult(None, "timeout", res.iterations)
        return res

    def call_limit(self) -> float | None:
        """Seconds a native time limit should allow this call: the shorter of
        ``time_limit_s`` and the time left before ``deadline``; None: no limit."""
        limit = self.time_limit_s
        if self.deadline is not None:
            left = self.deadline - perf_counter()
            limit = left if limit is None else min(limit, left)
        return None if limit is None else max(limit, MIN_LIMIT_S)

    def past_deadline(self) -> bool:
        return self.deadline is not None and perf_counter() > self.deadline

    def bind(self, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
        """Fix the simple bounds for the ``solve_bound`` calls that follow, and
        return the array (m,) the caller writes each tick's h into. A backend may
        hand out its own buffer, so that h needs no copy into its format."""
        self._bound_lb, self._bound_ub = np.array(lb, float), np.array(ub, float)
        self._bound_h = np.zeros(self.m)
        return self._bound_h

    def solve_bound(self, H, q, A) -> RawResult:
        """``solve`` with the bounds given to ``bind`` and h in the array it returned."""
        return self.solve(H, q, A, self._bound_h, self._bound_lb, self._bound_ub)

    def _solve_qp(self, H, q, A, h, lb, ub) -> RawResult:  # pragma: no cover - interface
        raise NotImplementedError

    def _solve_lp(self, q, A, h, lb, ub) -> RawResult:
        return self._solve_qp(np.zeros((self.n, self.n)), q, A, h, lb, ub)

    def _prepare_rows(self, A, h, lb, ub):
        """The constraints in the backend's own format, built once for a sequence
        of solves on the same rows (the proximal LP). Default: as given."""
        return A, h, lb, ub

    def _solve_prepared(self, H, q, rows, first: bool) -> RawResult:
        """``_solve_qp`` on prepared rows; ``first`` is False when only q changed
        since the previous call (same H and rows)."""
        return self._solve_qp(H, q, *rows)

    def _proximal_lp(self, q, A, h, lb, ub, max_outer: int = 50) -> RawResult:
        """Proximal-point method for an LP: x+ = argmin q^T x + rho/2 |x - x_k|^2.

        On an LP it stops at an exact optimal vertex after finitely many steps
        (Polyak & Tretyakov 1973); with a small rho the first step usually lands.
        """
        rho = self.prox_rho
        x = np.minimum(np.maximum(0.0, lb), ub)  # np.clip(0, lb, ub)
        H = rho * np.eye(self.n)
        iterations = 0
        rows = self._prepare_rows(A, h, lb, ub)  # the same rows for every step
        for outer in range(max_outer):
            if self.past_deadline():  # each step is bounded; the sequence is checked between them
                return RawResult(None, "timeout", iterations)
            res = self._solve_prepared(H, q - rho * x, rows, outer == 0)
            iterations += res.iterations
            if res.status != "optimal":
                return RawResult(None, res.status, iterations)
            step = np.max(np.abs(res.x - x)) if self.n else 0.0
            x = res.x
            # stop at the backend's own accuracy: asking for more only adds solves
            if step <= 10 * self.tolerance * max(1.0, np.max(np.abs(x))):
                break
        return RawResult(x, "optimal", iterations)


def finite(v: np.ndarray) -> np.ndarray:
    """np.clip(v, -BIG, BIG) (a new array), without np.clip's per-call overhead."""
    return np.minimum(np.maximum(v, -BIG), BIG)

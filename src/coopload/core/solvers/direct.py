"""The solver packages for code that drives one itself, outside a ``Backend``: the diagnosis's exact
QPs (core/diagnose.py) and the capacity LPs (capacity/polytope.py). Solver knowledge stays in
core/solvers/: these are the only imports of the packages outside the backends' own modules."""

from __future__ import annotations

import clarabel
import daqp


def daqp_solve(H, f, A, bupper, blower, sense, **settings):
    """``daqp.solve`` as it is: (x, fval, exitflag, info)."""
    return daqp.solve(H, f, A, bupper, blower, sense, **settings)


def clarabel_nonnegative_qp(P, q, A, b, **settings):
    """Clarabel on min 1/2 x^T P x + q^T x subject to b - A x >= 0 (one nonnegative cone), with
    ``settings`` set on its DefaultSettings in the order given; Clarabel's solution object."""
    options = clarabel.DefaultSettings()
    for key, value in settings.items():
        setattr(options, key, value)
    return clarabel.DefaultSolver(P, q, A, b, [clarabel.NonnegativeConeT(A.shape[0])], options).solve()


def highs_core():
    """HiGHS as SciPy ships it (its highspy bindings, ``scipy.optimize._highspy._core``), or None for a
    SciPy without them (callers then use ``scipy.optimize.linprog``)."""
    try:
        from scipy.optimize._highspy import _core
    except ImportError:  # pragma: no cover - SciPy's private layout changed
        return None
    return _core


def highs_version() -> str:
    """The HiGHS version ``highs_core`` gives, or "scipy.optimize.linprog" without it."""
    h = highs_core()
    if h is None:  # pragma: no cover
        return "scipy.optimize.linprog"
    return f"{h.HIGHS_VERSION_MAJOR}.{h.HIGHS_VERSION_MINOR}.{h.HIGHS_VERSION_PATCH}"

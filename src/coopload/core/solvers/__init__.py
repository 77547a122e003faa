"""Solver registry: one module per backend, selected by name.

>>> from coopload.core.solvers import make_backend, available_solvers
"""

from __future__ import annotations

import importlib
from importlib import metadata

from coopload.core.solvers.base import Backend, RawResult

# name -> (module, class, distribution)
_REGISTRY = {
    "proxsuite": ("proxsuite_backend", "ProxsuiteBackend", "proxsuite"),
    "osqp": ("osqp_backend", "OsqpBackend", "osqp"),
    "daqp": ("daqp_backend", "DaqpBackend", "daqp"),
    "quadprog": ("quadprog_backend", "QuadprogBackend", "quadprog"),
    "clarabel": ("clarabel_backend", "ClarabelBackend", "clarabel"),
    "piqp": ("piqp_backend", "PiqpBackend", "piqp"),
    "casadi": ("casadi_backend", "CasadiBackend", "casadi"),
}

SOLVER_NAMES = tuple(_REGISTRY)
# fastest exact backend on these small dense problems (results/solvers.md)
DEFAULT_SOLVER = "daqp"


class UnknownSolverError(ValueError):
    def __init__(self, name: str):
        super().__init__(f"unknown solver {name!r}; available: {', '.join(SOLVER_NAMES)}")
        self.name = name


def backend_class(name: str) -> type[Backend]:
    if name not in _REGISTRY:
        raise UnknownSolverError(name)
    module, cls, _ = _REGISTRY[name]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)


def make_backend(name: str, n: int, m: int, warm_start: bool = True,
                 time_limit_s: float | None = None) -> Backend:
    return backend_class(name)(n, m, warm_start=warm_start, time_limit_s=time_limit_s)


def solver_info() -> list[dict]:
    """Each backend's name, distribution version, availability, accuracy and whether it stops at a
    time limit itself (``Backend.native_time_limit``; False for a backend that is not installed)."""
    out = []
    for name, (_, _, dist) in _REGISTRY.items():
        try:
            version = metadata.version(dist)
            cls = backend_class(name)
            available, tolerance, native, error = True, cls.tolerance, cls.native_time_limit, None
        except Exception as exc:  # noqa: BLE001 - report, never crash a listing
            version, available, tolerance, native, error = None, False, None, False, str(exc)
        out.append({"name": name, "package": dist, "version": version, "available": available,
                    "tolerance": tolerance, "error": error, "native_time_limit": native})
    return out


def available_solvers() -> list[str]:
    return [s["name"] for s in solver_info() if s["available"]]


__all__ = ["Backend", "RawResult", "SOLVER_NAMES", "DEFAULT_SOLVER", "UnknownSolverError",
           "make_backend", "backend_class", "solver_info", "available_solvers"]

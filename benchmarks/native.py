"""Time the solver libraries' own calls inside an allocate (the "raw" time).

``native_clock()`` swaps, in every backend module of coopload.core.solvers, the
solver library it imported for a thin proxy that adds the time spent in the
library's entry points (solve, setup, update, constructors: whatever the
backend calls into C/C++) to a clock. Format conversion done by the backend in
Python is not counted: raw is what the solver itself costs on exactly the
matrices the hot path built. The proxy adds well under a microsecond per call.
"""

from __future__ import annotations

import contextlib
import importlib
import time

# backend module -> (global name of the library in it, which of its names to time)
# a spec is "call" (time calls), ("object", methods) (time the constructor and
# the given methods of what it returns), or a dict for a sub-namespace.
SPECS = {
    "daqp_backend": ("daqp", {"solve": "call"}),
    "quadprog_backend": ("quadprog", {"solve_qp": "call"}),
    "proxsuite_backend": ("proxsuite", {"proxqp": {"dense": {"QP": ("object", {"init", "update", "solve"})}}}),
    "osqp_backend": ("osqp", {"OSQP": ("object", {"setup", "update", "solve"})}),
    "clarabel_backend": ("clarabel", {"DefaultSolver": ("object", {"solve"})}),
    "piqp_backend": ("piqp", {"DenseSolver": ("object", {"setup", "update", "solve"})}),
    "casadi_backend": ("casadi", {"conic": ("object", {"__call__"})}),
}


class Clock:
    __slots__ = ("total", "calls")

    def __init__(self):
        self.total, self.calls = 0.0, 0

    def reset(self):
        self.total, self.calls = 0.0, 0


def _timed(fn, clock: Clock):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            clock.total += time.perf_counter() - t
            clock.calls += 1
    return wrapper


class _Object:
    """A solver object whose listed methods (and calls) are timed."""

    def __init__(self, obj, methods, clock):
        object.__setattr__(self, "_obj", obj)
        object.__setattr__(self, "_methods", methods)
        object.__setattr__(self, "_clock", clock)

    def __getattr__(self, name):
        attr = getattr(self._obj, name)
        return _timed(attr, self._clock) if name in self._methods else attr

    def __setattr__(self, name, value):
        setattr(self._obj, name, value)

    def __call__(self, *args, **kwargs):
        return _timed(self._obj, self._clock)(*args, **kwargs)


class _Namespace:
    def __init__(self, real, spec, clock):
        self._real, self._spec, self._clock = real, spec, clock

    def __getattr__(self, name):
        attr = getattr(self._real, name)
        spec = self._spec.get(name)
        if spec is None:
            return attr
        if spec == "call":
            return _timed(attr, self._clock)
        if isinstance(spec, dict):
            return _Namespace(attr, spec, self._clock)
        _, methods = spec
        clock = self._clock

        def make(*args, **kwargs):
            obj = _timed(attr, clock)(*args, **kwargs)
            return _Object(obj, methods, clock)
        return make


@contextlib.contextmanager
def native_clock():
    """Yield a Clock that accumulates the solver libraries' own time."""
    clock = Clock()
    patched = []
    for module_name, (lib, spec) in SPECS.items():
        try:
            module = importlib.import_module(f"coopload.core.solvers.{module_name}")
        except ImportError:
            continue
        real = getattr(module, lib)
        setattr(module, lib, _Namespace(real, spec, clock))
        patched.append((module, lib, real))
    try:
        yield clock
    finally:
        for module, lib, real in patched:
            setattr(module, lib, real)

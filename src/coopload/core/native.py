"""The compiled extensions (the allocator's kernel ``allocator._fastpath``, the simulation's
control law ``sim._controller``) and which path runs.

The extension is built from coopload/core/_fastpath.c by the build backend at
install time (setup.py; ``pip install`` or ``bash scripts/setup.sh``) and lives
inside the installed package. Nothing is compiled or loaded from anywhere else
at run time. When it was not built (no C compiler or Python headers at install)
or COOPLOAD_NO_KERNEL is set, ``fastpath()`` returns None and the allocator runs
its numpy path, which computes the same numbers more slowly.
"""

from __future__ import annotations

import importlib
import logging

from coopload import settings

DISABLE_ENV = settings.NO_KERNEL
MODULE = "coopload.core._fastpath"

_LOADED: dict[str, tuple] = {}


def disabled() -> bool:
    """COOPLOAD_NO_KERNEL set: every compiled path (allocator and simulation) is off."""
    return settings.get(DISABLE_ENV)


def _import(module_name: str, what: str):
    """(module or None, state) for an extension built at install: "compiled" or "numpy: <why>"."""
    if disabled():
        return None, f"numpy: disabled by {DISABLE_ENV}"
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            return None, f"numpy: {module_name} failed to import: {exc}"
        state = f"numpy: {what} was not built at install (no C compiler or Python headers?)"
        # once per process: the install's own warning is hidden by pip when the install succeeds
        logging.getLogger("coopload").warning("coopload: %s; the numpy path is slower (reinstall with a "
                                              "C compiler)", state)
        return None, state
    except ImportError as exc:  # built, but unloadable (ABI mismatch, missing symbol, ...)
        return None, f"numpy: {module_name} failed to import: {exc}"
    return module, "compiled"


def extension(module_name: str, what: str):
    """The compiled extension ``module_name`` (built at install), or None; imported once."""
    if module_name not in _LOADED:
        _LOADED[module_name] = _import(module_name, what)
    return _LOADED[module_name][0]


def extension_state(module_name: str, what: str) -> str:
    """Which path ``module_name``'s arithmetic takes: "compiled", or "numpy: <why>"."""
    extension(module_name, what)
    return _LOADED[module_name][1]


def fastpath():
    """The compiled allocator kernel module, or None (the numpy path runs)."""
    return extension(MODULE, "the compiled allocator")


def kernel_state() -> str:
    """Which path the allocator's per-tick arithmetic takes: "compiled", or "numpy: <why>"."""
    return extension_state(MODULE, "the compiled allocator")


def kernel_file() -> str | None:
    """Where the loaded compiled module lives (inside the installed package), or None."""
    module = fastpath()
    return getattr(module, "__file__", None) if module is not None else None

"""The compiled allocator kernel, ``allocator._fastpath``, and which path runs.

The extension is built from allocator/_fastpath.c by the build backend at
install time (setup.py; ``pip install`` or ``bash scripts/setup.sh``) and lives
inside the installed package. Nothing is compiled or loaded from anywhere else
at run time. When it was not built (no C compiler or Python headers at install)
or COOPLOAD_NO_KERNEL is set, ``fastpath()`` returns None and the allocator runs
its numpy path, which computes the same numbers more slowly.
"""

from __future__ import annotations

import importlib
import logging
import os

DISABLE_ENV = "COOPLOAD_NO_KERNEL"
MODULE = "allocator._fastpath"

_FASTPATH: dict = {}


def disabled() -> bool:
    return bool(os.environ.get(DISABLE_ENV))


def _load():
    if disabled():
        return None, f"numpy: disabled by {DISABLE_ENV}"
    try:
        module = importlib.import_module(MODULE)
    except ModuleNotFoundError as exc:
        if exc.name != MODULE:
            return None, f"numpy: {MODULE} failed to import: {exc}"
        state = "numpy: the compiled allocator was not built at install (no C compiler or Python headers?)"
        # once per process: the install's own warning is hidden by pip when the install succeeds
        logging.getLogger("coopload").warning("coopload: %s; about 10x slower (reinstall with a C compiler)",
                                              state)
        return None, state
    except ImportError as exc:  # built, but unloadable (ABI mismatch, missing symbol, ...)
        return None, f"numpy: {MODULE} failed to import: {exc}"
    return module, "compiled"


def fastpath():
    """The compiled allocator kernel module, or None (the numpy path runs)."""
    if "module" not in _FASTPATH:
        _FASTPATH["module"], _FASTPATH["state"] = _load()
    return _FASTPATH["module"]


def kernel_state() -> str:
    """Which path the allocator's per-tick arithmetic takes: "compiled", or "numpy: <why>"."""
    fastpath()
    return _FASTPATH["state"]


def kernel_file() -> str | None:
    """Where the loaded compiled module lives (inside the installed package), or None."""
    module = fastpath()
    return getattr(module, "__file__", None) if module is not None else None

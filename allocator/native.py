"""Compile the project's C sources on first use, and load them.

A source is compiled once per content version with the system C compiler
(``cc``, or $CC) into a per-user cache in the temp directory. Without a
compiler (or with COOPLOAD_NO_KERNEL set) the loaders return None and the
callers run their numpy paths, which compute the same numbers more slowly.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sysconfig
import tempfile
from importlib import resources

DISABLE_ENV = "COOPLOAD_NO_KERNEL"


def disabled() -> bool:
    return bool(os.environ.get(DISABLE_ENV))


def compile_c(source: str, stem: str, flags: tuple[str, ...] = (), suffix: str = ".so") -> str | None:
    """Path of the shared object built from ``source`` (cached), or None."""
    digest = hashlib.sha256((source + repr(flags)).encode()).hexdigest()[:16]
    cache = os.path.join(tempfile.gettempdir(), f"coopload-kernel-{os.getuid()}")
    so = os.path.join(cache, f"{stem}-{digest}{suffix}")
    if os.path.exists(so):
        return so
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        return None
    try:
        os.makedirs(cache, exist_ok=True)
        fd, csrc = tempfile.mkstemp(suffix=".c", dir=cache)
        with os.fdopen(fd, "w") as fh:
            fh.write(source)
    except OSError:  # no writable temp directory: run without compiled code
        return None
    tmp_so = csrc[:-2] + suffix
    try:
        subprocess.run([cc, "-O2", "-shared", "-fPIC", *flags, "-o", tmp_so, csrc, "-lm"], check=True,
                       capture_output=True, timeout=120)
        os.replace(tmp_so, so)  # atomic: concurrent builders never see a partial file
    except (OSError, subprocess.SubprocessError):
        return None
    finally:
        for p in (csrc, tmp_so):
            if os.path.exists(p):
                os.remove(p)
    return so


_FASTPATH: dict = {}


def fastpath():
    """The compiled allocator kernel module (allocator/_fastpath.c), or None."""
    if "module" in _FASTPATH:
        return _FASTPATH["module"]
    _FASTPATH["module"] = None
    if disabled():
        return None
    try:  # package data: pyproject lists allocator/_fastpath.c for wheels
        import numpy as np

        src = (resources.files("allocator") / "_fastpath.c").read_text()
        include = sysconfig.get_paths()["include"]
        if not os.path.exists(os.path.join(include, "Python.h")):
            return None
        so = compile_c(src, "fastpath", ("-I" + include, "-I" + np.get_include()),
                       suffix=sysconfig.get_config_var("EXT_SUFFIX") or ".so")
        if so is None:
            return None
        loader = importlib.machinery.ExtensionFileLoader("_fastpath", so)
        spec = importlib.util.spec_from_file_location("_fastpath", so, loader=loader)
        module = importlib.util.module_from_spec(spec)
        loader.exec_module(module)
    except (OSError, ImportError):
        return None
    _FASTPATH["module"] = module
    return module

"""Build of the compiled allocator kernel (src/coopload/core/_fastpath.c) and of the simulation
controller's (src/coopload/sim/_controller.c); the rest of the
package metadata is in pyproject.toml.

Both extensions are optional: when one cannot be built (no C compiler, no Python
headers) the install still succeeds, prints why, and the allocator (or the
simulation's controller) runs its numpy path, which computes the same numbers
more slowly.
"""

from __future__ import annotations

import glob
import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

NOT_BUILT = "coopload: the compiled allocator was NOT built"
# what each optional extension is, and what runs without it
WHAT = {"coopload.core._fastpath": (NOT_BUILT, "the numpy path will run, about 10x slower"),
        "coopload.sim._controller": ("coopload: the compiled simulation controller was NOT built",
                            "the simulation's numpy controller will run, slower")}


def warn_not_built(reason: str, ext: str = "coopload.core._fastpath") -> None:
    bar = "*" * 78
    what, fallback = WHAT.get(ext, (f"coopload: {ext} was NOT built", "its numpy path will run"))
    text = (f"\n{bar}\n{what} ({reason});\n"
            f"coopload: {fallback}.\n"
            "coopload: install a C compiler and the Python headers (Debian: build-essential python3-dev),\n"
            "coopload: then reinstall (bash scripts/setup.sh, or pip install -e .).\n"
            f"{bar}\n")
    print(text, file=sys.stderr, flush=True)
    if not sys.stderr.isatty():  # pip hides a successful build's output: tell the terminal, if any
        try:
            with open("/dev/tty", "w") as tty:
                tty.write(text)
        except OSError:
            pass


class OptionalBuildExt(build_ext):
    """build_ext that turns a failed build into a loud warning instead of a failed install."""

    def finalize_options(self):
        super().finalize_options()
        try:  # numpy is a build requirement; headers of the numpy the build runs with
            import numpy
        except ImportError:
            self.numpy_missing = True
        else:
            self.numpy_missing = False
            self.include_dirs.append(numpy.get_include())

    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - e.g. no compiler found at all (DistutilsPlatformError)
            warn_not_built(f"{type(exc).__name__}: {exc}")

    def build_extension(self, ext):
        if self.numpy_missing:
            warn_not_built("numpy is not importable at build time", ext.name)
            return
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001 - CompileError, LinkError, missing Python.h, ...
            warn_not_built(f"{type(exc).__name__}: {exc}", ext.name)


class BuildPyWithExamples(build_py):
    """build_py that also puts the repository's examples/*.json into the package (coopload/examples/),
    so that an installed coopload serves GET /v1/examples; an editable install reads examples/ itself."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        dst = os.path.join(self.build_lib, "coopload", "examples")
        self.mkpath(dst)
        for src in sorted(glob.glob(os.path.join("examples", "*.json"))):
            self.copy_file(src, os.path.join(dst, os.path.basename(src)))


setup(
    ext_modules=[Extension("coopload.core._fastpath", ["src/coopload/core/_fastpath.c"], libraries=["m"], optional=True),
                 # the simulation controller's per-tick arithmetic (coopload/sim/controller.py falls back to numpy);
                 # no FMA contraction: its object wrench rounds as the numpy path's Python floats do
                 Extension("coopload.sim._controller", ["src/coopload/sim/_controller.c"], libraries=["m"],
                           extra_compile_args=["-ffp-contract=off"], optional=True)],
    cmdclass={"build_ext": OptionalBuildExt, "build_py": BuildPyWithExamples},
)

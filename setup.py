"""Build of the compiled allocator kernel (allocator/_fastpath.c); the rest of the
package metadata is in pyproject.toml.

The extension is optional: when it cannot be built (no C compiler, no Python
headers) the install still succeeds, prints why, and the allocator runs its
numpy path, which computes the same numbers more slowly.
"""

from __future__ import annotations

import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

NOT_BUILT = "coopload: the compiled allocator was NOT built"


def warn_not_built(reason: str) -> None:
    bar = "*" * 78
    text = (f"\n{bar}\n{NOT_BUILT} ({reason});\n"
            "coopload: the numpy path will run, about 10x slower.\n"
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
            warn_not_built("numpy is not importable at build time")
            return
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001 - CompileError, LinkError, missing Python.h, ...
            warn_not_built(f"{type(exc).__name__}: {exc}")


setup(
    ext_modules=[Extension("allocator._fastpath", ["allocator/_fastpath.c"], libraries=["m"], optional=True)],
    cmdclass={"build_ext": OptionalBuildExt},
)

"""The compiled allocator is built at install, lives in the package, and nothing at run
time compiles, caches or loads code from the temp directory."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import sysconfig
import time
import urllib.error
import urllib.request
from importlib.machinery import EXTENSION_SUFFIXES
from pathlib import Path

import pytest

import coopload.core
from coopload.core.native import DISABLE_ENV, kernel_file, kernel_state

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "examples" / "paper.json"

# with a compiler at hand the extension must have been built: only its absence excuses the numpy path
_NO_COMPILER = kernel_state() != "compiled" and not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))
needs_kernel = pytest.mark.skipif(bool(os.environ.get(DISABLE_ENV)) or _NO_COMPILER,
                                  reason=f"{DISABLE_ENV} is set, or no C compiler built the extension at install")


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from coopload.cli.main import main; main()"]


def _env(tmpdir: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("COOPLOAD_TOKEN", DISABLE_ENV)}
    env.update(TMPDIR=str(tmpdir), TEMP=str(tmpdir), TMP=str(tmpdir), MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
    env.update(extra)
    return env


def _run(args, env, cwd, timeout=240) -> subprocess.CompletedProcess:
    res = subprocess.run(args, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{args}: exit {res.returncode}\n{res.stdout}\n{res.stderr}"
    return res


def _listing(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*"))


# one allocation through the compiled kernel, in a fresh interpreter
ALLOCATE = """
import json, sys
import numpy as np
from coopload.core import Allocator, ArmConfig
from coopload.core.native import kernel_state
state = kernel_state()
builds = []  # the numpy path is solve(build(...)); a compiled tick never builds
numpy_build = Allocator.build
Allocator.build = lambda self, *a, **k: builds.append(1) or numpy_build(self, *a, **k)
arms = [ArmConfig("arm1", False, 7, (1000.0,) * 7), ArmConfig("arm2", True, 7, (1000.0,) * 7)]
rng = np.random.default_rng(0)
res = Allocator(arms).allocate(np.array([0, 0, 33.9, 0, 0, 0.0]), np.array([[-0.25, 0, 0], [0.25, 0, 0.0]]),
                               np.array([[0, 0, 25.0, 0, 0, 0], [0.0] * 6]),
                               [rng.normal(size=(6, 7)), rng.normal(size=(6, 7))], [np.zeros(7), np.zeros(7)])
print(json.dumps({"state": state, "status": res.status, "alpha": float(np.atleast_1d(res.alpha)[0]),
                  "numpy_builds": len(builds)}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve_one_request(env, cwd) -> dict:
    port = _free_port()
    proc = subprocess.Popen(_coopload() + ["serve", "--port", str(port)], env=env, cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, f"server exited: {proc.communicate()}"
            try:
                with urllib.request.urlopen(f"{base}/healthz", timeout=1) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            assert time.monotonic() < deadline, "no /healthz within 60 s"
            time.sleep(0.1)
        req = urllib.request.Request(f"{base}/v1/allocate", data=PAPER.read_bytes(), method="POST",
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as r:
            assert r.status == 200
            return json.loads(r.read())
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            proc.wait(timeout=15)


@needs_kernel
@pytest.mark.timeout(600)
def test_allocator_service_and_simulation_leave_tmpdir_empty(tmp_path):
    tmpdir, out, cwd = tmp_path / "tmpdir", tmp_path / "out", tmp_path / "cwd"
    for d in (tmpdir, out, cwd):
        d.mkdir()
    env = _env(tmpdir)
    checked = []

    alloc = json.loads(_run([sys.executable, "-c", ALLOCATE], env, cwd).stdout)
    assert alloc == {"state": "compiled", "status": "optimal", "alpha": 1.0, "numpy_builds": 0}
    checked.append("allocate")

    solvers = _run(_coopload() + ["solvers"], env, cwd).stdout
    assert "hot path   compiled (" in solvers, solvers
    checked.append("solvers")

    response = _serve_one_request(env, cwd)
    assert response["status"] == "optimal" and response["alpha"] == pytest.approx(1.0)
    checked.append("serve")

    sim = _run(_coopload() + ["simulate", "paper", "--duration", "36.5", "--runs", "qp", "--no-frames",
                              "--out", str(out)], env, cwd)
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["runs"]) == {"qp"}, sim.stdout
    checked.append("simulate")

    assert checked == ["allocate", "solvers", "serve", "simulate"]
    assert _listing(tmpdir) == [], f"left in TMPDIR: {_listing(tmpdir)}"


@needs_kernel
def test_the_compiled_module_lives_in_the_installed_package():
    assert kernel_state() == "compiled"
    path = Path(kernel_file()).resolve()
    assert path.parent == Path(coopload.core.__file__).resolve().parent
    assert path.name.startswith("_fastpath.") and any(path.name.endswith(s) for s in EXTENSION_SUFFIXES)
    assert "coopload-kernel" not in str(path)


PLANTED = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen(MARKER, "w");
    if (f) { fputs("planted code ran\n", f); fclose(f); }
}
"""


@needs_kernel
@pytest.mark.timeout(300)
def test_a_library_planted_in_the_old_cache_is_never_loaded(tmp_path):
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler to build the planted library")
    tmpdir, cwd = tmp_path / "tmpdir", tmp_path / "cwd"
    tmpdir.mkdir(), cwd.mkdir()
    marker = tmp_path / "marker"
    src = tmp_path / "planted.c"
    src.write_text(f'#define MARKER "{marker}"\n' + PLANTED)
    lib = tmp_path / "planted.so"
    subprocess.run([cc, "-shared", "-fPIC", "-o", str(lib), str(src)], check=True, capture_output=True)
    # the old loader's cache: world-writable, pre-created by someone else, with the names it looked for
    cache = tmpdir / f"coopload-kernel-{os.getuid()}"
    cache.mkdir()
    cache.chmod(0o777)
    import numpy as np

    flags = ("-I" + sysconfig.get_paths()["include"], "-I" + np.get_include())
    source = (ROOT / "src" / "coopload" / "core" / "_fastpath.c").read_text()
    names = [f"fastpath-{hashlib.sha256((source + repr(flags)).encode()).hexdigest()[:16]}"
             f"{sysconfig.get_config_var('EXT_SUFFIX')}", "_fastpath.so", "fastpath.so", "kernel.so"]
    for name in names:
        shutil.copy(lib, cache / name)
    assert len(list(cache.iterdir())) == len(names)

    env = _env(tmpdir)
    alloc = json.loads(_run([sys.executable, "-c", ALLOCATE], env, cwd).stdout)
    assert alloc["state"] == "compiled" and alloc["status"] == "optimal" and alloc["numpy_builds"] == 0
    _run(_coopload() + ["solvers"], env, cwd)
    _run(_coopload() + ["allocate", str(PAPER)], env, cwd)
    assert not marker.exists(), "a library planted in the temp directory was loaded"
    # the planted library does run when something does load it: the check above can fail
    subprocess.run([sys.executable, "-c", f"import ctypes; ctypes.CDLL({str(cache / names[0])!r})"], check=True)
    assert marker.exists()


def _build_ext(tmp_path: Path, cc: str) -> subprocess.CompletedProcess:
    """`setup.py build_ext` of a copy of the build files, with the given compiler."""
    src = tmp_path / "src"
    (src / "src" / "coopload" / "core").mkdir(parents=True)
    (src / "src" / "coopload" / "sim").mkdir()
    for name in ("setup.py", "pyproject.toml", "README.md", "src/coopload/core/_fastpath.c",
                 "src/coopload/sim/_controller.c"):
        shutil.copy(ROOT / name, src / name)
    env = {**os.environ, "CC": cc}
    # a new session has no terminal: the warning goes to the captured stderr only
    return subprocess.run([sys.executable, "setup.py", "build_ext", "--build-lib", str(tmp_path / "lib"),
                           "--build-temp", str(tmp_path / "tmpbuild")], cwd=src, env=env,
                          capture_output=True, text=True, timeout=300, start_new_session=True)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("cc", ["/bin/false", "/nonexistent/cc"])
def test_a_failed_build_warns_and_lets_the_install_succeed(tmp_path, cc):
    res = _build_ext(tmp_path, cc)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "coopload: the compiled allocator was NOT built" in res.stderr
    assert "the numpy path will run" in res.stderr
    assert not list(tmp_path.rglob("_fastpath*.so"))


@pytest.mark.timeout(300)
def test_the_build_compiles_the_extension_with_a_compiler(tmp_path):
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    res = _build_ext(tmp_path, cc)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "NOT built" not in res.stderr, res.stderr
    built = list((tmp_path / "lib" / "coopload" / "core").glob("_fastpath*"))
    assert [p.name for p in built] == [f"_fastpath{sysconfig.get_config_var('EXT_SUFFIX')}"]


MISSING_EXTRA = """
import sys
sys.modules[{module!r}] = None  # as if the extra were not installed
from coopload.cli.main import main
sys.argv = ["coopload", *{args!r}]
main()
"""


@pytest.mark.parametrize(("module", "args", "extra"), [
    ("uvicorn", ["serve", "--port", "1"], "api"),
    ("mujoco", ["simulate", "paper", "--out", "unused", "--no-frames"], "sim"),
])
def test_a_command_without_its_extra_names_the_extra(tmp_path, module, args, extra):
    res = subprocess.run([sys.executable, "-c", MISSING_EXTRA.format(module=module, args=args)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    assert f"pip install 'coopload[{extra}]'" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "unused").exists()

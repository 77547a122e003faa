"""``coopload serve`` as a child process on a free loopback port: for the closed loop through the
network (``coopload simulate link --local-service``), the benchmarks and the tests."""

from __future__ import annotations

import http.client
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "coopload.cli.main"]


def wait_healthy(port: int, timeout: float = 30.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
            conn.request("GET", "/healthz")
            if conn.getresponse().status == 200:
                conn.close()
                return
        except OSError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"no /healthz on port {port} after {timeout} s")


def worker_pids(supervisor: int) -> set[int]:
    """PIDs of a supervisor's worker processes (spawned: their command line runs spawn_main)."""
    pids = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == supervisor and b"spawn_main" in cmdline:
            pids.add(int(stat.parent.name))
    return pids


@dataclass
class Running:
    """A started ``coopload serve``: its port, its supervisor process and its log (stderr)."""

    port: int
    proc: subprocess.Popen
    _log: object

    def workers(self) -> set[int]:
        return worker_pids(self.proc.pid)

    def log(self) -> str:
        self._log.flush()
        self._log.seek(0)
        return self._log.read().decode(errors="replace")


@contextmanager
def server(workers: int = 1, port: int | None = None, env: dict | None = None, args: tuple = (),
           cwd: str | os.PathLike | None = None, timeout: float = 30.0, exe: list[str] | None = None):
    """``coopload serve`` on a free loopback port; yields a ``Running``, stops it by PID. Its log
    goes to a temporary file (an unread pipe would fill and block the worker that logs). ``exe``:
    the command that runs coopload (default: this interpreter's)."""
    port = port or free_port()
    with tempfile.TemporaryFile() as errors:
        proc = subprocess.Popen((exe or _coopload()) + ["serve", "--port", str(port), "--workers", str(workers),
                                                        *args],
                                cwd=cwd, env={**os.environ, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=errors, start_new_session=True)
        running = Running(port, proc, errors)
        try:
            try:
                wait_healthy(port, timeout=timeout, proc=proc)
            except (RuntimeError, TimeoutError) as exc:
                raise RuntimeError(f"{exc}; server log: {running.log()[-4000:]}") from None
            yield running
        finally:
            try:
                os.killpg(proc.pid, signal.SIGTERM)  # the server's process group: its PID
                proc.wait(timeout=10)
            except ProcessLookupError:  # stopped already (a test that drains it)
                pass
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@contextmanager
def serve(workers: int = 1, port: int | None = None, env: dict | None = None, args: tuple = (),
          cwd: str | os.PathLike | None = None, timeout: float = 30.0):
    """``server(...)``, yielding only the port."""
    with server(workers, port, env, args, cwd, timeout) as running:
        yield running.port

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
from pathlib import Path


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _coopload() -> list[str]:
    exe = Path(sys.executable).with_name("coopload")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "coopload.cli"]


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


@contextmanager
def serve(workers: int = 1, port: int | None = None, env: dict | None = None, args: tuple = (),
          cwd: str | os.PathLike | None = None, timeout: float = 30.0):
    """``coopload serve`` on a free loopback port; yields the port, stops it by PID. Its log
    goes to a temporary file (an unread pipe would fill and block the worker that logs)."""
    port = port or free_port()
    with tempfile.TemporaryFile() as errors:
        proc = subprocess.Popen(_coopload() + ["serve", "--port", str(port), "--workers", str(workers), *args],
                                cwd=cwd, env={**os.environ, **(env or {})},
                                stdout=subprocess.DEVNULL, stderr=errors, start_new_session=True)
        try:
            try:
                wait_healthy(port, timeout=timeout, proc=proc)
            except (RuntimeError, TimeoutError) as exc:
                errors.seek(0)
                raise RuntimeError(f"{exc}; server log: {errors.read()[-4000:].decode(errors='replace')}") from None
            yield port
        finally:
            os.killpg(proc.pid, signal.SIGTERM)  # the server's process group: its PID
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

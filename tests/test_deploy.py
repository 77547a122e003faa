"""Deployment (docs/deploy.md): the systemd unit verifies and is hardened, the example config and
environment files name only real settings with valid values, ``scripts/run.sh`` reinstalls nothing
when nothing changed, and a trusted reverse proxy's ``X-Forwarded-For`` is the logged client."""

from __future__ import annotations

import http.client
import json
import os
import re
import shutil
import stat
import subprocess
import time
from pathlib import Path

import pytest

from coopload import settings as library
from coopload.http import local
from coopload.http import settings as service

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "coopload.service"
NO_SYSTEMD = "systemd-analyze is not installed"
_analyze = shutil.which("systemd-analyze")
needs_systemd = pytest.mark.skipif(_analyze is None, reason=f"{NO_SYSTEMD}: the unit cannot be checked here")


def _unit_here(tmp_path: Path) -> Path:
    """The unit with its ExecStart on this checkout's coopload (verify checks the command exists)."""
    coopload = Path(local._coopload()[0]).with_name("coopload")
    assert coopload.exists(), coopload
    text = UNIT.read_text().replace("/opt/coopload/.venv/bin/coopload", str(coopload))
    out = tmp_path / "coopload.service"
    out.write_text(text)
    return out


def _directives(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")) and "=" in line:
            key, _, value = line.partition("=")
            out.setdefault(key.strip(), []).append(value.strip())
    return out


def test_the_unit_is_hardened_and_drains_on_stop():
    d = _directives(UNIT.read_text())
    for key, value in {"DynamicUser": "yes", "ProtectSystem": "strict", "StateDirectory": "coopload",
                       "NoNewPrivileges": "yes", "ProtectHome": "yes", "PrivateTmp": "yes", "CapabilityBoundingSet": "",
                       "KillMode": "mixed", "SystemCallFilter": "@system-service", "Type": "exec"}.items():
        assert d.get(key) == [value], (key, d.get(key))
    assert d["ExecStart"][0].split()[1:] == ["serve", "--config", "/etc/coopload/coopload.toml"]
    assert d["Environment"] == ["COOPLOAD_TOKEN_FILE=%d/token"] and d["LoadCredential"] == ["token:/etc/coopload/token"]


@needs_systemd
def test_systemd_analyze_verifies_the_unit(tmp_path):
    unit = _unit_here(tmp_path)
    r = subprocess.run([_analyze, "verify", str(unit)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and not r.stderr.strip() and not r.stdout.strip(), r.stderr + r.stdout
    # verify is not blind: a misspelt directive is reported
    bad = tmp_path / "bad.service"
    bad.write_text(unit.read_text().replace("NoNewPrivileges=", "NoNewPrivilege="))
    r = subprocess.run([_analyze, "verify", str(bad)], capture_output=True, text=True, timeout=120)
    assert "NoNewPrivilege" in r.stderr
    # systemd's own exposure score of the sandbox: at most 2.0 of 10 ("OK")
    r = subprocess.run([_analyze, "security", "--offline=true", "--threshold=20", str(unit)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert re.search(r"Overall exposure level for coopload\.service: [01]\.\d|2\.0", r.stdout), r.stdout[-500:]


def test_the_example_config_names_real_settings_with_valid_values(tmp_path, monkeypatch):
    for name in [n for n in os.environ if n.startswith("COOPLOAD_")]:
        monkeypatch.delenv(name)
    monkeypatch.setenv("COOPLOAD_DATA_DIR", str(tmp_path))
    s = service.load({"config": str(DEPLOY / "coopload.toml")})
    assert s.log_format == "json" and s.workers == 2 and s.expensive_isolation == "process"
    assert s.forwarded_allow_ips == ("127.0.0.1", "::1") and s.max_client_connections == 0


def test_the_example_environment_names_real_settings():
    names = re.findall(r"^#?\s*(COOPLOAD_[A-Z_]+)=", (DEPLOY / "coopload.env").read_text(), re.M)
    assert names
    known = set(library.SETTINGS) | {service.env_name(f) for f in service.fields()}
    assert set(names) <= known, set(names) - known


# -- scripts/run.sh ----------------------------------------------------------------------------

_LOGGER = """#!/usr/bin/env bash
echo "{name} $*" >> "$CALLS"
{extra}
"""


def _fake(path: Path, name: str, extra: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(_LOGGER.format(name=name, extra=extra))
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


def _checkout(tmp_path: Path) -> tuple[Path, dict]:
    """The scripts in a tree of their own, with a fake .venv (python, coopload) and fake system tools on
    PATH (apt-get, ldconfig without EGL, id saying root, no chromium), each logging its calls."""
    tree = tmp_path / "tree"
    (tree / "scripts").mkdir(parents=True)
    for script in ("setup.sh", "run.sh"):
        shutil.copy(ROOT / "scripts" / script, tree / "scripts" / script)
    for f in ("pyproject.toml", "setup.py", "src/coopload/core/_fastpath.c", "src/coopload/sim/_controller.c"):
        (tree / f).parent.mkdir(parents=True, exist_ok=True)
        (tree / f).write_text("")
    for so in ("src/coopload/core/_fastpath.so", "src/coopload/sim/_controller.so"):
        (tree / so).write_text("")
    _fake(tree / ".venv/bin/python", "python", 'case "$*" in *-c*) echo compiled;; esac')
    _fake(tree / ".venv/bin/coopload", "coopload")
    tools = tmp_path / "bin"
    _fake(tools / "apt-get", "apt-get")
    _fake(tools / "ldconfig", "ldconfig", "echo 'libc.so.6 (libc6,x86-64) => /lib/libc.so.6'")
    _fake(tools / "id", "id", "echo 0")
    for tool in ("bash", "dirname", "grep", "touch", "cat", "env"):  # the few real tools the scripts use
        os.symlink(shutil.which(tool), tools / tool)
    env = {"PATH": str(tools), "CALLS": str(tmp_path / "calls.log"), "HOME": str(tmp_path)}
    return tree, env


def _run(tree: Path, env: dict, calls: Path) -> list[str]:
    calls.write_text("")
    r = subprocess.run([str(Path(env["PATH"]) / "bash"), str(tree / "scripts/run.sh"), "--workers", "1"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return [line for line in calls.read_text().splitlines() if not line.startswith(("ldconfig", "id"))]


def test_run_sh_installs_once_and_a_second_start_runs_no_pip_nor_apt_get(tmp_path):
    tree, env = _checkout(tmp_path)
    calls = tmp_path / "calls.log"
    first = _run(tree, env, calls)
    assert any(c.startswith("python -m pip install") for c in first), first
    assert any(c.startswith("apt-get install") and "libegl1" in c for c in first), first  # one attempt
    assert first[-1] == "coopload serve --host 127.0.0.1 --port 8000 --workers 1"
    # the libraries are still missing (the fake apt-get installs nothing): the next start tries no more
    assert _run(tree, env, calls) == ["coopload serve --host 127.0.0.1 --port 8000 --workers 1"]
    # the package metadata changed: one reinstall, then none again
    time.sleep(0.05)
    os.utime(tree / "pyproject.toml")  # now: newer than the install's stamp
    again = _run(tree, env, calls)
    assert any(c.startswith("python -m pip install") for c in again) and not any("apt-get" in c for c in again)
    assert _run(tree, env, calls) == ["coopload serve --host 127.0.0.1 --port 8000 --workers 1"]


# -- behind a reverse proxy --------------------------------------------------------------------

def _request_lines(log: str) -> list[dict]:
    out = []
    for line in log.splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if record.get("event") == "request" and record.get("request_id") == REQUEST_ID:
            out.append(record)
    return out


REQUEST_ID = "deploy-test-1"  # this test's request among the start's health checks


def _healthz(port: int, forwarded: str) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    conn.request("GET", "/healthz", headers={"X-Forwarded-For": forwarded, "X-Forwarded-Proto": "https",
                                             "X-Request-ID": REQUEST_ID})
    assert conn.getresponse().status == 200
    conn.close()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("trusted", [True, False])
def test_the_logged_client_is_the_proxys_forwarded_one_only_from_a_trusted_proxy(tmp_path, trusted):
    env = {"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TOKEN": ""}
    args = ("--log-format", "json", "--access-log") + (("--forwarded-allow-ip", "127.0.0.1") if trusted else ())
    with local.server(1, env=env, args=args, timeout=90) as running:
        _healthz(running.port, "203.0.113.7")
        deadline = time.monotonic() + 30
        while not _request_lines(running.log()):
            assert time.monotonic() < deadline, running.log()[-2000:]
            time.sleep(0.1)
        (line,) = _request_lines(running.log())
    assert line["client"] == ("203.0.113.7" if trusted else "127.0.0.1")


# -- metrics on a port of their own ------------------------------------------------------------

@pytest.mark.timeout(180)
def test_metrics_on_their_own_port_are_the_whole_scrape_and_the_service_port_answers_404(tmp_path):
    from prometheus_client.parser import text_string_to_metric_families

    port = local.free_port()
    env = {"COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TOKEN": ""}
    with local.server(2, env=env, args=("--metrics-port", str(port)), timeout=90) as running:
        _healthz(running.port, "198.51.100.1")
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("GET", "/metrics")
        resp = conn.getresponse()
        text = resp.read().decode()
        assert resp.status == 200 and resp.getheader("content-type").startswith("text/plain")
        conn.request("GET", "/v1/allocate")
        other = conn.getresponse()
        other.read()
        conn.close()
        main = http.client.HTTPConnection("127.0.0.1", running.port, timeout=30)
        main.request("GET", "/metrics")
        refused = main.getresponse()
        refused_body = json.loads(refused.read())
        main.close()
    samples = {s.name: s for f in text_string_to_metric_families(text) for s in f.samples}
    assert samples["coopload_registry_up"].value == 1.0 and samples["coopload_registry_robots"].value == 0.0
    healthz = [s for f in text_string_to_metric_families(text) for s in f.samples
               if s.name == "coopload_http_request_duration_seconds_count" and s.labels["route"] == "/healthz"]
    assert healthz and sum(s.value for s in healthz) >= 1  # the workers' samples, scraped by the supervisor
    assert other.status == 404
    assert refused.status == 404 and f"port {port}" in refused_body["detail"][0]["message"]


def test_a_metrics_port_in_use_stops_the_start_with_one_line_naming_it(tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = subprocess.run(local._coopload() + ["serve", "--port", str(local.free_port()), "--metrics-port", str(port)],
                           env={**os.environ, "COOPLOAD_DATA_DIR": str(tmp_path), "COOPLOAD_TOKEN": ""},
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: COOPLOAD_METRICS_PORT (--metrics-port): cannot listen")

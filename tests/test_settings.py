"""The service's one Settings (issue 20; issue 23 item 7): every `coopload serve` flag has an environment
variable and a config-file key and shows in --help; defaults < config file < environment < flags; a bad
value stops the start with one line naming the setting; tokens from a file, several during a rotation;
the database password never on the command line; a read-only data dir refused at start."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from coopload import settings
from coopload.http import local, security
from coopload.http import settings as service
from coopload.http.app import create_app

EXE = Path(sys.executable).with_name("coopload")
#: the flags of `coopload serve` before the Settings (issue 23): all kept, same names
EARLIER_FLAGS = ("--host", "--port", "--workers", "--worker-timeout", "--header-timeout", "--body-timeout",
                 "--keep-alive-timeout", "--access-log", "--log-level", "--data-dir", "--database-url",
                 "--session-transport", "--max-connections", "--max-client-connections", "--max-body-in-flight",
                 "--expensive-threads", "--expensive-queue", "--allowed-origin", "--allowed-host",
                 "--max-sessions-per-client")


@pytest.fixture(autouse=True)
def clean_env(monkeypatch, tmp_path):
    """No COOPLOAD_* or state-dir variable of the caller's; a writable data dir by default; the environment
    as it was afterwards (`coopload serve` writes its workers' variables into it)."""
    before = dict(os.environ)
    for name in list(os.environ):
        if name.startswith("COOPLOAD_") or name in ("STATE_DIRECTORY", "XDG_STATE_HOME"):
            monkeypatch.delenv(name)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "share"))  # no earlier registry of this machine's
    security._tokens.cache_clear()
    yield
    security._tokens.cache_clear()
    monkeypatch.undo()
    os.environ.clear()
    os.environ.update(before)


def _serve(*args: str, env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    """``coopload serve`` run to its end (an error at start) in this test's environment."""
    return subprocess.run([str(EXE), "serve", *args], capture_output=True, text=True, timeout=90, cwd=cwd,
                          env={**os.environ, **(env or {})})


def _one_error_line(done: subprocess.CompletedProcess, start: str) -> str:
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert lines[0].startswith(f"error: {start}"), lines[0]
    return lines[0]


# -- precedence ---------------------------------------------------------------------------------------

def test_defaults_then_config_file_then_environment_then_flags(tmp_path, monkeypatch):
    config = tmp_path / "coopload.toml"
    config.write_text('port = 8001\nworkers = 3\nheader_timeout = 7.5\nallowed_hosts = ["a.lan", "b.lan"]\n'
                      f'data_dir = "{tmp_path / "from-file"}"\naccess_log = true\n')
    monkeypatch.setenv("COOPLOAD_CONFIG", str(config))
    monkeypatch.setenv("COOPLOAD_PORT", "8002")
    monkeypatch.setenv("COOPLOAD_WORKERS", "4")
    monkeypatch.setenv("COOPLOAD_ACCESS_LOG", "0")
    s = service.load({"port": "8003"})
    assert s.port == 8003  # the flag over the environment and the file
    assert s.workers == 4 and s.access_log is False  # the environment over the file
    assert s.header_timeout == 7.5 and s.allowed_hosts == ("a.lan", "b.lan")  # the file over the defaults
    assert s.data_dir == str(tmp_path / "from-file") and (tmp_path / "from-file").is_dir()
    assert s.body_timeout == 30.0 and s.host == "127.0.0.1" and s.max_sessions == 16  # the defaults
    other = tmp_path / "other.toml"
    other.write_text("body_timeout = 12\n")
    s = service.load({"config": str(other)})  # --config over COOPLOAD_CONFIG
    assert s.body_timeout == 12.0 and s.header_timeout == service.Settings.model_fields["header_timeout"].default


def test_the_flags_reach_the_uvicorn_config_and_the_workers_environment(tmp_path, monkeypatch):
    import coopload.cli.serve
    from coopload.cli.main import app

    seen = {}
    monkeypatch.setattr(coopload.cli.serve, "run_server", lambda config: seen.update(config=config))
    monkeypatch.setenv("COOPLOAD_HEADER_TIMEOUT", "3")
    args = ["serve", "--port", "8765", "--workers", "2", "--graceful-timeout", "9", "--access-log",
            "--allowed-origin", "http://a:1", "--allowed-origin", "https://b", "--max-sessions", "5",
            "--session-idle-s", "2.5", "--data-dir", str(tmp_path / "d")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    config = seen["config"]
    assert (config.port, config.workers, config.timeout_graceful_shutdown, config.access_log) == (8765, 2, 9.0, True)
    assert config.coopload_header_timeout == 3.0  # from the environment
    coopload.cli.serve.hand_to_workers(config)  # as run_server does before the workers start
    assert os.environ["COOPLOAD_ALLOWED_ORIGINS"] == "http://a:1,https://b"
    assert os.environ["COOPLOAD_MAX_SESSIONS"] == "5" and os.environ["COOPLOAD_SESSION_IDLE_S"] == "2.5"
    assert os.environ["COOPLOAD_DATA_DIR"] == str(tmp_path / "d")
    # what the workers read back is what serve resolved
    assert settings.get(settings.MAX_SESSIONS) == 5 and settings.get(settings.SESSION_IDLE_S) == 2.5
    assert security.edge_settings().allowed_origins == {"http://a:1", "https://b"}


def test_a_data_dir_given_above_the_database_url_wins_it(tmp_path, monkeypatch):
    monkeypatch.setenv("COOPLOAD_DATABASE_URL", f"sqlite:///{tmp_path / 'env.db'}")
    assert service.load().database_url == f"sqlite:///{tmp_path / 'env.db'}"
    s = service.load({"data_dir": str(tmp_path / "flag")})  # as before: --data-dir over the variable
    assert s.database_url is None and s.data_dir == str(tmp_path / "flag")
    assert service.worker_environment(s)["COOPLOAD_DATABASE_URL"] is None


# -- every flag: a variable, a config key, --help --------------------------------------------------------

def test_every_serve_flag_has_a_variable_a_config_key_and_a_line_in_help(tmp_path, monkeypatch):
    from coopload.cli.serve import command

    out = _serve("--help")
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())  # click wraps the lines
    flags = {opt for p in command().params for opt in p.opts}
    assert set(EARLIER_FLAGS) <= flags
    for name in service.fields():
        i = service.info(name)
        assert i["env"] == "COOPLOAD_" + name.upper() and i["env"] in text, name
        if i["flag"] is None:  # a secret: the environment (or its own file) only
            assert name in ("token", "database_password", "resume_secret")
            continue
        assert i["flag"] in flags and i["flag"] in text and f"config: {name};" in text, name
        default = i["default"]
        if default is None or default == ():
            continue
        value = str(default).lower() if isinstance(default, bool) else default
        (tmp_path / "c.toml").write_text(f"{name} = {list(value) if isinstance(value, tuple) else repr(value)}\n"
                                         .replace("'", '"'))
        assert getattr(service.load({"config": str(tmp_path / "c.toml")}), name) == default, name
        monkeypatch.setenv(i["env"], str(value))
        assert getattr(service.load(), name) == default, name
        monkeypatch.delenv(i["env"])
    for param in command().params:  # and every flag is a setting
        assert param.name == "config" or param.name in service.fields(), param.name
    for name in settings.SETTINGS:  # every variable coopload reads is listed
        assert name in text, name


def test_settings_shared_with_the_library_parse_as_the_library_does(monkeypatch):
    for name in service.fields():
        env = service.env_name(name)
        # worker_timeout and expensive_isolation: `coopload serve` has its own default (the library's: an app in process)
        if env not in settings.SETTINGS or name in ("worker_timeout", "expensive_isolation", "allowed_origins",
                                                    "allowed_hosts"):
            continue
        assert service.Settings.model_fields[name].default == settings.SETTINGS[env].default, name
    monkeypatch.setenv("COOPLOAD_MAX_SESSIONS", "0")
    with pytest.raises(settings.SettingError, match="^COOPLOAD_MAX_SESSIONS="):
        settings.get(settings.MAX_SESSIONS)
    with pytest.raises(service.SettingsError, match="^COOPLOAD_MAX_SESSIONS: '0': must be >= 1"):
        service.load()


# -- bad values: one line naming the setting ----------------------------------------------------------

@pytest.mark.parametrize("flags,env,file,line", [
    ({"port": "70000"}, {}, "", "COOPLOAD_PORT (--port): '70000': must be >= 1 and <= 65535"),
    ({}, {"COOPLOAD_WORKERS": "many"}, "", "COOPLOAD_WORKERS: 'many': not an integer"),
    ({}, {}, "header_timeout = -1\n", "header_timeout in {file}: '-1': must be >= 0.1"),
    ({}, {}, "log_level = 3\n", "log_level in {file}: '3': must be one of critical"),
    ({}, {}, 'allowed_hosts = "x:80"\n', "allowed_hosts in {file}: 'x:80' is not a host name"),
    ({}, {}, "allowed_hosts = [1]\n", "allowed_hosts in {file}: '[1]': give a list of strings"),
    ({}, {}, "prot = 1\n", "prot in {file}: not a setting (did you mean port?)"),
    ({}, {}, "token = \"abc\"\n", "token in {file}: a secret is not read from the config file"),
    ({}, {}, "port = \n", "COOPLOAD_CONFIG: '{file}' is not TOML"),
    ({"session_transport": "tcp"}, {}, "", "COOPLOAD_SESSION_TRANSPORT (--session-transport): 'tcp': must be one of"),
    ({}, {"COOPLOAD_LOG_FORMAT": "xml"}, "", "COOPLOAD_LOG_FORMAT: 'xml': must be one of text, json"),
])
def test_a_bad_value_is_one_line_naming_the_setting_where_it_was_given(flags, env, file, line, tmp_path,
                                                                        monkeypatch):
    path = tmp_path / "c.toml"
    if file:
        path.write_text(file)
        monkeypatch.setenv("COOPLOAD_CONFIG", str(path))
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(service.SettingsError) as err:
        service.load(flags)
    assert str(err.value).startswith(line.format(file=path)) and "\n" not in str(err.value), str(err.value)


def test_the_log_format_from_flag_variable_and_file_and_the_request_log_follows_it(tmp_path, monkeypatch):
    assert service.load({}).log_format == "text" and not service.load({}).request_log()
    path = tmp_path / "c.toml"
    path.write_text('log_format = "json"\n')
    assert service.load({"config": str(path)}).request_log()  # JSON logs: every request logged
    monkeypatch.setenv("COOPLOAD_LOG_FORMAT", "json")
    s = service.load({"access_log": False})
    assert s.log_format == "json" and not s.request_log()  # --no-access-log says otherwise
    assert service.load({"log_format": "text"}).log_format == "text"  # the flag over the variable
    assert service.info("access_log")["kind"] == "bool" and service.info("log_format")["flag"] == "--log-format"


@pytest.mark.timeout(200)
def test_a_real_serve_stops_at_a_bad_value_with_one_line(tmp_path):
    env = {"XDG_STATE_HOME": str(tmp_path / "state")}
    _one_error_line(_serve("--port", "x", env=env), "COOPLOAD_PORT (--port): 'x': not an integer")
    (tmp_path / "c.toml").write_text("keep_alive_timeout = \"soon\"\n")
    _one_error_line(_serve("--config", str(tmp_path / "c.toml"), env=env),
                    f"keep_alive_timeout in {tmp_path / 'c.toml'}: 'soon': not a number")
    _one_error_line(_serve(env={**env, "COOPLOAD_MAX_ROBOTS": "0"}), "COOPLOAD_MAX_ROBOTS=")


# -- tokens ---------------------------------------------------------------------------------------------

def _status(client, token: str | None) -> int:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return client.get("/v1/solvers", headers=headers).status_code


def test_a_token_file_with_two_tokens_accepts_both_and_refuses_a_third(tmp_path, monkeypatch):
    tokens = tmp_path / "tokens"
    tokens.write_text("# rotation: the new token first, the old one until every client has the new\n"
                      "new-token-0123\n\n  old-token-4567  \n")
    s = service.load({"token_file": str(tokens)})
    assert s.tokens() == ("new-token-0123", "old-token-4567")
    monkeypatch.setenv("COOPLOAD_TOKEN_FILE", service.worker_environment(s)["COOPLOAD_TOKEN_FILE"])
    with TestClient(create_app()) as c:  # as a worker reads them
        assert _status(c, "new-token-0123") == 200 and _status(c, "old-token-4567") == 200
        assert _status(c, "third-token") == 401 and _status(c, None) == 401
        assert _status(c, "new-token-0123,old-token-4567") == 401
    digest = security.token_digest(s.tokens())  # the session transport's handshake check
    assert security.token_offered(None, ["bearer.old-token-4567"], digest)
    assert not security.token_offered(b"Bearer third-token", [], digest)
    assert not security.token_matches(None, digest)


def test_comma_separated_tokens_in_the_environment_rotate_too(monkeypatch):
    monkeypatch.setenv("COOPLOAD_TOKEN", "aaa, bbb")
    assert service.load().tokens() == ("aaa", "bbb")
    with TestClient(create_app()) as c:
        assert _status(c, "aaa") == 200 and _status(c, "bbb") == 200 and _status(c, "ccc") == 401
    monkeypatch.setenv("COOPLOAD_TOKEN", "only")  # one token, as before
    security._tokens.cache_clear()
    with TestClient(create_app()) as c:
        assert _status(c, "only") == 200 and _status(c, "aaa") == 401


def test_bad_token_sources_are_refused_without_showing_a_token(tmp_path, monkeypatch):
    tokens = tmp_path / "tokens"
    tokens.write_text("# nothing but comments\n\n")
    with pytest.raises(service.SettingsError, match=r"^COOPLOAD_TOKEN_FILE \(--token-file\): .* holds no token"):
        service.load({"token_file": str(tokens)})  # an empty file must not turn authentication off
    tokens.write_text("good\nsecret with-space\n")
    with pytest.raises(service.SettingsError, match="token 2 \\(line 2\\) has a space") as err:
        service.load({"token_file": str(tokens)})
    assert "secret" not in str(err.value)
    with pytest.raises(service.SettingsError, match="cannot read .*No such file"):
        service.load({"token_file": str(tmp_path / "missing")})
    monkeypatch.setenv("COOPLOAD_TOKEN", "x")
    tokens.write_text("y\n")
    with pytest.raises(service.SettingsError, match="COOPLOAD_TOKEN is set too"):
        service.load({"token_file": str(tokens)})


def _until(base: str, token: str, status: int, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            got = httpx.get(base + "/v1/solvers", headers={"Authorization": f"Bearer {token}"}, timeout=30).status_code
        except httpx.TransportError:  # a worker being replaced
            got = None
        if got == status:
            return
        assert time.monotonic() < deadline, (token, got, status)
        time.sleep(0.2)


@pytest.mark.timeout(400)
def test_a_real_serve_rotates_its_tokens_from_a_file_on_sighup(tmp_path):
    """The rotation as an operator runs it: add the new token, SIGHUP (the workers restart and read
    the file), move the clients, remove the old token, SIGHUP."""
    tokens = tmp_path / "tokens"
    tokens.write_text("old-token\n")
    env = {"COOPLOAD_DATA_DIR": str(tmp_path / "data"), "COOPLOAD_TOKEN": ""}
    with local.server(1, env=env, args=("--token-file", str(tokens)), timeout=150) as running:
        base = f"http://127.0.0.1:{running.port}"
        _until(base, "old-token", 200, timeout=5)
        _until(base, "new-token", 401, timeout=5)
        tokens.write_text("old-token\nnew-token\n")
        os.kill(running.proc.pid, signal.SIGHUP)
        _until(base, "new-token", 200)
        _until(base, "old-token", 200, timeout=5)  # both during the rotation
        _until(base, "third-token", 401, timeout=5)
        tokens.write_text("new-token\n")
        os.kill(running.proc.pid, signal.SIGHUP)
        _until(base, "old-token", 401)
        _until(base, "new-token", 200, timeout=5)


# -- the database password ----------------------------------------------------------------------------

def test_the_database_password_comes_from_a_file_or_the_environment_never_a_flag(tmp_path, monkeypatch):
    with pytest.raises(service.SettingsError, match=r"^COOPLOAD_DATABASE_URL \(--database-url\): a password in "
                       "the URL shows in `ps`") as err:
        service.load({"database_url": "postgresql+psycopg://app:hunter2@db/coopload"})
    assert "hunter2" not in str(err.value)
    (tmp_path / "pw").write_text("s3cret\n")
    s = service.load({"database_url": "postgresql+psycopg://app@db/coopload", "database_password_file": str(tmp_path / "pw")})
    assert s.database_url == "postgresql+psycopg://app:s3cret@db/coopload"
    assert service.worker_environment(s)["COOPLOAD_DATABASE_URL"] == s.database_url  # for the workers only
    monkeypatch.setenv("COOPLOAD_DATABASE_PASSWORD", "p@ss")
    s = service.load({"database_url": "postgresql+psycopg://app@db/coopload"})
    assert s.database_url == "postgresql+psycopg://app:p%40ss@db/coopload"
    with pytest.raises(service.SettingsError, match="is set too"):
        service.load({"database_url": "postgresql+psycopg://app@db/c", "database_password_file": str(tmp_path / "pw")})
    with pytest.raises(service.SettingsError, match="no --database-url"):
        service.load()
    monkeypatch.delenv("COOPLOAD_DATABASE_PASSWORD")
    monkeypatch.setenv("COOPLOAD_DATABASE_URL", "postgresql+psycopg://app:inline@db/c")  # not in ps: as before
    assert service.load().database_url == "postgresql+psycopg://app:inline@db/c"


# -- the data dir -------------------------------------------------------------------------------------

def test_the_data_dir_defaults_to_the_state_dir(tmp_path, monkeypatch):
    assert service.load().data_dir == str(tmp_path / "state" / "coopload")
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "systemd"))  # systemd's StateDirectory=
    assert service.load().data_dir == str(tmp_path / "systemd")


def test_an_earlier_versions_registry_is_used_where_it_is_and_said(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "share"))
    (tmp_path / "share" / "coopload").mkdir(parents=True)
    (tmp_path / "share" / "coopload" / "robots.db").touch()
    notes: list = []
    assert service.load(notes=notes).data_dir == str(tmp_path / "share" / "coopload")
    assert len(notes) == 1 and "earlier versions" in notes[0]


def _read_only(path: Path, *command: str) -> list[str]:
    """``command`` run with ``path`` read-only: a read-only bind mount in a user namespace as root
    (permissions do not stop root), else the directory's mode."""
    if os.geteuid() != 0:
        path.chmod(0o555)
        return list(command)
    if not shutil.which("unshare") or subprocess.run(["unshare", "-rm", "true"], capture_output=True).returncode:
        pytest.skip("running as root without user namespaces: no read-only directory to test with")
    return ["unshare", "-rm", "sh", "-c", 'mount --bind -o ro "$0" "$0" && exec "$@"', str(path), *command]


@pytest.mark.timeout(120)
def test_a_read_only_data_dir_stops_the_start_with_one_line_naming_it(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    done = subprocess.run(_read_only(data, str(EXE), "serve", "--data-dir", str(data)), capture_output=True,
                          text=True, timeout=90)
    line = _one_error_line(done, f"COOPLOAD_DATA_DIR (--data-dir): the robot registry cannot write to '{data}'")
    assert "Read-only file system" in line or "Permission denied" in line
    state = tmp_path / "state"
    state.mkdir()
    done = subprocess.run(_read_only(state, str(EXE), "serve"), capture_output=True, text=True, timeout=90,
                          env={**os.environ, "XDG_STATE_HOME": str(state)})  # the default, under a read-only dir
    _one_error_line(done, f"COOPLOAD_DATA_DIR (default): the robot registry cannot write to '{state / 'coopload'}'")


def test_an_unknown_coopload_variable_is_named(monkeypatch):
    monkeypatch.setenv("COOPLOAD_PROT", "1")
    assert service.unknown_variables() == ["COOPLOAD_PROT"]

"""The service's settings: one pydantic-settings ``Settings`` for every ``coopload serve`` flag, with its
environment variable (``COOPLOAD_<FIELD>``) and its config-file key (``<field>``).

Sources, lowest first: the defaults < a TOML config file (``--config FILE`` or ``COOPLOAD_CONFIG``) <
the environment < the flags. ``load(flags)`` resolves them and checks what only a start can check (the
token file, the database password, a writable data dir); a bad value raises ``SettingsError``, one line
naming the setting as it was given (``COOPLOAD_PORT (--port)``, ``COOPLOAD_PORT``, ``port in FILE``).

Secrets never come from a flag (a command line shows in ``ps``) nor from the config file: the bearer
tokens from ``COOPLOAD_TOKEN`` (comma-separated) or a file of them (``--token-file``), the database
password from ``COOPLOAD_DATABASE_PASSWORD`` or a file (``--database-password-file``).

Settings the library also reads (declared in ``coopload/settings.py``: the workers read them from the
environment ``coopload serve`` hands them) take their parser, default and help from there.
"""

from __future__ import annotations

import contextvars
import difflib
import ipaddress
import os
import secrets
import tempfile
import tomllib
from pathlib import Path
from typing import Annotated, Any

from pydantic import BeforeValidator, Field, SecretStr, ValidationError
from pydantic_settings import BaseSettings, InitSettingsSource, NoDecode, SettingsConfigDict

from coopload import settings
from coopload.http.admission import MAX_BODY_IN_FLIGHT, MAX_CLIENT_CONNECTIONS, MAX_CONNECTIONS
from coopload.http.security import (BODY_TIMEOUT, HEADER_TIMEOUT, KEEP_ALIVE_TIMEOUT, MAX_HEAD, allowed_host,
                                    allowed_origin, read_token_file, read_tokens)

PREFIX = "COOPLOAD_"
CONFIG_ENV = PREFIX + "CONFIG"  # the config file's path (flag --config)
MAX_CONFIG = 1 << 20  # bytes of a config file
LOG_LEVELS = ("critical", "error", "warning", "info", "debug", "trace")
LOG_FORMATS = ("text", "json")  # coopload/http/logs.py
#: ``--session-transport``: the uvicorn WebSocket protocol each choice runs
SESSION_TRANSPORTS = {"callback": "coopload.http.server:SessionWebSocketProtocol", "asgi": "coopload.http.server:DrainingWebSocketProtocol"}
_SOURCES = ("default", "file", "env", "flag")  # lowest first


class SettingsError(ValueError):
    """A setting with a bad value: ``str()`` is one line naming it and the problem."""


def _shown(value: Any) -> str:
    text = value if isinstance(value, str) else str(value)
    return repr(text if len(text) <= 60 else text[:60] + "...")


def _parsed(parse):
    """A before-validator running one of coopload.settings' parsers on the value as text."""
    def before(value):
        if value is None or isinstance(value, SecretStr):
            return value
        raw = str(value).lower() if isinstance(value, bool) else str(value)
        try:
            return parse(raw.strip())
        except ValueError as exc:
            raise ValueError(f"{_shown(value)}: {exc}") from None
    return BeforeValidator(before)


def _choice(*names: str):
    def parse(raw: str) -> str:
        if raw.lower() not in names:
            raise ValueError(f"must be one of {', '.join(names)}")
        return raw.lower()
    return parse


def _listed(check):
    """A comma-separated text (environment), a list (config file, repeated flags) or nothing."""
    def before(value):
        items = value.split(",") if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)) or not all(isinstance(i, str) for i in items):
            raise ValueError(f"{_shown(value)}: give a list of strings (environment: comma-separated)")
        items = tuple(i.strip() for i in items if i.strip())
        for item in items:
            check(item)
        return items
    return BeforeValidator(before)


def _network(item: str) -> str:
    """A proxy's address or network as uvicorn's ``forwarded_allow_ips`` takes it, or '*'."""
    if item.strip() == "*":
        return "*"
    try:
        ipaddress.ip_network(item.strip(), strict=False)
    except ValueError:
        raise ValueError(f"{item!r} is not an IP address or network: give e.g. 10.0.0.5, 10.0.0.0/24 or "
                         "'*'") from None
    return item.strip()


def _nonempty(raw: str) -> str:
    if not raw:
        raise ValueError("empty")
    return raw


def _opt(default, help: str, *, metavar: str = "TEXT", flag: str | None = "", config: bool = True):
    """A field: ``flag`` '' is ``--<field-name>``; None: no flag (a secret). ``config``: a config-file key."""
    return Field(default, description=help, json_schema_extra={"flag": flag, "metavar": metavar, "config": config})


def _shared(name: str, *, default=..., help: str | None = None, **kwargs):
    """A field for the library's setting ``name`` (coopload/settings.py): its default and help."""
    s = settings.SETTINGS[name]
    return _opt(s.default if default is ... else default, help or s.help[0].upper() + s.help[1:] + ".", **kwargs)


def _p(name: str):
    return _parsed(settings.SETTINGS[name].parse)


Seconds = Annotated[float, _parsed(settings.number(0.1))]
Count = Annotated[int, _parsed(settings.integer(0))]
Text = Annotated[str | None, _parsed(_nonempty)]

_FILE: contextvars.ContextVar[dict] = contextvars.ContextVar("coopload_config_file", default={})


class Settings(BaseSettings):
    """Everything ``coopload serve`` takes. Field order is the order of ``coopload serve --help``."""

    model_config = SettingsConfigDict(env_prefix=PREFIX, env_ignore_empty=True, extra="forbid", frozen=True)

    host: Annotated[str, _parsed(_nonempty)] = _opt("127.0.0.1", "Address to bind (loopback by default).",
                                                   metavar="ADDRESS")
    port: Annotated[int, _parsed(settings.integer(1, 65535))] = _opt(8000, "TCP port.", metavar="PORT")
    workers: Annotated[int, _parsed(settings.integer(1, 64))] = _opt(1, "Worker processes.", metavar="N")
    worker_timeout: Seconds = _shared(
        settings.WORKER_TIMEOUT, default=10.0, metavar="SECONDS", help="Kill and replace a worker whose request "
        "has been working (not waiting on its client) for this many seconds, or that stops answering the "
        "supervisor's ping.")
    graceful_timeout: Seconds = _opt(5.0, "Seconds open requests and sessions are given to finish on a stop or "
                                     "restart.", metavar="SECONDS")
    header_timeout: Seconds = _opt(HEADER_TIMEOUT, "Seconds a connection has to send a complete request head "
                                   f"(at most {MAX_HEAD // 1024} KiB): 408 and closed after.", metavar="SECONDS")
    body_timeout: Seconds = _opt(BODY_TIMEOUT, "Seconds a request body has to arrive after its head: closed after.",
                                 metavar="SECONDS")
    keep_alive_timeout: Seconds = _opt(KEEP_ALIVE_TIMEOUT, "Close a keep-alive connection idle for this many "
                                       "seconds.", metavar="SECONDS")
    access_log: Annotated[bool | None, _parsed(settings.flag)] = _opt(
        None, "Log every request: request id, route, status, latency (default: on with --log-format json, off "
        "with text).")
    log_level: Annotated[str, _parsed(_choice(*LOG_LEVELS))] = _opt("warning", "Log level of uvicorn and "
                                                                   "coopload.", metavar="|".join(LOG_LEVELS))
    log_format: Annotated[str, _parsed(_choice(*LOG_FORMATS))] = _opt(
        "text", "Log lines on stderr: 'text' (for a terminal) or 'json' (one object per line: timestamp, level, "
        "event, and request_id, route, status, latency_ms for requests).", metavar="|".join(LOG_FORMATS))
    data_dir: Text = _shared(settings.DATA_DIR, metavar="DIR")
    database_url: Text = _shared(settings.DATABASE_URL, metavar="URL", help="SQLAlchemy URL of the robot registry "
                                 "(overrides the data dir; e.g. a PostgreSQL server shared by replicas). Its "
                                 "password: --database-password-file or COOPLOAD_DATABASE_PASSWORD, not the flag.")
    database_password_file: Text = _opt(None, "File holding the password of --database-url (its first line).",
                                        metavar="FILE")
    database_password: SecretStr | None = _opt(None, "Password of --database-url.", flag=None, config=False)
    token_file: Text = _shared(settings.TOKEN_FILE, metavar="FILE")
    token: SecretStr | None = _shared(settings.TOKEN, flag=None, config=False)
    session_transport: Annotated[str, _parsed(_choice(*SESSION_TRANSPORTS))] = _opt(
        "callback", "How WebSocket /v1/sessions is served: 'callback' steps each session in the socket's read "
        "callback (the fast path); 'asgi' through uvicorn's own WebSocket protocol and the ASGI route (for "
        "comparison).", metavar="|".join(SESSION_TRANSPORTS))
    max_connections: Count = _opt(MAX_CONNECTIONS, "HTTP connections one worker keeps open; more are answered 503 "
                                  "and closed (0: no cap).", metavar="N")
    max_client_connections: Count = _opt(MAX_CLIENT_CONNECTIONS, "Of them, from one client address; more are "
                                         "answered 429 and closed (0: no cap).", metavar="N")
    max_body_in_flight: Count = _opt(MAX_BODY_IN_FLIGHT, "Bytes of request bodies over 64 KiB one worker receives "
                                     "or serves at once; a body that would go over is answered 503 unread (0: no "
                                     "cap).", metavar="BYTES")
    expensive_threads: Annotated[int, _p(settings.EXPENSIVE_THREADS)] = _shared(
        settings.EXPENSIVE_THREADS, metavar="N", help="Threads per worker for expensive requests (capacity, robot "
        "registration, allocations with a time limit over 20 ms).")
    expensive_queue: Annotated[int, _p(settings.EXPENSIVE_QUEUE)] = _shared(
        settings.EXPENSIVE_QUEUE, metavar="N", help="Expensive requests that may wait per worker; more are "
        "answered 503 with Retry-After.")
    expensive_isolation: Annotated[str, _p(settings.EXPENSIVE_ISOLATION)] = _shared(
        settings.EXPENSIVE_ISOLATION, default="process", metavar="process|thread", help="Where expensive requests "
        "run: 'process', in processes of their own (one per expensive thread, spawned by each worker at its first expensive request, "
        "at lower CPU priority), so they never hold the GIL of the event loop that steps the worker's sessions; "
        "'thread', on the worker's threads (robot registrations always do).")
    expensive_nice: Annotated[int, _p(settings.EXPENSIVE_NICE)] = _shared(settings.EXPENSIVE_NICE, metavar="N")
    allowed_origins: Annotated[tuple[str, ...], NoDecode, _listed(allowed_origin)] = _shared(
        settings.ALLOWED_ORIGINS, default=(), flag="--allowed-origin", metavar="ORIGIN", help="Origin "
        "(scheme://host[:port]) whose pages may open sessions, besides the service's own ('*': any; the flag "
        "repeatable, the variable comma-separated).")
    allowed_hosts: Annotated[tuple[str, ...], NoDecode, _listed(allowed_host)] = _shared(
        settings.ALLOWED_HOSTS, default=(), flag="--allowed-host", metavar="HOST", help="Host name the service "
        "answers to besides loopback names ('*': any; the flag repeatable, the variable comma-separated).")
    forwarded_allow_ips: Annotated[tuple[str, ...], NoDecode, _listed(_network)] = _opt(
        (), "Address or network of a reverse proxy whose X-Forwarded-For and X-Forwarded-Proto are trusted (the "
        "request log's client, the scheme; '*': any; the flag repeatable, the variable comma-separated). Unset: "
        "the headers are ignored.", flag="--forwarded-allow-ip", metavar="ADDRESS")
    metrics_port: Annotated[int, _p(settings.METRICS_PORT)] = _shared(settings.METRICS_PORT, metavar="PORT")
    max_sessions: Annotated[int, _p(settings.MAX_SESSIONS)] = _shared(settings.MAX_SESSIONS, metavar="N")
    max_sessions_per_client: Annotated[int, _p(settings.MAX_SESSIONS_PER_CLIENT)] = _shared(
        settings.MAX_SESSIONS_PER_CLIENT, metavar="N")
    session_idle_s: Annotated[float, _p(settings.SESSION_IDLE_S)] = _shared(settings.SESSION_IDLE_S,
                                                                            metavar="SECONDS")
    session_spin_us: Annotated[float, _p(settings.SESSION_SPIN_US)] = _shared(settings.SESSION_SPIN_US,
                                                                              metavar="MICROSECONDS")
    resume_secret: SecretStr | None = _shared(settings.RESUME_SECRET, flag=None, config=False)
    resume_ttl_s: Annotated[float, _p(settings.RESUME_TTL_S)] = _shared(settings.RESUME_TTL_S, metavar="SECONDS")
    max_robots: Annotated[int, _p(settings.MAX_ROBOTS)] = _shared(settings.MAX_ROBOTS, metavar="N")
    model_cache_mb: Annotated[float, _p(settings.MODEL_CACHE_MB)] = _shared(settings.MODEL_CACHE_MB, metavar="MIB")

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        # the flags (init) over the environment over the config file (no .env, no secrets directory)
        return init_settings, env_settings, InitSettingsSource(settings_cls, init_kwargs=_FILE.get())

    def request_log(self) -> bool:
        """Whether every request is logged (``access_log``; unset: with JSON logs)."""
        return self.log_format == "json" if self.access_log is None else self.access_log

    def tokens(self) -> tuple[str, ...]:
        """The bearer tokens /v1 accepts (empty: none needed)."""
        if self.token_file:
            return read_token_file(self.token_file)
        return read_tokens(self.token.get_secret_value().replace(",", "\n")) if self.token else ()


def env_name(field: str) -> str:
    return PREFIX + field.upper()


def info(field: str) -> dict:
    """A field's flag (None: none), metavar, config key (None: none), env variable, help and default."""
    f = Settings.model_fields[field]
    extra = f.json_schema_extra
    flag = extra["flag"]
    return {"flag": None if flag is None else flag or "--" + field.replace("_", "-"), "metavar": extra["metavar"],
            "config": field if extra["config"] else None, "env": env_name(field), "help": f.description,
            "default": f.default, "kind": "bool" if f.annotation in (bool, bool | None) else
            "list" if f.default == () else "value"}


def fields() -> list[str]:
    return list(Settings.model_fields)


class _Sources:
    """Where each field's value came from, for the error lines."""

    def __init__(self, flags: dict, environ, file: dict, config_path: str | None):
        self.flags, self.environ, self.file, self.config_path = flags, environ, file, config_path

    def of(self, field: str) -> str:
        if field in self.flags:
            return "flag"
        if (self.environ.get(env_name(field)) or "").strip():
            return "env"
        return "file" if field in self.file else "default"

    def label(self, field: str) -> str:
        source, i = self.of(field), info(field)
        if source == "flag":
            return f"{i['env']} ({i['flag']})"
        if source == "file":
            return f"{field} in {self.config_path}"
        return i["env"] if source == "env" else f"{i['env']} (default)"


def _config_label(flags_has: bool) -> str:
    return f"{CONFIG_ENV} (--config)" if flags_has else CONFIG_ENV


def read_config(path: str, label: str) -> dict:
    """The TOML config file's settings: keys are the field names; secrets and unknown keys refused."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG + 1)
    except OSError as exc:
        raise SettingsError(f"{label}: cannot read {path!r}: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG:
        raise SettingsError(f"{label}: {path!r} is over {MAX_CONFIG} bytes")
    try:
        data = tomllib.loads(raw.decode())
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SettingsError(f"{label}: {path!r} is not TOML: {exc}") from None
    keys = [name for name in fields() if info(name)["config"]]
    for key in data:
        if key in ("token", "database_password"):
            raise SettingsError(f"{key} in {path}: a secret is not read from the config file (config files get "
                                f"shared and versioned): give {key}_file or {env_name(key)}")
        if key not in keys:
            near = difflib.get_close_matches(key, keys, 1)
            raise SettingsError(f"{key} in {path}: not a setting" + (f" (did you mean {near[0]}?)" if near else
                                " (coopload serve --help lists them)"))
    return data


def load(flags: dict | None = None, notes: list | None = None) -> Settings:
    """The settings from the flags given (field name -> value; ``config``: the config file), the
    environment and the config file, checked; SettingsError (one line) for a bad one. ``notes``
    collects what a start should tell (an earlier default data dir in use)."""
    flags, environ = dict(flags or {}), os.environ
    config = flags.pop("config", None)
    path = config or (environ.get(CONFIG_ENV) or "").strip() or None
    file = read_config(path, _config_label(config is not None)) if path else {}
    sources = _Sources(flags, environ, file, path)
    token = _FILE.set(file)
    try:
        s = Settings(**flags)
    except ValidationError as exc:
        err = exc.errors()[0]
        problem = err["msg"].removeprefix("Value error, ")
        if err["type"] != "value_error":
            problem = f"{_shown(err.get('input'))}: {problem}"
        raise SettingsError(f"{sources.label(str(err['loc'][0]))}: {problem}") from None
    finally:
        _FILE.reset(token)
    return _checked(s, sources, [] if notes is None else notes)


def _rank(sources: _Sources, field: str) -> int:
    return _SOURCES.index(sources.of(field))


def _checked(s: Settings, sources: _Sources, notes: list) -> Settings:
    """What the fields alone cannot say: one source of tokens, a readable token file, a password not
    on the command line, a writable data dir."""
    label = sources.label
    if s.token_file and s.token:
        raise SettingsError(f"{label('token_file')}: {env_name('token')} is set too: give the tokens in one place")
    try:
        tokens = s.tokens()
    except OSError as exc:
        raise SettingsError(f"{label('token_file')}: cannot read {s.token_file!r}: {exc.strerror}") from None
    except ValueError as exc:
        field = "token_file" if s.token_file else "token"
        raise SettingsError(f"{label(field)}: {exc}") from None
    if s.token_file and not tokens:  # an empty file must not turn the authentication off
        raise SettingsError(f"{label('token_file')}: {s.token_file!r} holds no token")
    if s.data_dir and s.database_url and _rank(sources, "data_dir") > _rank(sources, "database_url"):
        s = s.model_copy(update={"database_url": None})  # a data dir given above the URL's source wins
    if s.database_url:
        return s.model_copy(update={"database_url": _with_password(s, sources)})
    if s.database_password or s.database_password_file:
        field = "database_password_file" if s.database_password_file else "database_password"
        raise SettingsError(f"{label(field)}: there is no --database-url ({env_name('database_url')}) to use it with")
    path = _writable(s.data_dir, label("data_dir"))
    if not s.data_dir and path == settings.legacy_data_dir():
        notes.append(f"the robot registry is in {path}, the default data dir of earlier versions; the default is "
                     "now the state dir ($STATE_DIRECTORY, else $XDG_STATE_HOME/coopload, else "
                     "~/.local/state/coopload): move robots.db* there, or set --data-dir or COOPLOAD_DATA_DIR")
    return s.model_copy(update={"data_dir": str(path)})


def _with_password(s: Settings, sources: _Sources) -> str:
    """The database URL with its password from the environment or a file; none on a command line."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    label = sources.label("database_url")
    try:
        url = make_url(s.database_url)
    except ArgumentError:
        raise SettingsError(f"{label}: not an SQLAlchemy URL (e.g. postgresql+psycopg://user@host/db)") from None
    if url.password is not None and sources.of("database_url") == "flag":
        # refused, not warned: a service runs for months, and its command line is readable by every user
        raise SettingsError(f"{label}: a password in the URL shows in `ps` to every user: give it in "
                            f"--database-password-file or {env_name('database_password')}, or the whole URL in "
                            f"{env_name('database_url')}")
    password = s.database_password.get_secret_value() if s.database_password else None
    if s.database_password_file:
        if password is not None:
            raise SettingsError(f"{sources.label('database_password_file')}: {env_name('database_password')} is "
                                "set too: give the password in one place")
        try:
            password = Path(s.database_password_file).read_text().splitlines()[0]
        except (OSError, IndexError) as exc:
            raise SettingsError(f"{sources.label('database_password_file')}: cannot read a password from "
                                f"{s.database_password_file!r}: {getattr(exc, 'strerror', None) or 'empty'}") from None
    if password is None:
        return s.database_url
    if url.password is not None:
        raise SettingsError(f"{label}: the URL has a password and a password is given too: give one")
    return url.set(password=password).render_as_string(hide_password=False)


def _writable(data_dir: str | None, label: str) -> Path:
    """The data dir (default: coopload.settings.default_data_dir()), made and written to once."""
    path = Path(data_dir).absolute() if data_dir else settings.default_data_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".coopload-write-check-")
        os.close(fd)
        os.unlink(probe)
        db = path / "robots.db"
        if db.exists() and not os.access(db, os.W_OK):
            raise PermissionError(13, "Permission denied", str(db))
    except OSError as exc:
        raise SettingsError(f"{label}: the robot registry cannot write to {str(path)!r} ({exc.strerror}): give a "
                            "writable directory (--data-dir, COOPLOAD_DATA_DIR, or systemd's StateDirectory=)") from None
    return path


def worker_environment(s: Settings) -> dict[str, str | None]:
    """The variables ``coopload serve`` hands its workers (None: removed): the library's settings, resolved."""
    shared = {name for name in fields() if env_name(name) in settings.SETTINGS}
    env: dict[str, str | None] = {}
    for name in shared:
        value = getattr(s, name)
        if isinstance(value, tuple):
            value = ",".join(value)
        elif isinstance(value, SecretStr):
            value = value.get_secret_value()
        elif isinstance(value, float):
            value = f"{value:g}"
        env[env_name(name)] = None if value in (None, "") else str(value)
    if s.token_file:
        env[env_name("token_file")] = str(Path(s.token_file).absolute())
    if env.get(settings.RESUME_SECRET) is None and not s.tokens():
        env[settings.RESUME_SECRET] = _SUPERVISOR_RESUME_KEY  # the workers share one key (session resume)
    return env


# one per supervisor, kept across worker restarts (SIGHUP): a session resumes on any of its workers
_SUPERVISOR_RESUME_KEY = secrets.token_urlsafe(32)


def unknown_variables(environ=None) -> list[str]:
    """``COOPLOAD_*`` variables set that no one reads (a typo, most likely)."""
    environ = os.environ if environ is None else environ
    known = set(settings.SETTINGS) | {env_name(f) for f in fields()} | {CONFIG_ENV}
    return sorted(name for name in environ if name.startswith(PREFIX) and name not in known)

"""The ``COOPLOAD_*`` environment variables the library reads, each declared and validated in one place.

The service's own settings (``coopload serve``'s flags, a config file) are the pydantic ``Settings``
of ``coopload/http/settings.py``; it takes those it shares with the library (declared here, read by
the workers and by any process) from this table: name, parser, default and help are written once.

``SETTINGS`` lists these (name, parser, default, help); ``get(name)`` reads one, raising
``SettingError`` with one line that names the variable and the problem; ``check()`` validates all
of them (``coopload`` does it at start: exit 2 with that line). An unset or empty variable is its
default. To add a setting: one ``_add(...)`` line below with a parser (``number``, ``integer``,
``text``, ``flag``, or any function that raises ValueError with a message), then ``get(NAME)``
where it is used. Standard library only (the core imports it).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable


class SettingError(ValueError):
    """A setting with a bad value: ``str()`` is one line naming it."""


@dataclass(frozen=True)
class Setting:
    name: str
    parse: Callable[[str], Any]
    default: Any
    help: str


def number(low: float = -math.inf, high: float = math.inf, low_open: bool = False) -> Callable[[str], float]:
    """A finite float in [low, high] (``low_open``: (low, high])."""
    def parse(raw: str) -> float:
        try:
            value = float(raw)
        except ValueError:
            raise ValueError("not a number") from None
        if not math.isfinite(value) or value > high or value < low or (low_open and value == low):
            raise ValueError(f"must be {'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}"
                             if math.isfinite(high) else ""))
        return value
    return parse


def integer(low: int = 0, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high]."""
    def parse(raw: str) -> int:
        try:
            value = int(raw)
        except ValueError:
            raise ValueError("not an integer") from None
        if value < low or (high is not None and value > high):
            raise ValueError(f"must be >= {low}" + (f" and <= {high}" if high is not None else ""))
        return value
    return parse


def text(raw: str) -> str:
    return raw


def flag(raw: str) -> bool:
    """1/true/yes/on or 0/false/no/off."""
    value = raw.strip().lower()
    if value in ("1", "true", "yes", "on"):
        return True
    if value in ("0", "false", "no", "off"):
        return False
    raise ValueError("not a flag: use 1 or 0 (true/false, yes/no, on/off)")


def choice(*names: str) -> Callable[[str], str]:
    """One of ``names`` (any case)."""
    def parse(raw: str) -> str:
        if raw.strip().lower() not in names:
            raise ValueError(f"must be one of {', '.join(names)}")
        return raw.strip().lower()
    return parse


SETTINGS: dict[str, Setting] = {}


def _add(name: str, parse: Callable[[str], Any], default: Any, help: str) -> str:
    SETTINGS[name] = Setting(name, parse, default, help)
    return name


TOKEN = _add("COOPLOAD_TOKEN", text, None, "bearer token for /v1 (service and clients); the service takes several, "
             "comma-separated, during a rotation; unset or empty: none")
TOKEN_FILE = _add("COOPLOAD_TOKEN_FILE", text, None, "file of the service's bearer tokens, one a line (several "
                  "during a rotation; '#' comments); instead of COOPLOAD_TOKEN")
DATA_DIR = _add("COOPLOAD_DATA_DIR", text, None, "data directory of the robot registry (<data dir>/robots.db; "
                "default: $STATE_DIRECTORY, else $XDG_STATE_HOME/coopload, else ~/.local/state/coopload)")
DATABASE_URL = _add("COOPLOAD_DATABASE_URL", text, None, "SQLAlchemy URL of the robot registry (overrides the "
                    "data dir; e.g. a PostgreSQL server shared by replicas)")
MAX_ROBOTS = _add("COOPLOAD_MAX_ROBOTS", integer(1, 10**7), 1000, "registered robots a store holds")
MODEL_CACHE_MB = _add("COOPLOAD_MODEL_CACHE_MB", number(0, 2**40, low_open=True), 64.0,
                      "[MiB] memory the robot model cache may hold (estimated per model)")
NO_KERNEL = _add("COOPLOAD_NO_KERNEL", flag, False, "1: never use the compiled allocator kernel")
SESSION_IDLE_S = _add("COOPLOAD_SESSION_IDLE_S", number(0, 86400, low_open=True), 30.0,
                      "[s] a WebSocket session may go without a frame")
MAX_SESSIONS = _add("COOPLOAD_MAX_SESSIONS", integer(1, 100000), 16, "WebSocket sessions per worker")
SESSION_SPIN_US = _add("COOPLOAD_SESSION_SPIN_US", number(0, 1e6), 0.0,
                       "[us] busy-poll after each session answer; 0: off")
RECORD_MAX_MB = _add("COOPLOAD_RECORD_MAX_MB", number(0, 2**20, low_open=True), 256.0,
                     "[MiB] messages one record (MCAP file of a session or simulation run) holds before it stops")
RESUME_SECRET = _add("COOPLOAD_RESUME_SECRET", text, None, "key that signs and checks session resume tokens "
                     "(the same on every replica a session may resume on; default: the first bearer token)")
RESUME_TTL_S = _add("COOPLOAD_RESUME_TTL_S", number(0, 86400, low_open=True), 300.0,
                    "[s] a session resume token is taken for this long after it was issued")
# the edge: lists checked in full by coopload/http/security.py's edge_settings (at start, by `coopload serve`)
ALLOWED_ORIGINS = _add("COOPLOAD_ALLOWED_ORIGINS", text, None,
                       "comma-separated origins (scheme://host[:port]; '*': any) whose pages may open sessions")
ALLOWED_HOSTS = _add("COOPLOAD_ALLOWED_HOSTS", text, None,
                     "comma-separated host names the service answers to besides loopback names ('*': any)")
MAX_SESSIONS_PER_CLIENT = _add("COOPLOAD_MAX_SESSIONS_PER_CLIENT", integer(1, 100000), 8,
                               "WebSocket sessions one client address may hold per worker")
WORKER_TIMEOUT = _add("COOPLOAD_WORKER_TIMEOUT", number(0), 0.0,
                      "[s] the worker watchdog's limit (set by `coopload serve` for its workers; 0: off)")
EXPENSIVE_THREADS = _add("COOPLOAD_EXPENSIVE_THREADS", integer(1, 64), 1,
                         "threads per worker that run expensive requests (set by `coopload serve`)")
EXPENSIVE_QUEUE = _add("COOPLOAD_EXPENSIVE_QUEUE", integer(0, 10000), 4,
                       "expensive requests that may wait per worker; more get 503 (set by `coopload serve`)")
EXPENSIVE_ISOLATION = _add("COOPLOAD_EXPENSIVE_ISOLATION", choice("process", "thread"), "thread",
                           "where expensive requests run: 'process', processes of their own (one per expensive "
                           "thread, at COOPLOAD_EXPENSIVE_NICE), so they never hold the GIL of the worker that "
                           "serves sessions (`coopload serve`'s default); 'thread', on the worker's own threads "
                           "(an app made in-process)")
EXPENSIVE_NICE = _add("COOPLOAD_EXPENSIVE_NICE", integer(0, 19), 19,
                      "niceness added to the expensive requests' processes (0-19): sessions get the CPU first")
METRICS_PORT = _add("COOPLOAD_METRICS_PORT", integer(0, 65535), 0,
                    "TCP port of GET /metrics apart from the service's (same address, served by the supervisor; "
                    "the service's port then answers it 404); 0: on the service's port")
TEST_SLOW_MS = _add("COOPLOAD_TEST_SLOW_MS", number(0, 1e7), 0.0,
                    "[ms] mounts the end-to-end tests' stuck route GET /_test/slow; 0: not mounted")
CHROMIUM = _add("COOPLOAD_CHROMIUM", text, None, "Chromium executable of the page benchmark")


def default_data_dir() -> Path:
    """The data directory when none is set: systemd's ``$STATE_DIRECTORY`` (``StateDirectory=``), else
    ``$XDG_STATE_HOME/coopload``, else ``~/.local/state/coopload``. A registry that earlier versions
    kept in ``legacy_data_dir()`` is used where it is while the new place holds none (no robot lost)."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if state:
        return Path(state)
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    new, old = Path(base) / "coopload", legacy_data_dir()
    if not (new / "robots.db").exists() and (old / "robots.db").exists():
        return old
    return new


def legacy_data_dir() -> Path:
    """The default data directory of earlier versions: ``$XDG_DATA_HOME/coopload`` (``~/.local/share/coopload``)."""
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "coopload"


def get(name: str) -> Any:
    """The value of setting ``name`` from the environment (its default when unset or empty)."""
    setting = SETTINGS[name]
    raw = os.environ.get(name)
    if raw is None or raw.strip() == "":
        return setting.default
    try:
        return setting.parse(raw.strip())
    except ValueError as exc:
        shown = raw if len(raw) <= 40 else raw[:40] + "..."
        raise SettingError(f"{name}={shown!r}: {exc} ({setting.help})") from None


def check() -> None:
    """Validate every setting in the environment; the first bad one raises ``SettingError``."""
    for name in SETTINGS:
        get(name)

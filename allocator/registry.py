"""The store of registered (user) robots: SQLAlchemy on any database URL, SQLite by default.

Default location: ``<data dir>/robots.db``, the data dir being an explicit argument, else
``COOPLOAD_DATA_DIR``, else ``$XDG_DATA_HOME/coopload`` (``~/.local/share/coopload``).
``COOPLOAD_DATABASE_URL`` overrides the URL (e.g. a PostgreSQL server shared by replicas).

Workers see each other's writes at once: every lookup reads the store's generation and trusts
its cache only while it is unchanged. On SQLite (WAL mode) that is the WAL-index header in the
``-shm`` file, mapped read-only: SQLite rewrites it on every commit by any connection of any
process (its change counter and checksum; https://www.sqlite.org/walformat.html), and reading
48 bytes from memory keeps SQLite's own code out of the request's path. Where that file is not
in use, ``PRAGMA data_version`` on a connection kept for it (it changes whenever another
connection commits); on other databases a one-row table that every write bumps.
"""

from __future__ import annotations

import json
import mmap
import os
import re
import sys
import threading
import time
from pathlib import Path

from sqlalchemy import (Column, Float, Integer, MetaData, String, Table, Text, create_engine, delete, event, insert,
                        select, update)
from sqlalchemy.exc import IntegrityError

from . import settings
from .library import NAME_PATTERN, RobotDescription, bundled

DATA_DIR_ENV, DATABASE_URL_ENV = settings.DATA_DIR, settings.DATABASE_URL
_NAME_RE = re.compile(NAME_PATTERN)

_meta = MetaData()
robots_table = Table(
    "robots", _meta,
    Column("name", String(64), primary_key=True),
    Column("format", String(8), nullable=False),
    Column("description", Text, nullable=False),
    Column("end_effector", String(256), nullable=False),
    Column("locked_joints", Text, nullable=False),  # JSON object
    Column("torque_limit", Text, nullable=True),  # JSON list or NULL
    Column("flange_offset", Text, nullable=True),  # JSON list of 7 or NULL
    Column("created_at", Float, nullable=False),  # UNIX time [s]
)
generation_table = Table("store_generation", _meta, Column("id", Integer, primary_key=True),
                         Column("generation", Integer, nullable=False))


class NameTaken(ValueError):
    """The name is bundled or already registered (HTTP 409)."""


class BundledRobot(ValueError):
    """A bundled robot cannot be removed (HTTP 403)."""


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The data directory: ``explicit``, else COOPLOAD_DATA_DIR, else the per-user default."""
    if explicit:
        return Path(explicit)
    if settings.get(DATA_DIR_ENV):
        return Path(settings.get(DATA_DIR_ENV))
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "coopload"


def database_url(data_dir_path: str | os.PathLike | None = None) -> str:
    """COOPLOAD_DATABASE_URL if set (and no explicit data dir), else SQLite in the data dir."""
    if data_dir_path is None and settings.get(DATABASE_URL_ENV):
        return settings.get(DATABASE_URL_ENV)
    return f"sqlite:///{data_dir(data_dir_path) / 'robots.db'}"


def check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"name: {name!r} must match {NAME_PATTERN} (a letter, then letters, digits, '_', '-' "
                         "or '.', at most 64)")


class RobotStore:
    """Registered robots in a database at ``url`` (SQLAlchemy URL). Thread-safe."""

    def __init__(self, url: str):
        self.url = url
        kwargs = {}
        if url.startswith("sqlite"):
            path = url.split(":///", 1)[1] if ":///" in url else ""
            if path and path != ":memory:":
                Path(path).parent.mkdir(parents=True, exist_ok=True)
            kwargs["connect_args"] = {"timeout": 30, "check_same_thread": False}
        self.engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            @event.listens_for(self.engine, "connect")
            def _pragmas(dbapi_conn, _record):  # readers never wait for a writer
                dbapi_conn.execute("PRAGMA journal_mode=WAL")
        _meta.create_all(self.engine)
        with self.engine.begin() as c:
            if c.execute(select(generation_table.c.generation)).first() is None:
                try:
                    with c.begin_nested():
                        c.execute(insert(generation_table).values(id=1, generation=0))
                except IntegrityError:  # another worker made it first
                    pass
        self._lock = threading.Lock()
        self._cache: dict[str, RobotDescription] = {}
        self._cache_generation = -1
        self._writes = 0  # this store's own commits (data_version counts only other connections')
        self._version_conn = None
        if url.startswith("sqlite") and ":memory:" not in url:
            import sqlite3

            path = url.split(":///", 1)[1]
            self._version_conn = sqlite3.connect(path, timeout=30, check_same_thread=False)
        self._version_cursor = None if self._version_conn is None else self._version_conn.cursor()
        self._shm = None if self._version_conn is None else _wal_index(self._version_cursor, path)

    # -- reads ---------------------------------------------------------------------------------
    def generation(self):
        """A value that changes whenever any store (any process) writes to the database."""
        with self._lock:
            token = self._token()
        if token is not None:
            return token
        with self.engine.connect() as c:
            return int(c.execute(select(generation_table.c.generation)).scalar_one())

    def _token(self):
        """SQLite's change token, or None elsewhere; call under self._lock."""
        shm = self._shm
        if shm is not None:
            head = shm[:_WAL_HDR]
            # the header's two copies: equal unless a commit is writing them (then ask SQLite)
            if head == shm[_WAL_HDR:2 * _WAL_HDR]:
                return head, self._writes
        if self._version_cursor is not None:
            # on a cursor kept for it: the statement stays prepared
            return self._version_cursor.execute("PRAGMA data_version").fetchone()[0], self._writes
        return None

    def get(self, name: str) -> RobotDescription | None:
        """The registered robot ``name`` (None if not registered); current at the call."""
        with self._lock:  # SQLite: the change check and the cache under one lock acquisition
            gen = self._token()
            if gen is not None:
                if gen != self._cache_generation:
                    self._cache.clear()
                    self._cache_generation = gen
                else:
                    desc = self._cache.get(name)
                    if desc is not None:
                        return desc
        if gen is None:
            gen = self.generation()
            with self._lock:
                if gen != self._cache_generation:
                    self._cache.clear()
                    self._cache_generation = gen
                elif name in self._cache:
                    return self._cache[name]
        with self.engine.connect() as c:
            row = c.execute(select(robots_table).where(robots_table.c.name == name)).mappings().first()
        if row is None:
            return None
        desc = _description(row)
        with self._lock:
            if self._cache_generation == gen:
                self._cache[name] = desc
        return desc

    def names(self) -> list[str]:
        with self.engine.connect() as c:
            return [r[0] for r in c.execute(select(robots_table.c.name).order_by(robots_table.c.name))]

    def all(self) -> list[RobotDescription]:
        with self.engine.connect() as c:
            rows = c.execute(select(robots_table).order_by(robots_table.c.name)).mappings().all()
        return [_description(r) for r in rows]

    # -- writes --------------------------------------------------------------------------------
    def add(self, desc: RobotDescription) -> None:
        """Store a validated user robot. Raises NameTaken for a bundled or registered name."""
        check_name(desc.name)
        if desc.name in bundled():
            raise NameTaken(f"name: {desc.name!r} is a bundled robot")
        values = dict(name=desc.name, format=desc.format, description=desc.text, end_effector=desc.end_effector,
                      locked_joints=json.dumps(desc.locked_joints),
                      torque_limit=None if desc.torque_limit is None else json.dumps(list(desc.torque_limit)),
                      flange_offset=None if desc.flange_offset is None else json.dumps(list(desc.flange_offset)),
                      created_at=time.time())
        try:
            with self.engine.begin() as c:
                c.execute(insert(robots_table).values(**values))
                self._bump(c)
        except IntegrityError:
            raise NameTaken(f"name: {desc.name!r} is already registered") from None

    def remove(self, name: str) -> bool:
        """Delete a user robot; False if it was not registered. Raises BundledRobot for a bundled one."""
        if name in bundled():
            raise BundledRobot(f"name: {name!r} is a bundled robot and cannot be removed")
        with self.engine.begin() as c:
            n = c.execute(delete(robots_table).where(robots_table.c.name == name)).rowcount
            if n:
                self._bump(c)
        return bool(n)

    def _bump(self, c) -> None:
        c.execute(update(generation_table).values(generation=generation_table.c.generation + 1))
        with self._lock:
            self._writes += 1

    def dispose(self) -> None:
        with self._lock:
            if self._shm is not None:
                self._shm.close()
                self._shm = None
            if self._version_conn is not None:
                self._version_cursor = None
                self._version_conn.close()
                self._version_conn = None
        self.engine.dispose()


#: WAL-index header: 48 bytes, written twice in a row (walformat.html, section 2.2.1).
_WAL_HDR = 48
_WAL_INDEX_VERSION = 3007000


def _wal_index(cursor, path: str) -> mmap.mmap | None:
    """The database's ``-shm`` file mapped read-only (its first two header copies), or None when
    the database is not in WAL mode or the file has another layout."""
    try:
        # a read opens the WAL and its index (made by the store's own connection on WAL mode)
        if cursor.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            return None
        cursor.execute("SELECT count(*) FROM sqlite_master").fetchall()  # to the end: no read left open
        with open(f"{path}-shm", "rb") as f:
            shm = mmap.mmap(f.fileno(), 2 * _WAL_HDR, access=mmap.ACCESS_READ)
    except (OSError, ValueError, IndexError):
        return None
    head = shm[:_WAL_HDR]
    # iVersion and isInit, native byte order
    if int.from_bytes(head[0:4], sys.byteorder) != _WAL_INDEX_VERSION or head[12] != 1:
        shm.close()
        return None
    return shm


def _description(row) -> RobotDescription:
    tl, fo = row["torque_limit"], row["flange_offset"]
    return RobotDescription(
        name=row["name"], format=row["format"], text=row["description"], path=None, package_dirs=(),
        end_effector=row["end_effector"],
        locked_joints={k: float(v) for k, v in json.loads(row["locked_joints"]).items()},
        torque_limit=None if tl is None else tuple(float(x) for x in json.loads(tl)), source="user",
        flange_offset=None if fo is None else tuple(float(x) for x in json.loads(fo)))


def register(reg, store: RobotStore | None = None) -> dict:
    """Validate and store one ``robot_schema.RobotRegistration``; return its catalog entry.

    Raises ``description.DescriptionError`` (field and message) for a refused description and
    ``NameTaken`` for a bundled or registered name.
    """
    from .description import validate
    from .library import catalog_entry

    store = store if store is not None else default_store()
    if reg.name in bundled():
        raise NameTaken(f"name: {reg.name!r} is a bundled robot")
    fo = None if reg.flange_offset is None else (*reg.flange_offset.position, *reg.flange_offset.orientation)
    desc, _model = validate(reg.name, reg.format, reg.description, reg.end_effector, reg.locked_joints,
                            reg.torque_limit, fo)
    store.add(desc)
    return catalog_entry(desc)


_default: RobotStore | None = None
_default_lock = threading.Lock()


def configure(data_dir_path: str | os.PathLike | None = None, url: str | None = None) -> RobotStore:
    """Make the process's default store (``url``, else SQLite in the data dir) and return it."""
    global _default
    store = RobotStore(url or database_url(data_dir_path))
    with _default_lock:
        old, _default = _default, store
    if old is not None:
        old.dispose()
    return store


def default_store() -> RobotStore:
    """The process's store, made on first use from COOPLOAD_DATABASE_URL / COOPLOAD_DATA_DIR."""
    global _default
    store = _default  # made once: the lock only for the first use
    if store is not None:
        return store
    with _default_lock:
        if _default is None:
            _default = RobotStore(database_url())
        return _default

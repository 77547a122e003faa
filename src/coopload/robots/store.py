"""The store of registered (user) robots: SQLAlchemy on any database URL, SQLite by default.

Default location: ``<data dir>/robots.db``, the data dir being an explicit argument, else
``COOPLOAD_DATA_DIR``, else ``coopload.settings.default_data_dir()`` (the XDG or systemd state dir).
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

import dataclasses
import json
import math
import mmap
import os
import re
import sys
import threading
import time
from pathlib import Path

from sqlalchemy import (Column, Float, Integer, MetaData, String, Table, Text, create_engine, delete, event, func,
                        insert, inspect, literal, select, text, update)
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

from coopload import settings
from coopload.robots.base import NAME_PATTERN, RobotDescription, cache_budget, cache_model, entry_of, quote
from coopload.robots.bundled import bundled
from coopload.robots.description import DescriptionError, validate

DATA_DIR_ENV, DATABASE_URL_ENV = settings.DATA_DIR, settings.DATABASE_URL
MAX_ROBOTS_ENV = settings.MAX_ROBOTS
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
    # JSON catalog entry, computed at registration (NULL in rows stored before it: computed once)
    Column("catalog", Text, nullable=True),
)
generation_table = Table("store_generation", _meta, Column("id", Integer, primary_key=True),
                         Column("generation", Integer, nullable=False))


class NameTaken(ValueError):
    """The name is bundled or already registered (HTTP 409)."""


class BundledRobot(ValueError):
    """A bundled robot cannot be removed (HTTP 403)."""


class StoreFull(ValueError):
    """The store holds MAX_ROBOTS (COOPLOAD_MAX_ROBOTS) robots already (HTTP 413)."""


def max_robots() -> int:
    """Most registered robots a store holds (COOPLOAD_MAX_ROBOTS); SettingError naming it."""
    return settings.get(MAX_ROBOTS_ENV)


def _bundled_name(name: str) -> str | None:
    """The bundled robot whose name is ``name`` ignoring case, or None."""
    low = name.lower()
    return next((b for b in bundled() if b.lower() == low), None)


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The data directory: ``explicit``, else COOPLOAD_DATA_DIR, else the per-user default."""
    if explicit:
        return Path(explicit)
    if settings.get(DATA_DIR_ENV):
        return Path(settings.get(DATA_DIR_ENV))
    return settings.default_data_dir()


def database_url(data_dir_path: str | os.PathLike | None = None) -> str:
    """COOPLOAD_DATABASE_URL if set (and no explicit data dir), else SQLite in the data dir."""
    if data_dir_path is None and settings.get(DATABASE_URL_ENV):
        return settings.get(DATABASE_URL_ENV)
    return f"sqlite:///{data_dir(data_dir_path) / 'robots.db'}"


def check_name(name: str) -> None:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"name: {quote(name)} must match {NAME_PATTERN} (a letter, then letters, digits, '_', '-' "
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
        self.max_robots = max_robots()
        cache_budget(strict=True)  # the setting checked where a bad one can stop the start
        self._catalogs: tuple | None = None  # (generation, entries)
        self._migrate()

    def _migrate(self) -> None:
        """Rows stored before the catalog column: the column added, each row's entry computed and
        stored, once (a row today's checks refuse is kept, marked refused)."""
        with self.engine.connect() as c:
            columns = {col["name"] for col in inspect(c).get_columns("robots")}
        if "catalog" not in columns:
            try:
                with self.engine.begin() as c:
                    c.execute(text("ALTER TABLE robots ADD COLUMN catalog TEXT"))
            except (OperationalError, ProgrammingError):  # another process added it first
                pass
        with self.engine.connect() as c:
            rows = c.execute(select(robots_table).where(robots_table.c.catalog.is_(None))).mappings().all()
        for row in rows:
            entry = json.dumps(stored_entry(_description(row)))
            with self.engine.begin() as c:
                done = c.execute(update(robots_table).where(robots_table.c.name == row["name"],
                                                            robots_table.c.catalog.is_(None)).values(catalog=entry))
                if done.rowcount:
                    self._bump(c)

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

    def catalogs(self) -> list[dict]:
        """The registered robots' stored catalog entries by name (refused rows left out): one query of
        that column per change of the store, no model built."""
        gen = self.generation()
        cached = self._catalogs
        if cached is not None and cached[0] == gen:
            return cached[1]
        with self.engine.connect() as c:
            rows = c.execute(select(robots_table.c.catalog).order_by(robots_table.c.name)).all()
        entries = [e for e in (json.loads(r[0]) for r in rows if r[0]) if "refused" not in e]
        self._catalogs = (gen, entries)
        return entries

    def count(self) -> int:
        with self.engine.connect() as c:
            return int(c.execute(select(func.count()).select_from(robots_table)).scalar_one())

    def names(self) -> list[str]:
        with self.engine.connect() as c:
            return [r[0] for r in c.execute(select(robots_table.c.name).order_by(robots_table.c.name))]

    def all(self) -> list[RobotDescription]:
        with self.engine.connect() as c:
            rows = c.execute(select(robots_table).order_by(robots_table.c.name)).mappings().all()
        return [_description(r) for r in rows]

    # -- writes --------------------------------------------------------------------------------
    def add(self, desc: RobotDescription) -> None:
        """Store a validated user robot with its catalog entry (``desc.catalog``). Raises NameTaken for
        a bundled or registered name (ignoring case) and StoreFull past ``max_robots``."""
        check_name(desc.name)
        if desc.catalog is None:  # validated without register(): the entry computed here
            entry = stored_entry(desc)
            if "refused" in entry:
                raise DescriptionError(entry["refused"]["field"], entry["refused"]["message"])
            desc = dataclasses.replace(desc, catalog=entry)
        taken = _bundled_name(desc.name)
        if taken is not None:
            raise NameTaken(f"name: {quote(desc.name)} is the bundled robot {taken!r} (names are compared "
                            "ignoring case)")
        values = dict(name=desc.name, format=desc.format, description=desc.text, end_effector=desc.end_effector,
                      locked_joints=json.dumps(desc.locked_joints),
                      torque_limit=None if desc.torque_limit is None else json.dumps(list(desc.torque_limit)),
                      flange_offset=None if desc.flange_offset is None else json.dumps(list(desc.flange_offset)),
                      created_at=time.time(), catalog=json.dumps(desc.catalog))
        same = func.lower(robots_table.c.name) == desc.name.lower()
        # one statement: the name (ignoring case) and the count checked where the row is written
        row = select(*[literal(v, robots_table.c[k].type) for k, v in values.items()]).where(
            ~select(robots_table.c.name).where(same).exists(),
            select(func.count()).select_from(robots_table).scalar_subquery() < self.max_robots)
        try:
            with self.engine.begin() as c:
                added = c.execute(insert(robots_table).from_select(list(values), row)).rowcount
                other = None if added else c.execute(select(robots_table.c.name).where(same)).scalar()
                if added:
                    self._bump(c)
        except IntegrityError:
            raise NameTaken(f"name: {quote(desc.name)} is already registered") from None
        if added:
            return
        if other is not None:
            raise NameTaken(f"name: {quote(desc.name)} is already registered"
                            + ("" if other == desc.name else f" as {quote(other)} (names are compared ignoring case)"))
        raise StoreFull(f"(store): the store holds {self.count()} robots; at most {self.max_robots} "
                        f"({MAX_ROBOTS_ENV}): remove one first")

    def remove(self, name: str) -> bool:
        """Delete a user robot; False if it was not registered. Raises BundledRobot for a bundled one."""
        if name in bundled():
            raise BundledRobot(f"name: {quote(name)} is a bundled robot and cannot be removed")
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
        flange_offset=None if fo is None else tuple(float(x) for x in json.loads(fo)),
        catalog=None if row.get("catalog") is None else json.loads(row["catalog"]))


def register(reg, store: RobotStore | None = None) -> dict:
    """Validate and store one ``robot_schema.RobotRegistration``; return its catalog entry.

    Raises ``description.DescriptionError`` (field and message) for a refused description,
    ``NameTaken`` for a bundled or registered name (ignoring case) and ``StoreFull`` past the cap.
    The entry is stored with the robot (lists never build a model) and the model kept warm here.
    """
    store = store if store is not None else default_store()
    taken = _bundled_name(reg.name)
    if taken is not None:
        raise NameTaken(f"name: {quote(reg.name)} is the bundled robot {taken!r} (names are compared ignoring case)")
    fo = None if reg.flange_offset is None else (*reg.flange_offset.position, *reg.flange_offset.orientation)
    desc, model = validate(reg.name, reg.format, reg.description, reg.end_effector, reg.locked_joints,
                           reg.torque_limit, fo)
    desc = dataclasses.replace(desc, catalog=_checked(desc, model))
    store.add(desc)
    cache_model(desc, model)
    return dict(desc.catalog)


def _checked(desc: RobotDescription, model) -> dict:
    """The catalog entry, every number in it finite (what lists serve unchecked; its types are
    GET /v1/robots' RobotEntry by construction, ``entry_of``: tests/test_robot_registry.py holds it there)."""
    entry = entry_of(desc, model)
    bad = _non_finite(entry)
    if bad is not None:
        raise DescriptionError("description", f"its catalog entry's {bad}: Input should be a finite number")
    return entry


def _non_finite(value, where: str = "") -> str | None:
    """The path (``joints.0.torque_limit``) of the first non-finite float in ``value``, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else where
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, v in items:
        found = _non_finite(v, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def stored_entry(desc: RobotDescription) -> dict:
    """The catalog entry of a robot stored without one, by today's checks; ``{"refused": {field,
    message}}`` when they refuse it (the row is kept: its owner removes it)."""
    try:
        _, model = validate(desc.name, desc.format, desc.text, desc.end_effector, desc.locked_joints,
                                  desc.torque_limit, desc.flange_offset)
        return _checked(desc, model)
    except (DescriptionError, ValueError) as exc:
        field, message = (exc.field, exc.message) if isinstance(exc, DescriptionError) else ("description", str(exc))
        return {"refused": {"field": field, "message": message}}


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

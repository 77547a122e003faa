"""The store of registered (user) robots: SQLAlchemy on any database URL, SQLite by default.

Default location: ``<data dir>/robots.db``, the data dir being an explicit argument, else
``COOPLOAD_DATA_DIR``, else ``coopload.settings.default_data_dir()`` (the XDG or systemd state dir).
``COOPLOAD_DATABASE_URL`` overrides the URL (e.g. a PostgreSQL server shared by replicas).

Requests never wait on the database: every registered robot is held in this process's catalog
(descriptions, and their models in the model cache of coopload/robots/base.py), and a lookup is a
dict read. The catalog is resynced (one query of names and stamps, then the rows that changed) when
the store learns of a change:

- PostgreSQL (psycopg): ``LISTEN coopload_robots`` on a connection of its own, in a thread that
  reconnects after an outage and resyncs on every reconnect; every write sends ``NOTIFY`` in its
  transaction. A name the catalog lacks is looked up once in the database (a robot just registered
  on another replica, its notice not here yet); during an outage it is unknown.
- SQLite (WAL mode): the WAL-index header in the ``-shm`` file, mapped read-only: SQLite rewrites it
  on every commit by any connection of any process (its change counter and checksum;
  https://www.sqlite.org/walformat.html), and reading 48 bytes from memory keeps SQLite's own code
  out of the request's path. Where that file is not in use, ``PRAGMA data_version`` on a connection
  kept for it (it changes whenever another connection commits).
- Other databases: a one-row table that every write bumps, read per lookup.

During a database outage registered robots go on being served from the catalog; writes raise
``RegistryUnavailable`` (HTTP 503). The schema is made and upgraded by alembic (coopload/robots/migrate.py).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import mmap
import os
import re
import sys
import threading
import time
from pathlib import Path

from sqlalchemy import (Column, Float, Integer, MetaData, String, Table, Text, create_engine, delete, event, func,
                        insert, literal, select, update)
from sqlalchemy.exc import DBAPIError, IntegrityError, InterfaceError, OperationalError, SQLAlchemyError

from coopload import settings
from coopload.robots.base import NAME_PATTERN, RobotDescription, cache_budget, cache_model, entry_of, quote
from coopload.robots.bundled import bundled
from coopload.robots.description import DescriptionError, validate
from coopload.robots.migrate import upgrade

log = logging.getLogger("coopload.registry")
#: PostgreSQL's notification channel of the registry's writes (payload: the robot's name)
CHANNEL = "coopload_robots"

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


class RegistryUnavailable(RuntimeError):
    """The database does not answer, so a write cannot be made (HTTP 503). Reads go on from the catalog."""

    def __init__(self, exc: Exception):
        super().__init__(f"(registry): the robot registry's database is unreachable ({type(exc).__name__}): "
                         "registering and removing robots is refused until it returns; registered robots are "
                         "still served")


def _unreachable(exc: Exception) -> bool:
    """A connection failure (down, restarting, locked too long), not a statement the database refused."""
    return isinstance(exc, (OperationalError, InterfaceError)) or (
        isinstance(exc, DBAPIError) and exc.connection_invalidated)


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
    """Registered robots in a database at ``url`` (SQLAlchemy URL). Thread-safe.

    listen: on PostgreSQL, keep the catalog current by LISTEN/NOTIFY (a thread and a connection);
    False for a short-lived store (a CLI command, the start's check), which then reads the generation
    table per lookup."""

    def __init__(self, url: str, listen: bool = True):
        self.url = url
        self.engine = _engine(url)
        upgrade(self.engine)
        self._lock = threading.Lock()
        self._sync_lock = threading.Lock()  # one resync at a time
        self._robots: dict[str, RobotDescription] = {}  # the catalog, by name (replaced whole, read lock-free)
        self._stamps: dict[str, tuple] = {}  # name -> (created_at, has a catalog entry): what a resync compares
        self._entries: list[dict] = []
        self._synced = None  # the change token the catalog was read at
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
        self._migrate()
        self._listener = None
        if listen and self.engine.dialect.name == "postgresql" and self.engine.dialect.driver == "psycopg":
            self._listener = _Listener(self)  # it reads the catalog once it listens
            self._listener.first.wait(10.0)
        if self._listener is None:
            self._fresh()
        elif not self._listener.connected:
            self.resync()  # the database answered the migration: read the catalog once here

    def _migrate(self) -> None:
        """Rows stored before the catalog column: each row's entry computed and stored, once (a row
        today's checks refuse is kept, marked refused)."""
        with self.engine.connect() as c:
            rows = c.execute(select(robots_table).where(robots_table.c.catalog.is_(None))).mappings().all()
        for row in rows:
            entry = json.dumps(stored_entry(_description(row)))
            with self.engine.begin() as c:
                done = c.execute(update(robots_table).where(robots_table.c.name == row["name"],
                                                            robots_table.c.catalog.is_(None)).values(catalog=entry))
                if done.rowcount:
                    self._bump(c, row["name"])

    # -- the catalog ---------------------------------------------------------------------------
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

    def _fresh(self) -> None:
        """The catalog current: resynced when the change token moved. With a listener nothing to do (it
        resyncs on each notice; while it reconnects, the catalog as it is: no request waits on an outage)."""
        if self._listener is not None:
            return
        with self._lock:
            token = self._token()
        if token is not None and token == self._synced:
            return
        try:
            if token is None:  # not SQLite: the generation table
                token = self.generation()
            if token != self._synced:  # read before the rows: a write in between makes the next call resync
                self.resync(token)
        except SQLAlchemyError:
            log.debug("registry: the change check failed; the catalog as it is", exc_info=True)

    def resync(self, token=None) -> None:
        """Read the names and stamps, then the rows new or changed since the last read; swap the catalog."""
        with self._sync_lock, self.engine.connect() as c:
            stamps = {r[0]: (r[1], bool(r[2])) for r in c.execute(
                select(robots_table.c.name, robots_table.c.created_at, robots_table.c.catalog.is_not(None)))}
            changed = [n for n, st in stamps.items() if self._stamps.get(n) != st]
            loaded = {}
            for k in range(0, len(changed), 500):
                for row in c.execute(select(robots_table).where(robots_table.c.name.in_(changed[k:k + 500]))).mappings():
                    loaded[row["name"]] = _description(row)
            robots = {}
            for n in sorted(stamps):
                desc = loaded.get(n) or (self._robots.get(n) if n not in changed else None)
                if desc is not None:  # None: removed between the two queries
                    robots[n] = desc
            self._stamps = {n: stamps[n] for n in robots}
            self._entries = [d.catalog for d in robots.values() if d.catalog and "refused" not in d.catalog]
            self._robots, self._synced = robots, token

    def get(self, name: str) -> RobotDescription | None:
        """The registered robot ``name`` (None if not registered), from the catalog."""
        self._fresh()
        desc = self._robots.get(name)
        if desc is None and self._listener is not None:
            return self._look_up(name)
        return desc

    def _look_up(self, name: str) -> RobotDescription | None:
        """A name the catalog lacks, from the database (registered elsewhere a moment ago); None when
        the database does not answer (the catalog holds every robot registered before the outage)."""
        try:
            with self.engine.connect() as c:
                row = c.execute(select(robots_table).where(robots_table.c.name == name)).mappings().first()
        except SQLAlchemyError as exc:
            log.debug("registry: %r not in the catalog and the database does not answer (%s)", name, exc)
            return None
        return None if row is None else _description(row)

    def catalogs(self) -> list[dict]:
        """The registered robots' stored catalog entries by name (refused rows left out), from the catalog."""
        self._fresh()
        return self._entries

    def names(self) -> list[str]:
        self._fresh()
        return list(self._robots)

    def count(self) -> int:
        """Robots in the database (a query: what /readyz asks)."""
        with self.engine.connect() as c:
            return int(c.execute(select(func.count()).select_from(robots_table)).scalar_one())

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
                added = self._insert(c, insert(robots_table).from_select(list(values), row))
                other = None if added else c.execute(select(robots_table.c.name).where(same)).scalar()
                if added:
                    self._bump(c, desc.name)
        except IntegrityError:
            raise NameTaken(f"name: {quote(desc.name)} is already registered") from None
        except SQLAlchemyError as exc:
            if _unreachable(exc):
                raise RegistryUnavailable(exc) from exc
            raise
        if added:
            self._wrote()
            return
        if other is not None:
            raise NameTaken(f"name: {quote(desc.name)} is already registered"
                            + ("" if other == desc.name else f" as {quote(other)} (names are compared ignoring case)"))
        raise StoreFull(f"(store): the store holds {self.count()} robots; at most {self.max_robots} "
                        f"({MAX_ROBOTS_ENV}): remove one first")

    def _insert(self, c, stmt) -> bool:
        """Whether the INSERT ... SELECT wrote its row: by RETURNING where the database has it
        (on PostgreSQL, psycopg, SQLAlchemy gives -1 as the rowcount of this INSERT ... SELECT, row or not)."""
        if self.engine.dialect.insert_returning:
            return c.execute(stmt.returning(robots_table.c.name)).first() is not None
        return c.execute(stmt).rowcount > 0

    def remove(self, name: str) -> bool:
        """Delete a user robot; False if it was not registered. Raises BundledRobot for a bundled one."""
        if name in bundled():
            raise BundledRobot(f"name: {quote(name)} is a bundled robot and cannot be removed")
        try:
            with self.engine.begin() as c:
                n = c.execute(delete(robots_table).where(robots_table.c.name == name)).rowcount
                if n:
                    self._bump(c, name)
        except SQLAlchemyError as exc:
            if _unreachable(exc):
                raise RegistryUnavailable(exc) from exc
            raise
        if n:
            self._wrote()
        return bool(n)

    def _bump(self, c, name: str) -> None:
        c.execute(update(generation_table).values(generation=generation_table.c.generation + 1))
        if self.engine.dialect.name == "postgresql":  # delivered at commit, to every listener
            c.execute(select(func.pg_notify(CHANNEL, name)))
        with self._lock:
            self._writes += 1

    def _wrote(self) -> None:
        """This process's catalog current after its own write (the write stands if the read fails)."""
        try:
            self.resync() if self._listener is not None else self._fresh()
        except SQLAlchemyError:
            log.warning("registry: the catalog could not be reread after a write", exc_info=True)

    def dispose(self) -> None:
        if self._listener is not None:
            self._listener.stop()
        with self._lock:
            if self._shm is not None:
                self._shm.close()
                self._shm = None
            if self._version_conn is not None:
                self._version_cursor = None
                self._version_conn.close()
                self._version_conn = None
        self.engine.dispose()


def _engine(url: str):
    """The store's engine: SQLite in WAL mode; elsewhere pre-pinged connections (one left broken by a
    database restart is replaced, not handed to a request) and, for psycopg, a 5 s connect timeout."""
    kwargs = {}
    if url.startswith("sqlite"):
        path = url.split(":///", 1)[1] if ":///" in url else ""
        if path and path != ":memory:":
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        kwargs["connect_args"] = {"timeout": 30, "check_same_thread": False}
    else:
        kwargs["pool_pre_ping"] = True
        if "+psycopg" in url.split("://", 1)[0] and "connect_timeout" not in url:
            kwargs["connect_args"] = {"connect_timeout": 5}
    engine = create_engine(url, **kwargs)
    if url.startswith("sqlite"):
        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record):  # readers never wait for a writer
            _wal(dbapi_conn)
    return engine


def _wal(dbapi_conn, patience_s: float = 30.0) -> None:
    """Put a SQLite database in WAL mode (persistent: a no-op once it is). Switching takes an exclusive
    lock and SQLite answers "database is locked" at once, without its busy handler, when another process
    opens the new file at the same moment (a concurrent first start): retried until ``patience_s``."""
    import sqlite3

    deadline = time.monotonic() + patience_s
    while True:
        try:
            if str(dbapi_conn.execute("PRAGMA journal_mode").fetchone()[0]).lower() != "wal":
                dbapi_conn.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.005)


class _Listener:
    """PostgreSQL: LISTEN on a connection of its own; resync on each notice and after each (re)connect.

    ``connected`` is True while it listens (then lookups trust the catalog); ``first`` is set once
    the first attempt ended (connected or not), so the store's start does not wait on an outage.
    """

    RETRY_S = (0.05, 2.0)  # [s] the first and the longest wait between reconnects
    PING_S = 5.0  # [s] without a notice, a query this often finds a connection that died quietly
    WAKE_S = 0.25  # [s] how often the wait for notices looks at stop(): what dispose() waits at most

    def __init__(self, store: RobotStore):
        self.store, self.connected = store, False
        self.first, self._stop = threading.Event(), threading.Event()
        self.thread = threading.Thread(target=self._run, name="coopload-registry-listen", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        wait, told = self.RETRY_S[0], False
        while not self._stop.is_set():
            try:
                self._listen()
                wait, told = self.RETRY_S[0], False
            except Exception as exc:  # noqa: BLE001 - any failure: reconnect
                if not told:
                    log.warning("registry: not listening for changes (%s: %s); serving the catalog as it is, "
                                "reconnecting", type(exc).__name__, (str(exc).strip().splitlines() or [""])[0])
                    told = True
            self.connected = False
            self.first.set()
            self._stop.wait(wait)
            wait = min(2 * wait, self.RETRY_S[1])

    def _listen(self) -> None:
        import psycopg

        engine = self.store.engine
        cargs, cparams = engine.dialect.create_connect_args(engine.url)
        cparams = {**cparams, "autocommit": True}
        cparams.setdefault("connect_timeout", 5)
        with psycopg.connect(*cargs, **cparams) as conn:
            conn.execute(f"LISTEN {CHANNEL}")
            self.store.resync()  # after LISTEN: a write between the two is both read and noticed
            self.connected = True
            self.first.set()
            log.info("registry: listening for changes; %d robots in the catalog", len(self.store._robots))
            quiet = 0.0
            while not self._stop.is_set():
                if any(True for _ in conn.notifies(timeout=self.WAKE_S, stop_after=1)):
                    self.store.resync()  # one read for every notice that came
                    quiet = 0.0
                else:
                    quiet += self.WAKE_S
                    if quiet >= self.PING_S:
                        conn.execute("SELECT 1")
                        quiet = 0.0

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5.0)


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


def configure(data_dir_path: str | os.PathLike | None = None, url: str | None = None,
              listen: bool = True) -> RobotStore:
    """Make the process's default store (``url``, else SQLite in the data dir) and return it."""
    global _default
    store = RobotStore(url or database_url(data_dir_path), listen=listen)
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

"""The registry's schema, made and upgraded by alembic (coopload/robots/migrations/), once, under a lock.

Every process that opens the store calls ``upgrade(engine)``. Where the schema is at ``HEAD`` already
(every start but the first after an upgrade) that is one query and alembic is not imported. Otherwise
the process takes the migration lock, then alembic upgrades whatever is not done yet: a second
process starting at the same moment waits on the lock and then finds nothing to do, so no two
create the same table or row (the UniqueViolation race of issue 23).

- PostgreSQL: a session-level ``pg_advisory_lock`` on the migrating connection.
- SQLite: an exclusive ``flock`` of ``<database>.migrate.lock`` beside the file (the database's own
  locks are per transaction; alembic commits as it goes).
- Other databases: no lock (one process at a time must make the schema).

A registry made before alembic (the tables, with or without the ``catalog`` column, and no
``alembic_version``) is upgraded in place: revision 0001 keeps existing tables, 0002 adds the column
only where it is missing. No row is changed by either.
"""

from __future__ import annotations

import contextlib
import threading
from pathlib import Path

from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

HEAD = "0002"
#: the key of the PostgreSQL advisory lock (any 64-bit number that other applications do not use)
ADVISORY_KEY = 0x636F6F706C6F6164  # "coopload"
_local = threading.Lock()  # one migration at a time within the process too (flock is per process)


def version(conn) -> str | None:
    """The database's alembic revision, None when it has no alembic_version table (or no row)."""
    try:
        return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
    except SQLAlchemyError:
        conn.rollback()  # PostgreSQL: the failed statement ended the transaction
        return None


def upgrade(engine) -> bool:
    """The schema at HEAD; True when this call migrated (False: it was there already)."""
    with engine.connect() as conn:
        current = version(conn)
        conn.rollback()
    if current == HEAD:
        return False
    with _local, _file_lock(engine), engine.connect() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": ADVISORY_KEY})
            conn.commit()  # the lock is the session's: it outlives this transaction
        try:
            if version(conn) == HEAD:  # another process migrated while this one waited
                conn.rollback()
                return False
            conn.rollback()
            _alembic_upgrade(conn)
            conn.commit()
        finally:
            if engine.dialect.name == "postgresql":
                conn.rollback()
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": ADVISORY_KEY})
                conn.commit()
    return True


def _alembic_upgrade(conn) -> None:
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(Path(__file__).with_name("migrations")))
    cfg.attributes["connection"] = conn
    command.upgrade(cfg, "head")


@contextlib.contextmanager
def _file_lock(engine):
    """An exclusive flock beside a SQLite file (nothing for other databases or :memory:)."""
    path = engine.url.database if engine.dialect.name == "sqlite" else None
    if not path or path == ":memory:":
        yield
        return
    import fcntl

    with open(f"{path}.migrate.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)

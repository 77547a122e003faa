"""The registry's schema by alembic (coopload/robots/migrate.py): an empty database made at head; a
registry made before alembic (the code of commit f2f30bf: tests/data/registry_before_alembic.db, and
the older schema without the catalog column) upgraded in place with every row kept; two processes
opening one new SQLite registry at once, 20 times, without an error."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from benchmarks.registry_bench import first_start_race
from coopload.robots import migrate
from coopload.robots import store as registry
from coopload.robots.kinematics import ArmKinematics
from coopload.robots.library import describe

from .test_robot_descriptions import chain_urdf

BEFORE = Path(__file__).parent / "data" / "registry_before_alembic.db"


def _version(path: Path) -> list:
    with sqlite3.connect(path) as c:
        return [r[0] for r in c.execute("SELECT version_num FROM alembic_version")]


def test_an_empty_database_is_made_at_head_once(tmp_path):
    db = tmp_path / "new.db"
    engine = create_engine(f"sqlite:///{db}")
    assert migrate.upgrade(engine) is True and migrate.upgrade(engine) is False  # the second: one query
    engine.dispose()
    assert _version(db) == [migrate.HEAD]
    store = registry.RobotStore(f"sqlite:///{db}")
    assert store.names() == [] and store.generation() is not None
    store.dispose()


def test_a_registry_made_before_alembic_keeps_its_robots(tmp_path):
    db = tmp_path / "robots.db"
    shutil.copy(BEFORE, db)
    with sqlite3.connect(db) as c:
        before = c.execute("SELECT * FROM robots ORDER BY name").fetchall()
        assert not c.execute("SELECT name FROM sqlite_master WHERE name = 'alembic_version'").fetchall()
    store = registry.RobotStore(f"sqlite:///{db}")
    assert store.names() == ["arm_three", "arm_two"]
    assert ArmKinematics(describe("arm_three", store)).n == 3 and ArmKinematics(describe("arm_two", store)).n == 2
    store.dispose()
    with sqlite3.connect(db) as c:
        assert c.execute("SELECT * FROM robots ORDER BY name").fetchall() == before  # not a byte changed
        assert c.execute("SELECT generation FROM store_generation").fetchall() == [(2,)]
    assert _version(db) == [migrate.HEAD]


def test_the_older_schema_without_the_catalog_column_is_upgraded(tmp_path):
    """The tables as the first registry made them (no catalog column): 0002 adds it, and the store
    computes each row's catalog entry once."""
    db = tmp_path / "old.db"
    with sqlite3.connect(db) as c:
        c.executescript("""
            CREATE TABLE robots (name VARCHAR(64) NOT NULL PRIMARY KEY, format VARCHAR(8) NOT NULL,
                description TEXT NOT NULL, end_effector VARCHAR(256) NOT NULL, locked_joints TEXT NOT NULL,
                torque_limit TEXT, flange_offset TEXT, created_at FLOAT NOT NULL);
            CREATE TABLE store_generation (id INTEGER NOT NULL PRIMARY KEY, generation INTEGER NOT NULL);
            INSERT INTO store_generation VALUES (1, 7);
        """)
        c.execute("INSERT INTO robots VALUES ('old_arm', 'urdf', ?, 'tip', '{}', NULL, NULL, 1.0)", (chain_urdf(2),))
    store = registry.RobotStore(f"sqlite:///{db}")
    assert [e["name"] for e in store.catalogs()] == ["old_arm"] and ArmKinematics(store.get("old_arm")).n == 2
    store.dispose()
    assert _version(db) == [migrate.HEAD]
    with sqlite3.connect(db) as c:
        assert c.execute("SELECT name, description FROM robots").fetchall() == [("old_arm", chain_urdf(2))]
        assert c.execute("SELECT catalog IS NOT NULL FROM robots").fetchall() == [(1,)]


@pytest.mark.timeout(300)
def test_concurrent_first_start_on_sqlite(tmp_path):
    n = iter(range(1000))
    urls: list[str] = []

    def new():
        urls.append(f"sqlite:///{tmp_path / f'race{next(n)}.db'}")
        return urls[-1]

    r = first_start_race(new, trials=20)
    assert r["errors"] == 0, r["error_kinds"]
    engine = create_engine(urls[-1])
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == [migrate.HEAD]
        assert c.execute(text("SELECT count(*) FROM store_generation")).scalar_one() == 1
    engine.dispose()

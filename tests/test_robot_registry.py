"""The robot store (coopload/robots/store.py): SQLite by default, any SQLAlchemy URL; writes seen at
once by every other store on the same database; names checked; where the data dir is."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from coopload.robots import store as registry
from coopload.robots.description import validate
from coopload.robots.library import describe
from coopload.robots.kinematics import ArmKinematics

from .test_robot_descriptions import chain_urdf


def _desc(name: str, n: int = 2):
    return validate(name, "urdf", chain_urdf(n), "tip")[0]


def test_data_dir_and_url(tmp_path, monkeypatch):
    monkeypatch.delenv(registry.DATABASE_URL_ENV, raising=False)
    monkeypatch.setenv(registry.DATA_DIR_ENV, str(tmp_path / "env"))
    assert registry.data_dir(tmp_path / "explicit") == tmp_path / "explicit"
    assert registry.data_dir() == tmp_path / "env"
    assert registry.database_url() == f"sqlite:///{tmp_path / 'env' / 'robots.db'}"
    monkeypatch.delenv(registry.DATA_DIR_ENV)
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert registry.data_dir() == tmp_path / "state" / "coopload"  # the default is the state dir (issue 23)
    (tmp_path / "xdg" / "coopload").mkdir(parents=True)
    (tmp_path / "xdg" / "coopload" / "robots.db").touch()  # an earlier version's registry: used where it is
    assert registry.data_dir() == tmp_path / "xdg" / "coopload"
    monkeypatch.setenv("STATE_DIRECTORY", f"{tmp_path / 'systemd'}:{tmp_path / 'other'}")  # StateDirectory=
    assert registry.data_dir() == tmp_path / "systemd"
    monkeypatch.setenv(registry.DATABASE_URL_ENV, "sqlite:///" + str(tmp_path / "u.db"))
    assert registry.database_url() == "sqlite:///" + str(tmp_path / "u.db")


def test_add_get_remove_and_survive_a_restart(tmp_path):
    url = f"sqlite:///{tmp_path / 'robots.db'}"
    store = registry.RobotStore(url)
    store.add(_desc("arm_a"))
    assert store.names() == ["arm_a"] and store.get("arm_a").text == _desc("arm_a").text
    store.dispose()
    again = registry.RobotStore(url)  # a restart: a new engine on the same file
    got = again.get("arm_a")
    assert got.source == "user" and got.end_effector == "tip" and got.path is None
    assert again.remove("arm_a") is True and again.remove("arm_a") is False and again.get("arm_a") is None


def test_taken_names_and_bad_names(tmp_path):
    store = registry.RobotStore(f"sqlite:///{tmp_path / 'r.db'}")
    store.add(_desc("arm_a"))
    with pytest.raises(registry.NameTaken, match="already registered"):
        store.add(_desc("arm_a"))
    with pytest.raises(registry.NameTaken, match="bundled"):
        store.add(_desc("panda"))
    with pytest.raises(registry.BundledRobot):
        store.remove("iiwa14")
    checked = 0
    for bad in ("", "1arm", "a b", "../x", "a" * 65, "arm/1"):
        with pytest.raises(ValueError, match="name"):
            registry.check_name(bad)
        checked += 1
    assert checked == 6


def test_two_stores_see_each_others_writes_at_once(tmp_path):
    """Two workers = two engines on one database: an add, a replace (remove + add with other
    content) and a remove are each visible to the other at once, cache or not."""
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    a, b = registry.RobotStore(url), registry.RobotStore(url)
    assert b.get("shared") is None
    a.add(_desc("shared", 2))
    assert b.get("shared") is not None and ArmKinematics(b.get("shared")).n == 2
    assert b.get("shared") is b.get("shared")  # cached while nothing changes
    a.remove("shared")
    a.add(_desc("shared", 3))
    assert ArmKinematics(b.get("shared")).n == 3
    a.remove("shared")
    assert b.get("shared") is None


def test_concurrent_writers_one_winner(tmp_path):
    url = f"sqlite:///{tmp_path / 'race.db'}"
    stores = [registry.RobotStore(url) for _ in range(4)]
    desc = _desc("race")
    outcomes = []

    def add(s):
        try:
            s.add(desc)
            outcomes.append("ok")
        except registry.NameTaken:
            outcomes.append("taken")

    threads = [threading.Thread(target=add, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcomes) == ["ok", "taken", "taken", "taken"]


def test_describe_reads_the_store(tmp_path):
    store = registry.RobotStore(f"sqlite:///{tmp_path / 'd.db'}")
    store.add(_desc("mine"))
    d = describe("mine", store)
    assert d.source == "user" and describe("panda", store).source == "bundled"
    kin = ArmKinematics(d)
    st = kin.state(np.zeros(2))
    np.testing.assert_allclose(st.position, [0, 0, 0.5], atol=1e-12)  # two 0.2 m links, then the 0.1 m tip


def test_the_generation_table_serves_other_databases(tmp_path):
    """Without SQLite's data_version (any other database), the one-row generation table that every
    write bumps tells a store that its cache is stale."""
    url = f"sqlite:///{tmp_path / 'generic.db'}"
    a, b = registry.RobotStore(url), registry.RobotStore(url)
    for s in (a, b):
        _without_sqlite_watch(s)  # as on PostgreSQL & co.
    g0 = b.generation()
    a.add(_desc("g", 2))
    assert b.generation() == g0 + 1 and ArmKinematics(b.get("g")).n == 2
    a.remove("g")
    a.add(_desc("g", 3))
    assert b.generation() == g0 + 3 and ArmKinematics(b.get("g")).n == 3


def _without_sqlite_watch(store, keep_pragma: bool = False) -> None:
    """Turn off the store's WAL-index watch (and its data_version connection unless keep_pragma)."""
    with store._lock:
        store._shm.close()
        store._shm = None
        if not keep_pragma:
            store._version_cursor = None
            store._version_conn.close()
            store._version_conn = None


def _replace_rounds(a, b, rounds: int, checkpoint: bool) -> int:
    """``rounds`` replacements of one name through ``a`` (n = 2, 3, 2, ...), each seen at once by
    ``b``, whose cache is warm before each; returns how many were checked."""
    checked = 0
    for k in range(rounds):
        n = 2 + k % 2
        a.add(_desc("swap", n))
        assert b.get("swap") is b.get("swap")  # cached while nothing changes
        assert ArmKinematics(b.get("swap")).n == n
        if checkpoint:  # the WAL moved into the database and restarted: the next write must still show
            with a.engine.connect() as c:
                c.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        a.remove("swap")
        assert b.get("swap") is None
        checked += 1
    return checked


def test_the_wal_index_watch_sees_every_write(tmp_path):
    """The SQLite store watches the WAL-index header: adds, replacements and removes through another
    store are seen at once, also across WAL checkpoints; with the header unreadable, the
    data_version pragma serves."""
    url = f"sqlite:///{tmp_path / 'watch.db'}"
    a, b = registry.RobotStore(url), registry.RobotStore(url)
    assert b._shm is not None  # WAL mode: the header is mapped
    assert _replace_rounds(a, b, 6, checkpoint=False) == 6
    assert _replace_rounds(a, b, 4, checkpoint=True) == 4
    _without_sqlite_watch(b, keep_pragma=True)
    assert _replace_rounds(a, b, 3, checkpoint=True) == 3


_WRITER = """
import sys
from coopload.robots import store as registry
from tests.test_robot_registry import _desc
s = registry.RobotStore(sys.argv[1])
for line in sys.stdin:
    s.remove("other")
    s.add(_desc("other", int(line)))
    print("done", flush=True)
"""


def test_another_process_writes_are_seen_at_once(tmp_path):
    """Writes by another process (as by a second worker) invalidate this store's warm cache: each
    replacement is seen by the next lookup."""
    import subprocess
    import sys

    url = f"sqlite:///{tmp_path / 'procs.db'}"
    b = registry.RobotStore(url)
    assert b._shm is not None
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, cwd=str(Path(__file__).resolve().parents[1]))
    checked = 0
    try:
        for n in (2, 3, 4, 3):
            writer.stdin.write(f"{n}\n")
            writer.stdin.flush()
            assert writer.stdout.readline().strip() == "done"
            assert ArmKinematics(b.get("other")).n == n
            assert b.get("other") is b.get("other")
            checked += 1
    finally:
        writer.stdin.close()
        writer.wait(timeout=60)
    assert checked == 4 and writer.returncode == 0


def test_catalog_entries_are_robot_entries_as_built(tmp_path):
    # the store keeps entry_of's dict as it is (robots/ imports no schema): it must already be
    # GET /v1/robots' RobotEntry, for a bundled robot and a registered one
    from coopload.robots.library import bundled, catalog_entry
    from coopload.service.schemas.robots import RobotEntry

    store = registry.RobotStore(f"sqlite:///{tmp_path / 'robots.db'}")
    store.add(_desc("arm_e", 3))
    entries = [catalog_entry(d) for d in bundled().values()] + store.catalogs()
    assert len(entries) == len(bundled()) + 1
    for entry in entries:
        assert RobotEntry.model_validate(entry).model_dump() == entry, entry["name"]
    store.dispose()


def test_a_non_finite_catalog_number_is_refused_naming_it():
    from coopload.robots.description import DescriptionError

    desc, model = validate("arm_nan", "urdf", chain_urdf(2), "tip")
    model.effortLimit[0] = float("inf")
    with pytest.raises(DescriptionError) as err:
        registry._checked(desc, model)
    assert err.value.field == "description" and "joints.0.torque_limit" in err.value.message


def test_names_resolve_through_robot_sources():
    from coopload.robots.base import RobotSource
    from coopload.robots.bundled import BUNDLED
    from coopload.robots.library import UnknownRobot, describe as look_up, names

    class Lab:  # any other source: one robot
        def get(self, name):
            return _desc("lab_arm") if name == "lab_arm" else None

        def names(self):
            return ["lab_arm"]

    assert isinstance(BUNDLED, RobotSource) and isinstance(Lab(), RobotSource)
    assert look_up("lab_arm", among=(BUNDLED, Lab())).name == "lab_arm"
    assert look_up("panda", among=(Lab(), BUNDLED)).name == "panda"
    assert names(among=(BUNDLED, Lab())) == BUNDLED.names() + ["lab_arm"]
    with pytest.raises(UnknownRobot, match="lab_arm"):
        look_up("nope", among=(BUNDLED, Lab()))


def test_a_lookup_of_a_registered_robot_sends_no_statement(tmp_path):
    """The catalog serves lookups, lists and names; SQLite's change token (read from memory) makes
    another store's write cost one resync, then nothing again."""
    from sqlalchemy import event

    url = f"sqlite:///{tmp_path / 'quiet.db'}"
    a, b = registry.RobotStore(url), registry.RobotStore(url)
    a.add(_desc("quiet", 2))
    assert describe("quiet", b).name == "quiet"
    sent = []
    event.listen(b.engine, "before_cursor_execute", lambda _c, _cur, stmt, *x: sent.append(stmt))
    for _ in range(100):
        describe("quiet", b)
    assert b.names() == ["quiet"] and len(b.catalogs()) == 1 and sent == []
    a.add(_desc("other", 3))
    assert ArmKinematics(describe("other", b)).n == 3 and len(sent) >= 1  # the resync
    sent.clear()
    for _ in range(100):
        describe("quiet", b)
        describe("other", b)
    assert sent == []
    a.dispose()
    b.dispose()

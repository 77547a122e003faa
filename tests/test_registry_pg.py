"""The robot registry on PostgreSQL (a throwaway cluster, tests/conftest.py's ``postgres``): the store's
suite, the catalog kept current by LISTEN/NOTIFY with no database statement per lookup, two replicas
on one database, the database going down and coming back, and the concurrent first start."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
from sqlalchemy import event

from benchmarks.registry_bench import ROBOT, _allocation, _registration, first_start_race, outage
from coopload.http.local import server
from coopload.robots import migrate
from coopload.robots import store as registry
from coopload.robots.kinematics import ArmKinematics
from coopload.robots.library import describe

from .test_robot_registry import _desc


def _statements(store) -> list:
    sent: list = []
    event.listen(store.engine, "before_cursor_execute", lambda _c, _cur, stmt, *a: sent.append(stmt))
    return sent


def _until(check, timeout: float = 10.0):
    deadline = time.monotonic() + timeout
    while not check():
        assert time.monotonic() < deadline, "not within the timeout"
        time.sleep(0.005)


@pytest.mark.timeout(120)
def test_add_get_remove_names_and_a_restart(pg_url):
    store = registry.RobotStore(pg_url)
    assert store.engine.dialect.name == "postgresql" and store._listener.connected
    store.add(_desc("arm_a"))
    assert store.names() == ["arm_a"] and store.get("arm_a").text == _desc("arm_a").text
    assert [e["name"] for e in store.catalogs()] == ["arm_a"]
    with pytest.raises(registry.NameTaken, match="already registered"):
        store.add(_desc("ARM_A"))  # ignoring case
    with pytest.raises(registry.NameTaken, match="bundled"):
        store.add(_desc("panda"))
    store.dispose()
    again = registry.RobotStore(pg_url)
    assert again.get("arm_a").source == "user" and describe("arm_a", again).end_effector == "tip"
    assert again.remove("arm_a") is True and again.remove("arm_a") is False and again.get("arm_a") is None
    again.dispose()


@pytest.mark.timeout(120)
def test_another_store_is_notified_and_a_lookup_sends_no_statement(pg_url):
    """Two workers = two stores: each write reaches the other's catalog by NOTIFY; lookups of a
    registered robot (and the list) then send nothing to the database."""
    a, b = registry.RobotStore(pg_url), registry.RobotStore(pg_url)
    try:
        a.add(_desc("shared", 2))
        _until(lambda: "shared" in b._robots)
        sent = _statements(b)
        for _ in range(100):
            assert describe("shared", b).name == "shared"
        assert b.names() == ["shared"] and len(b.catalogs()) == 1
        assert sent == []
        a.remove("shared")
        a.add(_desc("shared", 3))
        _until(lambda: b._robots.get("shared") is not None and ArmKinematics(b._robots["shared"]).n == 3)
        a.remove("shared")
        _until(lambda: "shared" not in b._robots)
        assert b.get("shared") is None  # a miss asks the database once: not there
    finally:
        a.dispose()
        b.dispose()


@pytest.mark.timeout(120)
def test_a_robot_registered_elsewhere_is_found_before_its_notice(pg_url):
    a, b = registry.RobotStore(pg_url), registry.RobotStore(pg_url)
    try:
        b._listener.stop()  # no notices reach b: its catalog lacks the new robot ...
        a.add(_desc("fresh", 2))
        assert "fresh" not in b._robots
        assert describe("fresh", b).name == "fresh"  # ... and the lookup of a miss finds it
    finally:
        a.dispose()
        b.dispose()


@pytest.mark.timeout(120)
def test_concurrent_writers_one_winner(pg_url):
    stores = [registry.RobotStore(pg_url) for _ in range(4)]
    outcomes: list[str] = []
    try:
        for trial in range(5):
            desc, barrier = _desc(f"race{trial}"), threading.Barrier(len(stores))

            def add(s, desc=desc, barrier=barrier):
                barrier.wait()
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
        assert outcomes.count("ok") == 5 and outcomes.count("taken") == 15
    finally:
        for s in stores:
            s.dispose()


@pytest.mark.timeout(180)
def test_the_store_through_an_outage(postgres, pg_url):
    """Stopped: known robots from the catalog (no statement), writes RegistryUnavailable; started:
    the first write succeeds and the listener resyncs."""
    a, b = registry.RobotStore(pg_url), registry.RobotStore(pg_url)
    try:
        a.add(_desc("known", 2))
        _until(lambda: "known" in b._robots)
        postgres.stop("fast")
        sent = _statements(b)
        assert describe("known", b).name == "known" and b.names() == ["known"]
        assert sent == []
        for write in (lambda: a.add(_desc("new", 2)), lambda: a.remove("known")):
            with pytest.raises(registry.RegistryUnavailable, match="unreachable"):
                write()
        _until(lambda: not b._listener.connected)
        postgres.start()
        a.add(_desc("after", 2))  # the pool's broken connections are replaced, not used
        _until(lambda: b._listener.connected and "after" in b._robots)
    finally:
        postgres.start_if_down()
        a.dispose()
        b.dispose()


@pytest.mark.timeout(240)
def test_two_replicas_share_the_registry(pg_url, tmp_path):
    """Two ``coopload serve`` on one database: a robot registered on A allocates on B; removed on A,
    it is gone from B's list."""
    env = {"COOPLOAD_DATABASE_URL": pg_url}
    with server(1, env={**env, "COOPLOAD_DATA_DIR": str(tmp_path / "a")}, timeout=60) as a, \
            server(1, env={**env, "COOPLOAD_DATA_DIR": str(tmp_path / "b")}, timeout=60) as b, \
            httpx.Client(timeout=30) as http:
        ua, ub = f"http://127.0.0.1:{a.port}", f"http://127.0.0.1:{b.port}"
        assert http.post(f"{ua}/v1/robots", json=_registration(ROBOT)).status_code == 201
        r = http.post(f"{ub}/v1/allocate", json=_allocation(ROBOT))
        assert r.status_code == 200, r.text
        assert ROBOT in [e["name"] for e in http.get(f"{ub}/v1/robots?source=user").json()["robots"]]
        assert http.post(f"{ub}/v1/robots", json=_registration(ROBOT)).status_code == 409
        assert http.delete(f"{ua}/v1/robots/{ROBOT}").status_code == 204
        _until(lambda: http.get(f"{ub}/v1/robots?source=user").json()["robots"] == [])
        assert http.post(f"{ub}/v1/allocate", json=_allocation(ROBOT)).status_code == 422


@pytest.mark.timeout(300)
def test_the_database_going_down_and_coming_back(postgres, pg_url):
    """Live session and allocations with a registered robot go on through the outage; writes get 503
    and /readyz 503 with the reason; after the restart the first write is 201 and nothing failed."""
    try:
        fig = outage(postgres, pg_url, down_s=3.0)
    finally:
        postgres.start_if_down()
    print(fig)
    for phase in ("before", "down", "after"):
        assert set(fig["ticks"][phase]) == {"optimal"}, fig["ticks"]
        assert set(fig["allocations"][phase]) == {200}, fig["allocations"]
    assert fig["ticks"]["down"]["optimal"] >= 50 and fig["hits_down"] >= 1  # the collision seen while down
    assert [s for s, _ in fig["writes_down"]] == [503, 503]
    assert all("unreachable" in m for _, m in fig["writes_down"])
    assert fig["readyz_down"][0] == 503
    reasons = " ".join(fig["readyz_down"][1]["reasons"])
    assert "robot registry" in reasons and "503" in reasons
    assert fig["first_write_after_restart"] == 201 and fig["allocation_with_robot_registered_after"] == 200
    assert fig["readyz_up_after_s"] < 10


@pytest.mark.timeout(300)
def test_concurrent_first_start_on_an_empty_database(postgres):
    """20 trials: two processes open the store on an empty database at once; none fails, and the
    schema is at alembic's head once."""
    urls: list[str] = []

    def new():
        urls.append(postgres.new_database())
        return urls[-1]

    r = first_start_race(new, trials=20)
    assert r["errors"] == 0, r
    from sqlalchemy import create_engine, text

    engine = create_engine(urls[-1])
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == [migrate.HEAD]
        assert c.execute(text("SELECT count(*) FROM store_generation")).scalar_one() == 1
    engine.dispose()


@pytest.mark.timeout(120)
def test_a_store_without_a_listener_sees_writes_by_the_generation_table(pg_url):
    """A short-lived store (``listen=False``: a CLI command) has no thread; each lookup reads the
    generation table, so another store's write is seen at once."""
    a, b = registry.RobotStore(pg_url), registry.RobotStore(pg_url, listen=False)
    try:
        assert b._listener is None
        a.add(_desc("gen", 2))
        assert ArmKinematics(b.get("gen")).n == 2
        a.remove("gen")
        assert b.get("gen") is None and b.names() == []
    finally:
        a.dispose()
        b.dispose()

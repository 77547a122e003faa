"""Issue 18 ("safe at the edges"), the robot items, on a real ``coopload serve`` (coopload/http/local.py):
descriptions capped (elements, sites, geoms, bytes) and the store capped (COOPLOAD_MAX_ROBOTS);
lists and lookups served from the entry stored at registration (no model built), rows from
before migrated once; every number parsed strictly; a one-joint arm allocates; names compared
ignoring case and cut short where echoed; the CLI's errors."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest
from typer.testing import CliRunner

from coopload.robots import library
from coopload.robots import store as registry
from coopload.robots.description import MAX_DESCRIPTION_BYTES, MAX_ELEMENTS, MAX_GEOMS, MAX_SITES, validate
from coopload.http.local import _coopload, serve

from .test_robot_descriptions import MJCF_ARM, chain_urdf

ROOT = Path(__file__).resolve().parents[1]
IIWA = (ROOT / "src" / "coopload" / "robots" / "models" / "iiwa14.xml").read_text()


def _sites(n: int) -> str:
    """The bundled iiwa14 with n more <site> elements on its last link (n + 1 sites in all)."""
    return IIWA.replace('<site name="flange"', "".join(f'<site name="s{i}"/>' for i in range(n))
                        + '<site name="flange"', 1)


def _mjcf(name: str, text: str, ee: str = "flange") -> dict:
    return {"name": name, "format": "mjcf", "description": text, "end_effector": ee}


def _urdf(name: str, text: str, ee: str = "tip", **over) -> dict:
    return {"name": name, "format": "urdf", "description": text, "end_effector": ee, **over}


def _allocate(robot: str, n: int) -> dict:
    q = [0.3, -0.4, 0.2, 0.5, -0.1, 0.2, 0.1][:n]
    return {"object_position": [0.0, 0.0, 0.6], "desired_wrench": {"force": [0, 0, 5.0], "torque": [0, 0, 0]},
            "arms": [{"robot": robot, "q": q, "base": {"position": [-0.3, 0, 0]}},
                     {"robot": robot, "q": q, "base": {"position": [0.3, 0, 0], "orientation": [0, 0, 0, 1]}}]}


class Server:
    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"

    def __getattr__(self, method):
        return lambda path, **kw: httpx.request(method.upper(), self.base + path, timeout=30, **kw)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = tmp_path_factory.mktemp("edges")
    with serve(env={registry.DATA_DIR_ENV: str(data)}, args=("--data-dir", str(data)), timeout=60) as port:
        yield Server(port)


def _refused(r, field: str, *words: str) -> str:
    assert r.status_code == 422, (r.status_code, r.text[:300])
    detail = r.json()["detail"][0]
    assert detail["field"] == field and all(w in detail["message"] for w in words), detail
    return detail["message"]


# -- item 1: caps; lists from the stored entries ---------------------------------------------------


@pytest.mark.timeout(120)
def test_descriptions_over_a_cap_get_422_naming_it(server):
    geoms = IIWA.replace('<site name="flange"', '<geom type="sphere" size="0.01"/>' * (MAX_GEOMS + 1)
                         + '<site name="flange"', 1)
    elements = IIWA.replace("</worldbody>", '<body><inertial mass="1" diaginertia="1 1 1"/></body>' * 2600
                            + "</worldbody>")
    cases = [(_sites(MAX_SITES), f"{MAX_SITES + 1} <site> elements; at most {MAX_SITES} (MAX_SITES)"),
             (geoms, f"at most {MAX_GEOMS} (MAX_GEOMS)"),
             (_sites(19000), f"at most {MAX_ELEMENTS} (MAX_ELEMENTS)"),
             (elements, f"at most {MAX_ELEMENTS} (MAX_ELEMENTS)")]
    for i, (text, words) in enumerate(cases):
        _refused(server.post("/v1/robots", json=_mjcf(f"big{i}", text)), "description", words)
    big = _sites(MAX_SITES).replace("<!--", "<!--" + " " * MAX_DESCRIPTION_BYTES, 1)
    r = server.post("/v1/robots", json=_mjcf("bytes", big))
    assert r.status_code in (413, 422) and str(MAX_DESCRIPTION_BYTES) in r.text, r.text[:300]
    at_cap = server.post("/v1/robots", json=_mjcf("at_cap", _sites(MAX_SITES - 1)))
    assert at_cap.status_code == 201, at_cap.text[:300]
    assert len(at_cap.json()["frames"]) >= MAX_SITES
    assert [e["name"] for e in server.get("/v1/robots?source=user").json()["robots"]] == ["at_cap"]
    assert server.delete("/v1/robots/at_cap").status_code == 204


@pytest.mark.timeout(180)
def test_lists_and_lookups_build_no_model_and_the_store_is_capped(tmp_path):
    """The stored entry serves GET: with every stored description text replaced by garbage behind the
    server's back, lists and lookups still answer the entries given at registration, after a restart
    too. COOPLOAD_MAX_ROBOTS=3: the fourth robot gets 413 naming the cap, until one is removed."""
    env = {registry.DATA_DIR_ENV: str(tmp_path), registry.MAX_ROBOTS_ENV: "3"}
    with serve(env=env, args=("--data-dir", str(tmp_path)), timeout=60) as port:
        s = Server(port)
        entries = {}
        for i in range(3):
            r = s.post("/v1/robots", json=_urdf(f"c{i}", chain_urdf(i + 1)))
            assert r.status_code == 201, r.text
            entries[f"c{i}"] = r.json()
        full = s.post("/v1/robots", json=_urdf("c3", chain_urdf(2)))
        assert full.status_code == 413 and full.json()["detail"] == [{"field": "(store)", "message": (
            "the store holds 3 robots; at most 3 (COOPLOAD_MAX_ROBOTS): remove one first")}]
        assert s.get("/v1/robots/c3").status_code == 404  # nothing stored
        assert s.delete("/v1/robots/c0").status_code == 204
        assert s.post("/v1/robots", json=_urdf("c3", chain_urdf(2))).status_code == 201
        entries["c3"] = s.get("/v1/robots/c3").json()
        del entries["c0"]
    with sqlite3.connect(tmp_path / "robots.db") as db:
        db.execute("UPDATE robots SET description = '<robot name=\"broken\"><link name=\"x\"/></robot>'")
    with serve(env=env, args=("--data-dir", str(tmp_path)), timeout=60) as port:
        s = Server(port)
        listed = s.get("/v1/robots?source=user").json()["robots"]
        assert {e["name"]: e for e in listed} == entries
        assert s.get("/v1/robots/c1").json() == entries["c1"]
        assert s.get("/v1/robots").json()["robots"][0]["name"] == "iiwa14"


def _old_store(path: Path, rows: list[dict]) -> None:
    """A store as the version before the catalog column wrote it."""
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE robots (name VARCHAR(64) PRIMARY KEY, format VARCHAR(8) NOT NULL, description TEXT "
                   "NOT NULL, end_effector VARCHAR(256) NOT NULL, locked_joints TEXT NOT NULL, torque_limit TEXT, "
                   "flange_offset TEXT, created_at FLOAT NOT NULL)")
        db.execute("CREATE TABLE store_generation (id INTEGER PRIMARY KEY, generation INTEGER NOT NULL)")
        db.execute("INSERT INTO store_generation VALUES (1, 0)")
        for r in rows:
            db.execute("INSERT INTO robots VALUES (?, ?, ?, ?, '{}', ?, NULL, 0)",
                       (r["name"], r["format"], r["text"], r["ee"], r.get("torque_limit")))


@pytest.mark.timeout(180)
def test_rows_from_before_the_catalog_are_migrated_once(tmp_path):
    """A good old row gets its entry (and allocates); an old row today's caps refuse (19,000 sites)
    is kept, left out of the list, and answered 422 saying why; entries are written once."""
    good = validate("old_chain", "urdf", chain_urdf(2, effort=False), "tip", torque_limit=[30.0, 20.0])[0]
    _old_store(tmp_path / "robots.db", [
        {"name": "old_chain", "format": "urdf", "text": good.text, "ee": "tip", "torque_limit": "[30.0, 20.0]"},
        {"name": "old_sites", "format": "mjcf", "text": _sites(19000), "ee": "flange"}])
    env = {registry.DATA_DIR_ENV: str(tmp_path)}
    with serve(env=env, args=("--data-dir", str(tmp_path)), timeout=90) as port:
        s = Server(port)
        assert [e["name"] for e in s.get("/v1/robots?source=user").json()["robots"]] == ["old_chain"]
        entry = s.get("/v1/robots/old_chain").json()
        assert [j["torque_limit"] for j in entry["joints"]] == [30, 20] and entry["mass_kg"] == pytest.approx(2.0)
        _refused(s.get("/v1/robots/old_sites"), "name", "'old_sites' was registered before the current checks",
                 "MAX_ELEMENTS", "remove it and register it again")
        _refused(s.post("/v1/allocate", json=_allocate("old_sites", 7)), "arms.0.robot", "remove it")
        assert s.post("/v1/allocate", json=_allocate("old_chain", 2)).status_code == 200
    with sqlite3.connect(tmp_path / "robots.db") as db:
        rows = dict(db.execute("SELECT name, catalog FROM robots").fetchall())
    assert set(rows) == {"old_chain", "old_sites"}  # nothing lost
    assert json.loads(rows["old_chain"])["joints"][0]["torque_limit"] == 30
    assert "MAX_ELEMENTS" in json.loads(rows["old_sites"])["refused"]["message"]
    store = registry.RobotStore(f"sqlite:///{tmp_path / 'robots.db'}")  # a second open computes nothing
    try:
        gen = store.generation()
        store._migrate()
        assert store.generation() == gen
    finally:
        store.dispose()


def test_the_model_cache_is_bounded_by_memory(monkeypatch):
    """Budget for about one model: only the newest stays; a larger one keeps them all."""
    descs = [validate(f"m{n}", "urdf", chain_urdf(n), "tip")[0] for n in (2, 3, 4)]
    one = library.model_bytes(library.reduce_model(library._load_full(descs[-1]), descs[-1]))
    try:
        for budget_mb, kept in ((one * 1.5 / 2**20, [descs[-1]]), (64, descs)):
            monkeypatch.setenv(library.MODEL_CACHE_ENV, repr(budget_mb))
            library._models.clear()
            for d in descs:
                library.pinocchio_model(d)
            assert [k for k in library._models] == [d.key for d in kept]
            assert sum(b for _, b in library._models.values()) <= library.cache_budget()
    finally:
        library._models.clear()


# -- item 2: numbers parsed strictly ------------------------------------------------------------------

_MJ1 = MJCF_ARM.replace('actuatorfrcrange="-30 30"', 'actuatorfrcrange="{}"')
_CHAIN = chain_urdf(2)
NUMBERS = [  # (description, format, words the message holds...)
    *[(_MJ1.format(v), "mjcf", "<joint name='j1'> actuatorfrcrange=")
      for v in ("-inf inf", "x y", "-30", "", "nan nan", "1_0 20", "0x10 20", "-30 30 40")],
    (_MJ1.format("30 -30"), "mjcf", "<joint name='j1'> actuatorfrcrange: its first number > its second"),
    (_MJ1.format("-1e12 1e12"), "mjcf", "<joint name='j1'> actuatorfrcrange='-1e12 1e12': every number must be "
     "finite and within +-1e+09"),
    (_MJ1.format("-1e-9 1e-9"), "mjcf", "<joint name='j1'> effort", "is 1e-09; must be in [1e-06, 1e+09]"),
    (MJCF_ARM.replace('range="-2 2"', 'range="2 -2"', 1), "mjcf", "<joint name='j1'> range"),
    (MJCF_ARM.replace('mass="1"', 'mass="0"'), "mjcf", "<body name='b1'> <inertial> mass=0: a mass must be > 0"),
    (MJCF_ARM.replace('diaginertia="0.01 0.01 0.01"', 'diaginertia="0.01 -0.01 0.01"'), "mjcf", "positive-definite"),
    (MJCF_ARM.replace('pos="0 0 0.3"', 'pos="0 0 inf"'), "mjcf", "<body name='b2'> pos="),
    (MJCF_ARM.replace('axis="0 0 1"', 'axis="0 0"'), "mjcf", "<joint name='j1'> axis="),
    (_CHAIN.replace('effort="50"', 'effort="inf"', 1), "urdf", "<joint name='j1'> <limit> effort="),
    (_CHAIN.replace('effort="50"', 'effort="1e12"', 1), "urdf", "<joint name='j1'> <limit> effort='1e12'"),
    (_CHAIN.replace('effort="50"', 'effort="1e-9"', 1), "urdf", "<joint name='j1'> effort", "must be in [1e-06"),
    (_CHAIN.replace('velocity="1"', 'velocity="-1"', 1), "urdf", "<joint name='j1'> <limit> velocity=-1"),
    (_CHAIN.replace('lower="-2" upper="2"', 'lower="2" upper="-2"', 1), "urdf", "lower > upper"),
    (_CHAIN.replace('<mass value="1.0"/>', '<mass value="1.0e400"/>', 1), "urdf", "<link name='l1'> <mass> value="),
    (_CHAIN.replace('ixx="0.01"', 'ixx="-0.01"', 1), "urdf", "<link name='l1'> <inertia>"),
    (_CHAIN.replace('<origin xyz="0 0 0.2"/>', '<origin xyz="0 0.2"/>', 1), "urdf", "<joint name='j1'> <origin> xyz="),
    (_CHAIN.replace('<origin xyz="0 0 0.2"/>', '<origin xyz="0 0 0.2" rpy="nan 0 0"/>', 1), "urdf",
     "<joint name='j1'> <origin> rpy="),
    (_CHAIN.replace('<inertia ', '<inertia ixy="x" ', 1).replace('ixy="0" ', "", 1), "urdf", "<inertia> ixy="),
]


@pytest.mark.timeout(120)
def test_every_number_is_parsed_strictly(server):
    """Each bad number: 422 naming the element and the attribute, nothing stored; capacity and
    allocation keep working."""
    checked = 0
    for i, (text, fmt, *words) in enumerate(NUMBERS):
        body = (_mjcf if fmt == "mjcf" else _urdf)(f"num{i}", text, "tip")
        message = _refused(server.post("/v1/robots", json=body), "description", *words)
        assert len(message) < 300, message
        checked += 1
    assert checked == len(NUMBERS) == 26
    assert server.get("/v1/robots?source=user").json()["robots"] == []
    assert server.post("/v1/robots", json=_mjcf("num_ok", MJCF_ARM, "tip")).status_code == 201
    entry = server.get("/v1/robots/num_ok").json()
    assert [j["torque_limit"] for j in entry["joints"]] == [30, 20]
    cap = server.post("/v1/capacity", json={**_allocate("num_ok", 2), "disturbed": "arm1"})
    assert cap.status_code == 200, cap.text[:300]
    assert server.post("/v1/allocate", json=_allocate("num_ok", 2)).status_code == 200
    assert server.delete("/v1/robots/num_ok").status_code == 204


# -- item 3: one free joint ---------------------------------------------------------------------------

ONE_HINGE_MJCF = ('<mujoco model="one"><compiler angle="radian"/><worldbody><body name="b1">'
                  '<joint name="j1" type="hinge" axis="0 1 0" range="-2 2" actuatorfrcrange="-40 40"/>'
                  '<inertial pos="0.1 0 0" mass="2" diaginertia="0.01 0.01 0.01"/>'
                  '<site name="tip" pos="0.3 0 0"/></body></worldbody></mujoco>')


@pytest.mark.timeout(120)
def test_a_one_joint_arm_registers_and_allocates(server, tmp_path):
    """A one-hinge URDF, a one-hinge MJCF and a 2-joint arm with one locked: 201 with n_joints 1; an
    allocation with two of them answers tau = J^T F + b per arm (checked by hand: one column); the
    capacity query too; and the CLI registers the same file."""
    bodies = {"one_urdf": _urdf("one_urdf", chain_urdf(1)), "one_mjcf": _mjcf("one_mjcf", ONE_HINGE_MJCF, "tip"),
              "one_locked": _urdf("one_locked", chain_urdf(2), locked_joints={"j2": 0.4})}
    for name, body in bodies.items():
        r = server.post("/v1/robots", json=body)
        assert r.status_code == 201, (name, r.text[:300])
        assert r.json()["n_joints"] == 1 and len(r.json()["joints"]) == 1
        res = server.post("/v1/allocate", json=_allocate(name, 1))
        assert res.status_code == 200, (name, res.text[:300])
        arms = res.json()["arms"]
        assert all(len(a["torque"]) == 1 for a in arms)
        from coopload.robots.kinematics import ArmKinematics, pose_matrix

        desc = validate(name, body["format"], body["description"], body["end_effector"],
                        body.get("locked_joints"))[0]
        for arm, req in zip(arms, _allocate(name, 1)["arms"]):
            base = req["base"]
            pose = pose_matrix(base["position"], base.get("orientation", [1, 0, 0, 0]))
            st = ArmKinematics(desc, pose).state(req["q"])
            f = np.array(arm["wrench"]["force"] + arm["wrench"]["torque"])
            assert st.jacobian.shape == (6, 1)
            np.testing.assert_allclose(arm["torque"], st.jacobian.T @ f + st.bias, rtol=1e-6, atol=1e-9)
        cap = server.post("/v1/capacity", json={**_allocate(name, 1), "disturbed": "arm1"})
        assert cap.status_code == 200, (name, cap.text[:300])
        assert server.delete(f"/v1/robots/{name}").status_code == 204
    from coopload.cli.main import app

    f = tmp_path / "one.urdf"
    f.write_text(chain_urdf(1))
    r = CliRunner().invoke(app, ["robots", "add", str(f), "--name", "one", "--end-effector", "tip",
                                 "--data-dir", str(tmp_path / "data")])
    assert r.exit_code == 0 and json.loads(r.stdout)["n_joints"] == 1, (r.stdout, r.stderr)


# -- item 4: names ---------------------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_names_are_compared_ignoring_case_and_cut_short_when_echoed(server):
    r = server.post("/v1/robots", json=_urdf("Panda", _CHAIN))
    assert r.status_code == 409 and r.json()["detail"][0] == {
        "field": "name", "message": "'Panda' is the bundled robot 'panda' (names are compared ignoring case)"}
    assert server.post("/v1/robots", json=_urdf("Chain", _CHAIN)).status_code == 201
    r = server.post("/v1/robots", json=_urdf("CHAIN", _CHAIN))
    assert r.status_code == 409 and "'CHAIN' is already registered as 'Chain'" in r.json()["detail"][0]["message"]
    huge = "x" * 12000
    for r in (server.get(f"/v1/robots/{huge}"), server.delete(f"/v1/robots/{huge}")):
        assert r.status_code == 404 and len(r.content) < 1000, (r.status_code, len(r.content))
        assert "'xxxxxxxx" in r.json()["detail"][0]["message"] and "(12000 characters)" in r.text
    r = server.post("/v1/allocate", json=_allocate(huge, 2))
    assert r.status_code == 422 and len(r.content) < 1000 and r.json()["detail"][0]["field"] == "arms.0.robot"
    msg = server.get("/v1/robots/nope").json()["detail"][0]["message"]
    assert msg.startswith("unknown robot 'nope'; available: iiwa14, panda") and "Chain" in msg
    assert server.delete("/v1/robots/Chain").status_code == 204


def test_unknown_robot_messages_list_at_most_twenty_names():
    err = library.UnknownRobot("y" * 5000, [f"r{i}" for i in range(1000)])
    text = str(err)
    assert len(text) < 400 and "(5000 characters)" in text and text.endswith(", r19, ... (980 more)")


# -- item 5: the CLI ----------------------------------------------------------------------------------------


@pytest.mark.timeout(120)
def test_the_cli_refuses_bad_files_with_exit_2_and_no_traceback(tmp_path):
    cases = {"frc.xml": (_MJ1.format("-inf inf"), "error: description: <joint name='j1'> actuatorfrcrange="),
             "sites.xml": (_sites(MAX_SITES), "error: description: "),
             "notxml.urdf": ("<robot", "error: description: not well-formed XML"),
             "mass.urdf": (_CHAIN.replace('<mass value="1.0"/>', '<mass value="-1"/>', 1),
                           "error: description: <link name='l1'> <mass> value=-1")}
    for name, (text, start) in cases.items():
        f = tmp_path / name
        f.write_text(text)
        ee = "flange" if name == "sites.xml" else "tip"
        proc = subprocess.run([*_coopload(), "robots", "add", str(f), "--name", "x",
                               "--end-effector", ee, "--data-dir", str(tmp_path / "data")],
                              capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert proc.returncode == 2 and proc.stderr.startswith(start), (name, proc.stderr[-500:])
        assert "Traceback" not in proc.stderr and len(proc.stderr) < 400, (name, proc.stderr[-500:])


@pytest.mark.timeout(120)
def test_bad_cap_settings_stop_the_start(tmp_path):
    """A bad COOPLOAD_MAX_ROBOTS or COOPLOAD_MODEL_CACHE_MB: `coopload serve` exits 2 naming it, before
    any worker starts."""
    from benchmarks.api_latency import free_port

    for var, value, words in ((registry.MAX_ROBOTS_ENV, "many", "not an integer"),
                              (registry.MAX_ROBOTS_ENV, "0", "must be >= 1"),
                              (library.MODEL_CACHE_ENV, "nan", "must be > 0")):
        proc = subprocess.run([*_coopload(), "serve", "--port", str(free_port()), "--data-dir", str(tmp_path)],
                              env={**os.environ, var: value}, capture_output=True, text=True,
                              timeout=60, cwd=ROOT)
        assert proc.returncode == 2 and f"{var}='{value}': {words}" in proc.stderr, (var, proc.stderr[-500:])
        assert "Traceback" not in proc.stderr


def test_a_one_joint_arm_streams_in_a_session(tmp_path):
    """Session ticks with two one-hinge arms: each answers one torque, J^T F + b."""
    from coopload.robots.kinematics import ArmKinematics, pose_matrix
    from coopload.service.schemas.robots import RobotRegistration
    from coopload.streaming.session import Session

    store = registry.configure(tmp_path)
    try:
        registry.register(RobotRegistration.model_validate(_urdf("one_s", chain_urdf(1))), store)
        bases = [{"position": [-0.3, 0, 0]}, {"position": [0.3, 0, 0], "orientation": [0, 0, 0, 1]}]
        s = Session({"arms": [{"name": f"a{i}", "robot": "one_s", "base": b} for i, b in enumerate(bases)]})
        for k in range(3):
            r = s.step({"seq": k, "t": 0.01 * k, "object_position": [0, 0, 0.6],
                        "desired_wrench": {"force": [0, 0, 5.0], "torque": [0, 0, 0]},
                        "arms": [{"q": [0.3], "dq": [0.0], "tau": [0.0]}] * 2})
            assert len(r.arms) == 2
            for arm, b in zip(r.arms, bases):
                st = ArmKinematics("one_s", pose_matrix(b["position"], b.get("orientation", [1, 0, 0, 0]))).state([0.3])
                assert arm.torque.shape == (1,)
                np.testing.assert_allclose(arm.torque, st.jacobian.T @ arm.wrench + st.bias, rtol=1e-9, atol=1e-9)
    finally:
        registry.configure()

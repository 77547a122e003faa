"""Untrusted robot descriptions (issue 10, item 2): every hostile one gets 422 naming the field, in
under 1 s, and an XML bomb costs no memory; good ones are stripped of geometry and build the same
dynamics as the bundled files."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from coopload.robots import store as registry
from coopload.robots.description import MAX_DESCRIPTION_BYTES, DescriptionError, validate
from coopload.robots.library import bundled
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.http.app import create_app

INERTIAL = ('<inertial><origin xyz="0 0 0.05"/><mass value="1.0"/>'
            '<inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>')


def chain_urdf(n: int = 2, *, effort: bool = True, inertial: bool = True, visual: str = "",
               joint_type: str = "revolute") -> str:
    """A serial arm of n revolute joints along z, links 0.2 m apart, a 'tip' link at the end."""
    parts = ['<robot name="chain"><link name="base"/>']
    parent = "base"
    for i in range(1, n + 1):
        parts.append(f'<link name="l{i}">{INERTIAL if inertial else ""}{visual}</link>')
        eff = ' effort="50"' if effort else ""
        lim = f'<limit lower="-2" upper="2" velocity="1"{eff}/>'
        parts.append(f'<joint name="j{i}" type="{joint_type}"><parent link="{parent}"/><child link="l{i}"/>'
                     f'<origin xyz="0 0 0.2"/><axis xyz="{"0 0 1" if i % 2 else "0 1 0"}"/>{lim}</joint>')
        parent = f"l{i}"
    parts.append(f'<link name="tip"/><joint name="tip_joint" type="fixed"><parent link="{parent}"/>'
                 '<child link="tip"/><origin xyz="0 0 0.1"/></joint></robot>')
    return "".join(parts)


MJCF_ARM = ('<mujoco model="m"><compiler angle="radian"/><worldbody><body name="b1">'
            '<joint name="j1" type="hinge" axis="0 0 1" range="-2 2" actuatorfrcrange="-30 30"/>'
            '<inertial pos="0 0 0.1" mass="1" diaginertia="0.01 0.01 0.01"/>'
            '<body name="b2" pos="0 0 0.3"><joint name="j2" type="hinge" axis="0 1 0" range="-2 2" '
            'actuatorfrcrange="-20 20"/><inertial pos="0 0 0.1" mass="0.5" diaginertia="0.005 0.005 0.005"/>'
            '<site name="tip" pos="0 0 0.2"/></body></body></worldbody></mujoco>')

LAUGHS = ('<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">'
          + "".join(f'<!ENTITY lol{i} "{("&lol%s;" % ("" if i == 1 else i - 1)) * 10}">' for i in range(1, 10))
          + ']><robot name="x"><link name="&lol9;"/></robot>')

QUADRATIC = ('<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "' + "x" * 50000 + '">]><robot name="r">'
             + "&a;" * 20000 + "</robot>")
XI = 'xmlns:xi="http://www.w3.org/2001/XInclude"'


def nested(tag: str, depth: int, root: str = "robot") -> str:
    """An XML depth bomb: ``depth`` nested <tag> elements."""
    return f'<{root} name="r">' + f"<{tag}>" * depth + f"</{tag}>" * depth + f"</{root}>"


def mjcf_chain(n: int) -> str:
    """An MJCF chain of n nested bodies, one hinge each."""
    body = ('<body name="b{i}" pos="0 0 0.1"><joint name="j{i}" type="hinge" actuatorfrcrange="-1 1"/>'
            '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>')
    return ('<mujoco><worldbody>' + "".join(body.format(i=i) for i in range(n)) + '<site name="tip"/>'
            + "</body>" * n + "</worldbody></mujoco>")


def _mjcf(**over):
    return {"format": "mjcf", "end_effector": "tip", **over}


def _asset(xml: str) -> str:
    return MJCF_ARM.replace("<worldbody>", xml + "<worldbody>")


def _compiler(attrs: str) -> str:
    return MJCF_ARM.replace('<compiler angle="radian"/>', f'<compiler angle="radian" {attrs}/>')


#: (case, body overrides, expected field, a word of the message)
HOSTILE = [
    ("billion laughs", {"description": LAUGHS}, "description", "DTD"),
    ("external entity", {"description": '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY x SYSTEM '
                         '"file:///etc/passwd">]><robot name="r">&x;</robot>'}, "description", "entities"),
    ("external DTD", {"description": '<!DOCTYPE robot SYSTEM "http://127.0.0.1:9/x.dtd"><robot name="r"/>'},
     "description", "DTD"),
    ("MJCF include", {"format": "mjcf", "end_effector": "tip",
                      "description": MJCF_ARM.replace("<worldbody>", '<include file="/etc/passwd"/><worldbody>')},
     "description", "include"),
    ("mesh absolute path", {"description": chain_urdf(visual='<visual><geometry><mesh filename="/etc/passwd"/>'
                                                              '</geometry></visual>')}, "description", "file"),
    ("mesh parent path", {"description": chain_urdf(visual='<collision><geometry><mesh filename="../../x.stl"/>'
                                                            '</geometry></collision>')}, "description", "file"),
    ("mesh file URI", {"description": chain_urdf(visual='<visual><geometry><mesh filename="file:///etc/hosts"/>'
                                                         '</geometry></visual>')}, "description", "file"),
    ("MJCF mesh asset", {"format": "mjcf", "end_effector": "tip", "description": MJCF_ARM.replace(
        "<worldbody>", '<asset><mesh name="m" file="/etc/passwd"/></asset><worldbody>')}, "description", "file"),
    ("MJCF meshdir", {"format": "mjcf", "end_effector": "tip", "description": MJCF_ARM.replace(
        '<compiler angle="radian"/>', '<compiler angle="radian" meshdir="/etc"/>')}, "description", "file"),
    ("missing inertial (URDF)", {"description": chain_urdf(inertial=False)}, "description", "inertial"),
    ("missing inertial (MJCF)", {"format": "mjcf", "end_effector": "tip", "description": MJCF_ARM.replace(
        '<inertial pos="0 0 0.1" mass="0.5" diaginertia="0.005 0.005 0.005"/>', "")}, "description", "inertial"),
    ("missing effort (URDF)", {"description": chain_urdf(effort=False)}, "torque_limit", "effort"),
    ("missing effort (MJCF)", {"format": "mjcf", "end_effector": "tip",
                               "description": MJCF_ARM.replace(' actuatorfrcrange="-20 20"', "")},
     "torque_limit", "effort"),
    ("unknown end effector", {"end_effector": "hand"}, "end_effector", "hand"),
    ("too many joints", {"description": chain_urdf(13)}, "description", "at most 12"),
    ("not XML", {"description": "this is { not xml"}, "description", "XML"),
    ("wrong format", {"format": "urdf", "description": MJCF_ARM}, "format", "mujoco"),
    ("unknown locked joint", {"locked_joints": {"nope": 0.0}}, "locked_joints.nope", "nope"),
    ("torque_limit length", {"torque_limit": [10.0, 10.0, 10.0]}, "torque_limit", "3 entries"),
    ("floating joint", {"description": chain_urdf(joint_type="floating")}, "description", "revolute"),
    ("Pinocchio cannot build", {"description": chain_urdf().replace('<parent link="l1"/>', '<parent link="zz"/>')},
     "description", "Pinocchio"),
    ("over the size cap", {"description": chain_urdf() + " " * MAX_DESCRIPTION_BYTES}, "description", "at most"),
    ("bad name", {"name": "../etc"}, "name", "pattern"),
    # entity expansion, inclusion, file references
    ("quadratic blowup", {"description": QUADRATIC}, "description", "DTD"),
    ("XInclude (URDF)", {"description": chain_urdf().replace(
        '<link name="base"/>', f'<link name="base"/><xi:include {XI} href="/etc/passwd" parse="text"/>')},
     "description", "XInclude"),
    ("XInclude (MJCF)", _mjcf(description=_asset(f'<xi:include {XI} href="robot.xml"/>')), "description", "XInclude"),
    ("namespaced include", _mjcf(description=_asset('<m:include xmlns:m="urn:x" file="other.xml"/>')),
     "description", "include"),
    ("MJCF hfield file", _mjcf(description=_asset('<asset><hfield name="h" file="/etc/passwd"/></asset>')),
     "description", "file"),
    ("MJCF skin file", _mjcf(description=_asset('<deformable><skin file="/etc/shadow"/></deformable>')),
     "description", "file"),
    ("MJCF texture fileright", _mjcf(description=_asset(
        '<asset><texture name="t" type="cube" fileright="file:///etc/passwd"/></asset>')), "description", "file"),
    ("MJCF texturedir", _mjcf(description=_compiler('texturedir="/etc"')), "description", "file"),
    ("MJCF assetdir", _mjcf(description=_compiler('assetdir="~/"')), "description", "file"),
    ("MJCF meshdir parent", _mjcf(description=_compiler('meshdir="../../"')), "description", "file"),
    ("package:// escaping", {"description": chain_urdf(
        visual='<visual><geometry><mesh filename="package://p/../../../etc/passwd"/></geometry></visual>')},
     "description", "file"),
    ("URDF texture", {"description": chain_urdf().replace(
        '<link name="base"/>', '<material name="m"><texture filename="/etc/passwd"/></material><link name="base"/>')},
     "description", "file"),
    ("URDF plugin library", {"description": chain_urdf().replace(
        "</robot>", '<gazebo><plugin name="p" filename="/usr/lib/libx.so"/></gazebo></robot>')}, "description", "file"),
    # size: depth, counts, attribute values
    ("depth bomb (4000 deep)", {"description": nested("a", 4000)}, "description", "nested"),
    ("depth bomb (nested links)", {"description": nested("link", 3000)}, "description", "nested"),
    ("depth bomb (MJCF bodies)", _mjcf(description=mjcf_chain(1000)), "description", "nested"),
    ("element bomb (70000 deep)", {"description": nested("a", 70000)}, "description", "elements"),
    ("100k deep (over the size cap)", {"description": nested("a", 100000)}, "description", "at most"),
    ("many moving joints", {"description": chain_urdf(200)}, "description", "at most 64"),
    ("many links", {"description": chain_urdf().replace("</robot>", "".join(
        f'<link name="f{i}"/><joint name="fj{i}" type="fixed"><parent link="tip"/><child link="f{i}"/></joint>'
        for i in range(1000)) + "</robot>")}, "description", "links"),
    ("many MJCF bodies", _mjcf(description=MJCF_ARM.replace("</worldbody>", "".join(
        f'<body name="x{i}"><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>' for i in range(1000))
        + "</worldbody>")), "description", "bodies"),
    ("giant attribute value", {"description": chain_urdf().replace(
        '<origin xyz="0 0 0.2"/>', '<origin xyz="' + "1 " * 100000 + '"/>', 1)}, "description", "characters"),
    ("giant link name", {"description": chain_urdf(inertial=False).replace("l1", "L" * 100000)},
     "description", "characters"),
    ("NUL character", {"description": chain_urdf().replace('name="chain"', 'name="a\x00b"')}, "description", "XML"),
    # numbers a parser would drop or that break the dynamics
    ("NaN mass (URDF)", {"description": chain_urdf().replace('<mass value="1.0"/>', '<mass value="nan"/>')},
     "description", "finite"),
    ("unreadable mass", {"description": chain_urdf().replace('<mass value="1.0"/>', '<mass value="heavy"/>')},
     "description", "finite"),
    ("negative mass", {"description": chain_urdf().replace('<mass value="1.0"/>', '<mass value="-1"/>')},
     "description", "<link name='l1'> <mass> value=-1: a mass must be > 0 kg"),
    ("infinite inertia", {"description": chain_urdf().replace('ixx="0.01"', 'ixx="inf"')}, "description", "finite"),
    ("NaN mass (MJCF)", _mjcf(description=MJCF_ARM.replace('mass="1"', 'mass="nan"')), "description", "finite"),
    ("huge joint offset", {"description": chain_urdf().replace('<origin xyz="0 0 0.2"/>', '<origin xyz="0 0 1e308"/>',
                                                               1)}, "description", "within +-10 m"),
    ("zero joint axis", {"description": chain_urdf().replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>')},
     "description", "does not move the flange"),
]


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    registry.configure(tmp_path_factory.mktemp("robots"))
    with TestClient(create_app(token=None)) as c:
        yield c
    registry.configure()  # back to the session's store


def _body(**over):
    return {"name": "chain", "format": "urdf", "description": chain_urdf(), "end_effector": "tip", **over}


def test_every_hostile_description_gets_422_naming_the_field(client):
    checked = 0
    for case, over, field, word in HOSTILE:
        t0 = time.process_time()  # CPU time of the process (the app runs in a thread of it), not wall time
        r = client.post("/v1/robots", json=_body(**over))
        elapsed = time.process_time() - t0
        assert r.status_code == 422, (case, r.status_code, r.text[:300])
        detail = r.json()["detail"]
        assert detail[0]["field"] == field, (case, detail)
        assert word.lower() in detail[0]["message"].lower(), (case, detail)
        assert elapsed < 1.0, (case, elapsed)
        assert len(r.content) < 2000, (case, len(r.content))  # names in messages are cut short
        checked += 1
    assert checked == len(HOSTILE) == 54
    assert client.get("/v1/robots", params={"source": "user"}).json()["robots"] == []  # nothing stored


def test_an_xml_bomb_costs_no_memory():
    """In a fresh process: peak RSS after the imports and one warm-up refusal, then after 10 rounds of
    billion-laughs, quadratic-blowup, depth-bomb and giant-attribute refusals. An expanded bomb
    would be ~3 GB; the growth allowed is 5 MB."""
    giant = chain_urdf().replace('<origin xyz="0 0 0.2"/>', '<origin xyz="' + "1 " * 100000 + '"/>', 1)
    texts = [LAUGHS, QUADRATIC, nested("a", 5000), nested("link", 3000), giant]
    script = f"""
import json, resource, sys
from coopload.robots.description import DescriptionError, sanitise
texts = json.loads(sys.stdin.read())
def refuse_all():
    n = 0
    for text in texts:
        try:
            sanitise(text, "urdf")
        except DescriptionError:
            n += 1
    return n
refuse_all()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
n = sum(refuse_all() for _ in range(10))
print(json.dumps({{"n": n, "grew_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before}}))
"""
    out = subprocess.run([sys.executable, "-c", script], input=json.dumps(texts), capture_output=True, text=True,
                         timeout=60, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n"] == 10 * len(texts) == 50
    assert res["grew_kb"] < 5 * 1024, res


def test_refusals_of_text_the_schema_lets_through():
    """Python callers (and the CLI) reach ``validate`` without the HTTP schema: a lone surrogate, a huge
    end-effector or locked-joint name, a non-string; each refused naming the field, messages short."""
    cases = [
        (dict(text=chain_urdf().replace('name="chain"', 'name="\ud800"')), "description", "surrogate"),
        (dict(end_effector="E" * 100000), "end_effector", "100000 characters"),
        (dict(locked_joints={"J" * 100000: 0.0}), "locked_joints." + "J" * 100000, "100000 characters"),
        (dict(text=chain_urdf(), fmt="sdf"), "format", "sdf"),
        (dict(text=None), "description", "empty"),
    ]
    checked = 0
    for over, field, word in cases:
        args = {"fmt": "urdf", "text": chain_urdf(), "end_effector": "tip", **over}
        with pytest.raises(DescriptionError) as err:
            validate("x", **args)
        assert err.value.field == field and word in err.value.message, (over.keys(), err.value)
        assert len(err.value.message) < 300, len(err.value.message)
        checked += 1
    assert checked == len(cases) == 5


def test_413_over_the_body_cap(client):
    r = client.post("/v1/robots", content=b"{" + b" " * (2 << 20) + b"}", headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_meshes_are_ignored_and_stripped():
    text = chain_urdf(visual='<visual><geometry><mesh filename="package://chain/meshes/l.stl"/></geometry></visual>'
                             '<collision><geometry><mesh filename="meshes/l.stl"/></geometry></collision>')
    desc, model = validate("chain", "urdf", text, "tip")
    assert "mesh" not in desc.text and "<visual" not in desc.text and model.nv == 2
    np.testing.assert_array_equal(model.effortLimit, [50, 50])


def test_a_continuous_joint_is_one_angle():
    desc, model = validate("chain", "urdf", chain_urdf(joint_type="continuous"), "tip")
    assert model.nq == model.nv == 2
    np.testing.assert_allclose(model.upperPositionLimit, [2 * np.pi] * 2)
    revolute = validate("chain", "urdf", chain_urdf(), "tip")[0]
    q = np.array([0.4, -0.7])
    a, b = ArmKinematics(desc).state(q), ArmKinematics(revolute).state(q)  # the same arm, bounded
    np.testing.assert_allclose(a.jacobian, b.jacobian, atol=1e-15)
    np.testing.assert_allclose(a.bias, b.bias, atol=1e-15)


def test_torque_limit_replaces_missing_efforts():
    desc, model = validate("chain", "urdf", chain_urdf(effort=False), "tip", torque_limit=[12.0, 7.0])
    np.testing.assert_array_equal(model.effortLimit, [12, 7])


def test_errors_name_the_element():
    with pytest.raises(DescriptionError) as err:
        validate("chain", "urdf", chain_urdf(inertial=False), "tip")
    assert "<link name='l1'>" in err.value.message and "j1" in err.value.message


def test_a_registered_mjcf_matches_the_bundled_file():
    """The iiwa14 MJCF registered as text (built from memory) gives the bundled iiwa14's J, b and pose."""
    iiwa = bundled()["iiwa14"]
    desc, _ = validate("my_iiwa", "mjcf", open(iiwa.path).read(), "flange")
    base = pose_matrix([0.2, -0.3, 0.1], [np.cos(0.3), 0, 0, np.sin(0.3)])
    mine, ref = ArmKinematics(desc, base), ArmKinematics("iiwa14", base)
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(5):
        q, dq = rng.uniform(-1.5, 1.5, 7), rng.uniform(-1, 1, 7)
        a, b = mine.state(q, dq), ref.state(q, dq)
        np.testing.assert_allclose(a.jacobian, b.jacobian, atol=1e-12)
        np.testing.assert_allclose(a.bias, b.bias, atol=1e-10)
        np.testing.assert_allclose(a.position, b.position, atol=1e-12)
        checked += 1
    assert checked == 5


def test_a_registered_urdf_matches_the_bundled_panda(client):
    panda = bundled()["panda"]
    body = {"name": "panda_copy", "format": "urdf", "description": open(panda.path).read(),
            "end_effector": "panda_link8", "locked_joints": dict(panda.locked_joints)}
    r = client.post("/v1/robots", json=body)
    assert r.status_code == 201, r.text
    entry = r.json()
    assert entry["n_joints"] == 7 and entry["source"] == "user" and entry["model_file"] is None
    assert [j["torque_limit"] for j in entry["joints"]] == [87, 87, 87, 87, 12, 12, 12]
    q = [0.1, -0.4, 0.2, -2.0, 0.1, 1.6, 0.7]
    req = {"object_position": [0.4, 0, 0.5], "desired_wrench": {"force": [0, 0, 20]},
           "arms": [{"robot": "panda_copy", "q": q}, {"robot": "panda", "q": q, "base": {"position": [0.9, 0, 0]}}]}
    r2 = client.post("/v1/allocate", json={**req, "arms": [{**req["arms"][0], "robot": "panda"}, req["arms"][1]]})
    r1 = client.post("/v1/allocate", json=req)
    assert r1.status_code == r2.status_code == 200
    assert r1.json()["arms"][0]["torque"] == pytest.approx(r2.json()["arms"][0]["torque"], abs=1e-10)
    assert client.delete("/v1/robots/panda_copy").status_code == 204

"""Arm placement (coopload place, POST /v1/placements): each grasp frame on its grasp within 1 mm and
1 mrad, checked by a forward kinematics of the test's own (Pinocchio's framesForwardKinematics on a
fresh copy of the robot's model, the base and tool composed here), within the joint limits by the
margin; the placed request allocates and holds m g; bad or unreachable requests exit 2 / answer 422."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from typer.testing import CliRunner

from coopload.cli.main import app
from coopload.core.grasp import rotation_from_quaternion
from coopload.robots.library import FLANGE, describe, pinocchio_model
from coopload.robots.placement import grasp_rotation
from coopload.service.allocate import allocate
from coopload.service.placement import placed

MASS = 2.0
BOX = {"mass": MASS, "shape": {"box": {"size": [0.3, 0.1, 0.1]}}}


def _pair(robot1: str, robot2: str, **arm2) -> dict:
    return {"object": json.loads(json.dumps(BOX)), "object_position": [0.5, 0.0, 0.4],
            "arms": [{"name": "left", "robot": robot1, "base": {"position": [0.0, -0.6, 0.0]}, "grasp": [0.0, -0.15, 0.0]},
                     {"name": "right", "robot": robot2, "base": {"position": [0.0, 0.6, 0.0]}, "grasp": [0.0, 0.15, 0.0],
                      **arm2}]}


def _plate() -> dict:
    # K = 3 iiwa14 round a 0.4 m plate at 0.45 m, bases 0.9 m from its centre, 120 degrees apart
    arms = []
    for k in range(3):
        a = 2 * np.pi * k / 3
        d = np.array([np.cos(a), np.sin(a), 0.0])
        arms.append({"robot": "iiwa14", "base": {"position": (0.9 * d).tolist(),
                                                  "orientation": [np.cos(a / 2 + np.pi / 2), 0, 0, np.sin(a / 2 + np.pi / 2)]},
                     "grasp": (0.2 * d).tolist()})
    return {"object": {"mass": 3.0, "shape": {"cylinder": {"radius": 0.2, "length": 0.02}}},
            "object_position": [0.0, 0.0, 0.45], "arms": arms}


def _independent_pose(arm: dict) -> pin.SE3:
    """World pose of arm's grasp frame at its q: FK of a fresh model copy, base and tool composed here."""
    model = pin.Model(pinocchio_model(describe(arm["robot"])))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array(arm["q"]))
    base = arm.get("base", {})
    world_base = pin.SE3(rotation_from_quaternion(base.get("orientation", [1, 0, 0, 0])),
                         np.array(base.get("position", [0.0, 0.0, 0.0]), dtype=float))
    tool = arm.get("tool") or {}
    flange_tool = pin.SE3(rotation_from_quaternion(tool.get("orientation", [1, 0, 0, 0])),
                          np.array(tool.get("position", [0.0, 0.0, 0.0]), dtype=float))
    return world_base * data.oMf[model.getFrameId(FLANGE)] * flange_tool


def _check(request: dict, out: dict, margin: float = 0.05) -> None:
    r_obj = rotation_from_quaternion(request.get("object_orientation", [1, 0, 0, 0]))
    com = np.array(request["object_position"], dtype=float)
    for given, arm in zip(request["arms"], out["arms"]):
        assert "grasp" not in arm and "grasp_orientation" not in arm
        pose = _independent_pose(arm)
        target_p = com + r_obj @ np.array(given["grasp"])
        if given.get("grasp_orientation") is not None:
            target_r = r_obj @ rotation_from_quaternion(given["grasp_orientation"])
        else:
            target_r = grasp_rotation(given["robot"], target_p - np.array(given["base"]["position"]))
        assert np.linalg.norm(pose.translation - target_p) <= 1e-3
        assert np.linalg.norm(pin.log3(target_r.T @ pose.rotation)) <= 1e-3
        model = pinocchio_model(describe(given["robot"]))
        q = np.array(arm["q"])
        assert np.all(q >= model.lowerPositionLimit + margin - 1e-9) and np.all(q <= model.upperPositionLimit - margin + 1e-9)
        report = arm["placement"]
        assert report["position_error"] <= 1e-3 and report["orientation_error"] <= 1e-3
        assert report["joint_limit_margin"] >= margin - 1e-9 and report["manipulability"] > 0
        assert report["grasp"] == given["grasp"]


def _holds_weight(out: dict, mass: float) -> None:
    r = allocate(out)
    assert r.status == "optimal"
    total = np.sum([a.wrench.force for a in r.arms], axis=0)
    assert total == pytest.approx([0.0, 0.0, mass * 9.81], abs=1e-6)
    assert not r.warnings


def test_panda_pair_is_placed_and_holds_the_box():
    request = _pair("panda", "panda")
    out = placed(request)
    _check(request, out)
    _holds_weight(out, MASS)


def test_ur5_and_panda_with_a_grasp_orientation():
    # the right arm's grasp frame: z down, x along the object's -y (away from its base), y along -x
    grasp_q = pin.Quaternion(np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
    request = _pair("ur5", "panda", grasp_orientation=[grasp_q.w, grasp_q.x, grasp_q.y, grasp_q.z])
    out = placed(request)
    _check(request, out)
    _holds_weight(out, MASS)


def test_k3_iiwa14_plate_with_a_larger_margin():
    request = _plate()
    request["joint_limit_margin"] = 0.1
    out = placed(request)
    assert "joint_limit_margin" not in out
    _check(request, out, margin=0.1)
    _holds_weight(out, 3.0)


def test_a_rotated_object_and_a_tool():
    request = _pair("panda", "panda")
    request["object_orientation"] = [np.cos(0.15), 0.0, 0.0, np.sin(0.15)]
    request["arms"][0]["tool"] = {"position": [0.0, 0.0, 0.1], "mass": 0.5}
    out = placed(request)
    _check(request, out)


def _cli(request: dict, tmp_path) -> tuple[int, str, str]:
    path = tmp_path / "request.json"
    path.write_text(json.dumps(request))
    r = CliRunner().invoke(app, ["place", str(path)])
    return r.exit_code, r.stdout, r.stderr


def test_cli_prints_the_placed_request_that_allocate_takes(tmp_path):
    code, out, _ = _cli(_pair("panda", "panda"), tmp_path)
    assert code == 0
    placed_request = json.loads(out)
    (tmp_path / "placed.json").write_text(out)
    r = CliRunner().invoke(app, ["allocate", str(tmp_path / "placed.json")])
    assert r.exit_code == 0, r.output
    forces = np.sum([a["wrench"]["force"] for a in json.loads(r.stdout)["arms"]], axis=0)
    assert forces == pytest.approx([0.0, 0.0, MASS * 9.81], abs=1e-6)
    assert [len(a["q"]) for a in placed_request["arms"]] == [7, 7]


def test_cli_unreachable_names_the_arm_and_its_shortfall(tmp_path):
    request = _pair("panda", "panda")
    request["arms"][1]["base"]["position"] = [0.0, 3.0, 0.0]
    code, out, err = _cli(request, tmp_path)
    assert code == 2 and out == ""
    assert err.startswith("error: arms.1.grasp: right (panda) cannot reach its grasp: it lies ")
    short = float(err.split("it lies ")[1].split(" m beyond")[0])
    # the grasp's distance from the panda's first joint minus its chain's link lengths (to the flange)
    m = pinocchio_model(describe("panda"))
    origin = np.array([0.0, 3.0, 0.0]) + m.jointPlacements[1].translation
    links = sum(np.linalg.norm(m.jointPlacements[j].translation) for j in range(2, m.njoints))
    links += np.linalg.norm(m.frames[m.getFrameId(FLANGE)].placement.translation)
    assert short == pytest.approx(np.linalg.norm(np.array([0.5, 0.15, 0.4]) - origin) - links, abs=1e-3)


def test_unreachable_within_the_link_sum_reports_the_closest_approach(tmp_path):
    # 0.93 m ahead of the shoulder: inside the 0.98 m sum of links, past what the panda's elbow offsets allow
    request = {"object_position": [0.93, 0.0, 0.333],
               "arms": [{"robot": "panda", "base": {"position": [0.0, 0.0, 0.0]}, "grasp": [0.0, 0.0, 0.0]}]}
    code, _, err = _cli(request, tmp_path)
    assert code == 2
    assert err.startswith("error: arms.0.grasp: arm1 (panda) cannot reach its grasp: the grasp frame falls ")
    short = float(err.split("falls ")[1].split(" m short")[0])
    # 60000 random postures within the shrunk limits, then a local random search, came no closer than 0.0725 m
    assert 0.06 < short < 0.08


@pytest.mark.parametrize(("change", "field", "text"), [
    (lambda r: r["arms"][0].update(q=[0.0] * 7), "arms.0", "'q': placement finds the joint angles"),
    (lambda r: r["arms"][0].update(robot="nosuchrobot"), "arms.0.robot", "nosuchrobot"),
    (lambda r: r["arms"][0].pop("grasp"), "arms.0.grasp", "Field required"),
    (lambda r: r.pop("object_position"), "object_position", "Field required"),
    (lambda r: r["object"].update(mass=-1.0), "object.mass", "greater than 0"),
    (lambda r: r.update(joint_limit_margin=2.0), "joint_limit_margin", "less than or equal to 1"),
])
def test_cli_bad_requests_exit_2_naming_the_field(tmp_path, change, field, text):
    request = _pair("panda", "panda")
    change(request)
    code, _, err = _cli(request, tmp_path)
    assert code == 2
    lines = [line for line in err.splitlines() if line.startswith(f"error: {field}: ")]
    assert lines and text in lines[0], err


def test_http_placements_200_and_422():
    from fastapi.testclient import TestClient

    from coopload.http.app import create_app

    client = TestClient(create_app(token=None))
    request = _pair("panda", "panda")
    r = client.post("/v1/placements", json=request)
    assert r.status_code == 200
    _check(request, r.json())
    far = _pair("panda", "panda")
    far["arms"][0]["base"]["position"] = [0.0, -3.0, 0.0]
    r = client.post("/v1/placements", json=far)
    assert r.status_code == 422
    (detail,) = r.json()["detail"]
    assert detail["field"] == "arms.0.grasp" and "left (panda) cannot reach its grasp" in detail["message"]
    r = client.post("/v1/placements", json={**request, "object": {"mass": 0}})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "object.mass"
    r = client.post("/v1/placements", content=b"", headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_the_openapi_document_resolves_every_placement_reference():
    import re

    from coopload.http.app import create_app

    spec = create_app(token=None).openapi()
    text = json.dumps(spec["paths"]["/v1/placements"])
    assert "schemas/PlacementArm" not in text and "grasp_orientation" in text
    assert set(re.findall(r"#/components/schemas/(\w+)", json.dumps(spec))) <= set(spec["components"]["schemas"])


def _unbased() -> dict:
    return {"object": json.loads(json.dumps(BOX)), "object_position": [0.0, 0.5, 0.3],
            "arms": [{"name": "left", "robot": "ur5", "grasp": [-0.15, 0.0, 0.0]},
                     {"name": "right", "robot": "panda", "grasp": [0.15, 0.0, 0.0]}]}


def test_a_missing_base_is_suggested_by_the_base_rule():
    """No base given: each is put by the rule (coopload.robots.placement's docstring), checked here by hand:
    on the outward horizontal from the object's centre through the grasp, at 0.55, 0.45 or 0.65 of the
    robot's reach from it, the shoulder at the grasp's height, the base's x axis pointing at the grasp;
    the arm placed on it within 1 mm / 1 mrad by the test's own forward kinematics, holding m g."""
    from coopload.robots.placement import BASE_REACH_FRACTIONS, reach

    request = _unbased()
    out = placed(request)
    centre = np.array(request["object_position"])
    for given, arm in zip(request["arms"], out["arms"]):
        assert arm["placement"]["base_suggested"] is True
        grasp = centre + np.array(given["grasp"])
        base = np.array(arm["base"]["position"])
        shoulder, reach_m = reach(describe(given["robot"]))
        outward = (grasp - centre) * [1, 1, 0] / np.linalg.norm((grasp - centre) * [1, 1, 0])
        horizontal = (base - grasp) * [1, 1, 0]
        assert np.allclose(horizontal / np.linalg.norm(horizontal), outward)
        assert np.linalg.norm(horizontal) / reach_m == pytest.approx(
            min(BASE_REACH_FRACTIONS, key=lambda f: abs(f - np.linalg.norm(horizontal) / reach_m)), abs=1e-12)
        assert base[2] + shoulder == pytest.approx(grasp[2], abs=1e-12)
        x_axis = rotation_from_quaternion(arm["base"]["orientation"])[:, 0]
        assert np.allclose(x_axis, -outward, atol=1e-12)
        pose = _independent_pose(arm)
        assert np.linalg.norm(pose.translation - grasp) <= 1e-3
        target_r = grasp_rotation(given["robot"], grasp - base)
        assert np.linalg.norm(pin.log3(target_r.T @ pose.rotation)) <= 1e-3
    _holds_weight(out, MASS)
    given = _pair("panda", "panda")
    assert all(a["placement"]["base_suggested"] is False for a in placed(given)["arms"])


def test_no_base_can_be_suggested_for_a_grasp_on_the_vertical_axis():
    from coopload.errors import RequestError

    request = _unbased()
    request["arms"][0]["grasp"] = [0.0, 0.0, 0.05]
    with pytest.raises(RequestError) as exc:
        placed(request)
    assert exc.value.field == "arms.0.base" and "vertical axis" in exc.value.message


def test_the_simulation_places_a_team_by_the_same_rule():
    pytest.importorskip("mujoco")
    from coopload.robots.placement import BASE_REACH_FRACTIONS, reach, suggested_base
    from coopload.sim.scene import Layout, SceneConfig

    cfg = SceneConfig(robots=("panda", "ur5"))
    layout = Layout.of(cfg)
    mid = 0.5 * (np.array(cfg.com_start) + np.array(cfg.com_goal))
    for r, base, yaw, desc in zip(cfg.grasp_points(), layout.bases, layout.yaws, layout.descs):
        rule = [suggested_base(mid + r, mid, *reach(desc), f) for f in BASE_REACH_FRACTIONS]
        assert any(np.allclose(base, p, atol=1e-12) and yaw == pytest.approx(y, abs=1e-12) for p, y in rule)

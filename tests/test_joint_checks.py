"""Joint data checked against the robot (issue 18): q within the position limits (422 / a session
error frame naming the arm, the joint and its limits, a degrees hint), the grasp point on the object
(a warning past max_grasp_distance), a rotation that is a rotation (both kernel paths), a quaternion
off unit norm (a warning), and the Python API taking a dict. Unit tests, then the real server
(`coopload serve`): HTTP and the WebSocket session."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import httpx
import numpy as np
import pytest
from pydantic import ValidationError

from coopload.capacity import polytope as capacity
from coopload.robots import store as registry
from coopload.service import allocate as service
from coopload.core.allocator import Allocator
from coopload.core.grasp import rotation_from_quaternion
from coopload.robots.kinematics import POSITION_TOL, ArmKinematics
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming.session import Session, SessionError
from benchmarks.api_latency import serve
from coopload.client.remote import Client
from coopload.client.remote import SessionError as ClientSessionError

from .test_robot_descriptions import chain_urdf
from .test_session import session_spec, static_ticks

ROOT = Path(__file__).resolve().parents[1]
PAPER_IIWA = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())


def paper(**over) -> dict:
    req = copy.deepcopy(PAPER_IIWA)
    req.update(over)
    return req


def in_degrees(req: dict) -> dict:
    """The request as a new user may write it: every joint angle in whole degrees."""
    out = copy.deepcopy(req)
    for arm in out["arms"]:
        arm["q"] = [round(math.degrees(x)) for x in arm["q"]]
    return out


def panda_request(q4: float) -> dict:
    q = [0.0, 0.0, 0.0, q4, 0.0, 1.6, 0.8]
    return {"method": "analytic", "object_position": [0.5, 0.0, 0.5],
            "arms": [{"name": "left", "robot": "panda", "q": q, "base": {"position": [0.0, 0.3, 0.0]}},
                     {"name": "right", "robot": "panda", "q": q, "base": {"position": [0.0, -0.3, 0.0]}}]}


# -- q within the position limits ----------------------------------------------------------------


def test_joints_past_limits_allow_a_joint_on_its_limit():
    kin = ArmKinematics("panda")
    lo, hi = kin.position_limit
    assert lo[3] == -3.0718 and hi[3] == -0.0698  # panda joint 4 (the one that must stay bent)
    q = np.array([0.0, 0.0, 0.0, -1.0, 0.0, 1.6, 0.8])
    assert kin.joints_past_limits(q) == []
    for on_limit in (hi[3], hi[3] + 0.5 * POSITION_TOL, lo[3] - 0.5 * POSITION_TOL):
        q[3] = on_limit
        assert kin.joints_past_limits(q) == [], on_limit
    q[3] = hi[3] + 2 * POSITION_TOL
    assert kin.joints_past_limits(q) == [3]
    q[3], q[5] = 0.5, 4.0  # the issue's +0.5 rad against -0.0698, and joint 6 past 3.7525
    assert kin.joints_past_limits(q) == [3, 5]


def test_q_past_a_limit_is_refused_naming_arm_joint_and_limit():
    with pytest.raises(service.RequestError) as err:
        service.allocate(panda_request(0.5))
    assert err.value.field == "arms.0.q"
    msg = err.value.message
    assert msg.startswith("left (panda): q[3] = 0.5 rad") and "'panda_joint4'" in msg, msg
    assert "[-3.0718, -0.0698] rad" in msg and "degrees" not in msg, msg
    assert service.allocate(panda_request(-1.0)).status in ("optimal", "limit_violated")


def test_q_in_degrees_gets_a_hint():
    with pytest.raises(service.RequestError) as err:
        service.allocate(in_degrees(PAPER_IIWA))
    assert err.value.field == "arms.0.q"
    msg = err.value.message
    assert msg.startswith("arm1 (iiwa14): q[0] = 74 rad is outside the position limits [-2.96706, 2.96706] rad "
                          "of joint 'joint1'"), msg
    assert msg.endswith("(degrees? q is in radians: multiply degrees by pi/180)"), msg
    # radians that happen to be whole numbers, all within the limits: accepted
    near = paper()
    for arm in near["arms"]:
        arm["q"] = [1.0, 1.0, 0.0, -1.0, 0.0, 1.0, -2.0]
    assert service.allocate(near).status in ("optimal", "infeasible", "limit_violated")


def test_a_continuous_joint_has_no_limit(tmp_path):
    store = registry.configure(tmp_path)
    try:
        body = {"format": "urdf", "end_effector": "tip"}
        registry.register(registry_request("spinner", chain_urdf(2, joint_type="continuous"), body), store)
        registry.register(registry_request("bounded", chain_urdf(2), body), store)
        spin = ArmKinematics("spinner")
        assert spin.joints_past_limits([7.0, -20.0]) == []
        req = {"object_position": [0.0, 0.0, 0.5],
               "arms": [{"robot": "spinner", "q": [7.0, -20.0]}, {"robot": "bounded", "q": [0.3, 2.5]}]}
        with pytest.raises(service.RequestError) as err:
            service.allocate(req)
        assert err.value.field == "arms.1.q" and "q[1] = 2.5 rad" in err.value.message
        assert "[-2, 2] rad of joint 'j2'" in err.value.message, err.value.message
    finally:
        registry.configure()


def registry_request(name: str, urdf: str, body: dict):
    from coopload.service.schemas.robots import RobotRegistration

    return RobotRegistration.model_validate({"name": name, "description": urdf, **body})


def test_a_session_tick_past_a_limit_is_refused_and_the_session_goes_on():
    s = Session(session_spec())
    ticks = static_ticks(12, dt=0.005)
    for tick in ticks[:5]:
        s.step(tick)
    bad = copy.deepcopy(ticks[5])
    bad["arms"][1]["q"][3] = 2.5  # iiwa14 joint 4: +-2.0944
    with pytest.raises(SessionError) as err:
        s.step(bad)
    assert err.value.errors[0]["field"] == "arms.1.q"
    assert err.value.errors[0]["message"].startswith("arm2 (iiwa14): q[3] = 2.5 rad is outside the position "
                                                     "limits [-2.0944, 2.0944] rad of joint 'joint4'")
    assert s.last_seq == 4 and s.ticks == 5  # nothing taken
    for tick in ticks[5:]:
        r = s.step(tick)
    assert r.seq == 11 and r.status == "optimal"


# -- the grasp point on the object --------------------------------------------------------------


def test_a_grasp_point_far_from_the_object_warns():
    assert not service.allocate(paper()).warnings  # grasps 0.25 m from the COM
    moved = paper(object_position=[0.0, 0.7, 0.5])  # the object 0.5 m above the grasps: 0.559 m away
    warned = service.allocate(moved).warnings
    assert len(warned) == 2 and warned[0].startswith("arm1: its grasp point (forward kinematics) is 0.559 m "
                                                     "from object_position, more than max_grasp_distance "
                                                     "(0.5 m)"), warned
    assert warned[1].startswith("arm2: its grasp point (forward kinematics) is 0.559 m"), warned
    assert "max_grasp_distance (0.3 m)" in service.allocate(dict(moved, max_grasp_distance=0.3)).warnings[0]
    assert not service.allocate(dict(moved, max_grasp_distance=0.6)).warnings
    far = {"arms": [{"grasp": [1.0, 0.0, 0.0]}, {"grasp": [-1.0, 0.0, 0.0]}]}  # grasp-only: the caller's own r_i
    assert not service.allocate(far).warnings


def test_max_grasp_distance_is_checked():
    for bad in (0, -1.0, 1e3):
        with pytest.raises(ValidationError) as err:
            AllocationRequest.model_validate(paper(max_grasp_distance=bad))
        assert err.value.errors()[0]["loc"] == ("max_grasp_distance",)


def test_a_session_warns_of_a_grasp_point_off_the_object():
    s = Session(dict(session_spec(), max_grasp_distance=0.2))
    r = s.step(static_ticks(1, dt=0.005)[0])
    assert [w.split(":")[0] for w in r.warnings] == ["arm1", "arm2"], r.warnings
    assert "0.25 m from object_position, more than max_grasp_distance (0.2 m)" in r.warnings[0]


# -- object_rotation and quaternions -------------------------------------------------------------


def _allocators():
    req = AllocationRequest.model_validate(paper())
    r = service.resolve(req)
    configs, grasps, jacobians, biases, dist = r.configs, r.grasps, r.jacobians, r.biases, r.disturbances
    compiled = Allocator(configs)
    numpy_path = Allocator(configs)
    numpy_path._kernel = None
    args = (service.wrench_vector(req.desired_wrench), grasps, dist, jacobians, biases)
    return [a for a in (compiled, numpy_path) if a is numpy_path or a._kernel is not None], args


def test_object_rotation_must_be_a_rotation_on_both_paths():
    allocators, args = _allocators()
    assert len(allocators) == 2, "the compiled kernel is not built"
    r = rotation_from_quaternion([0.9, 0.1, -0.3, 0.2])
    flip = r.copy()
    flip[:, 2] *= -1
    bad = {"scaled": (2 * r, "not a rotation matrix: R R^T differs from I by 3"),
           "sheared": (r + 1e-4 * np.triu(np.ones((3, 3))), "not a rotation matrix"),
           "reflection": (flip, "determinant -1: a reflection, not a rotation"),
           "zero": (np.zeros((3, 3)), "not a rotation matrix")}
    good = [r, r + 1e-9, np.eye(3), None]
    checked = 0
    for alloc in allocators:
        answers = [alloc.allocate(*args, rot) for rot in good]
        assert all(a.status == "optimal" for a in answers)
        for name, (rot, message) in bad.items():
            with pytest.raises(ValueError) as err:
                alloc.allocate(*args, rot)
            assert str(err.value).startswith("object_rotation: ") and message in str(err.value), (name, err.value)
            checked += 1
        after = alloc.allocate(*args, r)  # a refused tick leaves the allocator as it was
        np.testing.assert_allclose(after.wrenches, answers[0].wrenches, atol=1e-12)
    compiled, numpy_path = allocators
    np.testing.assert_allclose(compiled.allocate(*args, r).wrenches, numpy_path.allocate(*args, r).wrenches,
                               atol=1e-9)
    assert checked == 2 * len(bad)


def test_a_quaternion_off_unit_norm_warns():
    assert not service.allocate(paper(object_orientation=[1.0, 0.0, 0.0, 0.0])).warnings
    assert not service.allocate(paper(object_orientation=[0.7071, 0.0, 0.0, 0.7071])).warnings  # 4 digits
    twice = service.allocate(paper(object_orientation=[2.0, 0.0, 0.0, 0.0]))
    assert twice.warnings == ["object_orientation: quaternion of norm 2, normalised before use; a rotation's "
                              "quaternion has norm 1 (w, x, y, z): check that it is not a rotation vector, Euler "
                              "angles or a scaled copy"]
    np.testing.assert_allclose([a.wrench.force for a in twice.arms],
                               [a.wrench.force for a in service.allocate(paper()).arms], atol=1e-12)
    base = paper()
    base["arms"][1]["base"]["orientation"] = [0.0, 0.0, 0.0, 2.0]
    base["arms"][1]["q"] = PAPER_IIWA["arms"][1]["q"]
    warned = service.allocate(dict(base, max_grasp_distance=10.0)).warnings
    assert [w.split(":")[0] for w in warned] == ["arms.1.base.orientation"], warned


def test_a_session_tick_quaternion_off_unit_norm_warns():
    s = Session(session_spec())
    tick = static_ticks(1, dt=0.005)[0]
    r = s.step(dict(tick, object_orientation=[0.0, 0.0, 0.0, 3.0]))
    assert any(w.startswith("object_orientation: quaternion of norm 3,") for w in r.warnings), r.warnings
    spec = session_spec()
    spec["arms"][0]["base"] = dict(spec["arms"][0]["base"], orientation=[2.0, 0.0, 0.0, 0.0])  # same rotation
    s = Session(spec)
    for tick in static_ticks(3, dt=0.005):
        r = s.step(tick)
        assert [w.split(":")[0] for w in r.warnings] == ["arms.0.base.orientation"], r.warnings


# -- the Python API takes a dict -----------------------------------------------------------------


def test_service_entry_points_take_a_dict_or_say_what_to_pass():
    body = json.loads((ROOT / "examples" / "paper.json").read_text())
    model = AllocationRequest.model_validate(body)
    strip = lambda r: r.model_dump(exclude={"solve_time_us", "iterations"})  # noqa: E731
    assert strip(service.allocate(body)) == strip(service.allocate(model))
    assert service.compare(body).analytic.status == "optimal"
    assert json.loads(service.allocate_json(body))["status"] == "optimal"
    cap = capacity.capacity(dict(body, disturbed="arm1", n_directions=4))
    assert cap.directions and len(cap.directions) == 4
    checked = 0
    for call, want in ((service.allocate, "AllocationRequest"), (service.compare, "AllocationRequest"),
                       (service.allocate_json, "AllocationRequest"), (capacity.capacity, "CapacityRequest")):
        for wrong in ("examples/paper.json", [body], None):
            with pytest.raises(TypeError) as err:
                call(wrong)
            assert f"pass an coopload.service.schemas." in str(err.value) and want in str(err.value), err.value
            checked += 1
    assert checked == 12
    with pytest.raises(ValidationError) as err:  # a dict is validated as the HTTP body is
        service.allocate({"arms": [{"grasp": [0, 0]}]})
    assert err.value.errors()[0]["loc"][:3] == ("arms", 0, "GraspArm")


# -- the real server ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    with serve(1, env={"COOPLOAD_DATA_DIR": str(tmp_path_factory.mktemp("data"))}) as port:
        yield f"http://127.0.0.1:{port}"


@pytest.mark.timeout(120)
def test_http_refuses_q_past_the_limits(base):
    with httpx.Client(base_url=base, timeout=10) as c:
        checked = 0
        for path in ("/v1/allocate", "/v1/compare"):
            r = c.post(path, json=in_degrees(PAPER_IIWA))
            assert r.status_code == 422, r.text
            (err,) = r.json()["detail"]
            assert err["field"] == "arms.0.q" and "'joint1'" in err["message"] and "degrees?" in err["message"]
            r = c.post(path, json=panda_request(0.5))
            assert r.status_code == 422 and r.json()["detail"][0]["field"] == "arms.0.q", r.text
            assert "q[3] = 0.5 rad is outside the position limits [-3.0718, -0.0698] rad" in r.text
            checked += 1
        assert checked == 2
        spec = c.get("/openapi.json").json()
        assert "position limits" in json.dumps(spec["components"]["schemas"]["RobotArm"]["properties"]["q"])


@pytest.mark.timeout(120)
def test_http_warns_of_grasps_off_the_object_and_quaternions_off_unit_norm(base):
    with httpx.Client(base_url=base, timeout=10) as c:
        r = c.post("/v1/allocate", json=paper(object_position=[0.0, 0.7, 0.5], object_orientation=[2, 0, 0, 0]))
        assert r.status_code == 200
        warned = r.json()["warnings"]
        assert [w.split(":")[0] for w in warned] == ["arm1", "arm2", "object_orientation"], warned
        assert "0.559 m from object_position" in warned[0] and "norm 2" in warned[2]
        r = c.post("/v1/compare", json=paper(object_position=[0.0, 0.7, 0.5], max_grasp_distance=1.0))
        assert r.status_code == 200 and not r.json()["qp"]["warnings"] and not r.json()["analytic"]["warnings"]
        r = c.post("/v1/allocate", json=paper(max_grasp_distance=0))
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == "max_grasp_distance"


@pytest.mark.timeout(120)
def test_ws_session_refuses_a_tick_past_the_limits_and_goes_on(base):
    ticks = static_ticks(12, dt=0.005)
    with Client(base) as c, c.session(session_spec()) as s:
        for tick in ticks[:5]:
            s.step(tick)
        bad = copy.deepcopy(ticks[5])
        bad["arms"][0]["q"][1] = -2.2
        with pytest.raises(ClientSessionError) as err:
            s.step(bad)
        assert err.value.errors[0]["field"] == "arms.0.q"
        assert "arm1 (iiwa14): q[1] = -2.2 rad is outside the position limits" in err.value.errors[0]["message"]
        for tick in ticks[5:]:
            r = s.step(tick)
        assert r.seq == 11 and r.status == "optimal" and not r.warnings

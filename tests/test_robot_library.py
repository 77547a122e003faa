"""The bundled robot library, mixed teams and the tool's mass (issue 10, items 3 and 4).

The mixed-team check builds each arm's J and b here, independently of coopload/robots/kinematics.py: the
description file loaded by Pinocchio, fingers locked, J taken in the base frame and rotated into
the world, gravity rotated into the base frame."""

from __future__ import annotations

import os

import numpy as np
import pinocchio as pin
import pytest

from coopload.core.grasp import rotation_from_quaternion
from coopload.robots.library import FLANGE, UnknownRobot, bundled, catalog_entry, describe, pinocchio_model
from coopload.robots.kinematics import ArmKinematics, pose_matrix
from coopload.service.schemas.allocation import MAX_JOINTS, AllocationRequest
from coopload.service.allocate import allocate

#: The chosen flange of each bundled robot and its free-joint count (the README's table).
EXPECTED = {"iiwa14": ("flange", 7), "panda": ("panda_link8", 7), "ur3": ("tool0", 6), "ur5": ("tool0", 6),
            "ur10": ("tool0", 6), "xarm7": ("link_eef", 7), "z1": ("gripperStator", 6)}


def test_the_bundled_catalog():
    robots = bundled()
    assert set(EXPECTED) <= set(robots) and len(robots) >= 6
    checked = 0
    for name, desc in robots.items():
        ee, n = EXPECTED[name]
        e = catalog_entry(desc)
        assert e["source"] == "bundled" and e["end_effector"] == ee and e["n_joints"] == n <= MAX_JOINTS, name
        assert os.path.exists(desc.path) and e["model_file"] == desc.path
        assert FLANGE in e["frames"] and e["mass_kg"] > 1.0
        m = pinocchio_model(desc)
        assert m.nq == m.nv == n
        assert not any("finger" in j["name"].lower() or "gripper" in j["name"].lower() for j in e["joints"]), name
        for j in e["joints"]:
            assert 0 < j["torque_limit"] < 1e3 and j["position_limit"][0] < j["position_limit"][1]
        checked += 1
    assert checked == len(robots)


def test_locked_fingers_keep_their_mass():
    """Panda: the hand and the fingers are locked on, so they weigh on the arm."""
    desc = bundled()["panda"]
    full = pin.buildModelFromUrdf(desc.path)
    assert full.nv == 9 and pinocchio_model(desc).nv == 7
    assert catalog_entry(desc)["mass_kg"] == pytest.approx(sum(i.mass for i in full.inertias), rel=1e-12)


def test_unknown_robot_lists_the_available_ones():
    with pytest.raises(UnknownRobot) as err:
        describe("no_such_robot")
    assert "no_such_robot" in str(err.value) and "panda" in str(err.value) and "iiwa14" in str(err.value)


def _independent(name: str, base_pos, base_quat, q, dq):
    """J (6 x n at the flange, world-aligned), b and the flange position, from the file alone."""
    desc = bundled()[name]
    full = pin.buildModelFromUrdf(desc.path) if desc.format == "urdf" else pin.buildModelFromMJCF(desc.path)
    q0 = pin.neutral(full)
    ids = [full.getJointId(j) for j in desc.locked_joints]
    model = pin.buildReducedModel(full, ids, q0) if ids else full
    R = rotation_from_quaternion(base_quat)
    model.gravity = pin.Motion(R.T @ np.array([0, 0, -9.81]), np.zeros(3))
    data = model.createData()
    fid = model.getFrameId(desc.end_effector, pin.FrameType.BODY) if desc.format == "urdf" \
        else model.getFrameId(desc.end_effector)
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    jb = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
    J = np.vstack([R @ jb[:3], R @ jb[3:]])
    b = pin.rnea(model, data, q, dq, np.zeros(model.nv))
    p = R @ data.oMf[fid].translation + np.asarray(base_pos)
    return J, b, p


def test_mixed_team_panda_ur5_iiwa14():
    rng = np.random.default_rng(10)
    team = [("panda", [-0.7, 0.2, 0.0], [np.cos(0.3), 0, 0, np.sin(0.3)]),
            ("ur5", [0.7, 0.1, 0.05], [np.cos(1.4), 0, 0, np.sin(1.4)]),
            ("iiwa14", [0.0, -0.8, -0.1], [np.cos(0.8), 0.1, 0, np.sin(0.8)])]
    obj = np.array([0.0, 0.1, 0.45])
    arms, explicit = [], []
    for k, (name, pos, quat) in enumerate(team):
        m = pinocchio_model(bundled()[name])
        q = rng.uniform(np.maximum(m.lowerPositionLimit, -2), np.minimum(m.upperPositionLimit, 2))
        dq = rng.uniform(-1, 1, m.nv)
        J, b, p = _independent(name, pos, quat / np.linalg.norm(quat), q, dq)
        arm = {"robot": name, "q": q.tolist(), "dq": dq.tolist(), "base": {"position": pos, "orientation": quat}}
        common = {"name": f"arm{k + 1}", "torque_limit": [float(j["torque_limit"]) for j in catalog_entry(
            bundled()[name])["joints"]]}
        if k == 0:
            common["disturbance"] = {"force": [0, 0, 8.0], "torque": [0.5, 0, 0]}
        arms.append({**arm, **common})
        explicit.append({**common, "grasp": (p - obj).tolist(), "jacobian": J.tolist(), "bias": b.tolist()})
    base = {"object_position": obj.tolist(), "desired_wrench": {"force": [0, 0, 30.0], "torque": [0, 0, 0]},
            "internal_limit": {"force": 40.0}}
    model_res = allocate(AllocationRequest.model_validate({**base, "arms": arms}))
    expl_res = allocate(AllocationRequest.model_validate({**base, "arms": explicit}))
    assert model_res.status == expl_res.status == "optimal"
    assert model_res.alpha == pytest.approx(expl_res.alpha, abs=1e-9)
    checked = 0
    for a, e, ex in zip(model_res.arms, expl_res.arms, explicit):
        np.testing.assert_allclose(a.grasp, ex["grasp"], atol=1e-12)
        np.testing.assert_allclose(a.wrench.force + a.wrench.torque, e.wrench.force + e.wrench.torque, atol=1e-8)
        np.testing.assert_allclose(a.torque, e.torque, atol=1e-8)
        F = np.array(a.wrench.force + a.wrench.torque)
        np.testing.assert_allclose(a.torque, np.array(ex["jacobian"]).T @ F + np.array(ex["bias"]), atol=1e-8)
        checked += 1
    assert checked == 3


def test_tool_mass_is_in_the_bias():
    """b(tool of mass m, COM c) - b(no tool) = dV/dq with V = m g z_com(q) (finite differences)."""
    base = pose_matrix([0.1, -0.2, 0.0], [np.cos(0.2), 0, 0, np.sin(0.2)])
    tool = pose_matrix([0.0, 0.0, 0.08], [np.cos(0.4), np.sin(0.4), 0, 0])
    mass, com = 1.7, np.array([0.02, -0.01, 0.05])
    checked = 0
    for name in ("panda", "ur5", "iiwa14"):
        bare = ArmKinematics(name, base, tool)
        loaded = ArmKinematics(name, base, tool, tool_mass=mass, tool_com=com)
        rng = np.random.default_rng(3)
        q = rng.uniform(-1, 1, bare.n)

        def potential(qq):
            st = bare.state(qq)
            return mass * 9.81 * (st.rotation @ com + st.position)[2]

        eps = 1e-6
        grad = np.array([(potential(q + e) - potential(q - e)) / (2 * eps) for e in np.eye(bare.n) * eps])
        np.testing.assert_allclose(loaded.state(q).bias - bare.state(q).bias, grad, atol=1e-6)
        np.testing.assert_allclose(loaded.state(q).jacobian, bare.state(q).jacobian, atol=0)
        checked += 1
    assert checked == 3


def test_tool_mass_through_the_request():
    q = [0.1, -0.4, 0.2, -2.0, 0.1, 1.6, 0.7]
    arm = {"robot": "panda", "q": q, "tool": {"position": [0, 0, 0.1], "mass": 2.0, "com": [0, 0, 0.02]}}
    req = {"object_position": [0.3, 0, 0.5], "arms": [arm, {**arm, "tool": None}]}
    res = allocate(AllocationRequest.model_validate(req))
    kin = ArmKinematics("panda", tool=pose_matrix([0, 0, 0.1], [1, 0, 0, 0]), tool_mass=2.0, tool_com=[0, 0, 0.02])
    st = kin.state(q)
    F = np.array(res.arms[0].wrench.force + res.arms[0].wrench.torque)
    np.testing.assert_allclose(res.arms[0].torque, st.jacobian.T @ F + st.bias, atol=1e-9)
    assert not np.allclose(res.arms[0].torque, res.arms[1].torque)

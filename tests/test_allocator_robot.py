"""Pinocchio model of the bundled MJCF against MuJoCo on the same file, and
robot-model arms in requests."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coopload.robots.kinematics import ArmKinematics, base_model, model_path, pose_matrix, robot_catalog
from coopload.service.schemas.allocation import AllocationRequest
from coopload.service.allocate import allocate


@pytest.fixture(scope="module")
def mj():
    m = mujoco.MjModel.from_xml_path(model_path("iiwa14"))
    return m, mujoco.MjData(m)


def test_ratings_are_the_data_sheet():
    kin = ArmKinematics("iiwa14")
    np.testing.assert_array_equal(kin.torque_limit, [320, 320, 176, 176, 110, 40, 40])
    cat = robot_catalog()[0]
    assert cat["name"] == "iiwa14" and cat["n_joints"] == 7 and "flange" in cat["frames"]


def test_mujoco_motors_are_limited_to_the_ratings(mj):
    m, _ = mj
    np.testing.assert_array_equal(m.actuator_ctrlrange[:, 1], [320, 320, 176, 176, 110, 40, 40])
    np.testing.assert_array_equal(m.jnt_actfrcrange[:, 1], [320, 320, 176, 176, 110, 40, 40])


def test_pinocchio_matches_mujoco_jacobian_and_bias(mj):
    m, d = mj
    model = base_model("iiwa14")
    data = model.createData()
    fid = model.getFrameId("flange")
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "flange")
    rng = np.random.default_rng(7)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for _ in range(20):
        q = rng.uniform(lo, hi)
        dq = rng.uniform(-2, 2, 7)
        d.qpos[:], d.qvel[:] = q, dq
        mujoco.mj_forward(m, d)
        jp, jr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jp, jr, sid)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(J[:3], jp, atol=1e-9)
        np.testing.assert_allclose(J[3:], jr, atol=1e-9)
        np.testing.assert_allclose(pin.nonLinearEffects(model, data, q, dq), d.qfrc_bias, atol=1e-9)
        np.testing.assert_allclose(data.oMf[fid].translation, d.site_xpos[sid], atol=1e-12)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, M, d.qM) if hasattr(d, "qM") else mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(pin.crba(model, data, q), M, atol=1e-9)


def test_base_pose_and_tool_offset(mj):
    """A rotated base and a tool offset: grasp point, Jacobian and bias, checked
    against finite differences and against the world-gravity bias."""
    base = pose_matrix([0.3, -0.5, 0.1], [np.cos(0.4), 0.3 * np.sin(0.4), 0, np.sin(0.4)])
    tool = pose_matrix([0, 0.02, 0.1], [1, 0, 0, 0])
    kin = ArmKinematics("iiwa14", base, tool)
    q = np.array([0.2, 0.6, -0.3, -1.1, 0.4, 0.7, -0.2])
    st = kin.state(q)
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7); dq[j] = eps
        p1 = kin.state(q + dq).position
        p0 = kin.state(q - dq).position
        np.testing.assert_allclose((p1 - p0) / (2 * eps), st.jacobian[:3, j], atol=1e-6)
    # gravity torque = -J_com^T m g in the world: check by virtual work on the potential energy
    model = kin.model
    data = model.createData()

    def potential(qq):
        pin.centerOfMass(model, data, qq)
        com_world = data.com[0]  # the model carries its base pose
        return -data.mass[0] * (np.array([0, 0, -9.81]) @ com_world)  # moving links only

    grad = np.array([(potential(q + e) - potential(q - e)) / (2 * eps) for e in np.eye(7) * eps])
    np.testing.assert_allclose(st.bias, grad, atol=1e-5)


def test_robot_arm_request_takes_grasp_from_forward_kinematics():
    q1 = [0.3, 0.7, 0.0, -1.2, 0.0, 0.8, 0.0]
    q2 = [-0.3, 0.7, 0.0, -1.2, 0.0, 0.8, 0.0]
    base1 = {"position": [-0.6, 0.0, 0.0], "orientation": [1, 0, 0, 0]}
    base2 = {"position": [0.6, 0.0, 0.0], "orientation": [1, 0, 0, 0]}
    req = AllocationRequest.model_validate({
        "object_position": [0.0, 0.7, 0.0],
        "desired_wrench": {"force": [0, 0, 33.9], "torque": [0, 0, 0]},
        "arms": [
            {"robot": "iiwa14", "q": q1, "base": base1, "disturbance": {"force": [0, 0, 25], "torque": [0, 0, 0]}},
            {"robot": "iiwa14", "q": q2, "base": base2},
        ]})
    res = allocate(req)
    assert res.status == "optimal"
    for arm, q, b in ((res.arms[0], q1, base1), (res.arms[1], q2, base2)):
        kin = ArmKinematics("iiwa14", pose_matrix(b["position"], b["orientation"]))
        st = kin.state(q)
        np.testing.assert_allclose(arm.grasp, st.position - np.array([0, 0.7, 0]), atol=1e-12)
        f = np.array(arm.wrench.force + arm.wrench.torque)
        np.testing.assert_allclose(arm.torque, st.jacobian.T @ f + st.bias, atol=1e-9)
    assert res.alpha == pytest.approx(1.0)


def test_the_hot_path_state_is_the_full_state():
    """``jacobian_bias_position`` (the service's per-tick call: a kept view of the grasp frame's
    translation, RNEA at zero acceleration) gives ``state``'s J, b and position, and those match a
    fresh Pinocchio computation, for every bundled robot on a rotated base with a tool and its
    mass; the returned arrays are copies that later calls leave alone."""
    from coopload.robots.library import bundled

    rng = np.random.default_rng(3)
    checked = 0
    for name in bundled():
        base = pose_matrix([0.3, -0.2, 0.1], [np.cos(0.4), 0.0, np.sin(0.4), 0.0])
        tool = pose_matrix([0.0, 0.02, 0.1], [1.0, 0.0, 0.0, 0.0])
        kin = ArmKinematics(name, base, tool, tool_mass=0.8, tool_com=[0.0, 0.0, 0.05])
        ref_data = kin.model.createData()
        lo, hi = kin.model.lowerPositionLimit, kin.model.upperPositionLimit
        first = None
        for _ in range(5):
            q, dq = rng.uniform(np.maximum(lo, -3), np.minimum(hi, 3)), rng.uniform(-1, 1, kin.n)
            jac, bias, pos = kin.jacobian_bias_position(q, dq)
            st = kin.state(q, dq)
            assert jac.flags.c_contiguous and jac.shape == (6, kin.n)
            np.testing.assert_array_equal(jac, st.jacobian)
            np.testing.assert_array_equal(bias, st.bias)
            np.testing.assert_array_equal(pos, st.position)
            J = pin.computeFrameJacobian(kin.model, ref_data, q, kin.frame, pin.LOCAL_WORLD_ALIGNED)
            np.testing.assert_allclose(jac, J, atol=1e-12)
            np.testing.assert_allclose(bias, pin.nonLinearEffects(kin.model, ref_data, q, dq), atol=1e-10)
            np.testing.assert_allclose(pos, ref_data.oMf[kin.frame].translation, atol=1e-12)
            np.testing.assert_allclose(st.rotation, ref_data.oMf[kin.frame].rotation, atol=1e-12)
            if first is None:
                first = (q, pos.copy(), pos)
            checked += 1
        np.testing.assert_array_equal(first[2], first[1])  # not a view: later ticks did not move it
        np.testing.assert_array_equal(kin.jacobian_bias_position(first[0])[2], first[1])  # dq = None: at rest
    assert checked == 5 * len(bundled()) == 35

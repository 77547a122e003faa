"""The composed MuJoCo scene against the Pinocchio arm models (same MJCF)."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coopload.sim.scene import N_JOINTS, Scene, SceneConfig


@pytest.fixture(scope="module")
def scene():
    s = Scene()
    s.reset()
    return s


def test_scene_composition(scene):
    m = scene.model
    assert m.nu == 14 and m.neq == 2 and m.opt.timestep == pytest.approx(0.001)
    assert scene.rod_mass == pytest.approx(2700 * 0.8 * 0.04 * 0.04)  # 3.456 kg
    # motors limited to the ratings, both as ctrlrange and forcerange
    ratings = [320, 320, 176, 176, 110, 40, 40] * 2
    assert np.allclose(m.actuator_ctrlrange[:, 1], ratings)
    assert np.allclose(m.actuator_forcerange[:, 1], ratings)
    assert np.all(m.actuator_ctrllimited) and np.all(m.actuator_forcelimited)


def test_grasp_welds_hold_the_start_pose(scene):
    d = scene.data
    assert scene.weld_error() < 1e-12
    assert np.allclose(d.xpos[scene.rod_body], [0, 0.7, 0], atol=1e-12)
    # flanges at the grasp points, object-frame x = -+0.25
    for i, a in enumerate(scene.arms):
        sid = scene.model.site(f"{a.name}/flange").id
        assert np.allclose(d.site_xpos[sid], [(-0.25, 0.25)[i], 0.7, 0.0], atol=1e-9)


def test_start_and_goal_reachable_with_margin(scene):
    for com in (scene.cfg.com_start, scene.cfg.com_goal):
        qs = scene.configuration(com)
        assert scene.joint_limit_margin(qs) > 0.3  # rad
        for a, q, (p, r) in zip(scene.arms, qs, scene.grasp_targets(com)):
            pose = scene.flange_pose(a, q)
            assert np.allclose(pose.translation, p, atol=1e-9)
            assert np.allclose(pose.rotation, r, atol=1e-9)


def test_pinocchio_matches_mujoco_on_the_composed_scene(scene):
    """Mass matrix, bias forces, flange pose and Jacobian of each arm, at random states."""
    m = scene.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    full = np.zeros((m.nv, m.nv))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(5):
        d.qpos[:] = m.qpos0
        d.qvel[:] = 0
        for a in scene.arms:
            d.qpos[a.qadr : a.qadr + N_JOINTS] = rng.uniform(0.8 * a.q_low, 0.8 * a.q_high)
            d.qvel[a.dadr : a.dadr + N_JOINTS] = rng.normal(size=N_JOINTS)
        # the rod away from the grasp: the weld forces do not enter qfrc_bias or M
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        for a in scene.arms:
            q = d.qpos[a.qadr : a.qadr + N_JOINTS].copy()
            dq = d.qvel[a.dadr : a.dadr + N_JOINTS].copy()
            s = slice(a.dadr, a.dadr + N_JOINTS)
            mass = pin.crba(a.model, a.data, q)
            mass = np.triu(mass) + np.triu(mass, 1).T
            assert np.allclose(mass, full[s, s], atol=1e-10)
            assert np.allclose(pin.nonLinearEffects(a.model, a.data, q, dq), d.qfrc_bias[s], atol=1e-9)
            # the arms do not couple through the mass matrix
            other = [b for b in scene.arms if b is not a][0]
            assert np.allclose(full[s, other.dadr : other.dadr + N_JOINTS], 0)
            sid = m.site(f"{a.name}/flange").id
            pose = scene.flange_pose(a, q)
            assert np.allclose(pose.translation, d.site_xpos[sid], atol=1e-12)
            assert np.allclose(pose.rotation, d.site_xmat[sid].reshape(3, 3), atol=1e-12)
            pin.computeJointJacobians(a.model, a.data, q)
            pin.updateFramePlacements(a.model, a.data)
            jac = pin.getFrameJacobian(a.model, a.data, a.frame, pin.LOCAL_WORLD_ALIGNED)
            mujoco.mj_jacSite(m, d, jacp, jacr, sid)
            assert np.allclose(jac[:3], jacp[:, s], atol=1e-12)
            assert np.allclose(jac[3:], jacr[:, s], atol=1e-12)


def test_derated_limits_reach_mujoco_and_pinocchio():
    lim = list(SceneConfig().torque_limits[1])
    lim[4] = 7.0
    s = Scene(SceneConfig(torque_limits=(SceneConfig().torque_limits[0], tuple(lim))))
    a = s.model.actuator("arm2/motor5")
    assert a.ctrlrange[1] == 7.0 and a.forcerange[1] == 7.0
    assert s.arms[1].torque_limit[4] == 7.0

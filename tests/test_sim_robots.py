"""Pinocchio and MuJoCo from the same description file agree, for every bundled robot.

For each robot: ``coopload.robots.library.pinocchio_model`` (reduced, a "flange" frame) against
``coopload.sim.robots.arm_spec`` compiled by MuJoCo, at 20 seeded random configurations within the
joint limits and random joint velocities: the flange Jacobian (LOCAL_WORLD_ALIGNED against
mj_jacSite), the flange position, the joint-space mass matrix and the bias C(q, dq) dq + g(q)
(MuJoCo's qfrc_bias), to 1e-9. Joint damping, armature and friction are zeroed in the MuJoCo
model by ``arm_spec`` (Pinocchio's models have none); neither enters M or qfrc_bias anyway,
except armature, which both models then hold at zero (checked).
"""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coopload.robots import library
from coopload.sim import robots

N_CONFIGS = 20
TOL = 1e-9
BUNDLED = sorted(library.bundled())


def test_at_least_six_bundled_robots():
    assert len(BUNDLED) >= 6 and "iiwa14" in BUNDLED and "panda" in BUNDLED


@pytest.mark.parametrize("name", BUNDLED)
def test_pinocchio_and_mujoco_agree(name):
    desc = library.describe(name)
    arm = robots.arm_spec(desc)
    m = arm.spec.compile()
    d = mujoco.MjData(m)
    pm = library.pinocchio_model(desc)
    pd = pm.createData()
    assert pm.nq == pm.nv == m.nq == m.nv
    # the same free joints in the same order; the locked ones are gone from both
    assert [m.joint(i).name for i in range(m.njnt)] == list(pm.names)[1:] == list(arm.joints)
    assert not set(desc.locked_joints) & set(arm.joints)
    assert np.all(m.dof_armature == 0) and np.all(np.asarray(pm.armature) == 0)
    assert np.all(m.dof_damping == 0) and np.all(m.dof_frictionloss == 0)
    assert float(np.sum(m.body_mass)) == pytest.approx(sum(i.mass for i in pm.inertias), rel=1e-12)
    site = m.site(robots.FLANGE_SITE).id
    frame = pm.getFrameId(library.FLANGE)
    lo, hi = robots._limits(pm)
    rng = np.random.default_rng(7)
    full = np.zeros((m.nv, m.nv))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    checked = 0
    for _ in range(N_CONFIGS):
        q, dq = rng.uniform(lo, hi), rng.normal(size=m.nv)
        d.qpos[:], d.qvel[:] = q, dq
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        mujoco.mj_jacSite(m, d, jp, jr, site)
        mass = pin.crba(pm, pd, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        jac = pin.computeFrameJacobian(pm, pd, q, frame, pin.LOCAL_WORLD_ALIGNED)
        pin.framesForwardKinematics(pm, pd, q)
        np.testing.assert_allclose(jac, np.vstack([jp, jr]), rtol=0, atol=TOL)
        np.testing.assert_allclose(pd.oMf[frame].translation, d.site_xpos[site], rtol=0, atol=TOL)
        np.testing.assert_allclose(pd.oMf[frame].rotation, d.site_xmat[site].reshape(3, 3), rtol=0, atol=TOL)
        np.testing.assert_allclose(mass, full, rtol=0, atol=TOL)
        np.testing.assert_allclose(pin.nonLinearEffects(pm, pd, q, dq), d.qfrc_bias, rtol=0, atol=TOL)
        checked += 1
    assert checked == N_CONFIGS


def test_locked_joint_fixed_at_its_value():
    """A panda with its fingers locked open at 0.03 m: the finger bodies sit where Pinocchio puts them."""
    base = library.describe("panda")
    desc = library.RobotDescription(
        name="panda_open", format=base.format, text=None, path=base.path, package_dirs=base.package_dirs,
        end_effector="panda_leftfinger", locked_joints={"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03})
    m = robots.arm_spec(desc).spec.compile()
    d = mujoco.MjData(m)
    pm = library.pinocchio_model(desc)
    pd = pm.createData()
    q = np.array([0.3, -0.4, 0.2, -2.0, 0.1, 1.5, 0.6])
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    pin.framesForwardKinematics(pm, pd, q)
    fr = pm.getFrameId(library.FLANGE)
    np.testing.assert_allclose(d.site_xpos[m.site(robots.FLANGE_SITE).id], pd.oMf[fr].translation, atol=1e-12)
    mujoco.mj_forward(m, d)
    assert np.allclose(pin.rnea(pm, pd, q, np.zeros(7), np.zeros(7)), d.qfrc_bias, atol=1e-9)


def test_unknown_end_effector_and_locked_joint_are_named():
    base = library.describe("panda")
    checked = 0
    for kw, field in (({"end_effector": "nope"}, "end_effector"),
                      ({"end_effector": "panda_link8", "locked_joints": {"nope": 0.0}}, "locked_joints.nope")):
        desc = library.RobotDescription(name="p", format="urdf", text=None, path=base.path,
                                        package_dirs=base.package_dirs, **kw)
        with pytest.raises(robots.RobotModelError, match=field):
            robots.arm_spec(desc)
        checked += 1
    assert checked == 2


def _user(fmt, text, end_effector, locked=None):
    from coopload.robots.description import validate

    desc, _ = validate("user_arm", fmt, text, end_effector, locked)
    return desc


def test_user_descriptions_build_without_meshes_and_agree():
    """A registered robot (its text sanitised by coopload.robots.description: no geometry) gets capsules
    for drawing only, and the two engines still agree to 1e-9 (URDF and MJCF)."""
    panda = library.describe("panda")
    iiwa = library.describe("iiwa14")
    cases = [_user("urdf", open(panda.path).read(), "panda_link8", dict(panda.locked_joints)),
             _user("mjcf", open(iiwa.path).read(), "flange")]
    checked = 0
    for desc in cases:
        arm = robots.arm_spec(desc)
        m = arm.spec.compile()
        assert m.nmesh == 0 and m.ngeom > 0 and np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
        d = mujoco.MjData(m)
        pm = library.pinocchio_model(desc)
        pd = pm.createData()
        assert float(np.sum(m.body_mass)) == pytest.approx(sum(i.mass for i in pm.inertias), rel=1e-12)
        rng = np.random.default_rng(1)
        lo, hi = robots._limits(pm)
        full = np.zeros((m.nv, m.nv))
        for _ in range(5):
            q, dq = rng.uniform(lo, hi), rng.normal(size=m.nv)
            d.qpos[:], d.qvel[:] = q, dq
            mujoco.mj_forward(m, d)
            mujoco.mj_fullM(m, d, full)
            mass = pin.crba(pm, pd, q)
            np.testing.assert_allclose(np.triu(mass) + np.triu(mass, 1).T, full, atol=TOL)
            np.testing.assert_allclose(pin.nonLinearEffects(pm, pd, q, dq), d.qfrc_bias, atol=TOL)
            pin.framesForwardKinematics(pm, pd, q)
            np.testing.assert_allclose(pd.oMf[pm.getFrameId(library.FLANGE)].translation,
                                       d.site_xpos[m.site(robots.FLANGE_SITE).id], atol=TOL)
            checked += 1
    assert checked == 10

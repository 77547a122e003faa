"""The math contract: eqs. 12-16 by hand, weighted inverses, per-axis alpha,
and the reported physics."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from coopload.core import Allocator, ArmConfig, grasp_matrix, skew
from coopload.core.grasp import rotation_from_quaternion, weighted_inverse

from .reference import analytic

R1, R2 = np.array([-0.25, 0.0, 0.0]), np.array([0.25, 0.0, 0.0])


def two_arms(method="analytic", comp=(False, True), **kw):
    return Allocator([ArmConfig("arm1", comp[0]), ArmConfig("arm2", comp[1])], method=method, **kw)


def test_grasp_matrix_blocks():
    r = np.array([0.1, -0.2, 0.3])
    g = grasp_matrix([r, -r])
    assert g.shape == (6, 12)
    np.testing.assert_allclose(g[3:, :3], skew(r))
    np.testing.assert_allclose(skew(r) @ np.array([1.0, 2, 3]), np.cross(r, [1.0, 2, 3]), atol=1e-15)
    np.testing.assert_allclose(g[:3, 6:9], np.eye(3))


def test_default_inverse_is_moore_penrose():
    g = grasp_matrix([R1, R2, np.array([0, 0.3, 0.1])])
    np.testing.assert_allclose(weighted_inverse(g), np.linalg.pinv(g), atol=1e-12)
    w = np.arange(1, 19, dtype=float)
    gw = weighted_inverse(g, w)
    np.testing.assert_allclose(g @ gw, np.eye(6), atol=1e-12)


def test_eqs_12_to_16_arm1_hit_by_hand():
    """Arm-1 hit, arm-2 compensates: f2c = -f1, m2c = -(m1 + S(l1) f1 - S(l2) f1)."""
    l1, l2 = np.array([-0.25, 0.02, 0.01]), np.array([0.25, -0.01, 0.03])
    f1, m1 = np.array([3.0, -2.0, 25.0]), np.array([0.4, 1.0, -0.7])
    fo = np.array([1.0, 2.0, 33.9, 0.1, -0.2, 0.3])
    res = two_arms().allocate(fo, [l1, l2], [np.r_[f1, m1], np.zeros(6)], alpha=1.0)
    f2c = -f1                                  # (13)
    m1_ind = skew(l1) @ f1                     # (14)
    m2_ind = skew(l2) @ f2c                    # (15)
    m2c = -(m1 + m1_ind + m2_ind)              # (16)
    n_vec = np.r_[np.zeros(6), f2c, m2c]       # (18): arm-1 part zero
    g = grasp_matrix([l1, l2])
    expected = np.linalg.pinv(g) @ fo + n_vec  # (17) with alpha = 1
    np.testing.assert_allclose(res.wrenches.ravel(), expected, atol=1e-12)
    # the disturbance no longer reaches the object
    np.testing.assert_allclose(res.object_wrench, fo, atol=1e-12)
    np.testing.assert_allclose(res.residual, 0, atol=1e-12)


def test_eqs_12_to_16_both_hit_each_compensates_the_other():
    l1, l2 = np.array([-0.25, 0.0, 0.05]), np.array([0.25, 0.1, 0.0])
    d1 = np.array([0.0, 5.0, 25.0, 1.0, 0.0, -0.5])
    d2 = np.array([-4.0, 0.0, 10.0, 0.0, 0.3, 0.2])
    fo = np.array([0.0, 0.0, 30.0, 0.0, 0.0, 0.0])
    alpha = 0.6
    res = two_arms(comp=(True, True)).allocate(fo, [l1, l2], [d1, d2], alpha=alpha)
    # arm-2 compensates arm-1's hit (eqs. 13, 16), and arm-1 compensates arm-2's (the same, swapped)
    f2c, m2c = -d1[:3], -(d1[3:] + skew(l1) @ d1[:3] - skew(l2) @ d1[:3])
    f1c, m1c = -d2[:3], -(d2[3:] + skew(l2) @ d2[:3] - skew(l1) @ d2[:3])
    expected = np.linalg.pinv(grasp_matrix([l1, l2])) @ fo + alpha * np.r_[f1c, m1c, f2c, m2c]
    np.testing.assert_allclose(res.wrenches.ravel(), expected, atol=1e-12)
    w_ext = grasp_matrix([l1, l2]) @ np.r_[d1, d2]
    np.testing.assert_allclose(res.residual, (1 - alpha) * w_ext, atol=1e-12)


def test_no_compensator_means_no_compensation():
    d1 = np.array([0, 0, 25.0, 0, 0, 0])
    res = two_arms(comp=(False, False)).allocate(np.zeros(6), [R1, R2], [d1, np.zeros(6)], alpha=1.0)
    np.testing.assert_allclose(res.wrenches, 0, atol=1e-14)


def test_sole_compensator_that_is_hit_compensates_itself():
    """C = {d}: C_d = C, so arm-1 cancels its own disturbance."""
    d1 = np.array([1.0, 0, 25.0, 0, 0.2, 0])
    res = two_arms(comp=(True, False)).allocate(np.zeros(6), [R1, R2], [d1, np.zeros(6)], alpha=1.0)
    np.testing.assert_allclose(res.wrenches[0], -d1, atol=1e-12)
    np.testing.assert_allclose(res.wrenches[1], 0, atol=1e-14)


vec = st.lists(st.floats(-50, 50), min_size=6, max_size=6).map(np.array)
pos = st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(k=st.integers(2, 4), data=st.data(), alpha=st.floats(0, 1))
def test_property_object_wrench_identity(k, data, alpha):
    """G F_a(alpha) = F_o^d - alpha w_ext whenever some arm compensates."""
    grasps = np.array([data.draw(pos) for _ in range(k)])
    dist = np.array([data.draw(vec) for _ in range(k)])
    comp = data.draw(st.lists(st.booleans(), min_size=k, max_size=k).filter(any))
    shares = data.draw(st.lists(st.floats(0.1, 10), min_size=2 * k, max_size=2 * k))
    fo = data.draw(vec)
    arms = [ArmConfig(f"a{i}", comp[i], mass_share=shares[2 * i], inertia_share=shares[2 * i + 1])
            for i in range(k)]
    res = Allocator(arms, method="analytic").allocate(fo, grasps, dist, alpha=alpha)
    g = grasp_matrix(grasps)
    w_ext = g @ dist.ravel()
    np.testing.assert_allclose(g @ res.wrenches.ravel(), fo - alpha * w_ext, atol=1e-8)
    # and it matches the reference written from the definition
    w = np.repeat(np.array(shares).reshape(k, 2), 3, axis=1).ravel()
    fa, *_ = analytic(fo, grasps, dist, comp, w, alpha)
    np.testing.assert_allclose(res.wrenches.ravel(), fa, atol=1e-8)


def test_share_weights_shift_the_load():
    """A 3:1 mass share gives arm-1 three quarters of a pure lift (non-squeezing)."""
    arms = [ArmConfig("a", True, mass_share=3.0), ArmConfig("b", True, mass_share=1.0)]
    res = Allocator(arms, method="analytic").allocate([0, 0, 40.0, 0, 0, 0], [R1 * 0, R1 * 0], np.zeros((2, 6)))
    np.testing.assert_allclose(res.wrenches[:, 2], [30.0, 10.0], atol=1e-12)
    np.testing.assert_allclose(res.internal, 0, atol=1e-12)


def test_per_axis_alpha_in_object_axes():
    rot = rotation_from_quaternion([np.cos(0.3), 0, np.sin(0.3), 0])  # 0.6 rad about y
    d1 = np.array([2.0, -3.0, 25.0, 0.5, 0.1, -0.2])
    a = np.array([1.0, 0.0, 0.5, 0.2, 1.0, 0.0])
    arms = [ArmConfig("arm1", False), ArmConfig("arm2", True)]
    res = Allocator(arms, method="analytic", alpha_mode="per_axis").allocate(
        np.zeros(6), [R1, R2], [d1, np.zeros(6)], object_rotation=rot, alpha=a)
    r6 = np.kron(np.eye(2), rot)
    g = grasp_matrix([R1, R2])
    w_ext = g[:, :6] @ d1
    # object-axis components of the remaining disturbance are (1 - alpha) of w_ext's
    np.testing.assert_allclose(r6.T @ res.object_wrench, (1 - a) * (r6.T @ w_ext), atol=1e-12)
    # and a uniform per-axis alpha equals the scalar one
    res_u = Allocator(arms, method="analytic", alpha_mode="per_axis").allocate(
        np.zeros(6), [R1, R2], [d1, np.zeros(6)], object_rotation=rot, alpha=np.full(6, 0.4))
    res_s = Allocator(arms, method="analytic").allocate(np.zeros(6), [R1, R2], [d1, np.zeros(6)], alpha=0.4)
    np.testing.assert_allclose(res_u.wrenches, res_s.wrenches, atol=1e-12)


def test_reported_torque_and_internal_wrench():
    rng = np.random.default_rng(1)
    J = [rng.normal(size=(6, 7)) for _ in range(2)]
    b = [rng.normal(size=7) for _ in range(2)]
    rot = rotation_from_quaternion([1, 0.2, -0.1, 0.3])
    d1 = np.array([0, 0, 25.0, 0, 0, 0])
    fo = np.array([0, 0, 33.9, 0, 0, 0])
    res = two_arms().allocate(fo, [R1, R2], [d1, np.zeros(6)], J, b, rot, alpha=1.0)
    for i in range(2):
        np.testing.assert_allclose(res.torques[i], J[i].T @ res.wrenches[i] + b[i], atol=1e-12)
    g = grasp_matrix([R1, R2])
    total = res.wrenches.ravel() + np.r_[d1, np.zeros(6)]
    internal_world = (np.eye(12) - np.linalg.pinv(g) @ g) @ total
    for i in range(2):
        blk = internal_world[6 * i : 6 * i + 6]
        np.testing.assert_allclose(res.internal[i, :3], rot.T @ blk[:3], atol=1e-12)
        np.testing.assert_allclose(res.internal[i, 3:], rot.T @ blk[3:], atol=1e-12)
    # internal wrenches exert nothing on the object
    np.testing.assert_allclose(g @ internal_world, 0, atol=1e-10)


def test_unknown_method_and_mode_are_named():
    with pytest.raises(ValueError, match="method: unknown 'lp'; available: qp, analytic"):
        Allocator([ArmConfig("a", True)], method="lp")
    with pytest.raises(ValueError, match="alpha_mode"):
        Allocator([ArmConfig("a", True)], alpha_mode="vector")

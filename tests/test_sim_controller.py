"""The controller's compiled law (coopload/sim/_controller.c) against its numpy law (coopload/sim/controller.py).

Both compute F_o^d, the pose error, every arm's bias b_i and F_i^ext from tau_ext from the
same arguments, so they must agree to 1e-12 on random states for any number of arms and
joints, and refuse the same input. log3 is checked against pinocchio.log3 and exp3,
near 0 and near pi included.
"""

from __future__ import annotations

import os
import shutil

import numpy as np
import pinocchio as pin
import pytest

from coopload.core.native import DISABLE_ENV
from coopload.sim import controller as ctl
from coopload.sim.controller import ControlLaw, kernel, kernel_state

# with a compiler at hand the extension must have been built at install: only its absence excuses a skip
_NO_COMPILER = kernel_state() != "compiled" and not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))
needs_kernel = pytest.mark.skipif(kernel() is None and (bool(os.environ.get(DISABLE_ENV)) or _NO_COMPILER),
                                  reason="COOPLOAD_NO_KERNEL, or no C compiler built sim._controller")


def _close(a, b, tol, what):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = max(1.0, float(np.max(np.abs(b))) if b.size else 1.0)
    err = float(np.max(np.abs(a - b))) if b.size else 0.0
    assert err <= tol * scale, f"{what}: compiled and numpy differ by {err:.3g} (scale {scale:.3g})"


def _random_rotation(rng, angle=None):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return pin.exp3(axis * (rng.uniform(0, np.pi) if angle is None else angle))


def _law_args(rng, n_joints, bias):
    return dict(n_joints=n_joints, mass=rng.uniform(0.5, 5.0), inertia=rng.uniform(1e-3, 0.5, 3),
                gravity=rng.normal(scale=5.0, size=3), p_start=rng.normal(size=3), p_goal=rng.normal(size=3),
                t_move=rng.uniform(1.0, 10.0), kp_lin=rng.uniform(10, 200), kd_lin=rng.uniform(5, 50),
                k_rot=rng.uniform(5, 80), d_rot=rng.uniform(1, 20), null_kp=rng.uniform(1, 60),
                null_kd=rng.uniform(0.5, 10), q_posture=rng.uniform(-2, 2, sum(n_joints)), bias=bias)


def _pair(rng, n_joints):
    """The same law, compiled and numpy, each with its own bias buffer."""
    b_c, b_n = np.zeros(sum(n_joints)), np.zeros(sum(n_joints))
    args = _law_args(rng, n_joints, b_c)
    comp = kernel().ControlLaw(**args)
    ref = ControlLaw(**{**args, "bias": b_n})
    return comp, ref, b_c, b_n, args


def _state(rng, n_joints, t_move, jac_scale=1.0):
    k = len(n_joints)
    jacs = [rng.normal(scale=jac_scale, size=(6, n)) for n in n_joints]
    nles = [rng.normal(scale=20.0, size=n) for n in n_joints]
    qs = [rng.uniform(-3, 3, n) for n in n_joints]
    dqs = [rng.normal(size=n) for n in n_joints]
    t = rng.uniform(0.0, 1.5 * t_move)
    return dict(t=t, pos=rng.normal(size=3), rot=_random_rotation(rng), vel6=rng.normal(size=6), jacs=jacs,
                nles=nles, qs=qs, dqs=dqs, k=k)


def _tick_both(comp, ref, b_c, b_n, s, tau_ext=None):
    a = (s["t"], s["pos"], s["rot"], s["vel6"], s["jacs"], s["nles"], s["qs"], s["dqs"])
    if tau_ext is None:
        fo_c, e_c = comp.tick(*a)
        fo_n, e_n = ref.tick(*a)
        return fo_c, e_c, None, fo_n, e_n, None
    fx_c, fx_n = np.full((s["k"], 6), 7.0), np.full((s["k"], 6), 7.0)  # rows without tau_ext stay as they are
    fo_c, e_c = comp.tick(*a, tau_ext, fx_c)
    fo_n, e_n = ref.tick(*a, tau_ext, fx_n)
    return fo_c, e_c, fx_c, fo_n, e_n, fx_n


# ---- log3 -------------------------------------------------------------------------------


def _log3_cases(rng):
    cases = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(200):
        cases.append(_random_rotation(rng))
    for angle in (0.0, 1e-12, 1e-9, 1e-7, 6e-6, 1e-5, 2.4e-3, 1e-2):  # around Pinocchio's Taylor switches
        cases += [_random_rotation(rng, angle) for _ in range(5)]
    for gap in (0.0, 1e-12, 1e-9, 1e-7, 1e-6, 6e-6, 1e-5, 1e-3):  # near pi, random and coordinate axes
        cases += [_random_rotation(rng, np.pi - gap) for _ in range(5)]
        for axis in np.vstack([np.eye(3), -np.eye(3), [[1, 1, 0], [0, -1, 1], [1, -1, 1]]]):
            cases.append(pin.exp3((np.pi - gap) * axis / np.linalg.norm(axis)))
    for _ in range(20):  # rounding-level departures from orthogonality (as a measured pose has)
        cases.append(_random_rotation(rng) + rng.normal(scale=1e-12, size=(3, 3)))
    return cases


@needs_kernel
def test_log3_matches_pinocchio_near_zero_near_pi_and_in_between():
    rng = np.random.default_rng(3)
    log3 = kernel().log3
    checked = 0
    for r in _log3_cases(rng):
        ours, theirs = log3(r), pin.log3(r)
        assert np.max(np.abs(ours - theirs)) <= 1e-12, (r, ours, theirs)
        theta = np.linalg.norm(ours)
        assert theta <= np.pi + 1e-12
        if theta < np.pi - 1e-3:  # off pi the rotation vector is unique: exp3 gives R back
            assert np.max(np.abs(pin.exp3(ours) - r)) <= 1e-11
        else:  # at pi +-axis are both logs; either must give R back
            assert np.max(np.abs(pin.exp3(ours) - r)) <= 1e-5
        checked += 1
    assert checked == len(_log3_cases(np.random.default_rng(3)))


@needs_kernel
def test_log3_refuses_a_wrong_shape():
    with pytest.raises(ValueError, match=r"R: shape \(3,\); expected \(3, 3\)"):
        kernel().log3(np.zeros(3))


# ---- the whole tick ----------------------------------------------------------------------


@needs_kernel
@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_compiled_and_numpy_agree_on_random_states(k):
    rng = np.random.default_rng(100 + k)
    checked = 0
    for trial in range(30):
        n_joints = tuple(int(n) for n in rng.integers(6, 13, size=k))  # mixed n_i, 6..12
        comp, ref, b_c, b_n, args = _pair(rng, n_joints)
        assert comp.n_joints == n_joints
        s = _state(rng, n_joints, args["t_move"])
        if trial % 3 == 0:
            tau_ext = None
        else:  # some arms given an external joint torque, the others None
            tau_ext = [rng.normal(scale=5.0, size=n) if (i + trial) % 2 else None for i, n in enumerate(n_joints)]
            if all(te is None for te in tau_ext):
                tau_ext[0] = rng.normal(scale=5.0, size=n_joints[0])
        if trial % 5 == 4:  # non-contiguous and Fortran-ordered inputs, as a caller may hand them
            s["jacs"] = [np.asfortranarray(j) for j in s["jacs"]]
            s["qs"] = [np.repeat(q, 2)[::2] for q in s["qs"]]
            s["rot"] = np.asfortranarray(s["rot"])
            s["vel6"] = s["vel6"].tolist()
        fo_c, e_c, fx_c, fo_n, e_n, fx_n = _tick_both(comp, ref, b_c, b_n, s, tau_ext)
        _close(fo_c, fo_n, 1e-12, "F_o^d")
        _close(e_c, e_n, 1e-12, "pose error")
        _close(b_c, b_n, 1e-12, "bias")
        assert isinstance(e_c, tuple) and len(e_c) == 6 and all(isinstance(x, float) for x in e_c)
        if tau_ext is not None:
            _close(fx_c, fx_n, 1e-12, "F^ext")
            assert np.all(fx_c[[te is None for te in tau_ext]] == 7.0)
            for i, te in enumerate(tau_ext):  # F_i^ext reproduces the tau_ext's row-space part
                if te is not None:
                    j = s["jacs"][i]
                    proj = j.T @ np.linalg.lstsq(j.T, te, rcond=None)[0]
                    _close(j.T @ fx_c[i], proj, 1e-10, "J^T F^ext")
        checked += 1
    assert checked == 30


@needs_kernel
def test_the_bias_is_the_null_space_projection_of_the_posture_torque():
    rng = np.random.default_rng(7)
    checked = 0
    for n_joints in ((7,), (7, 7), (6, 9, 12), (12, 7, 8, 6)):
        comp, ref, b_c, b_n, args = _pair(rng, n_joints)
        s = _state(rng, n_joints, args["t_move"])
        _tick_both(comp, ref, b_c, b_n, s)
        off = np.cumsum((0,) + n_joints)
        for i, n in enumerate(n_joints):
            j, q, dq = s["jacs"][i], s["qs"][i], s["dqs"][i]
            tau0 = args["null_kp"] * (args["q_posture"][off[i] : off[i + 1]] - q) - args["null_kd"] * dq
            p = np.eye(n) - j.T @ np.linalg.solve(j @ j.T, j)
            _close(b_c[off[i] : off[i + 1]], s["nles"][i] + p @ tau0, 1e-11, f"arm {i} bias")
            _close(j @ (b_c[off[i] : off[i + 1]] - s["nles"][i]), np.zeros(6), 1e-10, "J P tau0")
            checked += 1
    assert checked == 1 + 2 + 3 + 4


@needs_kernel
def test_object_wrench_before_at_and_after_the_move():
    rng = np.random.default_rng(11)
    checked = 0
    for n_joints in ((7, 7), (6,), (8, 10, 12)):
        comp, ref, b_c, b_n, args = _pair(rng, n_joints)
        tm = args["t_move"]
        for t in (0.0, 1e-9, 0.5 * tm, tm * (1 - 1e-12), tm, 2 * tm):
            s = _state(rng, n_joints, tm)
            s["t"] = t
            if t == 0.0:
                s["rot"] = np.eye(3)
                s["vel6"] = np.zeros(6)
            fo_c, e_c, _, fo_n, e_n, _ = _tick_both(comp, ref, b_c, b_n, s)
            _close(fo_c, fo_n, 1e-12, f"F_o^d at t = {t}")
            _close(e_c, e_n, 1e-12, f"error at t = {t}")
            checked += 1
        # at rest at the goal, level: the wrench holds the weight against the model's gravity
        s = _state(rng, n_joints, tm)
        s.update(t=2 * tm, pos=np.array(args["p_goal"]), rot=np.eye(3), vel6=np.zeros(6))
        fo_c, e_c, *_ = _tick_both(comp, ref, b_c, b_n, s)
        _close(fo_c, np.r_[-args["mass"] * np.asarray(args["gravity"]), 0, 0, 0], 1e-12, "holding F_o^d")
        assert max(abs(x) for x in e_c) <= 1e-15
        checked += 1
    assert checked == 3 * 7


@needs_kernel
def test_ill_conditioned_jacobians_agree_to_the_conditioning():
    rng = np.random.default_rng(5)
    checked = 0
    for cond in (1e2, 1e3, 1e4):
        for n_joints in ((7, 7), (6, 12, 9)):
            comp, ref, b_c, b_n, args = _pair(rng, n_joints)
            s = _state(rng, n_joints, args["t_move"])
            for i, n in enumerate(n_joints):  # singular values 1 .. 1/cond: near a singularity
                u, _, vt = np.linalg.svd(rng.normal(size=(6, n)), full_matrices=False)
                s["jacs"][i] = u @ np.diag(np.geomspace(1.0, 1.0 / cond, 6)) @ vt
            tau_ext = [rng.normal(size=n) for n in n_joints]
            _, _, fx_c, _, _, fx_n = _tick_both(comp, ref, b_c, b_n, s, tau_ext)
            # normal equations: rounding grows with cond(J J^T) = cond^2
            _close(b_c, b_n, 1e-14 * cond**2, f"bias, cond(J) = {cond:g}")
            _close(fx_c, fx_n, 1e-14 * cond**3, f"F^ext, cond(J) = {cond:g}")
            checked += 1
    assert checked == 6


@needs_kernel
def test_a_singular_jacobian_is_refused_by_both_naming_the_arm():
    rng = np.random.default_rng(9)
    checked = 0
    for n_joints, arm in (((7,), 0), ((7, 7), 1), ((6, 8, 12), 2), ((9, 7, 6, 7), 1)):
        comp, ref, b_c, b_n, args = _pair(rng, n_joints)
        s = _state(rng, n_joints, args["t_move"])
        s["jacs"][arm][3] = 0.0  # an angular row lost: J J^T exactly singular
        for law in (comp, ref):
            with pytest.raises(np.linalg.LinAlgError, match=rf"J J\^T of arm {arm} singular at t = "):
                law.tick(s["t"], s["pos"], s["rot"], s["vel6"], s["jacs"], s["nles"], s["qs"], s["dqs"])
            checked += 1
    assert checked == 8


@needs_kernel
def test_wrong_input_is_refused_by_both_naming_the_field():
    rng = np.random.default_rng(13)
    n_joints = (7, 6)
    comp, ref, b_c, b_n, args = _pair(rng, n_joints)
    checked = 0
    bad_cases = [
        ("jacobians", lambda s: s["jacs"].__setitem__(1, np.zeros((6, 7))), r"jacobians\[1\]: shape \(6, 7\); "
                                                                           r"expected \(6, 6\)"),
        ("nles", lambda s: s["nles"].__setitem__(0, np.zeros(6)), r"nles\[0\]: shape \(6,\); expected \(7,\)"),
        ("jacobians", lambda s: s["jacs"].pop(), r"jacobians: 1 entries; expected one per arm \(2\)"),
    ]
    for _, spoil, msg in bad_cases:
        for law in (comp, ref):
            s = _state(rng, n_joints, args["t_move"])
            spoil(s)
            with pytest.raises(ValueError, match=msg):
                law.tick(s["t"], s["pos"], s["rot"], s["vel6"], s["jacs"], s["nles"], s["qs"], s["dqs"])
            checked += 1
    s = _state(rng, n_joints, args["t_move"])
    for name, value, msg in (("rot", np.eye(4), r"rot: shape \(4, 4\); expected \(3, 3\)"),
                             ("vel6", [0.0] * 5, r"vel6: shape \(5,\); expected \(6,\)"),
                             ("pos", [0.0, np.nan, 0.0], r"pos\[1\]: not a finite number")):
        a = {**s, name: value}
        with pytest.raises(ValueError, match=msg):
            comp.tick(a["t"], a["pos"], a["rot"], a["vel6"], a["jacs"], a["nles"], a["qs"], a["dqs"])
        checked += 1
    for field, value, msg in (("n_joints", (7, 0), r"n_joints\[1\]"), ("mass", 0.0, "mass"),
                              ("q_posture", np.zeros(3), r"q_posture: shape \(3,\); expected \(13,\)"),
                              ("bias", np.zeros(13, dtype=np.float32), "bias")):
        with pytest.raises(ValueError, match=msg):
            kernel().ControlLaw(**{**args, field: value})
        checked += 1
    assert checked == 3 * 2 + 3 + 4


def test_no_kernel_env_selects_the_numpy_law(monkeypatch):
    from coopload.core import native

    monkeypatch.setenv(DISABLE_ENV, "1")
    monkeypatch.setattr(native, "_LOADED", {})  # import afresh under the switch
    assert ctl.kernel() is None and ctl.kernel_state() == f"numpy: disabled by {DISABLE_ENV}"


# ---- in the loop -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    from coopload.sim.scene import Scene

    s = Scene()
    s.reset()
    return s


@needs_kernel
def test_the_controller_computes_the_same_tick_with_either_law(scene):
    from coopload.sim.controller import Controller

    rng = np.random.default_rng(17)
    d = scene.data
    arms = scene.arms
    comp, ref = Controller(scene, compiled=True), Controller(scene, compiled=False)
    assert comp.path == "compiled" and ref.path == "numpy"
    checked = 0
    for trial in range(6):
        qs = [d.qpos[a.qadr : a.qadr + 7] + rng.normal(scale=0.05, size=7) for a in arms]
        dqs = [rng.normal(scale=0.2, size=7) for _ in arms]
        pos = d.xpos[scene.rod_body] + rng.normal(scale=0.01, size=3)
        rot = _random_rotation(rng, 0.05)
        vel, w_body = rng.normal(scale=0.1, size=3), rng.normal(scale=0.1, size=3)
        flanges = pos + rng.normal(scale=0.3, size=(2, 3))
        f_ext = np.zeros((2, 6))
        f_ext[0, 2] = 25.0
        tau_ext = [rng.normal(size=7), None] if trial % 2 else None
        t = (0.5, 9.0, 40.0)[trial % 3]
        out = [c.compute(t, qs, dqs, pos, rot, vel, w_body, flanges, f_ext=f_ext, tau_ext=tau_ext) for c in (comp, ref)]
        (res_c, e_c, fx_c, g_c), (res_n, e_n, fx_n, g_n) = out
        _close(e_c, e_n, 1e-12, "pose error")
        _close(fx_c, fx_n, 1e-12, "F^ext used")
        _close(comp._bias, ref._bias, 1e-12, "bias")
        assert res_c.status == res_n.status and res_c.alpha == pytest.approx(res_n.alpha, abs=1e-9)
        for tc, tn in zip(res_c.torques, res_n.torques):
            _close(tc, tn, 1e-9, "motor torques")
        checked += 1
    assert checked == 6


@needs_kernel
def test_the_compiled_weld_reader_matches_numpy_in_the_loop(scene):
    import mujoco

    from coopload.sim.weld import WeldProbe

    m, d = scene.model, scene.data
    probe = WeldProbe(m, d, scene.weld, scene.rod_body, scene.rod_dadr)
    read_c, read_n = probe.reader(), probe.reader(compiled=False)
    assert read_c is not read_n and read_c.check_rows == probe.check_rows
    rng = np.random.default_rng(19)
    checked = 0
    for _ in range(20):  # random torques shake the welds: their forces change every step
        d.ctrl[:] = rng.uniform(-20, 20, m.nu)
        mujoco.mj_step(m, d)
        out_c, out_n = np.zeros((len(scene.weld), 6)), np.zeros((len(scene.weld), 6))
        read_c(out_c)
        read_n(out_n)
        assert np.max(np.abs(out_n)) > 0.0
        _close(out_c, out_n, 1e-12, "weld forces on the rod")
        checked += 1
    read_c.check_rows()
    assert checked == 20
    scene.reset()
    with pytest.raises(ValueError, match=r"out: must be a writeable C-contiguous float64 array of shape \(2, 6\)"):
        kernel().weld_rod_forces(d.efc_force, d.efc_J, 2, m.nv, scene.rod_dadr, np.zeros((2, 5)))


@needs_kernel
def test_put_rows_and_rows_minus_copy_exactly_and_refuse_what_does_not_fit():
    mod = kernel()
    rng = np.random.default_rng(23)
    a, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    out = np.zeros((3, 3))
    mod.rows_minus(a, b, out)
    assert np.array_equal(out, a - b)
    rows, src = np.zeros((4, 2, 6)), rng.normal(size=(2, 6))
    mod.put_rows(2, (src,), (rows,))
    mod.put_rows(0, ([1.0, 2.0],), (out[0],))  # any array-like source
    assert np.array_equal(rows[2], src) and not rows[[0, 1, 3]].any() and out[0, :2].tolist() == [1.0, 2.0]
    with pytest.raises(ValueError, match=r"dsts\[0\]: 48 doubles, too few for block 4 of 12"):
        mod.put_rows(4, (src,), (rows,))
    with pytest.raises(ValueError, match=r"dsts\[0\]: must be a writeable C-contiguous float64 array"):
        mod.put_rows(0, (src,), (rows[:, 0],))
    with pytest.raises(ValueError, match=r"a must have shape \(3, 3\) and b \(3,\)"):
        mod.rows_minus(a[:2], b, out)


@needs_kernel
def test_the_loops_compiled_copies_record_what_the_numpy_assignments_do(monkeypatch):
    from coopload.sim.scenarios import get, shortened
    from coopload.sim.simulation import Simulation

    sc = shortened(get("paper"), 0.1, 0.2, 0.3)
    spec = next(r for r in sc.runs if r.name == "qp")
    fast = sc.simulation(spec).execute()
    monkeypatch.setattr(Simulation, "_put_rows", lambda self, *a: None)
    plain = sc.simulation(spec).execute()
    for name in ("error", "alpha", "torque", "applied", "internal", "internal_measured", "weld_wrench", "grasps"):
        assert np.array_equal(getattr(fast, name), getattr(plain, name), equal_nan=True), name
    assert np.abs(fast.torque).max() > 0.0

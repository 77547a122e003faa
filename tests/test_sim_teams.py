"""Other robots in the simulator: teams placed by the rule, the Panda pair, a mixed pair and K = 3.

Short runs (the push at 10-13 s, after the 8 s move), as tests/test_sim_paper.py does for the
iiwa14 pair: the compensated error must be at most 1 % of the uncompensated one on every axis
that the push moves, and the QP must keep every commanded torque within its limit in ``limits``.
"""

import mujoco
import numpy as np
import pinocchio as pin
import pytest
from typer.testing import CliRunner

from coopload.cli.main import app
from coopload.sim import robots as sim_robots
from coopload.sim.metrics import run_metrics
from coopload.sim.scenario import LOAD_FRACTION
from coopload.sim.scenarios import get, shortened
from coopload.sim.scene import BASE_REACH_FRACTIONS, MIN_MARGIN, Scene, SceneConfig, SceneError

PUSH = (10.0, 13.0)
DURATION = 13.2


def _runs(name, robots=None, runs=None):
    sc = shortened(get(name, robots), *PUSH, DURATION)
    out = {}
    for spec in sc.runs:
        if runs is None or spec.name in runs:
            r = sc.simulation(spec).execute()
            out[spec.name] = (r, run_metrics(sc, r, sc.torque_limits))
    return sc, out


def _check_reduction(runs, axes=("z", "pitch")):
    none = runs["none"][1]["max_abs_error"]
    qp = runs["qp"][1]["max_abs_error"]
    checked = 0
    for axis in axes:
        assert none[axis] > 1e-3  # the push does move the object
        assert qp[axis] <= 0.01 * none[axis], (axis, qp[axis], none[axis])
        checked += 1
    assert checked == len(axes)
    assert runs["qp"][1]["allocation_not_optimal_ticks"] == 0


@pytest.mark.parametrize("team", [("panda", "panda"), ("panda", "ur5")])
def test_pair_compensation_within_one_percent(team):
    sc, runs = _runs("paper", team, runs=("none", "qp"))
    assert tuple(sc.robots) == team
    _check_reduction(runs)
    m = runs["qp"][1]
    assert m["alpha"]["min"] == pytest.approx(1.0)
    # the push was scaled so that full compensation stays within LOAD_FRACTION of the ratings (quasi-static)
    assert max(m["max_torque_ratio"].values()) < LOAD_FRACTION + 0.05
    if team == ("panda", "panda"):
        assert 0.0 < sc.push_scale < 1.0 and sc.push_force[2] == pytest.approx(25.0 * sc.push_scale)


def test_panda_limits_qp_within_ratings():
    sc, runs = _runs("limits", ("panda", "panda"))
    ratings = np.array(sim_robots.ratings(sim_robots.library.describe("panda")))
    derated = np.flatnonzero(np.asarray(sc.torque_limits[1]) < ratings)
    assert len(derated) == 1  # one joint of arm-2 derated below the rating
    r, m = runs["qp"]
    lim = np.concatenate([np.asarray(x, float) for x in sc.torque_limits])
    assert np.all(lim <= np.tile(ratings, 2) + 1e-12)
    assert np.max(np.abs(r.torque) / lim) <= 1 + 1e-6
    assert m["saturated_ticks"] == 0 and m["allocation_not_optimal_ticks"] == 0
    w = (r.t >= PUSH[0] + 1) & (r.t < PUSH[1])
    assert 0.05 < np.nanmin(r.alpha[w]) and np.nanmax(r.alpha[w]) < 0.95  # partial compensation
    # the analytic run asks the derated joint for more than it has, and its motor saturates
    assert runs["analytic"][1]["max_torque_ratio"]["arm2"] > 1.2
    assert runs["analytic"][1]["max_applied_torque_ratio"]["arm2"] <= 1 + 1e-9


@pytest.mark.parametrize("team", [None, ("panda", "ur5", "iiwa14")])
def test_plate_three_arms_share_the_compensation(team):
    sc, runs = _runs("plate", team, runs=("none", "qp"))
    assert len(sc.robots) == 3
    _check_reduction(runs, axes=("z", "pitch"))
    r, m = runs["qp"]
    w = (r.t >= PUSH[0] + 1) & (r.t < PUSH[1])
    # the push loads the plate: both compensating arms carry internal stress, the pushed one too
    steady = np.abs(r.internal[w]).max(axis=0)  # (3, 6)
    assert np.all(steady[:, 2] > 1.0)  # f_z [N], every arm
    assert np.all(steady[1:, 3:].max(axis=1) > 0.5)  # arm-2 and arm-3 twist against the push [N m]
    assert m["internal_steady_state"]["max_relative_difference"] < 0.02  # welds agree with the prediction


TEAMS = [("panda", "ur5", "iiwa14"), ("ur3", "xarm7"), ("ur10", "z1")]


@pytest.mark.parametrize("team", TEAMS)
def test_rule_places_any_team(team):
    """Bases by the rule, flanges on the grasps at start and goal, margins, and the composed scene
    against each arm's Pinocchio model (M blocks, bias, flange Jacobian) at random states."""
    k = len(team)
    grasps = ((-0.25, 0.0, 0.0), (0.25, 0.0, 0.0)) if k == 2 else ((-0.18, 0, 0), (0.18, -0.1, 0), (0.18, 0.1, 0))
    s = Scene(SceneConfig(robots=team, grasps=grasps))
    s.reset()
    assert s.weld_error() < 1e-12 and s.layout.placed_by_rule
    mid = 0.5 * (np.array(s.cfg.com_start) + np.array(s.cfg.com_goal))
    placed = posed = 0
    for a, r in zip(s.arms, s.cfg.grasp_points()):
        shoulder, reach = sim_robots.reach(sim_robots.library.describe(a.robot))
        u = np.array([r[0], r[1], 0.0]) / np.linalg.norm(r[:2])
        # on the outward line through the grasp, at one of the rule's fractions of the reach, shoulder level
        f = float(np.dot(a.base + [0, 0, shoulder] - mid - r, u)) / reach
        assert min(abs(f - x) for x in BASE_REACH_FRACTIONS) < 1e-12
        np.testing.assert_allclose(a.base, mid + r + f * reach * u - [0, 0, shoulder], atol=1e-12)
        # the base faces its grasp: the model's first joint is turned by the yaw atan2(-u_y, -u_x)
        yaw = s.layout.yaws[s.arms.index(a)]
        assert yaw == pytest.approx(np.arctan2(-u[1], -u[0]), abs=1e-12)
        placed += 1
    for com in (s.cfg.com_start, s.cfg.com_goal):
        qs = s.configuration(com)
        assert s.joint_limit_margin(qs) >= MIN_MARGIN
        for a, q, (p, rot) in zip(s.arms, qs, s.grasp_targets(com)):
            pose = s.flange_pose(a, q)
            assert np.allclose(pose.translation, p, atol=1e-9) and np.allclose(pose.rotation, rot, atol=1e-9)
            posed += 1
    assert placed == k and posed == 2 * k
    m, d = s.model, mujoco.MjData(s.model)
    full = np.zeros((m.nv, m.nv))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(3):
        d.qpos[:], d.qvel[:] = m.qpos0, 0.0
        for a in s.arms:
            n = a.model.nv
            lo, hi = sim_robots._limits(a.model)
            d.qpos[a.qadr : a.qadr + n] = rng.uniform(lo, hi)
            d.qvel[a.dadr : a.dadr + n] = rng.normal(size=n)
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        for a in s.arms:
            n = a.model.nv
            sl = slice(a.dadr, a.dadr + n)
            q, dq = d.qpos[a.qadr : a.qadr + n].copy(), d.qvel[sl].copy()
            mass = pin.crba(a.model, a.data, q)
            np.testing.assert_allclose(np.triu(mass) + np.triu(mass, 1).T, full[sl, sl], atol=1e-9)
            np.testing.assert_allclose(pin.nonLinearEffects(a.model, a.data, q, dq), d.qfrc_bias[sl], atol=1e-9)
            jac = pin.computeFrameJacobian(a.model, a.data, q, a.frame, pin.LOCAL_WORLD_ALIGNED)
            mujoco.mj_jacSite(m, d, jp, jr, m.site(f"{a.name}/flange").id)
            np.testing.assert_allclose(jac, np.vstack([jp, jr])[:, sl], atol=1e-9)
            checked += 1
    assert checked == 3 * k


def test_unreachable_or_unknown_team_is_a_clear_error():
    with pytest.raises(SceneError, match="robots: unknown robot 'nope'"):
        Scene(SceneConfig(robots=("panda", "nope")))
    with pytest.raises(SceneError, match="robots: 2 robots for 3 grasp points"):
        Scene(SceneConfig(robots=("panda", "panda"), grasps=((-0.2, 0, 0), (0.2, 0, 0), (0, 0.2, 0))))


@pytest.mark.parametrize("args, message", [
    (["--robots", "panda,nope"], "error: --robots: unknown robot 'nope'"),
    (["--robots", "panda,,ur5"], "error: --robots: give one robot name per arm"),
])
def test_cli_robots_bad_input_exits_2(args, message, tmp_path):
    res = CliRunner().invoke(app, ["simulate", "paper", "--out", str(tmp_path / "x")] + args)
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output


def test_registered_robot_builds_a_scene():
    """A robot registered in the store (no meshes in its description) stands in a mixed team."""
    from coopload.robots import store as registry
    from coopload.robots.description import validate

    panda = sim_robots.library.describe("panda")
    desc, _ = validate("sim_user_panda", "urdf", open(panda.path).read(), "panda_link8", dict(panda.locked_joints))
    store = registry.default_store()
    store.remove(desc.name)
    store.add(desc)
    try:
        s = Scene(SceneConfig(robots=("sim_user_panda", "ur5")))
        s.reset()
        assert s.weld_error() < 1e-12 and s.arms[0].robot == "sim_user_panda"
        m = s.model
        user_geoms = [g for g in range(m.ngeom) if m.body(int(m.geom_bodyid[g])).name.startswith("arm1/")]
        kinds = {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_SPHERE)}
        # drawn as capsules: the description has no meshes
        assert user_geoms and all(int(m.geom_type[g]) in kinds for g in user_geoms)
        # the bundled panda's kinematics: the same reach (its posture comes from the seeded search: the
        # registered name has no entry in coopload.sim.robots.NOMINAL)
        assert sim_robots.reach(desc) == pytest.approx(sim_robots.reach(panda), abs=1e-12)
        assert s.joint_limit_margin(s.configuration(s.cfg.com_goal)) >= MIN_MARGIN
    finally:
        store.remove(desc.name)

"""The four validation scenarios and the simulation loop.

Every run: 1 kHz control and simulation, ``mj_step1`` (kinematics at the new
state) -> controller -> ``mj_step2`` (dynamics and integration); the
controller sees the true rod pose (as the paper takes it from Gazebo) and the
arms' joint states. Times in s, forces in N, torques in N*m.

Scenarios (``SCENARIOS``):

* ``paper``: 25 N +z at arm-1's flange, t in [35, 90) s of 120 s; the
  controller is told F_1^ext. Runs none (alpha = 0), analytic (alpha = 1), qp.
* ``link``: the same push at a point on arm-1's link 4 (the elbow); the
  controller is not told: the product's streaming ``Session`` (coopload/sim/remote.py) observes
  tau_ext (momentum observer, the weld's force as the wrist F/T reading), detects and
  isolates the hit, F_1^ext = (J_1^T)^+ tau_coll, and allocates. Runs none, analytic, qp.
* ``limits``: arm-2 joint 5 (0-based index 4) derated from 110 to 7 N*m, in the
  allocator and in MuJoCo: holding the rod needs ~1 N*m there, the push without
  compensation ~3, full compensation ~11.4. Runs analytic (alpha = 1, the motor
  saturates), qp (alpha* each tick).
* ``fragile``: an internal-wrench limit on the rod, |f_z| <= 18 N and |m_y| <= 8 N*m
  per arm (object axes); without compensation the push itself loads 11.8 N / 2.9 N*m,
  full compensation 25 N / 12.5 N*m. Runs analytic, qp.
* ``plate``: K = 3, three iiwa14 hold a 0.4 x 0.4 x 0.01 m aluminium plate (placed by
  coopload/sim/scene.py's rule); ``paper``'s push on arm-1, arm-2 and arm-3 share the
  compensation. Runs none, analytic, qp.

Every scenario runs on any team of library robots (``get(name, robots)``,
``coopload simulate --robots``): ``for_team`` gives it the team's ratings and, where
a robot is weaker than the iiwa14, a smaller push (and ``limits`` its own derated
joint). The loop is the same for every K and every robot.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from coopload.sim.controller import Controller, Gains
from coopload.sim.scene import PAPER_TEAM, RATINGS, Scene, SceneConfig, SceneError
from coopload.sim.weld import WeldProbe, grasp_wrenches, internal_object_axes

PUSH_FORCE = (0.0, 0.0, 25.0)  # [N], world axes
LINK_PUSH_BODY = "arm1/link4"
LINK_PUSH_POINT = (0.0, 0.09, 0.065)  # on link 4's surface, link4 frame [m]
WINDOW_START = 36.0  # metrics window [s]


@dataclass
class RunSpec:
    """One run of a scenario. ``method``: analytic or qp; ``alpha`` for analytic."""

    name: str
    method: str
    alpha: float = 1.0


@dataclass
class Scenario:
    name: str
    description: str
    runs: list[RunSpec]
    duration: float = 120.0
    push_start: float = 35.0
    push_end: float = 90.0
    push_force: tuple = PUSH_FORCE
    push_at: str = "flange"  # "flange" (told to the controller) or "link4" (observed)
    torque_limits: tuple | None = (RATINGS, RATINGS)  # per arm [N*m]; None: the robots' ratings
    internal_limit: tuple | None = None  # ((fx, fy, fz), (tx, ty, tz)) object axes
    robots: tuple = PAPER_TEAM  # library robot per arm (coopload/sim/scene.py places any team)
    scene_kw: dict = field(default_factory=dict)  # SceneConfig fields of the held object (plate: size, grasps)
    derate: bool = False  # limits: derate the joint the compensation loads most (``for_team``)
    push_scale: float = 1.0  # the push and internal limits relative to the paper's (``for_team``)
    observer_gain: float = 50.0  # [1/s]
    t_move: float = 8.0  # start -> goal min-jerk duration [s]
    gains: Gains = field(default_factory=Gains)

    def scene_config(self) -> SceneConfig:
        """The scene this scenario runs on: its robots, their limits and its object."""
        return SceneConfig(robots=tuple(self.robots), torque_limits=self.torque_limits, **self.scene_kw)

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> "Simulation":
        """One run of this scenario (a scenario with its own scene returns its own Simulation; an observed
        one, pushed where the controller is not told, runs its detection and allocation through a Session)."""
        if self.push_at == "link4":
            from coopload.sim.remote import SessionSimulation

            return SessionSimulation(self, run, solver=solver, **kw)
        return Simulation(self, run, solver=solver, **kw)

    def report(self, sims: list, results: list, out: str) -> tuple[dict, dict]:
        """Scenario-specific (metrics, figures) for metrics.json beside the common ones; none here."""
        return {}, {}

    @property
    def window(self) -> tuple[float, float]:
        return (min(WINDOW_START, self.push_start + 1.0), self.push_end)

    def params(self, scene_cfg: SceneConfig) -> dict:
        return {
            "name": self.name, "description": self.description,
            "duration_s": self.duration, "dt_s": scene_cfg.timestep,
            "push": {"force_N": list(self.push_force), "start_s": self.push_start, "end_s": self.push_end,
                     "applied_at": (LINK_PUSH_BODY + f" point {list(LINK_PUSH_POINT)} (link frame)"
                                    if self.push_at == "link4" else "arm1/flange"),
                     "controller_told": self.push_at == "flange"},
            "window_s": list(self.window),
            "robots": list(self.robots), "push_scale": self.push_scale,
            "torque_limits_Nm": {f"arm{i + 1}": list(lim) for i, lim in enumerate(self.torque_limits or ())},
            "internal_limit": (None if self.internal_limit is None else
                               {"force_N": list(self.internal_limit[0]), "torque_Nm": list(self.internal_limit[1]),
                                "frame": "object axes"}),
            "gains": self.gains.as_dict(), "observer_gain_per_s": self.observer_gain if self.push_at == "link4"
            else None,
            "trajectory": {"com_start_m": list(scene_cfg.com_start), "com_goal_m": list(scene_cfg.com_goal),
                           "t_move_s": self.t_move, "profile": "min-jerk"},
            "rod": {"size_m": list(scene_cfg.rod_size), "density_kg_m3": scene_cfg.rod_density,
                    "mass_kg": scene_cfg.rod_mass, "weight_N": scene_cfg.rod_mass * 9.81,
                    "inertia_kg_m2": scene_cfg.rod_inertia.tolist()},
            "grasps_object_frame_m": scene_cfg.grasp_points().tolist(),
            "bases_m": [list(b) for b in (scene_cfg.base_positions or ())],  # the run fills in the resolved ones
            "tool_mass_kg": 0.0,
        }


def _derated(joint: int, value: float) -> tuple:
    arm2 = list(RATINGS)
    arm2[joint] = value
    return (RATINGS, tuple(arm2))


LIMITS_JOINT = 4  # arm-2 joint 5 (0-based 4): the wrist joint the compensation loads most
LIMITS_VALUE = 7.0  # [N*m] derated from 110: the push alone needs ~3, full compensation ~11.4
FRAGILE_LIMIT = ((np.inf, np.inf, 18.0), (np.inf, 8.0, np.inf))  # [N], [N*m], object axes


_REGISTERED: dict = {}  # name -> factory() of a Scenario defined in its own module (see register)


def register(name: str, factory) -> None:
    """Add a scenario made by ``factory()`` (e.g. one with its own scene and Simulation subclass)."""
    global SCENARIOS
    _REGISTERED[name] = factory
    if name not in SCENARIOS:
        SCENARIOS = SCENARIOS + (name,)


def scenarios() -> dict[str, Scenario]:
    return _builtin() | {name: f() for name, f in _REGISTERED.items()}


def _builtin() -> dict[str, Scenario]:
    both = [RunSpec("none", "analytic", 0.0), RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")]
    return {
        "paper": Scenario("paper", "25 N +z at arm-1's end effector, t = 35-90 s; the controller is told "
                          "F_1^ext (the paper's Fig. 2-3 experiment).", both),
        "link": Scenario("link", "25 N +z on arm-1's link 4 (elbow); not told: the streaming Session's "
                         "momentum observer detects it, F_1^ext = (J_1^T)^+ tau_coll.", both, push_at="link4"),
        "limits": Scenario("limits", f"arm-2 joint {LIMITS_JOINT + 1} derated to {LIMITS_VALUE} N m in the "
                           "allocator and in MuJoCo, below what full compensation needs.",
                           [RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")],
                           torque_limits=_derated(LIMITS_JOINT, LIMITS_VALUE), derate=True),
        "fragile": Scenario("fragile", "internal-wrench limit on the rod (object axes): |f_z| <= 18 N, "
                            "|m_y| <= 8 N m per arm; full compensation loads 25 N and 12.5 N m (arm-2).",
                            [RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")],
                            internal_limit=FRAGILE_LIMIT),
        "plate": Scenario("plate", "three arms hold an aluminium plate; 25 N +z at arm-1's end effector, "
                          "t = 35-90 s, told to the controller; arm-2 and arm-3 share the compensation.", both,
                          torque_limits=None, robots=PLATE_TEAM, scene_kw=dict(PLATE)),
    }


# K = 3: a 0.4 x 0.4 x 0.01 m aluminium plate (4.32 kg), grasped near three edge midpoints
PLATE_TEAM = ("iiwa14", "iiwa14", "iiwa14")
PLATE = {"rod_size": (0.4, 0.4, 0.01), "rod_density": 2700.0,
         "grasps": ((-0.18, 0.0, 0.0), (0.18, -0.1, 0.0), (0.18, 0.1, 0.0))}
LOAD_FRACTION = 0.6  # for_team: full compensation may load a joint to this fraction of its rating


def quasi_static_torques(scene: Scene, push) -> tuple[list, list, list]:
    """Every arm's joint torques [N*m] at the goal pose, the object held still (gravity only):
    holding alone, with ``push`` (N, world) at arm-1's flange uncompensated (alpha = 0), and fully
    compensated (alpha = 1) by the other arms, from the analytic allocation."""
    import pinocchio as pin

    from coopload.core import Allocator, ArmConfig

    cfg = scene.cfg
    com = np.asarray(cfg.com_goal, dtype=float)
    jacs, biases, grasps = [], [], []
    for arm, q in zip(scene.arms, scene.configuration(com)):
        jacs.append(pin.computeFrameJacobian(arm.model, arm.data, q, arm.frame, pin.LOCAL_WORLD_ALIGNED).copy())
        biases.append(pin.computeGeneralizedGravity(arm.model, arm.data, q).copy())
        pin.framesForwardKinematics(arm.model, arm.data, q)
        grasps.append(arm.data.oMf[arm.frame].translation + arm.base - com)
    alloc = Allocator([ArmConfig(name=a.name, compensates=i > 0, n_joints=a.model.nv)
                       for i, a in enumerate(scene.arms)], method="analytic")
    f_o = np.array([0.0, 0.0, scene.rod_mass * 9.81, 0.0, 0.0, 0.0])
    k = len(scene.arms)
    f_ext = np.zeros((k, 6))
    f_ext[0, :3] = push
    grasps = np.array(grasps)

    def tau(f, alpha):
        res = alloc.allocate(f_o, grasps, f, jacs, biases, np.eye(3), alpha=alpha)
        return [np.asarray(t, dtype=float) for t in res.torques]
    return tau(np.zeros((k, 6)), 0.0), tau(f_ext, 0.0), tau(f_ext, 1.0)


def for_team(sc: Scenario, robots=None) -> Scenario:
    """``sc`` for a team of robots (default: its own), with the team's limits and a push it can take.

    The paper team (two iiwa14) keeps the paper's numbers. Any other team:

    * torque limits: each robot's ratings;
    * push: 25 N, or less when full compensation at the goal pose (quasi-static, gravity included)
      would load a joint of any arm beyond LOAD_FRACTION of its rating: then the push is scaled by
      the largest factor (``push_scale``) that keeps every joint within it; an internal-wrench
      limit (``fragile``) is scaled by the same factor;
    * ``limits`` (``derate``): arm-2's joint that full compensation loads most (relative to its
      rating) is derated to halfway between what it carries without and with full compensation.
    """
    robots = tuple(sc.robots if robots is None else robots)
    if type(sc) is not Scenario and robots != tuple(sc.robots):
        raise SceneError(f"robots: scenario {sc.name!r} runs only on its own scene ({', '.join(sc.robots)})")
    if robots == PAPER_TEAM and tuple(sc.robots) == PAPER_TEAM and sc.torque_limits is not None:
        return sc
    sc = replace(sc, robots=robots, torque_limits=None)
    scene = Scene(sc.scene_config())
    ratings = [np.asarray(x, dtype=float) for x in scene.cfg.torque_limits]
    push = np.asarray(sc.push_force, dtype=float)
    hold, none, full = quasi_static_torques(scene, push)

    def worst(s):
        return max(float(np.max(np.abs(h + s * (t - h)) / r)) for taus in (none, full)
                   for h, t, r in zip(hold, taus, ratings))
    if max(float(np.max(np.abs(h) / r)) for h, r in zip(hold, ratings)) > LOAD_FRACTION:
        raise SceneError(f"robots: holding the object alone loads a joint beyond {LOAD_FRACTION:.0%} of its rating")
    scale = 1.0
    if worst(1.0) > LOAD_FRACTION:
        lo, hi = 0.0, 1.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if worst(mid) <= LOAD_FRACTION else (lo, mid)
        scale = float(np.floor(lo * 100) / 100)  # a round push: 0.01 of the paper's steps
    limits = [tuple(float(x) for x in r) for r in ratings]
    internal = sc.internal_limit
    if internal is not None and scale != 1.0:
        internal = tuple(tuple(v * scale for v in part) for part in internal)
    description = sc.description
    if sc.derate:
        a = 1 if len(ratings) > 1 else 0
        t_none = np.abs(hold[a] + scale * (none[a] - hold[a]))
        t_full = np.abs(hold[a] + scale * (full[a] - hold[a]))
        j = int(np.argmax((t_full - t_none) / ratings[a]))
        value = float(np.round(0.5 * (t_none[j] + t_full[j]), 2))
        lim = list(limits[a])
        lim[j] = value
        limits[a] = tuple(lim)
        description = (f"arm-{a + 1} joint {j + 1} derated from {ratings[a][j]:g} to {value:g} N m in the "
                       f"allocator and in MuJoCo: without compensation it carries {t_none[j]:.2f}, with full "
                       f"compensation {t_full[j]:.2f} N m.")
    if scale != 1.0:
        description += (f" For {', '.join(robots)}: the push is {scale:g} x the paper's "
                        f"({np.linalg.norm(push) * scale:g} N)" + (", the internal limits likewise" if internal else "")
                        + f", so that full compensation keeps every joint within {LOAD_FRACTION:.0%} of its rating.")
    return replace(sc, torque_limits=tuple(limits), push_force=tuple(float(x) for x in scale * push),
                   internal_limit=internal, push_scale=scale, description=description)


SCENARIOS = tuple(scenarios())


@dataclass
class RunResult:
    """Per-tick series of one run (tick k at t = k dt)."""

    spec: RunSpec
    t: np.ndarray
    error: np.ndarray  # (n, 6): COM position error [m], rotation-vector error [rad], world axes
    alpha: np.ndarray  # (n,) NaN on ticks the allocator found infeasible
    torque: np.ndarray  # (n, 14) commanded torque [N*m]
    applied: np.ndarray  # (n, 14) torque MuJoCo applied (clipped to its ctrlrange) [N*m]
    internal: np.ndarray  # (n, 2, 6): the allocator's internal wrench (prediction), object axes
    internal_measured: np.ndarray  # (n, 2, 6): (I - G^W G) of the welds' wrenches on the rod, object axes
    weld_wrench: np.ndarray  # (n, 2, 6): wrench each weld applies to the rod, world axes, at its grasp point
    grasps: np.ndarray  # (n, 2, 3): r_i, COM to grasp point, world axes [m]
    f_ext_used: np.ndarray  # (n, 6): F_1^ext given to the allocator
    tau_ext_true: np.ndarray | None  # (n, 7) J_c^T f on arm-1 (link scenario)
    tau_ext_est: np.ndarray | None  # (n, 7) the session's tau_coll (observer residual, grasp load removed)
    status: np.ndarray  # (n,) True where the allocator's status was not optimal
    wall_time_s: float
    frames: dict = field(default_factory=dict)


class Simulation:
    """One run of a scenario on a fresh scene (``compiled``: the controller's law and the weld probe:
    None compiled when built, False numpy; see ``Controller``). An observed scenario (``push_at``
    "link4") is a ``sim.remote.SessionSimulation``: its observer, detection, isolation and
    allocation are a streaming ``Session``'s, the product's one pipeline."""

    def __init__(self, scenario: Scenario, run: RunSpec, solver: str = "daqp", scene: Scene | None = None,
                 compiled: bool | None = None):
        self.scenario = scenario
        self.run = run
        self.compiled = compiled
        self.scene = scene if scene is not None else Scene(scenario.scene_config())
        self.ctrl = Controller(self.scene, method=run.method, alpha=run.alpha, solver=solver,
                               gains=scenario.gains, t_move=scenario.t_move,
                               internal_limit=scenario.internal_limit, compiled=compiled)
        m = self.scene.model
        self.flange_site = m.site("arm1/flange").id
        self.link_point = np.array(LINK_PUSH_POINT)
        if scenario.push_at == "link4":
            self.push_body, self.link_point = self.elbow()
        else:
            self.push_body = self.scene.flange_bodies[0]

    def grasp_reader(self, n_ticks: int):
        """What the loop calls after every step to read the grasps' wrenches on the object, ``read(out)``
        with out (K, 6) (coopload/sim/weld.py's format), and ``read.check_rows()`` after the run: the weld probe."""
        s = self.scene
        return WeldProbe(s.model, s.data, s.weld, s.rod_body, s.rod_dadr).reader(compiled=self.compiled)

    def elbow(self) -> tuple[int, np.ndarray]:
        """Where ``link`` pushes arm-1: the iiwa14's link 4 at LINK_PUSH_POINT; another robot's body of
        its middle joint (joint 4 of 7, 3 of 6: the elbow) at that body's origin."""
        m, arm = self.scene.model, self.scene.arms[0]
        if arm.robot == "iiwa14":
            return m.body(LINK_PUSH_BODY).id, np.array(LINK_PUSH_POINT)
        joint = self.scene.layout.specs[0].joints[(arm.model.nv - 1) // 2]
        return int(m.jnt_bodyid[m.joint(f"{arm.name}/{joint}").id]), np.zeros(3)

    def push_point(self, d) -> np.ndarray:
        if self.scenario.push_at == "link4":
            b = self.push_body
            return d.xpos[b] + d.xmat[b].reshape(3, 3) @ self.link_point
        return d.site_xpos[self.flange_site].copy()

    def execute(self, duration: float | None = None, progress=None, render=None) -> RunResult:
        """Run the loop: mj_step1 -> controller (Allocator.allocate) -> mj_step2, every tick.

        ``render(t, data)`` is called once per tick when given (for frames).
        """
        duration = self.scenario.duration if duration is None else duration
        sc, scene, ctrl = self.scenario, self.scene, self.ctrl
        m, d = scene.model, scene.data
        scene.reset()
        dt = m.opt.timestep
        n = int(round(duration / dt))
        arms = scene.arms
        k_arms = len(arms)
        a1 = arms[0]
        nj = [len(a.torque_limit) for a in arms]
        link = sc.push_at == "link4"
        force = np.array(sc.push_force, dtype=float)
        fx, fy, fz = force.tolist()
        # MjData arrays are fixed buffers that mj_step overwrites: these views stay valid
        qpos, qvel = d.qpos, d.qvel
        qs = [qpos[a.qadr : a.qadr + n_] for a, n_ in zip(arms, nj)]
        dqs = [qvel[a.dadr : a.dadr + n_] for a, n_ in zip(arms, nj)]
        rb, rd = scene.rod_body, scene.rod_dadr
        pos, rot = d.xpos[rb], d.xmat[rb].reshape(3, 3)
        vel6 = qvel[rd : rd + 6]  # COM velocity (world), angular velocity (object axes)
        sites = [m.site(f"{a.name}/flange").id for a in arms]
        site_xpos = d.site_xpos
        flanges = (site_xpos[sites[0] : sites[0] + k_arms] if sites == list(range(sites[0], sites[0] + k_arms))
                   else None)
        ctrl_views = []
        acts = []
        for a, n_ in zip(arms, nj):
            act = m.actuator(f"{a.name}/motor1").id
            ctrl_views.append(d.ctrl[act : act + n_])
            acts.append(np.arange(act, act + n_))
        dofs = np.concatenate([np.arange(a.dadr, a.dadr + n_) for a, n_ in zip(arms, nj)])
        qadrs = np.concatenate([np.arange(a.qadr, a.qadr + n_) for a, n_ in zip(arms, nj)])
        acts = np.concatenate(acts)
        # one view over every arm where their addresses are adjacent (they are here)
        ctrl_all, applied_all = _view(d.ctrl, acts), _view(d.qfrc_actuator, dofs)
        q_all, dq_all = _view(qpos, qadrs), _view(qvel, dofs)
        if q_all is None or dq_all is None:
            q_all = dq_all = None  # not adjacent: the controller stacks them
        qfrc_act = d.qfrc_actuator
        read_welds = self.grasp_reader(n)
        s1 = slice(a1.dadr, a1.dadr + nj[0])

        # the loop writes each record straight into its row; err, alpha and status go to lists
        # (an append costs less than a row write) and become arrays after the loop
        err, alpha_l, status_l = [], [], []
        torque = np.zeros((n, sum(nj)))
        applied = np.zeros((n, sum(nj)))
        internal = np.zeros((n, k_arms, 6))
        weld_q = np.zeros((n, k_arms, 6))
        grasps = np.zeros((n, k_arms, 3))
        rots = np.zeros((n, 3, 3))
        f_used = np.zeros((n, 6)) if link else None  # told: the push itself, filled in after the loop
        tau_true = np.zeros((n, nj[0])) if link else None
        tau_est = None  # link: the session's tau_coll (SessionSimulation.execute)
        jacp = np.zeros((3, m.nv))
        push_body = self.push_body
        xfrc_row, xipos_b = d.xfrc_applied[push_body], d.xipos[push_body]
        push_site = site_xpos[self.flange_site]
        link_pos, link_rot = d.xpos[push_body], d.xmat[push_body].reshape(3, 3)
        link_point = self.link_point
        t_on, t_off = sc.push_start, sc.push_end
        f_tell = np.zeros((k_arms, 6))
        f_tell_push = f_tell.copy()
        f_tell_push[0, :3] = force
        step1, step2, compute = mujoco.mj_step1, mujoco.mj_step2, ctrl.compute6
        err_append, alpha_append, status_append = err.append, alpha_l.append, status_l.append
        ctrl_pairs = list(zip(ctrl_views, range(k_arms)))
        wall0 = time.perf_counter()
        for k in range(n):
            t = k * dt
            step1(m, d)
            pushing = t_on <= t < t_off
            if pushing:
                # xfrc_applied acts at the body's COM: the push at p is (f, (p - COM) x f)
                p = link_pos + link_rot @ link_point if link else push_site
                px, py, pz = p.tolist()
                cx, cy, cz = xipos_b.tolist()
                a0, a1_, a2 = px - cx, py - cy, pz - cz
                xfrc_row[:] = (fx, fy, fz, a1_ * fz - a2 * fy, a2 * fx - a0 * fz, a0 * fy - a1_ * fx)
            elif k and t_on <= t - dt < t_off:
                xfrc_row[:] = 0.0
            fl = flanges if flanges is not None else site_xpos[sites]
            g_k = grasps[k]
            if link:
                if pushing:
                    mujoco.mj_jac(m, d, jacp, None, p, push_body)
                    tau_true[k] = jacp[:, s1].T @ force
                # not told: the session (SessionSimulation's compute6) observes and isolates the push
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl, None, None, q_all, dq_all, g_k)
                f_used[k] = f_ext[0]
            else:
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl,
                                           f_tell_push if pushing else f_tell, None, q_all, dq_all, g_k)
            tq = res.torques
            if tq[0] is not None:  # otherwise hold the last torques
                for c, i in ctrl_pairs:
                    c[...] = tq[i]
            alpha_append(res.alpha)
            status_append(res.status)
            err_append(e)
            rots[k] = rot
            internal[k] = res.internal
            step2(m, d)
            read_welds(weld_q[k])
            torque[k] = ctrl_all if ctrl_all is not None else d.ctrl[acts]
            applied[k] = applied_all if applied_all is not None else qfrc_act[dofs]
            if render is not None:
                render(t, d)
            if progress is not None and k % 1000 == 999:
                progress.update(1000 * dt)
        wall = time.perf_counter() - wall0
        if n:
            read_welds.check_rows()
        t_all = np.arange(n) * dt
        err = np.array(err, dtype=float).reshape(n, 6)
        alpha = np.array([np.nan if a is None else a for a in alpha_l], dtype=float)  # NaN: infeasible
        status = np.array([s_ != "optimal" for s_ in status_l], dtype=bool)
        if not link:
            on = (t_on <= t_all) & (t_all < t_off)
            f_used = np.where(on[:, None], f_tell_push[0], f_tell[0])
        welds = grasp_wrenches(weld_q, grasps, rots)
        measured = internal_object_axes(welds, grasps, rots, ctrl.allocator.w_diag)
        return RunResult(self.run, t_all, err, alpha, torque, applied, internal, measured, welds,
                         grasps, f_used, tau_true, tau_est, status, wall)


def _view(a: np.ndarray, idx: np.ndarray):
    """a[idx] as a view when idx is a run of adjacent indices (None otherwise)."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return a[idx[0] : idx[0] + len(idx)]
    return None


def get(name: str, robots=None) -> Scenario:
    """Scenario ``name``, for ``robots`` (a team, one library robot per arm; default: its own), see
    ``for_team``. Raises KeyError for an unknown name, SceneError for a team it cannot take."""
    all_ = scenarios()
    if name not in all_:
        raise KeyError(name)
    return for_team(all_[name], robots)


def shortened(sc: Scenario, push_start: float, push_end: float, duration: float) -> Scenario:
    """The same scenario on a shorter timeline (for tests and quick looks)."""
    return replace(sc, push_start=push_start, push_end=push_end, duration=duration)


# scenarios in their own modules subclass Simulation: imported once this module is complete
from coopload.sim import squeeze as _squeeze

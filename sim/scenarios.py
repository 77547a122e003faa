"""The four validation scenarios and the simulation loop.

Every run: 1 kHz control and simulation, ``mj_step1`` (kinematics at the new
state) -> controller -> ``mj_step2`` (dynamics and integration); the
controller sees the true rod pose (as the paper takes it from Gazebo) and the
arms' joint states. Times in s, forces in N, torques in N*m.

Scenarios (``SCENARIOS``):

* ``paper``: 25 N +z at arm-1's flange, t in [35, 90) s of 120 s; the
  controller is told F_1^ext. Runs none (alpha = 0), analytic (alpha = 1), qp.
* ``link``: the same push at a point on arm-1's link 4 (the elbow); the
  controller is not told: a momentum observer estimates tau_ext, mapped to
  F_1^ext = (J_1^T)^+ tau_ext. Runs none, analytic, qp.
* ``limits``: arm-2 joint 5 (0-based index 4) derated from 110 to 7 N*m, in the
  allocator and in MuJoCo: holding the rod needs ~1 N*m there, the push without
  compensation ~3, full compensation ~11.4. Runs analytic (alpha = 1, the motor
  saturates), qp (alpha* each tick).
* ``fragile``: an internal-wrench limit on the rod, |f_z| <= 18 N and |m_y| <= 8 N*m
  per arm (object axes); without compensation the push itself loads 11.8 N / 2.9 N*m,
  full compensation 25 N / 12.5 N*m. Runs analytic, qp.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from .controller import Controller, Gains
from .observer import MomentumObserver
from .scene import RATINGS, Scene, SceneConfig
from .weld import WeldProbe, grasp_wrenches, internal_object_axes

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
    torque_limits: tuple = (RATINGS, RATINGS)
    internal_limit: tuple | None = None  # ((fx, fy, fz), (tx, ty, tz)) object axes
    observer_gain: float = 50.0  # [1/s]
    t_move: float = 8.0  # start -> goal min-jerk duration [s]
    gains: Gains = field(default_factory=Gains)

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
            "torque_limits_Nm": {"arm1": list(self.torque_limits[0]), "arm2": list(self.torque_limits[1])},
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
            "bases_m": [list(b) for b in scene_cfg.base_positions],
            "tool_mass_kg": 0.0,
        }


def _derated(joint: int, value: float) -> tuple:
    arm2 = list(RATINGS)
    arm2[joint] = value
    return (RATINGS, tuple(arm2))


LIMITS_JOINT = 4  # arm-2 joint 5 (0-based 4): the wrist joint the compensation loads most
LIMITS_VALUE = 7.0  # [N*m] derated from 110: the push alone needs ~3, full compensation ~11.4
FRAGILE_LIMIT = ((np.inf, np.inf, 18.0), (np.inf, 8.0, np.inf))  # [N], [N*m], object axes


def scenarios() -> dict[str, Scenario]:
    both = [RunSpec("none", "analytic", 0.0), RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")]
    return {
        "paper": Scenario("paper", "25 N +z at arm-1's end effector, t = 35-90 s; the controller is told "
                          "F_1^ext (the paper's Fig. 2-3 experiment).", both),
        "link": Scenario("link", "25 N +z on arm-1's link 4 (elbow); not told: a momentum observer "
                         "estimates tau_ext, mapped to F_1^ext = (J_1^T)^+ r.", both, push_at="link4"),
        "limits": Scenario("limits", f"arm-2 joint {LIMITS_JOINT + 1} derated to {LIMITS_VALUE} N m in the "
                           "allocator and in MuJoCo, below what full compensation needs.",
                           [RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")],
                           torque_limits=_derated(LIMITS_JOINT, LIMITS_VALUE)),
        "fragile": Scenario("fragile", "internal-wrench limit on the rod (object axes): |f_z| <= 18 N, "
                            "|m_y| <= 8 N m per arm; full compensation loads 25 N and 12.5 N m (arm-2).",
                            [RunSpec("analytic", "analytic", 1.0), RunSpec("qp", "qp")],
                            internal_limit=FRAGILE_LIMIT),
    }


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
    tau_ext_est: np.ndarray | None  # (n, 7) observer residual r
    status: np.ndarray  # (n,) True where the allocator's status was not optimal
    wall_time_s: float
    frames: dict = field(default_factory=dict)


class Simulation:
    """One run of a scenario on a fresh scene (``compiled``: the controller's law and the weld probe:
    None compiled when built, False numpy; see ``Controller``)."""

    def __init__(self, scenario: Scenario, run: RunSpec, solver: str = "daqp", scene: Scene | None = None,
                 compiled: bool | None = None):
        self.scenario = scenario
        self.run = run
        self.compiled = compiled
        cfg = SceneConfig(torque_limits=scenario.torque_limits)
        self.scene = scene if scene is not None else Scene(cfg)
        self.ctrl = Controller(self.scene, method=run.method, alpha=run.alpha, solver=solver,
                               gains=scenario.gains, t_move=scenario.t_move,
                               internal_limit=scenario.internal_limit, compiled=compiled)
        m = self.scene.model
        self.flange_site = m.site("arm1/flange").id
        self.push_body = m.body(LINK_PUSH_BODY).id if scenario.push_at == "link4" else self.scene.link7[0]
        self.observer = (MomentumObserver(self.scene.arms[0].model, scenario.observer_gain, m.opt.timestep)
                         if scenario.push_at == "link4" else None)

    def push_point(self, d) -> np.ndarray:
        if self.scenario.push_at == "link4":
            b = self.push_body
            return d.xpos[b] + d.xmat[b].reshape(3, 3) @ np.array(LINK_PUSH_POINT)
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
        read_welds = WeldProbe(m, d, scene.weld, rb, rd).reader(compiled=self.compiled)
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
        tau_est = np.zeros((n, nj[0])) if link else None
        jacp = np.zeros((3, m.nv))
        push_body = self.push_body
        xfrc_row, xipos_b = d.xfrc_applied[push_body], d.xipos[push_body]
        push_site = site_xpos[self.flange_site]
        link_pos, link_rot = d.xpos[push_body], d.xmat[push_body].reshape(3, 3)
        link_point = np.array(LINK_PUSH_POINT)
        t_on, t_off = sc.push_start, sc.push_end
        f_tell = np.zeros((k_arms, 6))
        f_tell_push = f_tell.copy()
        f_tell_push[0, :3] = force
        tau_ext = [None] * k_arms
        tau_prev = tau_grasp_prev = None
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
                r = self.observer.update(qs[0], dqs[0], tau_prev, tau_grasp_prev)
                tau_est[k] = r
                tau_ext[0] = r
                if pushing:
                    mujoco.mj_jac(m, d, jacp, None, p, push_body)
                    tau_true[k] = jacp[:, s1].T @ force
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl, None, tau_ext, q_all, dq_all,
                                           g_k)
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
            if link:
                tau_prev = qfrc_act[s1].copy()
                tau_grasp_prev = d.qfrc_constraint[s1].copy()  # the wrist F/T sensor: J^T F_wrist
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


def get(name: str) -> Scenario:
    all_ = scenarios()
    if name not in all_:
        raise KeyError(name)
    return all_[name]


def shortened(sc: Scenario, push_start: float, push_end: float, duration: float) -> Scenario:
    """The same scenario on a shorter timeline (for tests and quick looks)."""
    return replace(sc, push_start=push_start, push_end=push_end, duration=duration)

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
import pinocchio as pin

from .controller import Controller, Gains
from .hotpath import cross
from .observer import MomentumObserver
from .scene import N_JOINTS, RATINGS, Scene, SceneConfig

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
    alpha: np.ndarray
    torque: np.ndarray  # (n, 14) commanded torque [N*m]
    applied: np.ndarray  # (n, 14) torque MuJoCo applied (clipped to its ctrlrange) [N*m]
    internal: np.ndarray  # (n, 2, 6): allocator's internal wrench, object axes
    f_ext_used: np.ndarray  # (n, 6): F_1^ext given to the allocator
    tau_ext_true: np.ndarray | None  # (n, 7) J_c^T f on arm-1 (link scenario)
    tau_ext_est: np.ndarray | None  # (n, 7) observer residual r
    status: np.ndarray  # (n,) allocator status != optimal marks
    wall_time_s: float
    frames: dict = field(default_factory=dict)


class Simulation:
    """One run of a scenario on a fresh scene."""

    def __init__(self, scenario: Scenario, run: RunSpec, solver: str = "daqp", scene: Scene | None = None,
                 fast: bool = True):
        self.scenario = scenario
        self.run = run
        cfg = SceneConfig(torque_limits=scenario.torque_limits)
        self.scene = scene if scene is not None else Scene(cfg)
        self.ctrl = Controller(self.scene, method=run.method, alpha=run.alpha, solver=solver,
                               gains=scenario.gains, t_move=scenario.t_move,
                               internal_limit=scenario.internal_limit, fast=fast)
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
        """Run the loop. ``render(t, data)`` is called once per tick when given (for frames).

        With ``fast`` and a C compiler the per-tick arithmetic runs in sim/_kernel.c
        (same equations as the numpy path); otherwise in numpy.
        """
        duration = self.scenario.duration if duration is None else duration
        self.used_kernel = False
        if self.ctrl.fast:
            from .kernel import load
            lib = load()
            if lib is not None:
                self.used_kernel = True
                return self._execute_kernel(lib, duration, progress, render)
        return self._execute_python(duration, progress, render)

    def _execute_kernel(self, lib, duration: float, progress=None, render=None) -> RunResult:
        """The loop with the compiled kernel: Pinocchio in Python, the arithmetic in C."""
        from allocator.core import _ratio_test

        from .kernel import REC, KernelBuffer

        sc, scene, ctrl = self.scenario, self.scene, self.ctrl
        m, d = scene.model, scene.data
        scene.reset()
        dt = m.opt.timestep
        n = int(round(duration / dt))
        a1, a2 = scene.arms
        link = sc.push_at == "link4"
        buf = KernelBuffer()
        g = ctrl.gains
        for name, val in (("qadr1", a1.qadr), ("qadr2", a2.qadr), ("dadr1", a1.dadr), ("dadr2", a2.dadr),
                          ("rod_dadr", scene.rod_dadr), ("t_move", ctrl.t_move), ("p_start", ctrl.p_start),
                          ("delta", ctrl.delta), ("mass", ctrl.mass), ("inertia", ctrl.inertia),
                          ("kp_lin", g.kp_lin), ("kd_lin", g.kd_lin), ("kp_rot", ctrl.kp_rot),
                          ("kd_rot", ctrl.kd_rot), ("null_kp", g.null_kp), ("null_kd", g.null_kd),
                          ("qpost1", ctrl.q_posture[0]), ("qpost2", ctrl.q_posture[1]),
                          ("tq_bound", a2.torque_limit), ("in_bound", np.inf), ("use_tau_ext", float(link)),
                          ("obs_on", float(link)), ("obs_gain", sc.observer_gain), ("dt", dt),
                          ("site1", m.site(f"{a1.name}/flange").id), ("site2", m.site(f"{a2.name}/flange").id)):
            buf.set(name, val)
        hot = ctrl.hot
        if len(hot.in_idx):
            full = np.full(6, np.inf)
            full[hot.in_idx] = hot.in_bound
            buf.set("in_bound", full)
        n_rows = hot.n_rows
        A = buf.A_rows[: 2 * n_rows].reshape(-1, 1)
        h = buf.h_rows[: 2 * n_rows]
        qp = ctrl.method == "qp"
        backend = hot.backend
        qv, lb, ub = hot.q, hot.lb, hot.ub
        alpha_fixed = float(ctrl.alpha)
        rb = scene.rod_body
        addr = (buf.addr, d.qpos.ctypes.data, d.qvel.ctypes.data, d.xpos.ctypes.data + 8 * 3 * rb,
                d.xmat.ctypes.data + 8 * 9 * rb, d.qfrc_actuator.ctypes.data, d.qfrc_constraint.ctypes.data,
                d.site_xpos.ctypes.data)
        ctrl_addr = d.ctrl.ctypes.data
        pre, post = lib.tick_pre, lib.tick_post
        q1s, q2s = slice(a1.qadr, a1.qadr + N_JOINTS), slice(a2.qadr, a2.qadr + N_JOINTS)
        s1, s2 = slice(a1.dadr, a1.dadr + N_JOINTS), slice(a2.dadr, a2.dadr + N_JOINTS)
        m1, d1, f1, m2, d2, f2 = a1.model, a1.data, a1.frame, a2.model, a2.data, a2.frame
        J1, J2, nle1, nle2 = buf.J1, buf.J2, buf.nle1, buf.nle2
        M1, C1, g1 = buf.M1, buf.C1, buf.g1
        t_cell = buf.t
        rec = buf.rec
        recs = np.zeros((n, len(rec)))
        applied = np.zeros((n, 2 * N_JOINTS))
        status = np.zeros(n, dtype=bool)
        tau_true = np.zeros((n, N_JOINTS)) if link else None
        f1_in = buf.f1_in
        force = np.array(sc.push_force, dtype=float)
        jacp = np.zeros((3, m.nv))
        push_body = self.push_body
        xfrc = d.xfrc_applied
        qpos, qvel = d.qpos, d.qvel
        t_on, t_off = sc.push_start, sc.push_end
        pushing_prev = False
        qfrc_act = d.qfrc_actuator
        # the two arms' dofs, one slice when they are adjacent (they are: 0-6, 7-13)
        arm_dofs = (slice(a1.dadr, a1.dadr + 2 * N_JOINTS) if a2.dadr == a1.dadr + N_JOINTS
                    else np.r_[a1.dadr : a1.dadr + N_JOINTS, a2.dadr : a2.dadr + N_JOINTS])
        LWA = pin.LOCAL_WORLD_ALIGNED
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        cfj, nle_f = pin.computeFrameJacobian, pin.nonLinearEffects
        wall0 = time.perf_counter()
        for k in range(n):
            t = k * dt
            step1(m, d)
            q1, dq1, q2, dq2 = qpos[q1s], qvel[s1], qpos[q2s], qvel[s2]
            J1[...] = cfj(m1, d1, q1, f1, LWA)  # forward kinematics + flange Jacobian
            nle1[...] = nle_f(m1, d1, q1, dq1)
            J2[...] = cfj(m2, d2, q2, f2, LWA)
            nle2[...] = nle_f(m2, d2, q2, dq2)
            if link:
                M1[...] = pin.crba(m1, d1, q1)
                C1[...] = pin.computeCoriolisMatrix(m1, d1, q1, dq1)
                g1[...] = pin.computeGeneralizedGravity(m1, d1, q1)
            pushing = t_on <= t < t_off
            if pushing:
                p = self.push_point(d)
                xfrc[push_body, :3] = force
                xfrc[push_body, 3:] = cross(p - d.xipos[push_body], force)
                if link:
                    mujoco.mj_jac(m, d, jacp, None, p, push_body)
                    tau_true[k] = jacp[:, s1].T @ force
                else:
                    f1_in[:3] = force
            elif pushing_prev:
                xfrc[push_body] = 0.0
                f1_in[:] = 0.0
            pushing_prev = pushing
            t_cell[0] = t
            rows = pre(*addr)
            if rows < 0:
                raise RuntimeError(f"kernel: singular Gram matrix at t = {t:.3f} s")
            if qp:
                if rows:
                    res = backend.solve(None, qv, A, h, lb, ub)
                    if res.status == "optimal":
                        alpha = _ratio_test(A, h, res.x)
                    else:  # hand the tick to Allocator.allocate (diagnoses infeasibility)
                        alpha = self._fallback_alpha(buf)
                        status[k] = True
                else:
                    alpha = 1.0
            else:
                alpha = alpha_fixed
            post(buf.addr, alpha, ctrl_addr)
            step2(m, d)
            recs[k] = rec
            applied[k] = qfrc_act[arm_dofs]
            if render is not None:
                render(t, d)
            if progress is not None and k % 1000 == 999:
                progress.update(1000 * dt)
        wall = time.perf_counter() - wall0
        err = recs[:, REC["ERR"] : REC["ERR"] + 6]
        return RunResult(self.run, np.arange(n) * dt, err.copy(), recs[:, REC["ALPHA"]].copy(),
                         recs[:, REC["TAU"] : REC["TAU"] + 14].copy(), applied,
                         recs[:, REC["INT"] : REC["INT"] + 12].reshape(n, 2, 6).copy(),
                         recs[:, REC["F1"] : REC["F1"] + 6].copy(), tau_true,
                         recs[:, REC["OBS"] : REC["OBS"] + 7].copy() if link else None, status, wall)

    def _fallback_alpha(self, buf) -> float:
        """alpha from allocator.Allocator.allocate for this tick (the LP did not return optimal)."""
        ctrl = self.ctrl
        self.ctrl.fallbacks += 1
        d = self.scene.data
        rb = self.scene.rod_body
        pos = d.xpos[rb]
        rot = d.xmat[rb].reshape(3, 3)
        r1 = buf.p1 - pos  # flange positions the kernel read (world)
        r2 = buf.p2 - pos
        dist = np.zeros((2, 6))
        dist[0] = buf.f1_used
        res = ctrl.allocator.allocate(buf.f_o.copy(), [r1, r2], dist, [buf.J1.copy(), buf.J2.copy()],
                                      [buf.b1.copy(), buf.b2.copy()], rot.copy())
        return float(res.alpha)

    def _execute_python(self, duration: float, progress=None, render=None) -> RunResult:
        """The loop in numpy (sim/controller.py, sim/observer.py)."""
        sc, scene = self.scenario, self.scene
        m, d = scene.model, scene.data
        scene.reset()
        dt = m.opt.timestep
        n = int(round(duration / dt))
        a1, a2 = scene.arms
        rb, rd = scene.rod_body, scene.rod_dadr
        link = sc.push_at == "link4"
        force = np.array(sc.push_force, dtype=float)
        err = np.zeros((n, 6))
        alpha = np.zeros(n)
        torque = np.zeros((n, 2 * N_JOINTS))
        applied = np.zeros((n, 2 * N_JOINTS))
        internal = np.zeros((n, 2, 6))
        f_used = np.zeros((n, 6))
        status = np.zeros(n, dtype=bool)
        tau_true = np.zeros((n, N_JOINTS)) if link else None
        tau_est = np.zeros((n, N_JOINTS)) if link else None
        jacp = np.zeros((3, m.nv))
        s1, s2 = slice(a1.dadr, a1.dadr + N_JOINTS), slice(a2.dadr, a2.dadr + N_JOINTS)
        q1s, q2s = slice(a1.qadr, a1.qadr + N_JOINTS), slice(a2.qadr, a2.qadr + N_JOINTS)
        tau_prev = None
        tau_grasp_prev = None
        wall0 = time.perf_counter()
        for k in range(n):
            t = k * dt
            mujoco.mj_step1(m, d)
            q1, dq1 = d.qpos[q1s].copy(), d.qvel[s1].copy()
            q2, dq2 = d.qpos[q2s].copy(), d.qvel[s2].copy()
            pos = d.xpos[rb].copy()
            rot = d.xmat[rb].reshape(3, 3).copy()
            vel = d.qvel[rd : rd + 3].copy()
            omega = rot @ d.qvel[rd + 3 : rd + 6]
            pushing = sc.push_start <= t < sc.push_end
            d.xfrc_applied[self.push_body] = 0.0
            if pushing:
                p = self.push_point(d)
                d.xfrc_applied[self.push_body, :3] = force
                d.xfrc_applied[self.push_body, 3:] = np.cross(p - d.xipos[self.push_body], force)
            if link:
                r = self.observer.update(q1, dq1, tau_prev, tau_grasp_prev)
                tau_est[k] = r
                if pushing:
                    mujoco.mj_jac(m, d, jacp, None, p, self.push_body)
                    tau_true[k] = jacp[:, s1].T @ force
                out = self.ctrl.compute(t, (q1, q2), (dq1, dq2), pos, rot, vel, omega,
                                        tau_ext1=r)
            else:
                f_tell = np.concatenate([force, np.zeros(3)]) if pushing else np.zeros(6)
                out = self.ctrl.compute(t, (q1, q2), (dq1, dq2), pos, rot, vel, omega, f_tell)
            tau, a_k, int_k, e, f_tell, st = out
            d.ctrl[:] = tau
            mujoco.mj_step2(m, d)
            if link:
                tau_prev = d.qfrc_actuator[s1].copy()
                tau_grasp_prev = d.qfrc_constraint[s1].copy()  # the wrist F/T sensor: J^T F_wrist
            err[k] = e
            alpha[k] = a_k
            torque[k] = tau
            applied[k, :N_JOINTS] = d.qfrc_actuator[s1]
            applied[k, N_JOINTS:] = d.qfrc_actuator[s2]
            internal[k] = int_k
            f_used[k] = f_tell
            status[k] = st != "optimal"
            if render is not None:
                render(t, d)
            if progress is not None and k % 1000 == 999:
                progress.update(1000 * dt)
        wall = time.perf_counter() - wall0
        return RunResult(self.run, np.arange(n) * dt, err, alpha, torque, applied, internal, f_used,
                         tau_true, tau_est, status, wall)


def get(name: str) -> Scenario:
    all_ = scenarios()
    if name not in all_:
        raise KeyError(name)
    return all_[name]


def shortened(sc: Scenario, push_start: float, push_end: float, duration: float) -> Scenario:
    """The same scenario on a shorter timeline (for tests and quick looks)."""
    return replace(sc, push_start=push_start, push_end=push_end, duration=duration)

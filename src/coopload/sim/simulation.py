"""The simulation loop: one run of a scenario on a fresh scene, and its per-tick series.

Every run: 1 kHz control and simulation, ``mj_step1`` (kinematics at the new
state) -> controller -> ``mj_step2`` (dynamics and integration); the
controller sees the true rod pose (as the paper takes it from Gazebo) and the
arms' joint states. Times in s, forces in N, torques in N*m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from coopload.sim.controller import AllocationStep, Controller, kernel
from coopload.sim.scene import Scene
from coopload.sim.weld import WeldProbe, grasp_wrenches, internal_object_axes

LINK_PUSH_BODY = "arm1/link4"
LINK_PUSH_POINT = (0.0, 0.09, 0.065)  # on link 4's surface, link4 frame [m]


@dataclass
class RunResult:
    """Per-tick series of one run (tick k at t = k dt); ``spec``: the run's ``scenario.RunSpec``."""

    spec: object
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


class _Views:
    """The MjData arrays the loop reads and writes, as views (MjData's arrays are fixed buffers that
    mj_step overwrites: views stay valid). ``*_all``: one view over every arm where their addresses
    are adjacent (they are in the scenes here), else None and the loop gathers them."""

    def __init__(self, scene: Scene):
        m, d = scene.model, scene.data
        arms = scene.arms
        self.nj = nj = [len(a.torque_limit) for a in arms]
        qpos, qvel = d.qpos, d.qvel
        self.qs = [qpos[a.qadr : a.qadr + n_] for a, n_ in zip(arms, nj)]
        self.dqs = [qvel[a.dadr : a.dadr + n_] for a, n_ in zip(arms, nj)]
        rb, rd = scene.rod_body, scene.rod_dadr
        self.pos, self.rot = d.xpos[rb], d.xmat[rb].reshape(3, 3)
        self.vel6 = qvel[rd : rd + 6]  # COM velocity (world), angular velocity (object axes)
        k = len(arms)
        self.sites = sites = [m.site(f"{a.name}/flange").id for a in arms]
        self.flanges = (d.site_xpos[sites[0] : sites[0] + k] if sites == list(range(sites[0], sites[0] + k))
                        else None)
        self.ctrl_views, acts = [], []
        for a, n_ in zip(arms, nj):
            act = m.actuator(f"{a.name}/motor1").id
            self.ctrl_views.append(d.ctrl[act : act + n_])
            acts.append(np.arange(act, act + n_))
        self.dofs = np.concatenate([np.arange(a.dadr, a.dadr + n_) for a, n_ in zip(arms, nj)])
        qadrs = np.concatenate([np.arange(a.qadr, a.qadr + n_) for a, n_ in zip(arms, nj)])
        self.acts = np.concatenate(acts)
        self.ctrl_all, self.applied_all = _view(d.ctrl, self.acts), _view(d.qfrc_actuator, self.dofs)
        self.q_all, self.dq_all = _view(qpos, qadrs), _view(qvel, self.dofs)
        if self.q_all is None or self.dq_all is None:
            self.q_all = self.dq_all = None  # not adjacent: the controller stacks them
        self.arm1 = slice(arms[0].dadr, arms[0].dadr + nj[0])


class _Records:
    """The loop's records: each written straight into its row; err, alpha and status go to lists
    (an append costs less than a row write) and become arrays in ``result``."""

    def __init__(self, n: int, nj: list, link: bool):
        k = len(nj)
        self.err, self.alpha, self.status = [], [], []
        self.torque = np.zeros((n, sum(nj)))
        self.applied = np.zeros((n, sum(nj)))
        self.internal = np.zeros((n, k, 6))
        self.weld = np.zeros((n, k, 6))
        self.grasps = np.zeros((n, k, 3))
        self.rots = np.zeros((n, 3, 3))
        self.f_used = np.zeros((n, 6)) if link else None  # told: the push itself, filled in by ``result``
        self.tau_true = np.zeros((n, nj[0])) if link else None


class Simulation:
    """One run (a ``scenario.RunSpec``) of a ``scenario.Scenario`` on a fresh scene (``compiled``: the controller's law and the weld probe:
    None compiled when built, False numpy; see ``Controller``). A subclass changes what the loop
    reads of the grasps (``grasp_reader``) or what allocates each tick (``allocation_step``): an
    observed scenario's ``sim.observed.SessionSimulation`` allocates in a streaming ``Session``,
    the product's one pipeline."""

    def __init__(self, scenario, run, solver: str = "daqp", scene: Scene | None = None,
                 compiled: bool | None = None):
        self.scenario = scenario
        self.run = run
        self.compiled = compiled
        self.scene = scene if scene is not None else Scene(scenario.scene_config())
        self.ctrl = Controller(self.scene, method=run.method, alpha=run.alpha, solver=solver,
                               gains=scenario.gains, t_move=scenario.t_move,
                               internal_limit=scenario.internal_limit, compiled=compiled,
                               allocation=self.allocation_step())
        m = self.scene.model
        self.flange_site = m.site("arm1/flange").id
        self.link_point = np.array(LINK_PUSH_POINT)
        if scenario.push_at == "link4":
            self.push_body, self.link_point = self.elbow()
        else:
            self.push_body = self.scene.flange_bodies[0]

    def allocation_step(self) -> AllocationStep | None:
        """What allocates each tick after the controller's law (``Controller``'s ``allocation``):
        None, the controller's own Allocator."""
        return None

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
        self.scene.reset()
        n = int(round(duration / self.scene.model.opt.timestep))
        views = _Views(self.scene)
        rec = _Records(n, views.nj, self.scenario.push_at == "link4")
        read_welds = self.grasp_reader(n)
        wall = self._loop(n, views, rec, read_welds, progress, render)
        if n:
            read_welds.check_rows()
        return self._result(n, rec, wall)

    def _told(self) -> tuple[np.ndarray, np.ndarray]:
        """The disturbance the controller is told, (K, 6): without the push and with it (on arm-1)."""
        f_tell = np.zeros((len(self.scene.arms), 6))
        f_tell_push = f_tell.copy()
        f_tell_push[0, :3] = np.array(self.scenario.push_force, dtype=float)
        return f_tell, f_tell_push

    def _loop(self, n: int, v: _Views, rec: _Records, read_welds, progress, render) -> float:
        """The ticks; returns their wall time [s]. Everything the loop touches is bound to a local first:
        attribute lookups cost more than some of the per-tick arithmetic."""
        sc, m, d = self.scenario, self.scene.model, self.scene.data
        dt = m.opt.timestep
        link = sc.push_at == "link4"
        force = np.array(sc.push_force, dtype=float)
        fx, fy, fz = force.tolist()
        qs, dqs, pos, rot, vel6, q_all, dq_all = v.qs, v.dqs, v.pos, v.rot, v.vel6, v.q_all, v.dq_all
        flanges, sites, site_xpos, s1 = v.flanges, v.sites, d.site_xpos, v.arm1
        ctrl_all, applied_all, acts, dofs, qfrc_act = v.ctrl_all, v.applied_all, v.acts, v.dofs, d.qfrc_actuator
        torque, applied, internal, weld_q, grasps, rots = (rec.torque, rec.applied, rec.internal, rec.weld,
                                                           rec.grasps, rec.rots)
        f_used, tau_true = rec.f_used, rec.tau_true
        jacp = np.zeros((3, m.nv))
        push_body = self.push_body
        xfrc_row, xipos_b = d.xfrc_applied[push_body], d.xipos[push_body]
        push_site = site_xpos[self.flange_site]
        link_pos, link_rot = d.xpos[push_body], d.xmat[push_body].reshape(3, 3)
        link_point = self.link_point
        t_on, t_off = sc.push_start, sc.push_end
        f_tell, f_tell_push = self._told()
        step1, step2, compute = mujoco.mj_step1, mujoco.mj_step2, self.ctrl.compute6
        err_append, alpha_append, status_append = rec.err.append, rec.alpha.append, rec.status.append
        ctrl_pairs = list(zip(v.ctrl_views, range(len(v.ctrl_views))))
        # the compiled copies (one call for the tick's records, one for the motor commands) where the
        # controller's module is built and the arms' arrays are adjacent; else a numpy assignment each
        put = self._put_rows(ctrl_all, applied_all)
        ctrl_views, rec_dsts = tuple(v.ctrl_views), (rots, internal, torque, applied)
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
                # not told: the allocation step (SessionSimulation's) observes and isolates the push
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl, q_all=q_all, dq_all=dq_all,
                                           grasps_out=g_k)
                f_used[k] = f_ext[0]
            else:
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl, f_ext=f_tell_push if pushing else f_tell,
                                           q_all=q_all, dq_all=dq_all, grasps_out=g_k)
            tq = res.torques
            alpha_append(res.alpha)
            status_append(res.status)
            err_append(e)
            if put is not None:
                if tq[0] is not None:  # otherwise hold the last torques
                    put(0, tq, ctrl_views)
                step2(m, d)  # (it leaves xmat, the rotation, as step1 made it)
                read_welds(weld_q[k])
                put(k, (rot, res.internal, ctrl_all, applied_all), rec_dsts)
            else:
                if tq[0] is not None:
                    for c, i in ctrl_pairs:
                        c[...] = tq[i]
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
        return time.perf_counter() - wall0

    def _put_rows(self, ctrl_all, applied_all):
        """The compiled module's ``put_rows`` (coopload/sim/_controller.c) when the loop can use it: the
        controller's module built and not refused (``compiled`` False), the arms' ctrl and qfrc_actuator adjacent."""
        if self.compiled is False or ctrl_all is None or applied_all is None:
            return None
        mod = kernel()
        return None if mod is None else mod.put_rows

    def _result(self, n: int, rec: _Records, wall: float) -> RunResult:
        """The records as a RunResult, with the measured internal wrench and (told) the F^ext used."""
        sc = self.scenario
        t_all = np.arange(n) * self.scene.model.opt.timestep
        err = np.array(rec.err, dtype=float).reshape(n, 6)
        alpha = np.array([np.nan if a is None else a for a in rec.alpha], dtype=float)  # NaN: infeasible
        status = np.array([s_ != "optimal" for s_ in rec.status], dtype=bool)
        f_used = rec.f_used
        if f_used is None:
            f_tell, f_tell_push = self._told()
            on = (sc.push_start <= t_all) & (t_all < sc.push_end)
            f_used = np.where(on[:, None], f_tell_push[0], f_tell[0])
        welds = grasp_wrenches(rec.weld, rec.grasps, rec.rots)
        measured = internal_object_axes(welds, rec.grasps, rec.rots, self.ctrl.allocator.w_diag)
        return RunResult(self.run, t_all, err, alpha, rec.torque, rec.applied, rec.internal, measured, welds,
                         rec.grasps, f_used, rec.tau_true, None, status, wall)


def _view(a: np.ndarray, idx: np.ndarray):
    """a[idx] as a view when idx is a run of adjacent indices (None otherwise)."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return a[idx[0] : idx[0] + len(idx)]
    return None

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
ELBOW = "(elbow)"  # Push.link of the canned ``link`` scenario: ``Simulation.elbow``'s body and point


@dataclass(frozen=True)
class Push:
    """One push (world axes, absolute simulated time): ``force`` [N] on arm ``arm`` (0-based) from
    ``start`` to ``end`` [s]; a step, or with ``ramp`` > 0 [s] a trapezoid that rises linearly over
    ``ramp`` from ``start`` and falls over ``ramp`` to zero at ``end``. ``link`` None: at the arm's
    flange, told to the controller (as ``paper``); else the arm's MuJoCo body of that name (unprefixed)
    at its origin, or ELBOW, observed (as ``link``)."""

    arm: int
    force: tuple
    start: float
    end: float
    ramp: float = 0.0
    link: str | None = None

    def scale(self, t: float) -> float:
        """The push's magnitude at ``t`` relative to ``force``: 0 outside [start, end), 1 on the step."""
        if not self.start <= t < self.end:
            return 0.0
        if self.ramp <= 0.0:
            return 1.0
        return min(1.0, (t - self.start) / self.ramp, (self.end - t) / self.ramp)

    def profile(self, t: np.ndarray) -> np.ndarray:
        """``scale`` at every time of ``t`` (an array)."""
        on = (self.start <= t) & (t < self.end)
        if self.ramp <= 0.0:
            return on.astype(float)
        return np.where(on, np.minimum(1.0, np.minimum(t - self.start, self.end - t) / self.ramp), 0.0)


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
    f_ext_used: np.ndarray  # (n, 6): F^ext given to the allocator for arm 1 (observed: the observed arm)
    tau_ext_true: np.ndarray | None  # (n, n_j) J_c^T f on the observed arm (arm 1 in ``link``)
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

    def __init__(self, n: int, nj: list, link: bool, observed: int = 0):
        k = len(nj)
        self.err, self.alpha, self.status = [], [], []
        self.torque = np.zeros((n, sum(nj)))
        self.applied = np.zeros((n, sum(nj)))
        self.internal = np.zeros((n, k, 6))
        self.weld = np.zeros((n, k, 6))
        self.grasps = np.zeros((n, k, 3))
        self.rots = np.zeros((n, 3, 3))
        self.f_used = np.zeros((n, 6)) if link else None  # told: the push itself, filled in by ``result``
        self.tau_true = np.zeros((n, nj[observed])) if link else None  # the observed arm's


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
                               compensates=getattr(scenario, "compensates", None),
                               allocation=self.allocation_step())
        self._resolve_pushes(scenario.push_list())

    def _resolve_pushes(self, pushes) -> None:
        """Each push's MuJoCo body, point (a site, or a point in the body's frame) and whether it is told;
        ``push_body``, ``flange_site`` and ``link_point`` are the first push's (frames and video draw it)."""
        m, arms = self.scene.model, self.scene.arms
        self.pushes = []  # (push, body, site or None, point in the body frame, told)
        for p in pushes:
            if not 0 <= p.arm < len(arms):
                raise ValueError(f"push: arm index {p.arm} for {len(arms)} arms")
            if p.link is None:
                self.pushes.append((p, self.scene.flange_bodies[p.arm], m.site(f"{arms[p.arm].name}/flange").id,
                                    np.zeros(3), True))
            elif p.link == ELBOW:
                body, point = self.elbow()
                self.pushes.append((p, body, None, point, False))
            else:
                self.pushes.append((p, m.body(f"{arms[p.arm].name}/{p.link}").id, None, np.zeros(3), False))
        first = self.pushes[0]
        self.push_body, self.link_point = first[1], first[3]
        self.flange_site = first[2] if first[2] is not None else m.site("arm1/flange").id
        self._push_rows = sorted({b for _, b, _, _, _ in self.pushes})
        # the arm whose J_c^T f and F^ext the records keep (an observed push's; else arm 1)
        self.observed_arm = next((p.arm for p, _, _, _, told in self.pushes if not told), 0)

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
        """Where the first push acts, world [m]."""
        if self.scenario.push_at == "link4":
            b = self.push_body
            return d.xpos[b] + d.xmat[b].reshape(3, 3) @ self.link_point
        return d.site_xpos[self.flange_site].copy()

    def acting_push(self, d):
        """(point [m], force [N]) of the first push acting at ``d.time`` (frames and video draw it), or None."""
        for p, b, site, point, _ in self.pushes:
            s = p.scale(d.time)
            if s and any(p.force):
                at = d.site_xpos[site].copy() if site is not None else d.xpos[b] + d.xmat[b].reshape(3, 3) @ point
                return at, s * np.asarray(p.force, dtype=float)
        return None

    def push_applier(self, d, f_told: np.ndarray, jacp: np.ndarray | None = None, tau_true=None):
        """``apply(t, k) -> bool``: every push at ``t`` into ``d.xfrc_applied`` (at the body's COM: (f,
        (p - COM) x f)), whether any acts; the told ones' sum in ``f_told`` (K, 6), rewritten only when a
        push's magnitude changes (a step: at its start and end); with ``tau_true`` (n, n_j), the observed
        ones' J_c^T f on ``observed_arm`` into its row k. Everything bound once, Python floats per tick:
        a numpy call costs more than a push's arithmetic."""
        m, obs = self.scene.model, self._observed_dofs
        # per body: its xfrc_applied row, its COM, and its pushes (index, force, where, told, body)
        groups = {}
        for i, (p, b, site, point, told) in enumerate(self.pushes):
            where = d.site_xpos[site] if site is not None else (d.xpos[b], d.xmat[b].reshape(3, 3), point)
            observed = tau_true is not None and not told and p.arm == self.observed_arm
            groups.setdefault(b, (d.xfrc_applied[b], d.xipos[b], []))[2].append((i, p.force, where, observed, b))
        groups = list(groups.values())
        scalers = [p.scale for p, *_ in self.pushes]
        told = [(p.arm, np.asarray(p.force, dtype=float)) if t_ else None for p, _, _, _, t_ in self.pushes]
        last = [None]

        def apply(t: float, k: int) -> bool:
            scales = [f(t) for f in scalers]
            if scales != last[0]:
                last[0] = scales
                f_told[...] = 0.0
                for tl, sc in zip(told, scales):
                    if tl is not None and sc:
                        f_told[tl[0], :3] += sc * tl[1]
            acting = False
            for row, com, members in groups:
                f0 = f1 = f2 = m0 = m1 = m2 = 0.0
                for i, (fx, fy, fz), where, observed, b in members:
                    sc = scales[i]
                    if sc == 0.0:
                        continue
                    if sc != 1.0:
                        fx, fy, fz = sc * fx, sc * fy, sc * fz
                    if type(where) is tuple:
                        px, py, pz = (where[0] + where[1] @ where[2]).tolist()
                    else:
                        px, py, pz = where.tolist()
                    cx, cy, cz = com.tolist()
                    a0, a1, a2 = px - cx, py - cy, pz - cz
                    f0, f1, f2 = f0 + fx, f1 + fy, f2 + fz
                    m0, m1, m2 = m0 + a1 * fz - a2 * fy, m1 + a2 * fx - a0 * fz, m2 + a0 * fy - a1 * fx
                    acting = True
                    if observed:
                        mujoco.mj_jac(m, d, jacp, None, np.array([px, py, pz]), b)
                        tau_true[k] += jacp[:, obs].T @ np.array([fx, fy, fz])
                row[:] = (f0, f1, f2, m0, m1, m2)
            return acting
        return apply

    def execute(self, duration: float | None = None, progress=None, render=None) -> RunResult:
        """Run the loop: mj_step1 -> controller (Allocator.allocate) -> mj_step2, every tick.

        ``render(t, data)`` is called once per tick when given (for frames).
        """
        duration = self.scenario.duration if duration is None else duration
        self.scene.reset()
        n = int(round(duration / self.scene.model.opt.timestep))
        views = _Views(self.scene)
        rec = _Records(n, views.nj, self.scenario.push_at == "link4", self.observed_arm)
        read_welds = self.grasp_reader(n)
        wall = self._loop(n, views, rec, read_welds, progress, render)
        if n:
            read_welds.check_rows()
        return self._result(n, rec, wall)

    def _loop(self, n: int, v: _Views, rec: _Records, read_welds, progress, render) -> float:
        """The ticks; returns their wall time [s]. Everything the loop touches is bound to a local first:
        attribute lookups cost more than some of the per-tick arithmetic."""
        sc, m, d = self.scenario, self.scene.model, self.scene.data
        dt = m.opt.timestep
        link = sc.push_at == "link4"
        qs, dqs, pos, rot, vel6, q_all, dq_all = v.qs, v.dqs, v.pos, v.rot, v.vel6, v.q_all, v.dq_all
        flanges, sites, site_xpos = v.flanges, v.sites, d.site_xpos
        ctrl_all, applied_all, acts, dofs, qfrc_act = v.ctrl_all, v.applied_all, v.acts, v.dofs, d.qfrc_actuator
        torque, applied, internal, weld_q, grasps, rots = (rec.torque, rec.applied, rec.internal, rec.weld,
                                                           rec.grasps, rec.rots)
        f_used, tau_true = rec.f_used, rec.tau_true
        jacp = np.zeros((3, m.nv))
        obs = self.scene.arms[self.observed_arm]
        self._observed_dofs = slice(obs.dadr, obs.dadr + v.nj[self.observed_arm])
        o = self.observed_arm
        push_rows = [d.xfrc_applied[b] for b in self._push_rows]
        t_on, t_off = min(p.start for p, *_ in self.pushes), max(p.end for p, *_ in self.pushes)
        f_tell = np.zeros((len(self.scene.arms), 6))
        f_tell_push = f_tell.copy()
        apply_pushes = self.push_applier(d, f_tell_push, jacp, tau_true if link else None)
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
            pushing = t_on <= t < t_off and apply_pushes(t, k)
            if not pushing and k and t_on <= t - dt < t_off:
                for row in push_rows:
                    row[:] = 0.0
            fl = flanges if flanges is not None else site_xpos[sites]
            g_k = grasps[k]
            if link:
                # not told: the allocation step (SessionSimulation's) observes and isolates the push
                res, e, f_ext, _ = compute(t, qs, dqs, pos, rot, vel6, fl, q_all=q_all, dq_all=dq_all,
                                           grasps_out=g_k)
                f_used[k] = f_ext[o]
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
        if f_used is None:  # told: the pushes on arm 1's flange
            f_used = np.zeros((n, 6))
            for p, _, site, _, told in self.pushes:
                if told and p.arm == 0:
                    f_used[:, :3] += p.profile(t_all)[:, None] * np.asarray(p.force, dtype=float)
        welds = grasp_wrenches(rec.weld, rec.grasps, rec.rots)
        measured = internal_object_axes(welds, rec.grasps, rec.rots, self.ctrl.allocator.w_diag)
        return RunResult(self.run, t_all, err, alpha, rec.torque, rec.applied, rec.internal, measured, welds,
                         rec.grasps, f_used, rec.tau_true, None, status, wall)


def _view(a: np.ndarray, idx: np.ndarray):
    """a[idx] as a view when idx is a run of adjacent indices (None otherwise)."""
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return a[idx[0] : idx[0] + len(idx)]
    return None

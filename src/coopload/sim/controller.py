"""The paper's controller (eqs. 19-22) on the multi-arm scene.

High level (object, world axes, at the COM):

    F_o^d = M_o xdd_r + C_o + g_o,       xdd_r = xdd_d - K_v e_v - K_p e       (19)-(20)

with e = (p - p_d, log(R R_d^T)) (a proper rotation error, world axes) and
M_o = blockdiag(m I, R I_o R^T). The rotational gains are given as torque
stiffness and damping [N*m/rad, N*m*s/rad] and divided by the rod's principal
inertia: M_o xdd_r then gives the same stiffness on every axis. Scalar
acceleration gains would leave roll (I_xx = 9.2e-4 kg m^2, 200x less than
pitch) with almost no stiffness against the arms' own inertia, and it swings.
With R_d = I the rotational part is

    F_o,rot = -k_rot e_r + R (-d_rot w + w x I_o w),     w = R^T omega (object axes).

Load distribution (17)/(21): ``allocator.Allocator.allocate`` every tick --
method ``analytic`` (alpha given: 0 = no compensation, 1 = the paper) or ``qp``
(alpha* decided each tick under the torque and internal-stress limits).

Low level (22), per arm, Pinocchio dynamics of the same MJCF:

    tau_i = J_i^T F_i^d + C_i dq_i + g_i + P_i (-K_n (q_i - q_i^0) - D_n dq_i),

P_i = I - J_i^T (J_i J_i^T)^-1 J_i, the projector onto null(J_i): it makes no
end-effector wrench, and it settles the redundant arm's self-motion. The
null-space term is handed to the allocator as part of the bias b_i, so the
QP's torque limits hold for the torque actually commanded.

Any number of arms and joints per arm. The per-tick arithmetic (F_o^d, the pose
error, every arm's b_i and F_i^ext from tau_ext) is ``ControlLaw``: compiled
(coopload/sim/_controller.c, built at install by setup.py) when it was built, else numpy.
Pinocchio (J_i, C_i dq_i + g_i) and the allocator are called from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from coopload.core import Allocator, ArmConfig
from coopload.core.native import extension, extension_state  # one loader, one switch (COOPLOAD_NO_KERNEL)

from coopload.sim.scene import Scene


@dataclass
class Gains:
    """Controller gains (SI)."""

    kp_lin: float = 145.0  # [1/s^2]: translational stiffness m kp = 501 N/m
    kd_lin: float = 45.0  # [1/s]: m kd = 156 N s/m (the arms' reflected mass adds to m)
    k_rot: float = 50.0  # rotational stiffness [N m/rad], every axis
    d_rot: float = 12.0  # rotational damping [N m s/rad], every axis
    null_kp: float = 40.0  # null-space posture stiffness [N m/rad]
    null_kd: float = 6.0  # null-space damping [N m s/rad]

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def min_jerk(t: float, t_move: float):
    """Quintic blend s(t), s'(t), s''(t) from 0 to 1 over [0, t_move]."""
    if t >= t_move:
        return 1.0, 0.0, 0.0
    x = t / t_move
    s = x**3 * (10 - 15 * x + 6 * x * x)
    ds = 30 * x**2 * (1 - x) ** 2 / t_move
    dds = 60 * x * (1 - x) * (1 - 2 * x) / t_move**2
    return s, ds, dds


KERNEL_MODULE = "coopload.sim._controller"


def kernel():
    """The compiled controller module (coopload/sim/_controller.c, built at install), or None: numpy runs."""
    return extension(KERNEL_MODULE, "the compiled controller")


def kernel_state() -> str:
    """Which path the controller's per-tick arithmetic takes: "compiled", or "numpy: <why>"."""
    return extension_state(KERNEL_MODULE, "the compiled controller")


class ControlLaw:
    """The controller's per-tick arithmetic, numpy: the reference, and the fallback when
    coopload/sim/_controller.c was not built (or COOPLOAD_NO_KERNEL is set).

    sim._controller.ControlLaw computes the same from the same arguments. Two
    implementations of one law only because the compiled one pays: at 1 kHz with the QP
    in the loop this arithmetic is a dozen numpy calls a tick, which cost far more than
    their flops (tests/test_sim_controller.py holds the two together to 1e-12).

    Keyword arguments (SI): n_joints per arm; the object's mass, principal inertia
    (object axes) and the model's gravity (world); the min-jerk move p_start -> p_goal
    over t_move; the gains (see ``Gains``); q_posture, every arm's posture stacked;
    bias, a float64 array of sum(n_joints) that ``tick`` writes every arm's b_i into.

    ``tick(t, pos, rot, vel6, jacobians, nles, qs, dqs, tau_ext=None, f_ext_out=None)``
    returns (F_o^d (6,), the pose error (6 floats)); jacobians: per arm (6, n_i) at the
    grasp; nles: per arm C dq + g (n_i); tau_ext: per arm None or n_i joint torques,
    whose F_i^ext = (J_i J_i^T)^-1 J_i tau_ext,i goes into row i of f_ext_out (K, 6).
    """

    def __init__(self, *, n_joints, mass, inertia, gravity, p_start, p_goal, t_move, kp_lin, kd_lin, k_rot, d_rot,
                 null_kp, null_kd, q_posture, bias):
        self.n_joints = tuple(int(n) for n in n_joints)
        self.k = k = len(self.n_joints)
        self.jslice = []
        o = 0
        for n in self.n_joints:
            self.jslice.append(slice(o, o + n))
            o += n
        self.n_total = o
        self.mass, self.t_move = float(mass), float(t_move)
        self.k_rot, self.d_rot = float(k_rot), float(d_rot)
        self._null_kp, self._null_kd = float(null_kp), float(null_kd)
        p_start, p_goal = np.array(p_start, dtype=float), np.array(p_goal, dtype=float)
        up = -np.array(gravity, dtype=float)  # -g [m/s^2]: what holding the object takes
        self._kq0 = self._null_kp * np.array(q_posture, dtype=float)
        self._bias = bias
        self._jblk = np.zeros((6 * k, o))  # every arm's Jacobian, block diagonal
        self._jviews = [self._jblk[6 * i : 6 * i + 6, s] for i, s in enumerate(self.jslice)]
        self._nle = np.zeros(o)
        self._nle_views = [self._nle[s] for s in self.jslice]
        self._rhs2 = np.zeros((6 * k, 2))
        self._shapes = [((6, n), (n,)) for n in self.n_joints]
        # after the move the reference is constant: F_o's linear feed-forward m (a_d + kd v_d + g)
        self._mkp = self.mass * float(kp_lin)
        self._mkd = self.mass * float(kd_lin)
        self._pd_static_l = p_goal.tolist()
        self._ff_static_l = (self.mass * up).tolist()
        self._delta_l, self._p_start_l = (p_goal - p_start).tolist(), p_start.tolist()
        self._inertia_l = np.array(inertia, dtype=float).tolist()
        self._log3, self._array = pin.log3, np.array

    def object_wrench(self, t, pos, rot, vel6):
        """F_o^d (world axes, at the COM) and the pose error (6: m, rad, world axes).

        pos: COM position (world); rot: object to world; vel6: COM velocity (world)
        and angular velocity in object axes (MuJoCo's free-joint qvel), 6 numbers.
        The error is a tuple of floats (the loop records it as it is).
        """
        # 3-vector arithmetic on Python floats: a numpy call costs more than the flops it saves
        if t >= self.t_move:
            pdx, pdy, pdz = self._pd_static_l
            ffx, ffy, ffz = self._ff_static_l
        else:
            s, ds, dds = min_jerk(t, self.t_move)
            (dx, dy, dz), (sx, sy, sz) = self._delta_l, self._p_start_l
            c = self.mass * dds + self._mkd * ds
            ux, uy, uz = self._ff_static_l
            pdx, pdy, pdz = sx + s * dx, sy + s * dy, sz + s * dz
            ffx, ffy, ffz = c * dx + ux, c * dy + uy, c * dz + uz
        px, py, pz = pos.tolist() if isinstance(pos, np.ndarray) else pos
        vx, vy, vz, wx, wy, wz = vel6.tolist() if isinstance(vel6, np.ndarray) else vel6
        rx, ry, rz = self._log3(rot).tolist()  # R_d = I: log(R R_d^T), world axes
        ex, ey, ez = px - pdx, py - pdy, pz - pdz
        mkd, mkp, kr, dr = self._mkd, self._mkp, self.k_rot, self.d_rot
        ix, iy, iz = self._inertia_l
        # c = w x (I w) - d_rot w, object axes; F_rot = R c - k_rot e_r
        cx = wy * iz * wz - wz * iy * wy - dr * wx
        cy = wz * ix * wx - wx * iz * wz - dr * wy
        cz = wx * iy * wy - wy * ix * wx - dr * wz
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rot.tolist()
        f = self._array([ffx - mkd * vx - mkp * ex, ffy - mkd * vy - mkp * ey, ffz - mkd * vz - mkp * ez,
                         r00 * cx + r01 * cy + r02 * cz - kr * rx, r10 * cx + r11 * cy + r12 * cz - kr * ry,
                         r20 * cx + r21 * cy + r22 * cz - kr * rz])
        return f, (ex, ey, ez, rx, ry, rz)

    def tick(self, t, pos, rot, vel6, jacobians, nles, qs, dqs, tau_ext=None, f_ext_out=None, *, q_all=None,
             dq_all=None):
        """See the class (the compiled law takes the same positional arguments); q_all, dq_all: qs, dqs
        stacked, when the caller has them so."""
        if len(jacobians) != self.k or len(nles) != self.k:
            bad, got = ("jacobians", len(jacobians)) if len(jacobians) != self.k else ("nles", len(nles))
            raise ValueError(f"{bad}: {got} entries; expected one per arm ({self.k})")
        for i, (jv, nv, j, b, (sj, sb)) in enumerate(zip(self._jviews, self._nle_views, jacobians, nles,
                                                          self._shapes)):
            if j.shape != sj or b.shape != sb:
                bad, got, want = ("jacobians", j.shape, sj) if j.shape != sj else ("nles", b.shape, sb)
                raise ValueError(f"{bad}[{i}]: shape {got}; expected {want}")
            jv[...] = j
            nv[...] = b
        if q_all is None:
            q_all = np.concatenate(qs) if self.k > 1 else np.asarray(qs[0], dtype=float)
            dq_all = np.concatenate(dqs) if self.k > 1 else np.asarray(dqs[0], dtype=float)
        tau0 = self._kq0 - self._null_kp * q_all  # posture torque, every arm
        tau0 -= self._null_kd * dq_all
        jb = self._jblk
        # block diagonal: one Cholesky solve for every arm's (J J^T)^-1. J J^T is symmetric: its
        # transpose is Fortran-ordered, as LAPACK reads it, so f2py passes it without a copy
        gram = jb.dot(jb.T).T
        if tau_ext is None:
            _, x, info = dposv(gram, jb.dot(tau0), overwrite_a=1, overwrite_b=1)
            x0 = x
        else:
            rhs = self._rhs2
            rhs[:, 0] = jb.dot(tau0)
            t_ext = np.zeros(self.n_total)
            for i, te in enumerate(tau_ext):
                if te is not None:
                    t_ext[self.jslice[i]] = te
            rhs[:, 1] = jb.dot(t_ext)
            _, x, info = dposv(gram, rhs, overwrite_a=1)
            x0 = x[:, 0]
        if info:
            raise np.linalg.LinAlgError(f"J J^T of arm {(info - 1) // 6} singular at t = {t:.3f} s "
                                        "(an arm at a singularity)")
        bias = self._bias  # C dq + g + P tau0, every arm
        np.add(self._nle, tau0, out=bias)
        bias -= jb.T.dot(x0)
        if tau_ext is not None:
            for i, te in enumerate(tau_ext):
                if te is not None:
                    f_ext_out[i] = x[6 * i : 6 * i + 6, 1]
        return self.object_wrench(t, pos, rot, vel6)


class AllocationStep(Protocol):
    """What allocates a tick after the controller's law, in place of the controller's own Allocator (a
    streaming Session, a recorder): ``step(ctrl, t, f_o, grasps, f_ext, rot) -> (allocation, f_ext used)``.

    f_o: F_o^d (6,); grasps (K, 3) and f_ext (K, 6) as ``Allocator.allocate`` takes them; rot: object
    to world. The law's other outputs are on ``ctrl`` for this tick: ``jacobians``, ``nles`` (C dq + g)
    and ``biases`` (C dq + g + the null-space term); ``ctrl.allocate`` is the controller's own step.
    The allocation needs ``torques`` (the motor torques, or a None first entry: hold the last),
    ``alpha``, ``status``, ``internal`` (K, 6) and, for the squeeze recorder, ``wrenches``.
    """

    def __call__(self, ctrl: "Controller", t: float, f_o: np.ndarray, grasps: np.ndarray, f_ext: np.ndarray,
                 rot: np.ndarray) -> tuple[Any, np.ndarray]: ...


class Controller:
    """Computes every arm's motor torques from the measured state, once per tick.

    ``alpha``: the fixed alpha for method ``analytic`` (0 = none, 1 = full).
    ``internal_limit``: ((fx, fy, fz), (tx, ty, tz)) object axes, for the QP.
    ``compensates``: per arm (default: every arm but the first, the pushed one).
    ``compiled``: None (default) runs the compiled law when it was built, False the numpy one,
    True the compiled one or a RuntimeError. ``path`` says which runs.
    ``allocation``: an ``AllocationStep`` that allocates each tick instead of ``allocate`` (None: it).
    """

    def __init__(self, scene: Scene, method: str = "qp", alpha: float = 1.0, solver: str = "daqp",
                 gains: Gains | None = None, t_move: float = 8.0, internal_limit=None, compensates=None,
                 compiled: bool | None = None, allocation: AllocationStep | None = None):
        self.scene = scene
        self.gains = g = gains or Gains()
        self.method = method
        self.alpha = alpha
        self.t_move = t_move
        cfg = scene.cfg
        self.p_start = np.array(cfg.com_start, dtype=float)
        self.p_goal = np.array(cfg.com_goal, dtype=float)
        self.delta = self.p_goal - self.p_start
        self.mass = scene.rod_mass
        self.inertia = scene.rod_inertia  # principal, object axes (box: principal = object axes)
        arms = scene.arms
        self.k = len(arms)
        comp = [i > 0 for i in range(self.k)] if compensates is None else list(compensates)
        # a scene that holds the object by pads says so (coopload/sim/scenarios/squeeze.py): per arm a ContactSpec or None
        contacts = scene.contact_specs() if hasattr(scene, "contact_specs") else [None] * self.k
        self.allocator = Allocator(
            [ArmConfig(name=a.name, compensates=bool(c), n_joints=len(a.torque_limit),
                       torque_limit=tuple(float(x) for x in a.torque_limit), contact=s)
             for a, c, s in zip(arms, comp, contacts)],
            method=method, solver=solver, internal_limit=internal_limit)
        self.alpha_fixed = float(alpha) if method == "analytic" else None
        self.n_joints = [a.model.nv for a in arms]
        self.q_posture = np.concatenate(scene.configuration(cfg.com_goal))
        self._bias = np.zeros(sum(self.n_joints))  # every arm's b_i: the law writes, the allocator reads
        offs = np.cumsum([0] + self.n_joints)
        self._bias_views = [self._bias[a:b] for a, b in zip(offs[:-1], offs[1:])]
        law_args = dict(n_joints=self.n_joints, mass=self.mass, inertia=self.inertia,
                        gravity=np.array(scene.model.opt.gravity, dtype=float), p_start=self.p_start,
                        p_goal=self.p_goal, t_move=t_move, kp_lin=g.kp_lin, kd_lin=g.kd_lin, k_rot=g.k_rot,
                        d_rot=g.d_rot, null_kp=g.null_kp, null_kd=g.null_kd, q_posture=self.q_posture,
                        bias=self._bias)
        self.law_numpy = ControlLaw(**law_args)
        mod = kernel() if compiled is not False else None
        if compiled and mod is None:
            raise RuntimeError(f"the compiled controller is not available ({kernel_state()})")
        self.law = mod.ControlLaw(**law_args) if mod is not None else self.law_numpy
        self.path = "compiled" if mod is not None else ("numpy" if compiled is False else kernel_state())
        self._compiled = mod is not None
        self._rows_minus = getattr(mod, "rows_minus", None)
        self._zero_ext = np.zeros((self.k, 6))
        self.allocation = allocation
        # this tick's, for an AllocationStep: per arm J_i at the grasp, C dq + g, and b_i (views of one array)
        self.jacobians = [None] * self.k
        self.nles = [None] * self.k
        self.biases = self._bias_views
        # bound once: attribute lookups cost more than some of the per-tick arithmetic
        self._pin = [(a.model, a.data, a.frame) for a in arms]
        self._cfj, self._nle_fn, self._lwa = pin.computeFrameJacobian, pin.nonLinearEffects, pin.LOCAL_WORLD_ALIGNED
        self._tick = self.law.tick
        self._allocate = self.allocator.allocate

    def reference(self, t: float):
        s, ds, dds = min_jerk(t, self.t_move)
        return self.p_start + s * self.delta, ds * self.delta, dds * self.delta

    def object_wrench(self, t, pos, rot, vel, w_body):
        """F_o^d (world axes, at the COM) and the pose error: ``ControlLaw.object_wrench``.

        vel: COM velocity (world); w_body: angular velocity in object axes.
        """
        return self.law_numpy.object_wrench(t, pos, rot, vel.tolist() + w_body.tolist())

    def compute(self, t, qs, dqs, pos, rot, vel, w_body, flanges, *, f_ext=None, tau_ext=None, q_all=None,
                dq_all=None, grasps_out=None):
        """One tick: returns (the Allocation, pose error (6 floats), F^ext used (K, 6), grasps (K, 3)).

        qs, dqs: per arm joint positions/velocities (q_all, dq_all: the same
        stacked, when the caller has them as one array); pos, rot, vel, w_body:
        the rod state (see ``object_wrench``); flanges: (K, 3) grasp points,
        world. f_ext: (K, 6) disturbance wrenches the controller is told (world
        axes, at the grasp points) or None; tau_ext: per arm None or an
        estimated external joint torque, mapped to F_i^ext = (J_i^T)^+ tau_ext,i
        with this tick's J_i (it replaces that arm's row of f_ext). The
        Allocation's torques are the motor torques tau_i. ``grasps_out``: a
        (K, 3) float64 C-contiguous array to write the grasps into (else a new one).
        """
        return self.compute6(t, qs, dqs, pos, rot, np.concatenate([vel, w_body]), flanges, f_ext=f_ext,
                             tau_ext=tau_ext, q_all=q_all, dq_all=dq_all, grasps_out=grasps_out)

    def compute6(self, t, qs, dqs, pos, rot, vel6, flanges, *, f_ext=None, tau_ext=None, q_all=None, dq_all=None,
                 grasps_out=None):
        """``compute`` with the rod's velocity and body angular velocity as one array (or list) of 6."""
        cfj, nle, lwa = self._cfj, self._nle_fn, self._lwa
        jacs, nles = self.jacobians, self.nles
        for i, (model, data, frame) in enumerate(self._pin):
            q = qs[i]
            jacs[i] = cfj(model, data, q, frame, lwa)  # forward kinematics + flange Jacobian
            nles[i] = nle(model, data, q, dqs[i])
        if tau_ext is None:
            if self._compiled:
                f_o, err = self._tick(t, pos, rot, vel6, jacs, nles, qs, dqs)
            else:
                f_o, err = self._tick(t, pos, rot, vel6, jacs, nles, qs, dqs, q_all=q_all, dq_all=dq_all)
            if f_ext is None:
                f_ext = self._zero_ext
        else:
            f_ext = (self._zero_ext if f_ext is None else np.array(f_ext, dtype=float)).copy()
            if self._compiled:
                f_o, err = self._tick(t, pos, rot, vel6, jacs, nles, qs, dqs, tau_ext, f_ext)
            else:
                f_o, err = self._tick(t, pos, rot, vel6, jacs, nles, qs, dqs, tau_ext, f_ext, q_all=q_all,
                                      dq_all=dq_all)
        if self._rows_minus is not None and grasps_out is not None:
            self._rows_minus(flanges, pos, grasps_out)  # r_i = flange_i - COM, without numpy's broadcasting
            grasps = grasps_out
        else:
            grasps = np.subtract(flanges, pos, out=grasps_out)
        if self.allocation is None:
            res = self._allocate(f_o, grasps, f_ext, jacs, self._bias_views, rot, alpha=self.alpha_fixed)
        else:
            res, f_ext = self.allocation(self, t, f_o, grasps, f_ext, rot)
        return res, err, f_ext, grasps

    def allocate(self, f_o, grasps, f_ext, rot):
        """The controller's own allocation of this tick (``Allocator.allocate`` with this tick's Jacobians
        and biases, at the run's alpha): what an ``AllocationStep`` calls to allocate here."""
        return self._allocate(f_o, grasps, f_ext, self.jacobians, self._bias_views, rot, alpha=self.alpha_fixed)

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

Any number of arms and joints per arm: the arms' (J_i J_i^T) solves run as one
block-diagonal Cholesky solve, the arms' posture terms as one vector.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dposv

from allocator import Allocator, ArmConfig

from .scene import Scene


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


def cross(a, b):
    """3-vector cross product (np.cross costs ~15 us a call on 3-vectors)."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


class Controller:
    """Computes every arm's motor torques from the measured state, once per tick.

    ``alpha``: the fixed alpha for method ``analytic`` (0 = none, 1 = full).
    ``internal_limit``: ((fx, fy, fz), (tx, ty, tz)) object axes, for the QP.
    ``compensates``: per arm (default: every arm but the first, the pushed one).
    """

    def __init__(self, scene: Scene, method: str = "qp", alpha: float = 1.0, solver: str = "daqp",
                 gains: Gains | None = None, t_move: float = 8.0, internal_limit=None, compensates=None):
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
        self.up = -np.array(scene.model.opt.gravity, dtype=float)  # -g [m/s^2]: what holding the rod takes
        arms = scene.arms
        self.k = len(arms)
        comp = [i > 0 for i in range(self.k)] if compensates is None else list(compensates)
        self.allocator = Allocator(
            [ArmConfig(name=a.name, compensates=bool(c), n_joints=len(a.torque_limit),
                       torque_limit=tuple(float(x) for x in a.torque_limit)) for a, c in zip(arms, comp)],
            method=method, solver=solver, internal_limit=internal_limit)
        self.alpha_fixed = float(alpha) if method == "analytic" else None
        # joints of all arms stacked (arm order); the block-diagonal Jacobian of all arms
        self.n_joints = [a.model.nv for a in arms]
        self.jslice = []
        o = 0
        for n in self.n_joints:
            self.jslice.append(slice(o, o + n))
            o += n
        self.n_total = o
        self.q_posture = np.concatenate(scene.configuration(cfg.com_goal))
        self._kq0 = g.null_kp * self.q_posture
        self._jblk = np.zeros((6 * self.k, self.n_total))
        self._jviews = [self._jblk[6 * i : 6 * i + 6, s] for i, s in enumerate(self.jslice)]
        self._nle = np.zeros(self.n_total)
        self._nle_views = [self._nle[s] for s in self.jslice]
        self._rhs2 = np.zeros((6 * self.k, 2))
        self._zero_ext = np.zeros((self.k, 6))
        self._lwa = pin.LOCAL_WORLD_ALIGNED
        # after the move the reference is constant: F_o's linear feed-forward m (a_d + kd v_d + g)
        self._ff_static = self.mass * self.up
        self._pd_static = self.p_goal.copy()
        self._mkp = self.mass * g.kp_lin
        self._mkd = self.mass * g.kd_lin
        self._pd_static_l = self.p_goal.tolist()
        self._ff_static_l = self._ff_static.tolist()
        self._delta_l, self._p_start_l = self.delta.tolist(), self.p_start.tolist()
        self._inertia_l = self.inertia.tolist()
        self._bias = np.zeros(self.n_total)
        self._bias_views = [self._bias[s] for s in self.jslice]
        self._jacs = [None] * self.k
        # bound once: attribute lookups cost more than some of the per-tick arithmetic
        self._pin = [(a.model, a.data, a.frame, jv, nv) for a, jv, nv in zip(arms, self._jviews, self._nle_views)]
        self._cfj, self._nle_fn, self._log3 = pin.computeFrameJacobian, pin.nonLinearEffects, pin.log3
        self._array = np.array
        self._null_kp, self._null_kd = g.null_kp, g.null_kd
        self._allocate = self.allocator.allocate

    def reference(self, t: float):
        s, ds, dds = min_jerk(t, self.t_move)
        return self.p_start + s * self.delta, ds * self.delta, dds * self.delta

    def object_wrench(self, t, pos, rot, vel, w_body):
        """F_o^d (world axes, at the COM) and the pose error (6: m, rad, world axes).

        pos, vel: COM position and velocity (world); rot: object to world;
        w_body: angular velocity in object axes (MuJoCo's free-joint qvel).
        The error is a tuple of floats (the loop records it as it is).
        """
        return self._object_wrench(t, pos.tolist(), rot, vel.tolist() + w_body.tolist())

    def _object_wrench(self, t, pos, rot, vel6):
        # 3-vector arithmetic on Python floats: a numpy call costs more than the flops it saves.
        # pos: [x, y, z]; vel6: [vx, vy, vz, wx, wy, wz] (w in object axes), lists of floats
        g = self.gains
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
        px, py, pz = pos
        vx, vy, vz, wx, wy, wz = vel6
        rx, ry, rz = self._log3(rot).tolist()  # R_d = I: log(R R_d^T), world axes
        ex, ey, ez = px - pdx, py - pdy, pz - pdz
        mkd, mkp, kr, dr = self._mkd, self._mkp, g.k_rot, g.d_rot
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

    def compute(self, t, qs, dqs, pos, rot, vel, w_body, flanges, f_ext=None, tau_ext=None, q_all=None,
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
        return self.compute6(t, qs, dqs, pos, rot, vel.tolist() + w_body.tolist(), flanges, f_ext, tau_ext,
                             q_all, dq_all, grasps_out)

    def compute6(self, t, qs, dqs, pos, rot, vel6, flanges, f_ext=None, tau_ext=None, q_all=None, dq_all=None,
                 grasps_out=None):
        """``compute`` with the rod's velocity and body angular velocity as one list of 6 floats."""
        f_o, err = self._object_wrench(t, pos.tolist(), rot, vel6)
        cfj, nle, lwa = self._cfj, self._nle_fn, self._lwa
        jacs = self._jacs
        for i, (model, data, frame, jview, nview) in enumerate(self._pin):
            q = qs[i]
            jac = cfj(model, data, q, frame, lwa)  # forward kinematics + flange Jacobian
            jview[...] = jac
            nview[...] = nle(model, data, q, dqs[i])
            jacs[i] = jac
        if q_all is None:
            q_all = np.concatenate(qs) if self.k > 1 else qs[0]
            dq_all = np.concatenate(dqs) if self.k > 1 else dqs[0]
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
            raise np.linalg.LinAlgError(f"J J^T singular at t = {t:.3f} s (an arm at a singularity)")
        bias = self._bias  # C dq + g + P tau0, every arm (the allocator reads it in this call)
        np.add(self._nle, tau0, out=bias)
        bias -= jb.T.dot(x0)
        if tau_ext is not None:
            f_ext = (self._zero_ext if f_ext is None else np.array(f_ext, dtype=float)).copy()
            for i, te in enumerate(tau_ext):
                if te is not None:
                    f_ext[i] = x[6 * i : 6 * i + 6, 1]
        elif f_ext is None:
            f_ext = self._zero_ext
        grasps = np.subtract(flanges, pos, out=grasps_out)
        res = self._allocate(f_o, grasps, f_ext, jacs, self._bias_views, rot, alpha=self.alpha_fixed)
        return res, err, f_ext, grasps

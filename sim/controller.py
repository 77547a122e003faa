"""The paper's controller (eqs. 19-22) on the dual-arm scene.

High level (object, world axes, at the COM):

    F_o^d = M_o xdd_r + C_o + g_o,       xdd_r = xdd_d - K_v e_v - K_p e       (19)-(20)

with e = (p - p_d, log(R R_d^T)) (a proper rotation error, world axes) and
M_o = blockdiag(m I, R I_o R^T). The rotational gains are given as torque
stiffness and damping [N*m/rad, N*m*s/rad] and divided by the rod's principal
inertia: M_o xdd_r then gives the same stiffness on every axis. Scalar
acceleration gains would leave roll (I_xx = 9.2e-4 kg m^2, 200x less than
pitch) with almost no stiffness against the arms' own inertia, and it swings.

Load distribution (17)/(21): ``allocator.Allocator`` -- method ``analytic``
(alpha given: 0 = no compensation, 1 = the paper) or ``qp`` (alpha* decided
each tick under the torque and internal-stress limits).

Low level (22), per arm, Pinocchio dynamics of the same MJCF:

    tau_i = J_i^T F_i^d + C_i dq_i + g_i + P_i (-K_n (q_i - q_i^0) - D_n dq_i),

P_i = I - J_i^T (J_i J_i^T)^-1 J_i, the projector onto null(J_i): it makes no
end-effector wrench, and it settles the redundant arm's self-motion. The
null-space term is handed to the allocator as part of the bias b_i, so the
QP's torque limits hold for the torque actually commanded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from allocator import Allocator, ArmConfig

from .hotpath import TwoArmAllocation, cross
from .scene import N_JOINTS, Scene

G = 9.81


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


class Controller:
    """Computes the 14 motor torques from the measured state, once per tick.

    ``alpha``: the fixed alpha for method ``analytic`` (0 = none, 1 = full).
    ``internal_limit``: ((fx, fy, fz), (tx, ty, tz)) object axes, for the QP.
    ``fast``: True uses sim.hotpath (the allocator's backend and ratio test,
    specialised to this structure); False calls ``allocator.Allocator.allocate``
    every tick (the reference, ~4x slower). Both give the same alpha and torques.
    """

    def __init__(self, scene: Scene, method: str = "qp", alpha: float = 1.0, solver: str = "daqp",
                 gains: Gains | None = None, t_move: float = 8.0, internal_limit=None, fast: bool = True):
        self.scene = scene
        self.gains = gains or Gains()
        self.method = method
        self.alpha = alpha
        self.t_move = t_move
        self.fast = fast
        cfg = scene.cfg
        self.p_start = np.array(cfg.com_start, dtype=float)
        self.p_goal = np.array(cfg.com_goal, dtype=float)
        self.delta = self.p_goal - self.p_start
        self.mass = scene.rod_mass
        self.inertia = scene.rod_inertia  # principal, object axes (box: principal = object axes)
        g = self.gains
        self.kp_rot = g.k_rot / self.inertia  # per object axis [1/s^2]
        self.kd_rot = g.d_rot / self.inertia
        arms = [ArmConfig(name=a.name, compensates=(i == 1), n_joints=N_JOINTS,
                          torque_limit=tuple(float(x) for x in a.torque_limit))
                for i, a in enumerate(scene.arms)]
        self.allocator = Allocator(arms, method=method, solver=solver, internal_limit=internal_limit)
        self.hot = TwoArmAllocation(scene.arms[1].torque_limit, internal_limit, method, solver)
        self.q_posture = [q.copy() for q in scene.configuration(cfg.com_goal)]
        self.fallbacks = 0  # ticks the hot path handed to Allocator.allocate
        self._gram = np.zeros((2, 6, 6))
        self._rhs = np.zeros((2, 6, 2))

    def reference(self, t: float):
        s, ds, dds = min_jerk(t, self.t_move)
        return self.p_start + s * self.delta, ds * self.delta, dds * self.delta

    def object_wrench(self, t, pos, rot, vel, omega) -> tuple[np.ndarray, np.ndarray]:
        """F_o^d (world axes, at the COM) and the pose error (6: m, rad, world axes)."""
        g = self.gains
        p_d, v_d, a_d = self.reference(t)
        e = np.empty(6)
        e[:3] = pos - p_d
        e[3:] = pin.log3(rot)  # R_d = I: log(R R_d^T), world axes
        f = np.empty(6)
        f[:3] = self.mass * (a_d - g.kd_lin * (vel - v_d) - g.kp_lin * e[:3])
        f[2] += self.mass * G
        w_o = omega @ rot  # R^T omega, object axes
        # M_o xdd_r with the rotational gains scaled by the inertia, plus omega x I omega
        f[3:] = rot @ (self.inertia * (-self.kd_rot * w_o - self.kp_rot * (e[3:] @ rot))) \
            + cross(omega, rot @ (self.inertia * w_o))
        return f, e

    def _pin(self, arm, q, dq):
        m, d = arm.model, arm.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        jac = pin.getFrameJacobian(m, d, arm.frame, pin.LOCAL_WORLD_ALIGNED)
        nle = pin.nonLinearEffects(m, d, q, dq)
        return jac, d.oMf[arm.frame].translation + arm.base, nle

    def compute(self, t, qs, dqs, pos, rot, vel, omega, f_ext1=None, tau_ext1=None):
        """One tick. qs, dqs: per arm (7,). pos, rot, vel, omega: rod COM state, world axes.

        f_ext1: the disturbance wrench the controller is told at arm-1's grasp
        point (6, world axes); or tau_ext1: arm-1's estimated external joint
        torque (7), mapped to F_1^ext = (J_1^T)^+ tau_ext1 with this tick's J_1.
        Returns (torques (14,), alpha, internal (2, 6) object axes, error (6,),
        F_1^ext used (6,), status).
        """
        f_o, err = self.object_wrench(t, pos, rot, vel, omega)
        g = self.gains
        j1, p1, n1 = self._pin(self.scene.arms[0], qs[0], dqs[0])
        j2, p2, n2 = self._pin(self.scene.arms[1], qs[1], dqs[1])
        t01 = -g.null_kp * (qs[0] - self.q_posture[0]) - g.null_kd * dqs[0]
        t02 = -g.null_kp * (qs[1] - self.q_posture[1]) - g.null_kd * dqs[1]
        # one batched solve: (J J^T)^-1 J tau0 per arm (null-space projection), and (J_1^T)^+ tau_ext
        gram, rhs = self._gram, self._rhs
        gram[0] = j1 @ j1.T
        gram[1] = j2 @ j2.T
        rhs[0, :, 0] = j1 @ t01
        rhs[1, :, 0] = j2 @ t02
        if tau_ext1 is not None:
            rhs[0, :, 1] = j1 @ tau_ext1
        x = np.linalg.solve(gram, rhs)
        b1 = n1 + t01 - j1.T @ x[0, :, 0]  # C dq + g + P tau0
        b2 = n2 + t02 - j2.T @ x[1, :, 0]
        if tau_ext1 is not None:
            f1 = x[0, :, 1].copy()
        elif f_ext1 is not None:
            f1 = np.asarray(f_ext1, dtype=float)
        else:
            f1 = np.zeros(6)
        r1, r2 = p1 - pos, p2 - pos
        alpha_fixed = self.alpha if self.method == "analytic" else None
        if self.fast:
            alpha, _, tau1, tau2, internal, ok = self.hot.solve(
                f_o, r1, r2, f1, j1, j2, b1, b2, rot, 1.0 if alpha_fixed is None else alpha_fixed)
            if ok:
                return np.concatenate([tau1, tau2]), alpha, internal, err, f1, "optimal"
            self.fallbacks += 1
        dist = np.zeros((2, 6))
        dist[0] = f1
        res = self.allocator.allocate(f_o, [r1, r2], dist, [j1, j2], [b1, b2], rot, alpha=alpha_fixed)
        return np.concatenate(res.torques), float(res.alpha), res.internal, err, f1, res.status

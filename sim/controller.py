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
    """

    def __init__(self, scene: Scene, method: str = "qp", alpha: float = 1.0, solver: str = "daqp",
                 gains: Gains | None = None, t_move: float = 8.0, internal_limit=None):
        self.scene = scene
        self.gains = gains or Gains()
        self.method = method
        self.alpha = alpha
        self.t_move = t_move
        cfg = scene.cfg
        self.p_start = np.array(cfg.com_start, dtype=float)
        self.p_goal = np.array(cfg.com_goal, dtype=float)
        self.mass = scene.rod_mass
        self.inertia = scene.rod_inertia  # principal, object axes (box: principal = object axes)
        g = self.gains
        self.kp_rot = g.k_rot / self.inertia  # per object axis [1/s^2]
        self.kd_rot = g.d_rot / self.inertia
        arms = [ArmConfig(name=a.name, compensates=(i == 1), n_joints=N_JOINTS,
                          torque_limit=tuple(float(x) for x in a.torque_limit))
                for i, a in enumerate(scene.arms)]
        self.allocator = Allocator(arms, method=method, solver=solver, internal_limit=internal_limit)
        self.q_posture = [q.copy() for q in scene.configuration(cfg.com_goal)]
        self.eye7 = np.eye(N_JOINTS)

    def reference(self, t: float):
        s, ds, dds = min_jerk(t, self.t_move)
        delta = self.p_goal - self.p_start
        return self.p_start + s * delta, ds * delta, dds * delta

    def object_wrench(self, t, pos, rot, vel, omega) -> tuple[np.ndarray, np.ndarray]:
        """F_o^d (world axes, at the COM) and the pose error (6: m, rad)."""
        p_d, v_d, a_d = self.reference(t)
        e_p = pos - p_d
        e_r = pin.log3(rot)  # R_d = I: log(R R_d^T)
        a_lin = a_d - self.gains.kd_lin * (vel - v_d) - self.gains.kp_lin * e_p
        # rotational acceleration in object axes, gains scaled by the inertia
        a_rot_obj = -(self.kd_rot * (rot.T @ omega)) - self.kp_rot * (rot.T @ e_r)
        i_w = rot @ (self.inertia[:, None] * rot.T)
        f = np.empty(6)
        f[:3] = self.mass * a_lin
        f[2] += self.mass * G
        f[3:] = rot @ (self.inertia * a_rot_obj) + np.cross(omega, i_w @ omega)
        return f, np.concatenate([e_p, e_r])

    def arm_terms(self, arm, q, dq):
        """Jacobian (6x7 world-aligned at the flange), grasp position, bias incl. the null-space term."""
        m, d = arm.model, arm.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        jac = pin.getFrameJacobian(m, d, arm.frame, pin.LOCAL_WORLD_ALIGNED)
        nle = pin.nonLinearEffects(m, d, q, dq)
        proj = self.eye7 - jac.T @ np.linalg.solve(jac @ jac.T, jac)
        idx = 0 if arm is self.scene.arms[0] else 1
        tau0 = -self.gains.null_kp * (q - self.q_posture[idx]) - self.gains.null_kd * dq
        return jac, d.oMf[arm.frame].translation + arm.base, nle + proj @ tau0

    def compute(self, t, qs, dqs, pos, rot, vel, omega, f_ext1):
        """One tick. qs, dqs: per arm (7,). pos, rot, vel, omega: rod COM state, world axes.

        f_ext1: the disturbance wrench the controller is told (or estimates) at
        arm-1's grasp point (6, world axes). Returns (torques (14,), allocation, error (6,)).
        """
        f_o, err = self.object_wrench(t, pos, rot, vel, omega)
        jacs, grasps, biases = [], [], []
        for arm, q, dq in zip(self.scene.arms, qs, dqs):
            j, p, b = self.arm_terms(arm, q, dq)
            jacs.append(j)
            grasps.append(p - pos)
            biases.append(b)
        dist = np.zeros((2, 6))
        dist[0] = f_ext1
        res = self.allocator.allocate(f_o, grasps, dist, jacs, biases, rot,
                                      alpha=self.alpha if self.method == "analytic" else None)
        return np.concatenate(res.torques), res, err

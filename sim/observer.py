"""Momentum observer for the external joint torque of one arm (paper eqs. 3-4).

Generalised momentum p = M(q) dq obeys  dp/dt = tau + tau_g + C^T(q, dq) dq - g(q) + tau_ext,
where tau is the motor torque, tau_g the joint torque of the grasp load (the
wrench the rod applies at the flange, J^T F_wrist) and tau_ext the collision.
The residual

    r(t) = K_I [ p(t) - p(0) - int_0^t (tau + tau_g + C^T dq - g + r) ds ]

follows dr/dt = K_I (tau_ext - r): a first-order filter of tau_ext with time
constant 1/K_I per joint. (The paper's eq. (4) writes the same filter with the
opposite sign convention for r.) Without tau_g the observer would report the
grasp load -- the rod's weight and the compensation wrench -- as a collision;
it is subtracted here as a wrist force/torque sensor measures it (in MuJoCo:
the weld constraint's joint force, ``qfrc_constraint`` on the arm's dofs; the
arms stay clear of their joint limits, so the welds are the only constraints --
tests/test_sim_observer.py checks the row count).

Dynamics are Pinocchio's (``M`` from CRBA, ``C`` from computeCoriolisMatrix,
``g`` from computeGeneralizedGravity). Units: N*m, rad, s.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class MomentumObserver:
    """Discrete momentum observer, one update per control tick of ``dt`` seconds."""

    def __init__(self, model: pin.Model, gain: float | np.ndarray = 50.0, dt: float = 0.001):
        self.model = model
        self.data = model.createData()
        self.gain = np.broadcast_to(np.asarray(gain, dtype=float), (model.nv,)).copy()
        self.dt = dt
        self.reset()

    def reset(self):
        self.r = np.zeros(self.model.nv)
        self.integral = np.zeros(self.model.nv)
        self.p0 = None
        self.beta = None  # C^T dq - g at the previous sample

    def update(self, q, dq, tau_prev=None, tau_grasp_prev=None) -> np.ndarray:
        """New sample (q, dq) and the torques that acted since the previous one.

        tau_prev: motor torque applied over the last step [N*m].
        tau_grasp_prev: grasp-load joint torque over the last step [N*m].
        Returns r, the estimate of tau_ext [N*m].
        """
        m, d = self.model, self.data
        mass = pin.crba(m, d, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        p = mass @ dq
        if self.p0 is None:
            self.p0 = p
        else:
            rhs = self.beta + self.r
            if tau_prev is not None:
                rhs = rhs + tau_prev
            if tau_grasp_prev is not None:
                rhs = rhs + tau_grasp_prev
            self.integral += self.dt * rhs
            self.r = self.gain * (p - self.p0 - self.integral)
        cor = pin.computeCoriolisMatrix(m, d, q, dq)
        grav = pin.computeGeneralizedGravity(m, d, q)
        self.beta = cor.T @ dq - grav
        return self.r

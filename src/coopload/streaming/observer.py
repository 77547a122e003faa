"""Momentum observer for the external joint torque of one arm (the paper's eqs. 3-4).

Dynamics convention: M(q) ddq + C(q, dq) dq + g(q) = tau + tau_ext, with tau the
measured (motor) joint torque and tau_ext every external joint torque. The
generalised momentum p = M(q) dq then obeys dp/dt = tau + C^T dq - g + tau_ext,
and the discrete residual, sample k at time t_k with dt_k = t_k - t_{k-1},

    r_k = K_I (p_k - p_0 - sum_{0 < j <= k} (tau_j + C(q_j, dq_j)^T dq_j - g(q_j) + r_{j-1}) dt_j)

follows dr/dt = K_I (tau_ext - r): a first-order filter of tau_ext with time
constant 1/K_I per joint (the paper's eq. 4 writes r with the opposite sign).
The first sample only sets p_0 (r_0 = 0). Stable for K_I dt < 2 (deadbeat at 1); a
sample more than 1/K_I after the previous one (a transport that dropped ticks) is
integrated in ceil(K_I dt) equal sub-steps with that sample held, so any gap is stable
(for K_I dt <= 1, the usual case, this is the formula itself).

``tau_known`` adds a known external torque to the integrand (the grasp load: J^T
of the wrench the object applies to the arm), so r then estimates tau_ext minus
it, the known part passing through the same filter.

Dynamics are Pinocchio's: p = M dq as rnea(q, 0, dq) - g(q), C by
computeCoriolisMatrix, g by computeGeneralizedGravity, on the model given (whose ``gravity`` sets the base's
tilt). Units: N*m, rad, rad/s, s.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from coopload.core.native import fastpath


class MomentumObserver:
    """Discrete momentum observer of one arm. Not thread-safe (it owns one pinocchio Data).

    model: the arm's Pinocchio model (n = model.nv joints).
    gain: K_I [1/s], a scalar or one per joint.
    dt: the default sample period [s] for ``update`` calls that give none.
    """

    def __init__(self, model: pin.Model, gain: float | np.ndarray = 50.0, dt: float | None = None):
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self._zero = np.zeros(self.n)
        self.gain = np.broadcast_to(np.asarray(gain, dtype=float), (self.n,)).copy()
        self._gain_max = float(self.gain.max())
        self.dt = dt
        self._compiled = getattr(fastpath(), "observer_step", None)
        self.reset()

    def reset(self) -> None:
        """Forget every sample: the next ``update`` sets p_0."""
        self.r = np.zeros(self.n)
        self.integral = np.zeros(self.n)
        self.p0 = None

    def update(self, q, dq, tau=None, tau_known=None, dt: float | None = None) -> np.ndarray:
        """One sample: q [rad], dq [rad/s], tau the measured joint torque [N*m] (None: zero),
        tau_known a known external torque to discount [N*m] (None: zero), dt [s] since the
        previous sample (default: the observer's ``dt``). Returns r (n,), the estimate of
        tau_ext - tau_known [N*m] (the next update makes a new array)."""
        m, d = self.model, self.data
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        grav = pin.computeGeneralizedGravity(m, d, q)  # the binding returns a fresh array
        p = pin.rnea(m, d, q, self._zero, dq)
        p -= grav  # M(q) dq, without forming M
        if self.p0 is None:
            self.p0 = p
            return self.r
        step = self.dt if dt is None else dt
        base = pin.computeCoriolisMatrix(m, d, q, dq).T.dot(dq)  # C^T dq (.dot: the same gemv as @, less overhead)
        base -= grav
        if tau is not None:
            base += tau
        if tau_known is not None:
            base += tau_known
        n_sub = math.ceil(step * self._gain_max - 1e-12)
        if n_sub <= 1:  # the formula above, one term per sample
            self.integral += step * (base + self.r)
            self.r = self.gain * (p - self.p0 - self.integral)
            return self.r
        # A gap longer than 1/K_I (ticks a transport dropped): n_sub equal sub-steps h = dt / n_sub,
        # the newest sample held, so K_I h <= 1 and the recursion stays stable for any gap. The
        # first sub-step takes the momentum change; the others follow r + base <- (1 - K_I h)(r + base),
        # summed in closed form; the integral is then the one that gives this r.
        h = step / n_sub
        r1 = self.gain * (p - self.p0 - self.integral - h * (base + self.r))
        self.r = -base + (1.0 - self.gain * h) ** (n_sub - 1) * (r1 + base)
        self.integral = p - self.p0 - self.r / self.gain
        return self.r

    def update_grasp(self, q, dq, tau, jac, wrist, dt: float | None = None) -> np.ndarray:
        """``update(q, dq, tau, -J^T wrist, dt)``: the known torque of a grasp load ``wrist`` (6,)
        [N, N*m] through the grasp's Jacobian ``jac`` (6 x n), as a session gives it. The
        arithmetic after the dynamics runs compiled (coopload/core/_fastpath.c observer_step) where
        the extension is built; ``update`` stays its numpy reference (the same numbers to rounding)."""
        if self.p0 is None or self._compiled is None or type(q) is not np.ndarray or type(dq) is not np.ndarray:
            return self.update(q, dq, tau, -(jac.T.dot(wrist)), dt=dt)
        m, d = self.model, self.data
        step = self.dt if dt is None else dt
        grav = pin.computeGeneralizedGravity(m, d, q)
        p = pin.rnea(m, d, q, self._zero, dq)
        r = self._compiled(self.integral, self.r, self.p0, self.gain, p, grav, pin.computeCoriolisMatrix(m, d, q, dq),
                           dq, tau, jac, wrist, float(step), self._gain_max)
        if r is None:  # arrays of another form: the reference takes them (integral and r untouched)
            return self.update(q, dq, tau, -(jac.T.dot(wrist)), dt=dt)
        self.r = r
        return r

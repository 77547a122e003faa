"""Joint torque limits: tau_i = J_i^T F_i + b_i, |tau_ij| <= bound_j [N*m]."""

from __future__ import annotations

import numpy as np

from coopload.core.limits.base import BoxLimit, LimitRows, Tick, _new_tuple


class TorqueLimit(BoxLimit):
    """|tau_ij| <= bound_j, tau_i = J_i^T F_i + b_i [N*m]; joints with an infinite bound are left out."""

    def __init__(self, arm: int, arm_name: str, bound):
        bound = np.asarray(bound, dtype=float).reshape(-1)
        self.joints = np.flatnonzero(np.isfinite(bound))
        self.n_joints = len(bound)
        self._all = len(self.joints) == self.n_joints
        super().__init__(arm, [f"{arm_name}.torque[{j}]" for j in self.joints], bound[self.joints])
        self.joint_rows = tuple(int(j) for j in self.joints)  # compute_rows' rows, for the compiled path

    def compute_rows(self, tick: Tick) -> LimitRows:
        jac, bias = tick.jacobians[self.arm], tick.biases[self.arm]
        if jac is None:
            raise ValueError(f"jacobians[{self.arm}]: this arm has a torque limit, so it needs its "
                             f"Jacobian (6 x {self.n_joints}) and bias")
        if self._all:  # tuple.__new__: a third cheaper than LimitRows(...) on the per-tick path
            return _new_tuple(LimitRows, (jac.T, None, bias))
        return _new_tuple(LimitRows, (jac.T[self.joints], None, bias[self.joints]))


__all__ = ["TorqueLimit"]

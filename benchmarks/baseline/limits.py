"""Limits that contribute inequality rows to the allocation QP (one class each).

Every limit is a vector quantity that is affine in the end-effector wrenches F
(6K, world axes), value = L F + c, and is bounded component-wise:
|value_k| <= bound_k. Given the affine parametrisation F = f0 + M x of the
decision variables, a limit returns (L M, L f0 + c); the problem builder turns
that into two scaled rows per component. Components with an infinite bound are
dropped when the limit is made, so the row count is fixed for a given structure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class TickData:
    """What limits need to know at one instant (all world axes unless said)."""

    jacobians: list  # per arm: (6 x n_i) at the grasp point, LOCAL_WORLD_ALIGNED, or None
    biases: list  # per arm: (n_i,) gravity + Coriolis torque [N*m], or None
    projector: np.ndarray  # I - G^W G (6K x 6K)
    r6: np.ndarray  # blockdiag(R, R), object orientation
    f_ext: np.ndarray  # disturbances F^ext stacked (6K,)


class TorqueLimit:
    """|tau_ij| <= bound_j with tau_i = J_i^T F_i + b_i [N*m]."""

    def __init__(self, arm: int, arm_name: str, bound: np.ndarray):
        bound = np.asarray(bound, dtype=float)
        self.arm = arm
        self.joints = np.flatnonzero(np.isfinite(bound))
        self.bound = bound[self.joints]
        self.names = [f"{arm_name}.torque[{j}]" for j in self.joints]

    def affine(self, tick: TickData, f0: np.ndarray, m: np.ndarray):
        jt = tick.jacobians[self.arm].T[self.joints]
        s = slice(6 * self.arm, 6 * self.arm + 6)
        return jt @ m[s], jt @ f0[s] + tick.biases[self.arm][self.joints]


class InternalLimit:
    """|internal wrench of arm i, object axes| <= bound (force N, torque N*m).

    internal = R6^T [(I - G^W G)(F + F^ext)]_i.
    """

    def __init__(self, arm: int, arm_name: str, force_bound, torque_bound):
        bound = np.concatenate([np.asarray(force_bound, float), np.asarray(torque_bound, float)])
        self.arm = arm
        self.components = np.flatnonzero(np.isfinite(bound))
        self.bound = bound[self.components]
        labels = [f"force[{k}]" for k in range(3)] + [f"torque[{k}]" for k in range(3)]
        self.names = [f"{arm_name}.internal.{labels[c]}" for c in self.components]

    def affine(self, tick: TickData, f0: np.ndarray, m: np.ndarray):
        s = slice(6 * self.arm, 6 * self.arm + 6)
        rows = (tick.r6.T @ tick.projector[s])[self.components]
        return rows @ m, rows @ (f0 + tick.f_ext)

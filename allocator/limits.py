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


class LimitRows:
    """Every limit's components stacked, in order, as one affine map of F.

    value = L F + c (one row per bounded component, ``bound`` > 0). The row
    layout (which arm, joints and components) is fixed at construction; a tick
    only writes the Jacobian blocks, the biases and, when internal limits
    exist, R6^T (I - G^W G) into preallocated arrays. The arrays are reused by
    the next ``build``.
    """

    def __init__(self, k: int, limits: list):
        self.k = k
        self.limits = list(limits)
        self.names = [n for lim in self.limits for n in lim.names]
        self.bound = np.concatenate([lim.bound for lim in self.limits]) if self.limits else np.zeros(0)
        self.n = len(self.bound)
        self.L = np.zeros((self.n, 6 * k))
        self.c = np.zeros(self.n)
        self._torque, self._internal, self._parts = [], [], []
        row = 0
        for lim in self.limits:
            rows = slice(row, row + len(lim.bound))
            if isinstance(lim, TorqueLimit):
                every = len(lim.joints) == int(lim.joints.max()) + 1 if len(lim.joints) else True
                sel = slice(0, len(lim.joints)) if every else lim.joints
                self._torque.append((lim.arm, rows, sel))
            else:
                sel = slice(None) if len(lim.components) == 6 else lim.components
                self._internal.append((lim.arm, rows, sel))
            self._parts.append((isinstance(lim, TorqueLimit), lim.arm, sel))
            row = rows.stop
        self._eye = np.eye(6 * k)
        int_rows = [np.arange(r.start, r.stop) for _, r, _ in self._internal]
        self._int_rows = np.concatenate(int_rows) if int_rows else None

    def values(self, torques: list, internal: np.ndarray) -> np.ndarray:
        """Every row's value from already computed torques (per arm) and
        internal wrenches (K x 6, object axes), in row order."""
        return np.concatenate([torques[arm][sel] if is_torque else internal[arm][sel]
                               for is_torque, arm, sel in self._parts])

    def build(self, jacobians, biases, g=None, g_w=None, r6=None, f_ext=None):
        """Fill and return (L, c) for this tick (g, g_w, r6, f_ext needed for internal limits)."""
        L, c = self.L, self.c
        for arm, rows, joints in self._torque:
            L[rows, 6 * arm : 6 * arm + 6] = jacobians[arm].T[joints]
            c[rows] = biases[arm][joints]
        if self._internal:
            # R6^T [(I - G^W G)]_i for every arm at once: (K, 6, 6K)
            rotated = np.matmul(r6.T, (self._eye - g_w @ g).reshape(self.k, 6, 6 * self.k))
            for arm, rows, comps in self._internal:
                L[rows] = rotated[arm][comps]
            c[self._int_rows] = L[self._int_rows] @ f_ext
        return L, c

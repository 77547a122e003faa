"""Wrench box: per-axis bounds on the wrench an arm applies, for force-limited arms.

Arm i's wrench F_i = (f, m) is the wrench its end effector applies to the object
at its grasp point, in world axes (the allocation's ``wrenches[i]``, the response's
``arms[i].wrench``). The box bounds each component:

    |f_x|, |f_y|, |f_z| <= force bound [N],    |m_x|, |m_y|, |m_z| <= torque bound [N*m]

one symmetric row per bounded axis, named ``<arm>.wrench_box.<axis>`` with axis
fx, fy, fz, mx, my, mz (an axis without a bound has no row). The rows read F_i
alone, so for an arm outside the compensating set they are a fixed check at the
nominal share, like a torque limit. Being world axes, the rows are the same at
every tick (constant_rows): the compiled path reads them once.
"""

from __future__ import annotations

import numpy as np

from coopload.core.limits.base import BoxLimit, LimitRows, Tick

#: the row labels, in row order (an axis without a bound is left out)
AXES: tuple[str, ...] = ("fx", "fy", "fz", "mx", "my", "mz")


def _three(value, where: str) -> np.ndarray:
    """One bound for the three axes or three of them (None / inf: no bound), as (3,) floats."""
    try:
        v = np.array([np.inf if x is None else x for x in np.atleast_1d(np.asarray(value, dtype=object))],
                     dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: one number or three (None for no bound) expected") from None
    if v.shape == (1,):
        v = np.repeat(v, 3)
    if v.shape != (3,) or np.any(np.isnan(v)) or np.any(v <= 0):
        raise ValueError(f"{where}: bounds must be > 0 (None or inf for none), one or three of them")
    return v


class WrenchBoxLimit(BoxLimit):
    """|F_i,k| <= bound_k per world axis on arm i's own wrench (force [N], torque [N*m]).

    force, torque: one bound for the three axes or three bounds; None or inf: no bound.
    At least one axis must be bounded.
    """

    constant_rows = True

    def __init__(self, arm: int, arm_name: str, force=None, torque=None):
        bound = np.concatenate([_three(force, "wrench_box.force"), _three(torque, "wrench_box.torque")])
        self.components = np.flatnonzero(np.isfinite(bound))
        if not len(self.components):
            raise ValueError("wrench_box: bound at least one axis (force or torque)")
        super().__init__(arm, [f"{arm_name}.wrench_box.{AXES[c]}" for c in self.components],
                         bound[self.components])
        wrench = np.eye(6)[self.components]
        wrench.flags.writeable = False
        self._rows = LimitRows(wrench, None, None)

    def compute_rows(self, tick: Tick) -> LimitRows:
        return self._rows


__all__ = ["WrenchBoxLimit", "AXES"]

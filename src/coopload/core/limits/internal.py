"""Internal-stress limits: arm i's internal wrench I_i (object axes), |I_i,k| <= bound_k."""

from __future__ import annotations

import numpy as np

from coopload.core.limits.base import BoxLimit, LimitRows, Tick


class InternalLimit(BoxLimit):
    """|I_i,k| <= bound_k on arm i's internal wrench, object axes (force N, torque N*m)."""

    reads_internal = True
    constant_rows = True

    def __init__(self, arm: int, arm_name: str, force_bound, torque_bound):
        bound = np.concatenate([np.broadcast_to(np.asarray(force_bound, float), (3,)),
                                np.broadcast_to(np.asarray(torque_bound, float), (3,))])
        self.components = np.flatnonzero(np.isfinite(bound))
        labels = [f"force[{k}]" for k in range(3)] + [f"torque[{k}]" for k in range(3)]
        super().__init__(arm, [f"{arm_name}.internal.{labels[c]}" for c in self.components],
                         bound[self.components])
        self._rows = LimitRows(None, np.eye(6)[self.components], None)

    def compute_rows(self, tick: Tick) -> LimitRows:
        return self._rows


__all__ = ["InternalLimit"]

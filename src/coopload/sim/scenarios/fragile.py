"""``fragile``: an internal-wrench limit on the rod, |f_z| <= 18 N and |m_y| <= 8 N*m per arm (object
axes); without compensation the push itself loads 11.8 N / 2.9 N*m, full compensation 25 N /
12.5 N*m. Runs analytic, qp."""

from __future__ import annotations

import numpy as np

from coopload.sim.scenario import Scenario, analytic_qp

FRAGILE_LIMIT = ((np.inf, np.inf, 18.0), (np.inf, 8.0, np.inf))  # [N], [N*m], object axes


def scenario() -> Scenario:
    return Scenario("fragile", "internal-wrench limit on the rod (object axes): |f_z| <= 18 N, "
                    "|m_y| <= 8 N m per arm; full compensation loads 25 N and 12.5 N m (arm-2).",
                    analytic_qp(), internal_limit=FRAGILE_LIMIT)

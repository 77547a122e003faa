"""``paper``: 25 N +z at arm-1's flange, t in [35, 90) s of 120 s; the controller is told F_1^ext
(the paper's Fig. 2-3 experiment). Runs none (alpha = 0), analytic (alpha = 1), qp."""

from __future__ import annotations

from coopload.sim.scenario import Scenario, none_analytic_qp


def scenario() -> Scenario:
    return Scenario("paper", "25 N +z at arm-1's end effector, t = 35-90 s; the controller is told "
                    "F_1^ext (the paper's Fig. 2-3 experiment).", none_analytic_qp())

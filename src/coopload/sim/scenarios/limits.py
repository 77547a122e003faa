"""``limits``: arm-2 joint 5 (0-based index 4) derated from 110 to 7 N*m, in the allocator and in
MuJoCo: holding the rod needs ~1 N*m there, the push without compensation ~3, full compensation
~11.4. Runs analytic (alpha = 1, the motor saturates), qp (alpha* each tick). On another team
``for_team`` derates that team's own most loaded joint (``derate``)."""

from __future__ import annotations

from coopload.sim.scenario import Scenario, analytic_qp
from coopload.sim.scene import RATINGS

LIMITS_JOINT = 4  # arm-2 joint 5 (0-based 4): the wrist joint the compensation loads most
LIMITS_VALUE = 7.0  # [N*m] derated from 110: the push alone needs ~3, full compensation ~11.4


def _derated(joint: int, value: float) -> tuple:
    arm2 = list(RATINGS)
    arm2[joint] = value
    return (RATINGS, tuple(arm2))


def scenario() -> Scenario:
    return Scenario("limits", f"arm-2 joint {LIMITS_JOINT + 1} derated to {LIMITS_VALUE} N m in the "
                    "allocator and in MuJoCo, below what full compensation needs.", analytic_qp(),
                    torque_limits=_derated(LIMITS_JOINT, LIMITS_VALUE), derate=True)

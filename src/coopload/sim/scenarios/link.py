"""``link``: ``paper``'s push at a point on arm-1's link 4 (the elbow); the controller is not told:
the product's streaming ``Session`` (coopload/sim/observed.py) observes tau_ext (momentum
observer, the weld's force as the wrist F/T reading), detects and isolates the hit,
F_1^ext = (J_1^T)^+ tau_coll, and allocates. Runs none, analytic, qp."""

from __future__ import annotations

from dataclasses import dataclass

from coopload.sim.observed import SessionSimulation
from coopload.sim.scenario import RunSpec, Scenario, none_analytic_qp


@dataclass
class ObservedScenario(Scenario):
    """A scenario pushed where the controller is not told: its runs allocate through a Session."""

    push_at: str = "link4"

    def simulation(self, run: RunSpec, solver: str = "daqp", **kw) -> SessionSimulation:
        return SessionSimulation(self, run, solver=solver, **kw)


def scenario() -> ObservedScenario:
    return ObservedScenario("link", "25 N +z on arm-1's link 4 (elbow); not told: the streaming Session's "
                            "momentum observer detects it, F_1^ext = (J_1^T)^+ tau_coll.", none_analytic_qp())

"""The validation scenarios, one per file, and their registry (``REGISTRY``: name -> factory).

* ``paper`` (paper.py): 25 N +z at arm-1's flange, told to the controller;
* ``link`` (link.py): the same push on arm-1's elbow, observed through a streaming Session;
* ``limits`` (limits.py): arm-2's wrist joint derated below what full compensation needs;
* ``fragile`` (fragile.py): an internal-wrench limit on the rod;
* ``plate`` (plate.py): three arms hold a plate;
* ``squeeze`` (squeeze.py): two pads hold a box by friction alone;
* ``carry`` (carry.py): the rod carried 0.5 m on a min-jerk path, arm-1 pushed mid-path;
* ``regrasp`` (regrasp.py): K = 3, arm-3's share ramped to zero, it lets go and grasps again.

A new scenario is one file here with a ``scenario()`` factory, and one line in ``REGISTRY``
(or ``register`` from outside the package).
"""

from __future__ import annotations

from collections.abc import Callable

from coopload.sim.scenario import Scenario, for_team, shortened
from coopload.sim.scenarios import carry, fragile, limits, link, paper, plate, regrasp, squeeze

#: name -> factory() of the Scenario, in the order ``coopload simulate`` lists them
REGISTRY: dict[str, Callable[[], Scenario]] = {
    "paper": paper.scenario,
    "link": link.scenario,
    "limits": limits.scenario,
    "fragile": fragile.scenario,
    "plate": plate.scenario,
    "squeeze": squeeze.scenario,
    "carry": carry.scenario,
    "regrasp": regrasp.scenario,
}
SCENARIOS = tuple(REGISTRY)


def register(name: str, factory: Callable[[], Scenario]) -> None:
    """Add a scenario made by ``factory()`` from outside this package (e.g. a lab's own scene)."""
    global SCENARIOS
    REGISTRY[name] = factory
    SCENARIOS = tuple(REGISTRY)


def scenarios() -> dict[str, Scenario]:
    """Every registered scenario, freshly made (a Scenario is mutable: callers may ``replace`` it)."""
    return {name: f() for name, f in REGISTRY.items()}


def get(name: str, robots=None) -> Scenario:
    """Scenario ``name``, for ``robots`` (a team, one library robot per arm; default: its own), see
    ``for_team``. Raises KeyError for an unknown name, SceneError for a team it cannot take."""
    if name not in REGISTRY:
        raise KeyError(name)
    return for_team(REGISTRY[name](), robots)


__all__ = ["REGISTRY", "SCENARIOS", "Scenario", "get", "register", "scenarios", "shortened"]

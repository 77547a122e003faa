"""``plate``: K = 3, three iiwa14 hold a 0.4 x 0.4 x 0.01 m aluminium plate (4.32 kg, placed by
coopload/sim/scene.py's rule), grasped near three edge midpoints; ``paper``'s push on arm-1,
arm-2 and arm-3 share the compensation. Runs none, analytic, qp."""

from __future__ import annotations

from coopload.sim.scenario import Scenario, none_analytic_qp

PLATE_TEAM = ("iiwa14", "iiwa14", "iiwa14")
PLATE = {"rod_size": (0.4, 0.4, 0.01), "rod_density": 2700.0,
         "grasps": ((-0.18, 0.0, 0.0), (0.18, -0.1, 0.0), (0.18, 0.1, 0.0))}


def scenario() -> Scenario:
    return Scenario("plate", "three arms hold an aluminium plate; 25 N +z at arm-1's end effector, "
                    "t = 35-90 s, told to the controller; arm-2 and arm-3 share the compensation.",
                    none_analytic_qp(), torque_limits=None, robots=PLATE_TEAM, scene_kw=dict(PLATE))

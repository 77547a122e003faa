"""The momentum observer of the simulation: ``coopload.streaming.observer.MomentumObserver``, the one
implementation in the product (also behind ``coopload.streaming.session.Session``).

In the ``link`` scenario the observer runs inside the streaming ``Session``
(coopload/sim/observed.py) and the grasp load is discounted as a wrist force/torque sensor
measures it: the tick's ``wrist_wrench`` is -(J^T)^+ of MuJoCo's weld joint force,
``qfrc_constraint`` on the arm's dofs (the arms stay clear of their joint limits, so
the welds are the only constraints; tests/test_sim_observer.py checks the row count).
Without it the observer would report the grasp load -- the rod's weight and the
compensation wrench -- as a collision.
"""

from coopload.streaming.observer import MomentumObserver

__all__ = ["MomentumObserver"]

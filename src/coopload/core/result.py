"""The result of one allocation (``Allocator.allocate``), apart from the allocator so that the
compiled kernel's wrapper (kernel.py) can build one without importing the allocator."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coopload.core.contact import ContactState, contact_state


@dataclass
class Allocation:
    """Result of one allocation. Wrenches are (force, torque) rows, world axes,
    at each grasp point; ``internal`` is in object axes.

    status: optimal | limit_violated (analytic, a limit broken: see violations) | infeasible |
      solver_failed | timeout.
    alpha: the compensation factor of the returned wrenches (a float, or (6,) per
      axis); None when infeasible (the wrenches are then the least-violation ones).
    wrenches: (K, 6) [N, N*m]. torques: per arm (n_i,) [N*m] or None.
    internal: (K, 6) object axes. object_wrench, residual: (6,) at the COM.
    analytic_wrenches: (K, 6) F_a(alpha) (F_a(0) when alpha is None).
    grip: (K, 6) the rest grip F_grip inside F_a [N, N*m]; None when no limit holds
      at rest (no contact arm: F_grip = 0).
    contacts: per arm a ContactState (contact wrench in contact axes, its margin to
      the cone) for contact arms, None for rigid ones; [] when no arm has a contact.
    accuracy: "exact" (every stage KKT-certified: alpha and the wrenches are the optimum
      of the problem as posed, to the certificate's tolerances) or "approximate" (some
      stage's answer could not be certified nor solved exactly: the backend's own
      tolerance); None unless status is optimal.
    """

    status: str
    method: str
    solver: str | None
    alpha: float | np.ndarray | None
    wrenches: np.ndarray
    torques: list
    internal: np.ndarray
    object_wrench: np.ndarray
    residual: np.ndarray
    active_limits: list[str] = field(default_factory=list)
    violations: list[dict] = field(default_factory=list)  # limits exceeded: name, value, limit, excess
    conflicts: list[dict] = field(default_factory=list)  # infeasible: limits that must give way
    analytic_wrenches: np.ndarray | None = None
    solve_time_us: float = 0.0
    iterations: int = 0
    max_limit_ratio: float = 0.0  # max over the rows of (value / limit), 1 at the bound
    warnings: list[str] = field(default_factory=list)
    grip: np.ndarray | None = None
    #: (specs, rotation, disturbances) for ``contacts``, which is computed when read
    contact_data: tuple | None = field(default=None, repr=False, compare=False)
    accuracy: str | None = None

    @property
    def contacts(self) -> list[ContactState | None]:
        if self.contact_data is None:
            return []
        specs, rotation, disturbances = self.contact_data
        return [None if spec is None else contact_state(spec, rotation, self.wrenches[i], disturbances[i])
                for i, spec in enumerate(specs)]

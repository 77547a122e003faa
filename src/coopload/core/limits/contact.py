"""Contact limits: a pad's contact wrench stays in its contact wrench cone (17 rows).

The spec and the cone's geometry (rows, labels, scale) are in coopload/core/contact.py.
"""

from __future__ import annotations

import math

import numpy as np

from coopload.core.contact import ROW_LABELS, ContactSpec, _number, cone_matrix
from coopload.core.limits.base import Limit, LimitRows, Tick, _new_tuple


class ContactWrenchCone(Limit):
    """Arm i's contact wrench w_c stays in its pad's contact wrench cone (17 rows).

    The rows read F_i only (world axes): wrench = A blockdiag(Rc^T, Rc^T) and
    offset = wrench @ F_i^ext, with Rc from the tick's object rotation. For an arm
    outside C they are a fixed check at the nominal share (the Limit protocol).
    ``force_scale`` [N] > 0 sets the rows' scale (module docstring). With
    ``rest_grip`` (the default, and what ArmConfig.contact makes) the rest grip must
    meet the rows (holds_at_rest) and an arm outside C may press harder along its
    normal (press = (normal, 0) times lambda's unit, object axes); without it they are
    plain limit rows. The rows are fixed to the object (``object_rows``, (17, 6)), so
    the compiled path rotates them itself.
    """

    def __init__(self, arm: int, arm_name: str, spec: ContactSpec, force_scale: float = 1.0,
                 rest_grip: bool = True):
        if not isinstance(spec, ContactSpec):
            raise ValueError(f"contact: a ContactSpec expected, not {type(spec).__name__}")
        fs = _number(force_scale, "force_scale")
        if fs <= 0:
            raise ValueError(f"force_scale: {fs!r}; must be > 0 [N]")
        self.spec = spec
        self.force_scale = fs
        a, lower, upper = cone_matrix(spec)
        super().__init__(arm, [f"{arm_name}.contact.{label}" for label in ROW_LABELS], lower, upper,
                         fs * np.linalg.norm(a, axis=1))
        # the cone on object axes: A blockdiag(B^T, B^T), B the contact frame; R^T is applied per tick
        b = spec.frame
        n = len(ROW_LABELS)
        # (2n, 3): row 2r is row r's force part, 2r + 1 its torque part, so that one matmul
        # with R^T into a (2n, 3) buffer is the (n, 6) rows (a view of it)
        self._parts = np.ascontiguousarray(np.stack([a[:, :3] @ b.T, a[:, 3:] @ b.T], axis=1).reshape(2 * n, 3))
        self._buffer = np.zeros((2 * n, 3))
        self._wrench = self._buffer.reshape(n, 6)
        self._offset = np.zeros(n)
        object_rows = np.hstack([a[:, :3] @ b.T, a[:, 3:] @ b.T])  # the same rows, (n, 6)
        object_rows.flags.writeable = False
        self.object_rows = object_rows
        self.holds_at_rest = bool(rest_grip)
        if rest_grip:
            # lambda's unit: between 1 (its column then reads like alpha's) and the squeeze a
            # unit wrench needs through friction (1/mu) or the centre of pressure (1/X [1/m]),
            # where lambda* is of order 1; the geometric mean conditions the LP best (ProxQP)
            unit = math.sqrt(max(1.0 / spec.mu, 1.0 / min(spec.half_size)))
            press = np.concatenate([unit * spec.normal, np.zeros(3)])
            press.flags.writeable = False
            self.press = press

    def compute_rows(self, tick: Tick) -> LimitRows:
        """The rows at this tick; the arrays are reused by the next call (the engine copies them)."""
        w = self._wrench
        np.matmul(self._parts, tick.rotation.T, out=self._buffer)
        np.matmul(w, tick.disturbances[self.arm], out=self._offset)
        return _new_tuple(LimitRows, (w, None, self._offset))  # as TorqueLimit: cheaper than LimitRows(...)


__all__ = ["ContactWrenchCone"]

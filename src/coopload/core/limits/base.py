"""The base of every limit kind: each contributes its rows to the allocation problem through one method.

A limit belongs to one arm i and bounds a vector quantity that is affine in
that arm's wrench F_i (world axes, at its grasp point) and in its internal
wrench I_i (object axes, the arm's block of R6^T (I - G^W G)(F + F^ext)):

    value = W F_i + V I_i + c,        lower <= value <= upper   (component-wise)

``compute_rows(tick)`` returns (W, V, c) for one control tick as ``LimitRows``
(None for a term that is absent). Which rows exist, their names, bounds and
scales belong to the limit and stay fixed for an ``Allocator``; only W, V and c
may change from tick to tick. The allocator substitutes its parametrisation of
F, scales every row by ``scale`` (so a row reads "fraction of the limit"),
and never needs to know which kind a row came from; the compiled path reads
the same rows. A new kind is a subclass that sets the structure in
``__init__`` and implements ``compute_rows``: one file in this package
(torque.py, internal.py, contact.py, wrench_box.py), re-exported by ``__init__``,
and one schema variant in coopload/service/schemas/limits.py for the service.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Tick(NamedTuple):
    """What a limit may read at one control tick (world axes unless said).

    The arrays are valid during the call only: the allocator reuses them.
    """

    desired_wrench: np.ndarray  #: (6,) F_o^d at the COM [N, N*m]
    grasps: np.ndarray  #: (K, 3) COM to grasp point r_i [m]
    disturbances: np.ndarray  #: (K, 6) F_i^ext at each grasp point [N, N*m]
    rotation: np.ndarray  #: (3, 3) object to world
    jacobians: list  #: per arm (6, n_i) at the grasp point, LOCAL_WORLD_ALIGNED [m/rad], or None
    biases: list  #: per arm (n_i,) gravity + Coriolis torque [N*m], or None


class LimitRows(NamedTuple):
    """One limit's rows at one tick: value = wrench @ F_i + internal @ I_i + offset.

    wrench: (n, 6) coefficients on the arm's wrench F_i (world axes), or None.
    internal: (n, 6) coefficients on the arm's internal wrench I_i (object axes), or None.
    offset: (n,) constant part, in the row's unit, or None for zero.
    """

    wrench: np.ndarray | None
    internal: np.ndarray | None
    offset: np.ndarray | None


_new_tuple = tuple.__new__


class Limit:
    """Base class of every limit kind (see the module docstring).

    Attributes set by ``__init__`` (the structure):
      arm: index of the arm whose F_i and I_i the rows read.
      names: one name per row, e.g. 'arm2.torque[3]'.
      lower, upper: (n,) bounds in the row's unit; -inf / +inf for an open side.
      scale: (n,) > 0, the row's unit per "fraction of the limit" (the bound itself
        for a symmetric |value| <= bound).
      reads_internal: whether ``compute_rows`` gives internal coefficients. A limit
        that reads only F_i of an arm that does not compensate is a fixed check
        (F_i is fixed at the nominal share), not a QP row.
      constant_rows: whether ``compute_rows`` gives the same rows at every tick (the
        compiled path then reads them once).
      holds_at_rest: the rest grip (coopload.core.allocator) must meet these rows with no
        disturbance. Such a limit's rows read the arm's total wrench only:
        value = wrench (F_i + F_i^ext), i.e. internal None and offset = wrench F_i^ext,
        so that at rest they are value = wrench F_i.
      press: None, or (6,) a wrench direction in object axes along which arm i, when
        outside C, may add lambda >= 0 (F_i = F_a(0)_i + lambda R6 press), balanced by
        the compensating arms (a pad pressing harder along its normal); its length is
        lambda's unit (pick it so that lambda* is of order 1: it conditions the LP).
      object_rows: None, or (n, 6) coefficients in object axes on the arm's total wrench,
        for a limit whose ``compute_rows`` gives exactly wrench = object_rows
        blockdiag(R^T, R^T), internal None, offset = wrench F_i^ext (rows fixed to the
        object): the compiled path then forms them itself instead of calling it.
      joint_rows: None, or one joint index of the arm per row, for a limit whose ``compute_rows``
        gives exactly wrench = J_i^T[j], internal None, offset = b_i[j] (joint torques): the
        compiled path then reads them from the tick's Jacobian and bias instead of calling it.
    """

    arm: int
    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    scale: np.ndarray
    reads_internal: bool = False
    constant_rows: bool = False
    holds_at_rest: bool = False
    press: np.ndarray | None = None
    object_rows: np.ndarray | None = None
    joint_rows: tuple[int, ...] | None = None

    def __init__(self, arm: int, names, lower, upper, scale=None):
        self.arm = int(arm)
        self.names = tuple(names)
        self.lower = np.array(lower, dtype=float).reshape(-1)
        self.upper = np.array(upper, dtype=float).reshape(-1)
        n = len(self.names)
        if self.lower.shape != (n,) or self.upper.shape != (n,):
            raise ValueError(f"{type(self).__name__}: lower and upper need {n} entries, one per name")
        if np.any(np.isnan(self.lower)) or np.any(np.isnan(self.upper)) or np.any(self.lower > self.upper):
            raise ValueError(f"{type(self).__name__}: need lower <= upper for every row")
        if scale is None:
            scale = np.maximum(np.abs(np.where(np.isfinite(self.upper), self.upper, 0.0)),
                               np.abs(np.where(np.isfinite(self.lower), self.lower, 0.0)))
        self.scale = np.array(scale, dtype=float).reshape(-1)
        if self.scale.shape != (n,) or not np.all(np.isfinite(self.scale)) or np.any(self.scale <= 0):
            raise ValueError(f"{type(self).__name__}: scale needs {n} finite entries > 0")

    @property
    def n_rows(self) -> int:
        return len(self.names)

    def compute_rows(self, tick: Tick) -> LimitRows:  # pragma: no cover - interface
        raise NotImplementedError


class BoxLimit(Limit):
    """|value_k| <= bound_k: a symmetric limit, scaled by its bound."""

    def __init__(self, arm: int, names, bound):
        bound = np.asarray(bound, dtype=float).reshape(-1)
        if not np.all(np.isfinite(bound)) or np.any(bound <= 0):
            raise ValueError(f"{type(self).__name__}: bounds must be finite and > 0")
        super().__init__(arm, names, -bound, bound, bound)


__all__ = ["Tick", "LimitRows", "Limit", "BoxLimit"]

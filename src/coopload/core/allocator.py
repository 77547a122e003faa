"""The allocation engine: a fixed structure, a built problem per tick, and its solve.

Decision variables. Every feasible F can be written

    F = G^W F_o^d + B alpha + Z y

where B alpha = N(alpha) is the analytic compensation (allocator.compensation)
and Z spans the internal-wrench directions of the compensating arms C with the
other arms held at their nominal share: G Z = 0 and (Z y)_i = 0 for i not in C.
So G F + alpha w_comp = F_o^d and F_i = (G^W F_o^d)_i (i not in C) hold exactly
by construction, and the QP runs over x = (y, alpha) with inequality rows only.
Z is explicit: y_j is arm j's extra wrench (j in C after the first, c0), and
arm c0 takes -G_c0^-1 G_j y_j = -[[I, 0], [S(r_j - r_c0), I]] y_j.

Every limit contributes rows value = L F + c, lower <= value <= upper
(coopload/core/limits/); with F = offset + M x they become A x <= h, each row
divided by its scale so that it reads "fraction of the limit".

Lexicographic objective, in two stages (each an exact solve):

1. an LP, max sum(alpha) over the rows (skipped when alpha is given);
2. a QP over y with alpha held at alpha*: min 1/2 (Zy)^T W^-1 (Zy), i.e.
   the F closest to F_a(alpha*) in the W^-1 metric, since F - F_a(alpha) = Z y.
   Skipped when y is empty (K = 2 with one compensator: F = F_a(alpha*)).

Every stage's answer goes through the exact finish (coopload.core.solvers.crossover):
moved onto its active set and KKT-certified, else solved by an exact method;
``Allocation.accuracy`` says whether every stage was certified. For scalar alpha,
stage 1's alpha is first polished by a ratio test along alpha. Stage 2 is
answered by stage 1's y without a solve when that certifies; a backend's refusal
at alpha* goes to the exact method, and only when that fails too is alpha backed
off by 1e-7 (accuracy "approximate").

When no alpha >= 0 meets the limits, the answer is the least-violation point:
the smallest total violation (sum of row excesses, in fractions of the
limits), and among those the F closest to the nominal share F_a(0) in the
W^-1 metric.

Contact grasps (issue 12, coopload/core/contact.py). Limits with ``holds_at_rest``
(a pad's cone) first fix the rest grip F_grip, the least internal wrench in the
W^-1 metric that holds the object inside them with no disturbance (a QP over
the null space of G, every arm; ``grip_problem``), and F_a(alpha) = G^W F_o^d +
F_grip + B alpha. A limit with ``press`` on an arm outside C adds a column to Z:
that arm may push harder along it (lambda >= 0, y's last entries), balanced by
arm c0; its rows are then variable rows, not fixed checks.

``Allocator.build`` makes an ``AllocationProblem`` (a value: its matrices and
row names), ``Allocator.solve`` solves it; ``Allocator.allocate`` does both,
through the compiled kernel (coopload/core/_fastpath.c) when it is built.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from coopload.core.compensation import CompensationPlan, compensator_sets
from coopload.core.contact import ContactSpec, ContactState, contact_state
from coopload.core.diagnose import FEASIBILITY_TOL, Diagnosis, DiagnosisTimeout
from coopload.core.grasp import GraspMatrixBuilder, share_weights, weighted_inverse, wrench_rotation
from coopload.core.kernel import make_kernel
from coopload.core.limits import ContactWrenchCone, InternalLimit, Limit, LimitRows, Tick, TorqueLimit
from coopload.core.result import Allocation
from coopload.core.solvers import DEFAULT_SOLVER, RawResult, make_backend
from coopload.core.solvers.crossover import PRIMAL_TOL, finish, vertex_answer

METHODS = ("qp", "analytic")
ALPHA_MODES = ("scalar", "per_axis")
STATUSES = ("optimal", "limit_violated", "infeasible", "solver_failed", "timeout")
#: An analytic answer (method 'analytic') that breaks a limit: its ``violations`` name each one.
LIMIT_VIOLATED = "limit_violated"
#: Allocation.accuracy: "exact" when every stage's answer passed its KKT certificate
#: (coopload.core.solvers.crossover), "approximate" when one did not (the backend's tolerance)
ACCURACIES = ("exact", "approximate")
ALPHA_BAND = 1e-7  # stage 2 may give back at most this much alpha
ACTIVE_TOL = 1e-6  # a row within this fraction of its limit is "active"
#: stage 2's rows at alpha* get this much room (fraction of the limit): alpha* comes from an exact
#: ratio test, so a refusal at rounding level (a row 1e-16 past) is spurious
STAGE2_ROOM = 1e-12
RESIDUAL_TOL = 1e-6  # a solution must meet every limit to this fraction

Vector3 = tuple[float, float, float]


@dataclass(frozen=True)
class ArmConfig:
    """Structure of one arm (what stays fixed across control ticks).

    n_joints: joints n of the arm's model, when it has one (then every tick's
      Jacobian must be 6 x n); None: taken from torque_limit, or any n.
    torque_limit: |tau_j| bound per joint [N*m]; inf for no limit.
    mass_share, inertia_share: load-share weights m_i, j_i (> 0).
    internal_limit: ((fx, fy, fz), (tx, ty, tz)) bound on this arm's internal
      wrench, object axes [N, N*m], inf for none; None: the Allocator's default.
    contact: a pad (coopload.core.contact.ContactSpec, object axes) whose contact wrench
      must stay in its friction / centre-of-pressure cone; None: a rigid grasp.
    """

    name: str
    compensates: bool
    n_joints: int | None = None
    torque_limit: tuple[float, ...] | None = None
    mass_share: float = 1.0
    inertia_share: float = 1.0
    internal_limit: tuple[Vector3, Vector3] | None = None
    contact: ContactSpec | None = None


@dataclass
class AllocationProblem:
    """One tick's allocation problem, built (``Allocator.build``); world axes.

    Limit rows (all of them, the variable ones first): value = L F + c, with
    lower <= value <= upper and scale the row's unit per fraction of its limit.
    Decision variables x = (y, alpha) (alpha absent when fixed): F = offset + M x;
    y = (internal wrenches of C, then lambda >= 0 per pressing arm, Allocator.press).
    Stage 1 (an LP): minimise q1 . x subject to A x <= h and lb <= x <= ub; A has
    one row per finite side of each variable row (``a_row_source`` gives that row).
    Stage 2 (a QP over y, alpha held): minimise 1/2 y^T H2 y under the same rows.

    Shapes: L (n_rows, 6K), c (n_rows,), offset (6K,), M (6K, nx), A (m, nx),
    h (m,), f0 = F_a(0) = G^W F_o^d + grip and B (6K, p) with F_a(alpha) = f0 + B alpha,
    Z (6K, ny) (y is scaled by y_scale: F = ... + Z y_scale y).
    """

    tick: Tick
    row_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    scale: np.ndarray
    L: np.ndarray
    c: np.ndarray
    n_var: int
    offset: np.ndarray
    M: np.ndarray
    A: np.ndarray
    h: np.ndarray
    a_row_source: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    q1: np.ndarray
    H2: np.ndarray
    f0: np.ndarray
    B: np.ndarray
    Z: np.ndarray
    y_scale: float
    grasp_matrix: np.ndarray
    weighted_inverse: np.ndarray
    rotation6: np.ndarray
    alpha_fixed: np.ndarray | None
    fixed_excess: list[dict]
    warnings: list[str]
    t0: float
    deadline: float | None
    grip: np.ndarray | None = None  #: (6K,) F_grip, or None without rest-grip rows
    #: rows no grip can meet; "timeout" / "solver_failed": the grip could not be decided
    grip_conflicts: list[dict] | str = field(default_factory=list)
    grip_exact: bool = True  #: the rest grip passed its KKT certificate (or none was needed)

    @property
    def variables(self) -> int:
        return self.A.shape[1]


def _ratio_test(A: np.ndarray, h: np.ndarray, x: np.ndarray) -> float:
    """Exact largest scalar alpha (last variable) <= 1 with y = x[:-1] held (< 0: none >= 0).

    Polishes the LP's alpha to machine precision whatever the backend's
    tolerance; with K = 2 and one compensator (no y) it is the exact alpha*.
    """
    a = A[:, -1]
    slack = h - A[:, :-1] @ x[:-1] if len(x) > 1 else h
    up = a > 1e-12
    ratios = (slack[up] / a[up]).tolist()  # a handful of rows: Python's min is cheaper
    return min(1.0, min(ratios)) if ratios else 1.0  # < 0: no alpha >= 0 meets the rows with this y


def _analytic_status(out: "Allocation") -> "Allocation":
    """An analytic answer past a limit is not 'optimal': 'limit_violated' (QP statuses stay)."""
    if out.violations and out.method == "analytic" and out.status == "optimal":
        out.status = LIMIT_VIOLATED
    return out


def _readonly(v: np.ndarray) -> np.ndarray:
    v.flags.writeable = False
    return v


def _finite_array(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` with finite entries, or ValueError naming it."""
    if isinstance(value, np.ndarray) and value.dtype == np.float64:
        a = value
    else:
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: not an array of numbers") from None
    if a.shape != shape:
        if len(shape) == 1 and a.ndim <= 1 and a.size == shape[0]:
            a = a.reshape(shape)
        else:
            raise ValueError(f"{name}: shape {a.shape}; expected {shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or infinity")
    return a


#: object_rotation must be orthonormal to this (max |R R^T - I|) with det +1 (_fastpath.c: the same)
ROTATION_TOL = 1e-6


def _rotation(value) -> np.ndarray:
    """``value`` as a (3, 3) rotation matrix (object to world), or ValueError saying what it is."""
    r = _finite_array(value, "object_rotation", (3, 3))
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = r.tolist()  # 9 floats: builtins beat ufuncs
    off = max(abs(a0 * a0 + a1 * a1 + a2 * a2 - 1.0), abs(b0 * b0 + b1 * b1 + b2 * b2 - 1.0),
              abs(c0 * c0 + c1 * c1 + c2 * c2 - 1.0), abs(a0 * b0 + a1 * b1 + a2 * b2),
              abs(a0 * c0 + a1 * c1 + a2 * c2), abs(b0 * c0 + b1 * c1 + b2 * c2))
    if off > ROTATION_TOL:
        raise ValueError(f"object_rotation: not a rotation matrix: R R^T differs from I by {off:.3g} (at most "
                         f"{ROTATION_TOL:g}); give an orthonormal R (e.g. from a unit quaternion)")
    det = a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)
    if not det > 0:
        raise ValueError(f"object_rotation: determinant {det:.6g}: a reflection, not a rotation (det +1)")
    return r


class Allocator:
    """A fixed problem structure with warm solvers: call ``allocate`` each tick.

    arms: the arms' structure (ArmConfig each). method: 'qp' (largest alpha within
    the limits) or 'analytic' (the paper's F_a(alpha), limits only reported).
    alpha_mode: 'scalar' or 'per_axis' (alpha per object axis). internal_limit:
    default ((fx, fy, fz), (tx, ty, tz)) bound on every arm's internal wrench,
    object axes [N, N*m]. fixed_alpha: the QP takes alpha from each call.
    time_limit_s: bound on each allocation [s], diagnosis included. limits: extra
    Limit objects (coopload.core.limits: e.g. ContactWrenchCone, WrenchBoxLimit),
    after the built-in torque, internal and ArmConfig.contact ones. contact_force_scale: the cone rows' unit [N] (ContactWrenchCone's
    force_scale): the order of the forces the pads carry keeps the rows well scaled.

    Rest grip: when some limit has holds_at_rest (a contact arm), F_grip is the
    least-norm internal wrench (W^-1 metric, G F_grip = 0, every arm) that puts
    G^W F_o^d + F_grip inside those rows with no disturbance; F_a(alpha) =
    G^W F_o^d + F_grip + N(alpha) for both methods. A QP arm outside C whose limit
    has ``press`` gets lambda >= 0 (F_i = F_a(0)_i + lambda R6 press, balanced by C).

    The per-tick numbers go to ``allocate`` (or ``build``). An Allocator reuses
    work arrays and solver objects between ticks: use one per thread.
    """

    def __init__(
        self,
        arms: Sequence[ArmConfig],
        *,
        method: str = "qp",
        solver: str = DEFAULT_SOLVER,
        alpha_mode: str = "scalar",
        internal_limit: tuple[Vector3, Vector3] | None = None,
        fixed_alpha: bool = False,
        warm_start: bool = True,
        time_limit_s: float | None = None,
        limits: Sequence[Limit] = (),
        contact_force_scale: float = 1.0,
    ):
        if method not in METHODS:
            raise ValueError(f"method: unknown {method!r}; available: {', '.join(METHODS)}")
        if alpha_mode not in ALPHA_MODES:
            raise ValueError(f"alpha_mode: unknown {alpha_mode!r}; available: {', '.join(ALPHA_MODES)}")
        if time_limit_s is not None and not (time_limit_s > 0 and math.isfinite(time_limit_s)):
            raise ValueError(f"time_limit_s: {time_limit_s!r}; a finite number > 0 expected")
        self.arms = list(arms)
        if not self.arms:
            raise ValueError("arms: at least one arm is needed")
        self.k = len(self.arms)
        self.method = method
        self.solver_name = solver
        self.per_axis = alpha_mode == "per_axis"
        self.p = 6 if self.per_axis else 1
        self.compensating = np.array([a.compensates for a in self.arms], dtype=bool)
        self.comp_arms = [int(i) for i in np.flatnonzero(self.compensating)]
        self.sets = compensator_sets(self.compensating)
        self.w_diag = share_weights([a.mass_share for a in self.arms], [a.inertia_share for a in self.arms])
        if not np.all(np.isfinite(self.w_diag)) or np.any(self.w_diag <= 0):
            raise ValueError("arms: mass_share and inertia_share must be finite and > 0")
        self.ny_internal = 6 * max(len(self.comp_arms) - 1, 0)
        # without a compensating arm alpha has no effect: it is fixed at 0 (and said so)
        self.fixed_alpha = fixed_alpha or not self.comp_arms
        self.n_alpha = 0 if self.fixed_alpha else self.p
        self.n_joints = [self._joint_count(i, a) for i, a in enumerate(self.arms)]
        if not (isinstance(contact_force_scale, (int, float)) and math.isfinite(contact_force_scale)
                and contact_force_scale > 0):
            raise ValueError(f"contact_force_scale: {contact_force_scale!r}; a finite number > 0 [N] expected")
        self.contact_force_scale = float(contact_force_scale)
        self.press: list[tuple[int, np.ndarray]] = []  # (arm, direction in object axes) per lambda
        self.limits, self.n_var_limits = self._make_limits(internal_limit, limits)
        self.ny = self.ny_internal + len(self.press)
        self.nx = self.ny + self.n_alpha
        self.grip_limits = [j for j, lim in enumerate(self.limits) if lim.holds_at_rest]
        self._index_rows()
        self.warm_start = warm_start
        self.time_limit_s = time_limit_s
        self._backends: dict[int, object] = {}
        # the least-violation diagnoses (infeasible tick, rest grip), warm between ticks
        self._diagnose, self._diagnose_grip = Diagnosis(), Diagnosis()
        self._exact_only = False  # set while _exact_retry runs
        if method == "qp":
            make_backend(solver, 1, 1)  # fail early on an unknown or broken solver
        self._prepare()

    # -- structure -----------------------------------------------------------

    @staticmethod
    def _joint_count(i: int, arm: ArmConfig) -> int:
        n = arm.n_joints
        if arm.torque_limit is not None:
            if n is not None and len(arm.torque_limit) != n:
                raise ValueError(f"arms[{i}].torque_limit: {len(arm.torque_limit)} entries; arm "
                                 f"{arm.name!r} has {n} joints")
            n = len(arm.torque_limit)
        return -1 if n is None else int(n)

    def _make_limits(self, internal_limit, extra: Sequence[Limit]) -> tuple[list[Limit], int]:
        """The built-in limits then ``extra``; variable ones first, then the fixed checks."""
        built: list[Limit] = []
        for i, arm in enumerate(self.arms):
            if arm.torque_limit is not None:
                bound = np.array([np.inf if b is None else b for b in arm.torque_limit], dtype=float)
                if np.any(np.isnan(bound)) or np.any(bound <= 0):
                    raise ValueError(f"arms[{i}].torque_limit: bounds must be > 0 (inf for none)")
                if np.isfinite(bound).any():
                    built.append(TorqueLimit(i, arm.name, bound))
        for i, arm in enumerate(self.arms):
            own = arm.internal_limit if arm.internal_limit is not None else internal_limit
            if own is None:
                continue
            force, torque = own
            bound = np.concatenate([np.broadcast_to(np.asarray(force, float), (3,)),
                                    np.broadcast_to(np.asarray(torque, float), (3,))])
            if np.any(np.isnan(bound)) or np.any(bound <= 0):
                where = f"arms[{i}].internal_limit" if arm.internal_limit is not None else "internal_limit"
                raise ValueError(f"{where}: bounds must be > 0 (inf for none)")
            if np.isfinite(bound).any():
                built.append(InternalLimit(i, arm.name, bound[:3], bound[3:]))
        for i, arm in enumerate(self.arms):
            if arm.contact is not None:
                if not isinstance(arm.contact, ContactSpec):
                    raise ValueError(f"arms[{i}].contact: a ContactSpec expected, not {type(arm.contact).__name__}")
                built.append(ContactWrenchCone(i, arm.name, arm.contact, self.contact_force_scale))
        for j, lim in enumerate(extra):
            if not isinstance(lim, Limit):
                raise ValueError(f"limits[{j}]: {type(lim).__name__} is not a coopload.core.limits.Limit")
            if not 0 <= lim.arm < self.k:
                raise ValueError(f"limits[{j}]: arm {lim.arm} out of range (K = {self.k})")
            built.append(lim)
        # lambda: a QP arm outside C may press along a limit's direction, balanced by C
        pressing = set()
        for lim in built:
            if lim.press is None or self.compensating[lim.arm] or not self.comp_arms or self.method != "qp":
                continue
            d = np.asarray(lim.press, dtype=float).reshape(-1)
            if d.shape != (6,) or not np.isfinite(d).all() or not np.any(d):
                raise ValueError(f"limit {lim.names[0]}: press must be 6 finite numbers, not all zero")
            if lim.arm in pressing:
                raise ValueError(f"arms[{lim.arm}]: more than one limit gives a press direction")
            pressing.add(lim.arm)
            self.press.append((lim.arm, d))
        moving = self.compensating.copy()
        moving[list(pressing)] = True
        fixed = [lim for lim in built if not moving[lim.arm] and not lim.reads_internal]
        variable = [lim for lim in built if lim not in fixed]
        names = [n for lim in variable + fixed for n in lim.names]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"limits: row names must be unique; repeated: {', '.join(dupes)}")
        return variable + fixed, len(variable)

    def _index_rows(self):
        lims = self.limits
        cat = (lambda xs: np.concatenate(xs) if xs else np.zeros(0))
        self.row_names = tuple(n for lim in lims for n in lim.names)
        self.row_lower = _readonly(cat([lim.lower for lim in lims]))
        self.row_upper = _readonly(cat([lim.upper for lim in lims]))
        self.row_scale = _readonly(cat([lim.scale for lim in lims]))
        self.row_arm = _readonly(np.array([lim.arm for lim in lims for _ in lim.names], dtype=np.intp))
        self.row_symmetric = _readonly(self.row_lower == -self.row_upper)
        self.n_var = sum(lim.n_rows for lim in lims[: self.n_var_limits])
        self._limit_slices = []
        r = 0
        for lim in lims:
            self._limit_slices.append(slice(r, r + lim.n_rows))
            r += lim.n_rows
        nv = self.n_var
        up = np.flatnonzero(np.isfinite(self.row_upper[:nv]))
        lo = np.flatnonzero(np.isfinite(self.row_lower[:nv]))
        self._up_rows, self._lo_rows = up, lo
        self.a_row_source = _readonly(np.concatenate([up, lo]).astype(np.intp))
        self.m = len(self.a_row_source)
        self.reads_internal = any(lim.reads_internal for lim in lims)

    def _prepare(self):
        """Everything about the structure that the per-tick code reuses."""
        k = self.k
        self._grasp_matrix = GraspMatrixBuilder(k)
        self._compensation = CompensationPlan(self.compensating, self.w_diag, self.per_axis, self.sets)
        n_int, n_press = self.ny_internal, len(self.press)
        self._lb2 = np.concatenate([np.full(n_int, -np.inf), np.zeros(n_press)])  # lambda >= 0
        self._ub2 = np.full(self.ny, np.inf)
        self._lb = np.concatenate([self._lb2, np.zeros(self.n_alpha)])
        self._ub = np.concatenate([self._ub2, np.ones(self.n_alpha)])
        self._q1 = np.concatenate([np.zeros(self.ny), -np.ones(self.n_alpha)])
        self._q2 = np.zeros(self.ny)
        self._zero_alpha = _readonly(np.zeros(self.p))
        self._one_alpha = _readonly(np.ones(self.p))
        self._z = np.zeros((6 * k, self.ny))
        for col, j in enumerate(self.comp_arms[1:]):
            self._z[6 * j : 6 * j + 6, 6 * col : 6 * col + 6] = np.eye(6)
        self._eye6 = np.eye(6)
        self._prepare_grip()
        # the pads, for Allocation.contacts (whether from ArmConfig.contact or limits=); None without any
        specs = [None] * k
        for lim in self.limits:
            if isinstance(lim, ContactWrenchCone) and specs[lim.arm] is None:
                specs[lim.arm] = lim.spec
        self._specs = tuple(specs) if any(s is not None for s in specs) else None
        self._kernel = make_kernel(self)  # None when the extension was not built

    def _prepare_grip(self):
        """The rest grip's fixed structure: its rows (finite sides) and variables."""
        self.grip_n = self.grip_m = 0
        if not self.grip_limits:
            self._grip_source, self._grip_up = np.zeros(0, np.intp), np.zeros(0, np.intp)
            self._grip_lb = self._grip_ub = self._grip_q = np.zeros(0)
            return
        rows = np.concatenate([np.arange(self._limit_slices[j].start, self._limit_slices[j].stop)
                               for j in self.grip_limits]) if self.grip_limits else np.zeros(0, np.intp)
        self._grip_rows = rows.astype(np.intp)
        up = rows[np.isfinite(self.row_upper[rows])]
        lo = rows[np.isfinite(self.row_lower[rows])]
        self._grip_up, self._grip_lo = up, lo
        self._grip_source = np.concatenate([up, lo]).astype(np.intp)
        self.grip_m = len(self._grip_source)
        self.grip_n = 6 * (self.k - 1) if self.grip_limits else 0
        self._grip_lb, self._grip_ub = np.full(self.grip_n, -np.inf), np.full(self.grip_n, np.inf)
        self._grip_q = np.zeros(self.grip_n)
        self._grip_z = np.zeros((6 * self.k, self.grip_n))
        for col in range(self.k - 1 if self.grip_limits else 0):
            j = col + 1
            self._grip_z[6 * j : 6 * j + 6, 6 * col : 6 * col + 6] = np.eye(6)


    def _backend(self, stage: int):
        """Stage 0 is the rest grip; stage 1 runs over x = (y, alpha); stage 2 over y alone (alpha held)."""
        if stage not in self._backends:
            n, m = {0: (self.grip_n, self.grip_m), 1: (self.nx, self.m), 2: (self.ny, self.m)}[stage]
            self._backends[stage] = make_backend(
                self.solver_name, n, m, warm_start=self.warm_start, time_limit_s=self.time_limit_s)
        return self._backends[stage]

    # -- one tick --------------------------------------------------------------

    def allocate(self, desired_wrench, grasps, disturbances=None, jacobians=None, biases=None,
                 object_rotation=None, alpha=None) -> Allocation:
        """Allocate the desired object wrench F_o^d; see ``build`` for the arguments."""
        t0 = time.perf_counter()
        if self.time_limit_s is not None:
            deadline = t0 + self.time_limit_s
            for backend in self._backends.values():
                backend.deadline = deadline
        if self._kernel is not None:  # the compiled path; anything unusual goes the numpy way
            out = self._kernel.run(desired_wrench, grasps, disturbances, jacobians, biases,
                                   object_rotation, alpha, t0)
            if out is not None:
                _analytic_status(out)
                if self._specs and out.contact_data is None:  # (the kernel sets it with contact rows)
                    rot = np.eye(3) if object_rotation is None else np.array(object_rotation, dtype=float)
                    dist = np.zeros((self.k, 6)) if disturbances is None else np.array(disturbances, dtype=float)
                    out.contact_data = (self._specs, rot, dist)
                return out
        return self.solve(self.build(desired_wrench, grasps, disturbances, jacobians, biases,
                                     object_rotation, alpha, _t0=t0))

    def fallback(self, desired_wrench, grasps, disturbances=None, jacobians=None, biases=None,
                 object_rotation=None, alpha=None, status: str = "solver_failed") -> Allocation:
        """The nominal share F_a(0) (or the fixed alpha) for these inputs, reported with ``status``: what
        a QP answers when its solve cannot finish (timeout, solver_failed), for a caller whose
        ``allocate`` raised. Arguments as ``build``'s."""
        return self._fallback(self.build(desired_wrench, grasps, disturbances, jacobians, biases,
                                         object_rotation, alpha), status, 0)

    def tick(self, desired_wrench, grasps, disturbances=None, jacobians=None, biases=None,
             object_rotation=None) -> Tick:
        """The validated per-tick inputs (see ``build``), or ValueError naming the argument."""
        k = self.k
        f_o = _finite_array(desired_wrench, "desired_wrench", (6,))
        r = _finite_array(grasps, "grasps", (k, 3))
        f_ext = np.zeros((k, 6)) if disturbances is None else _finite_array(disturbances, "disturbances", (k, 6))
        rot = np.eye(3) if object_rotation is None else _rotation(object_rotation)
        jacs, bs = self._joint_models(jacobians, biases)
        return Tick(f_o, r, f_ext, rot, jacs, bs)

    def _joint_models(self, jacobians, biases):
        k = self.k
        if jacobians is None and biases is None:
            return [None] * k, [None] * k
        if jacobians is None or biases is None:
            raise ValueError("jacobians, biases: give both or neither")
        for name, seq in (("jacobians", jacobians), ("biases", biases)):
            if isinstance(seq, np.ndarray) and seq.ndim < 2 or not hasattr(seq, "__len__") or len(seq) != k:
                raise ValueError(f"{name}: one entry per arm expected ({k})")
        jacs, bs = [], []
        for i in range(k):
            j, b = jacobians[i], biases[i]
            if j is None and b is None:
                jacs.append(None)
                bs.append(None)
                continue
            if j is None or b is None:
                raise ValueError(f"jacobians[{i}], biases[{i}]: give both or neither")
            ja = np.asarray(j, dtype=float) if not isinstance(j, np.ndarray) or j.dtype != float else j
            n = self.n_joints[i]
            if ja.ndim != 2 or ja.shape[0] != 6 or (n >= 0 and ja.shape[1] != n):
                want = f"(6, {n})" if n >= 0 else "(6, n)"
                raise ValueError(f"jacobians[{i}]: shape {ja.shape}; expected {want} for arm "
                                 f"{self.arms[i].name!r}")
            jacs.append(_finite_array(ja, f"jacobians[{i}]", ja.shape))
            bs.append(_finite_array(b, f"biases[{i}]", (ja.shape[1],)))
        return jacs, bs

    def _alpha_vector(self, alpha) -> np.ndarray | None:
        """The fixed alpha for this tick (p,), or None when the QP decides it."""
        if not self.comp_arms:
            return self._zero_alpha
        if alpha is None:
            return self._one_alpha if self.method == "analytic" else None
        try:
            a = np.atleast_1d(np.asarray(alpha, dtype=float))
        except (TypeError, ValueError):
            raise ValueError("alpha: not a number") from None
        if a.ndim != 1 or a.size not in (1, self.p):
            raise ValueError(f"alpha: {a.size} components; 1 or {self.p} expected for this alpha_mode")
        if not np.all((a >= 0) & (a <= 1)):
            raise ValueError("alpha: every component must be a number in [0, 1]")
        return np.full(self.p, float(a[0])) if a.size == 1 else a
        # (a fixed alpha on a QP without fixed_alpha is refused in build)

    def build(self, desired_wrench, grasps, disturbances=None, jacobians=None, biases=None,
              object_rotation=None, alpha=None, *, _t0: float | None = None) -> AllocationProblem:
        """The allocation problem of one tick.

        desired_wrench: F_o^d, (6,) at the object COM, world axes [N, N*m].
        grasps: (K, 3) r_i, COM to grasp point, world axes [m].
        disturbances: (K, 6) F_i^ext at each grasp point, world axes [N, N*m]; None: zero.
        jacobians: per arm (6, n_i) at the grasp point, LOCAL_WORLD_ALIGNED [m/rad], or None.
        biases: per arm (n_i,) gravity + Coriolis torque [N*m], or None (with its Jacobian).
        object_rotation: (3, 3) object to world; None: identity.
        alpha: fixed alpha (a number, or 6 per axis) for 'analytic' or a fixed-alpha QP.
        Raises ValueError naming the argument for non-finite numbers and wrong shapes.
        """
        t0 = time.perf_counter() if _t0 is None else _t0
        tick = self.tick(desired_wrench, grasps, disturbances, jacobians, biases, object_rotation)
        a_fixed = self._alpha_vector(alpha)
        if self.method == "qp" and a_fixed is not None and not self.fixed_alpha:
            raise ValueError("alpha: this QP Allocator optimises alpha (make it with fixed_alpha=True)")
        if self.method == "qp" and a_fixed is None and self.fixed_alpha:
            raise ValueError("alpha: this Allocator was made with fixed_alpha=True; give alpha")
        k, ny = self.k, self.ny
        f_o, f_ext_k = tick.desired_wrench, tick.disturbances
        r6 = wrench_rotation(tick.rotation)
        g = self._grasp_matrix(tick.grasps).copy()
        try:
            g_w = weighted_inverse(g, self.w_diag)
        except np.linalg.LinAlgError:
            raise ValueError("grasps: G W G^T is singular for these grasp points and share weights") from None
        comp = self._compensation(g, f_ext_k, r6 if self.per_axis else None)
        f0 = g_w @ f_o
        f_ext = f_ext_k.ravel()
        warnings = []
        L, c = self._rows(tick, g, g_w, r6, f_ext)
        grip, grip_conflicts = None, []
        self._grip_certified = True
        if self.grip_limits:
            grip, grip_conflicts = self._grip(L, g, f0, f_o, t0)
            f0 = f0 + grip
        if not self.comp_arms and np.any(f_ext):
            hit = [self.arms[i].name for i in range(k) if np.any(f_ext_k[i])]
            warnings.append(f"no arm can compensate: {', '.join(hit)} disturbed and no arm has compensates "
                            "true; alpha is 0 and the disturbance stays on the object (see residual)")
        y_scale = max(1.0, float(np.abs(f_o).max()), float(np.abs(comp.w_comp).max())) if ny else 1.0
        z = self._null_basis(g, r6)
        if a_fixed is None:
            m_map = np.hstack([z * y_scale, comp.b])
            offset = f0
        else:
            m_map = z * y_scale
            offset = f0 + comp.b @ a_fixed
        nv = self.n_var
        values = L[:nv] @ offset + c[:nv]
        lm = L[:nv] @ m_map
        s = self.row_scale[:nv]
        up, lo = self._up_rows, self._lo_rows
        A = np.concatenate([lm[up] / s[up, None], -lm[lo] / s[lo, None]])
        h = np.concatenate([self.row_upper[up] / s[up] - values[up] / s[up],
                            values[lo] / s[lo] - self.row_lower[lo] / s[lo]])
        if ny:
            zw = z * (y_scale / np.sqrt(self.w_diag))[:, None]
            h2 = zw.T @ zw
            h2 /= float(np.max(np.diag(h2)))
        else:
            h2 = np.zeros((0, 0))
        fixed_excess = self._fixed_excess(L, c, f0)
        return AllocationProblem(
            tick=tick, row_names=self.row_names, lower=self.row_lower, upper=self.row_upper,
            scale=self.row_scale, L=L, c=c, n_var=nv, offset=offset, M=m_map, A=A, h=h,
            a_row_source=self.a_row_source, lb=self._lb if a_fixed is None else self._lb[:ny],
            ub=self._ub if a_fixed is None else self._ub[:ny],
            q1=self._q1 if a_fixed is None else np.zeros(ny), H2=h2, f0=f0, B=comp.b, Z=z.copy(),
            y_scale=y_scale, grasp_matrix=g, weighted_inverse=g_w, rotation6=r6, alpha_fixed=a_fixed,
            fixed_excess=fixed_excess, warnings=warnings, t0=t0,
            deadline=None if self.time_limit_s is None else t0 + self.time_limit_s,
            grip=grip, grip_conflicts=grip_conflicts, grip_exact=self._grip_certified)

    def grip_problem(self, L: np.ndarray, g: np.ndarray, f_plain: np.ndarray, y_scale: float):
        """The rest grip as a QP over y (6(K-1),), F_grip = Z_all y_scale y:
        (H, A, h): minimise 1/2 y^T H y subject to A y <= h, the rest-grip rows at
        F = f_plain + F_grip (f_plain = G^W F_o^d) with no disturbance, scaled.

        L: the tick's rows (n_rows, 6K) (a rest-grip row is value = L F + L F^ext,
        so at rest value = L F); g: G (6, 6K). Z_all spans G Z = 0 over every arm:
        arm 0 takes -G_0^-1 G_j y_j.
        """
        z = self._grip_z
        g0 = g[:, :6]
        for col in range(self.k - 1):
            j = col + 1
            np.subtract(g0, self._eye6 + g[:, 6 * j : 6 * j + 6], out=z[:6, 6 * col : 6 * col + 6])
        rows = self._grip_rows
        s = self.row_scale
        lm = L[rows] @ z * y_scale
        value = L[rows] @ f_plain
        up, lo = self._grip_up, self._grip_lo
        iu = np.searchsorted(rows, up)
        il = np.searchsorted(rows, lo)
        A = np.concatenate([lm[iu] / s[up, None], -lm[il] / s[lo, None]])
        h = np.concatenate([(self.row_upper[up] - value[iu]) / s[up], (value[il] - self.row_lower[lo]) / s[lo]])
        zw = z * (y_scale / np.sqrt(self.w_diag))[:, None]
        hess = zw.T @ zw
        if self.grip_n:
            hess /= float(np.max(np.diag(hess)))
        return hess, A, h

    def _grip(self, L, g, f_plain, f_o, t0: float) -> tuple[np.ndarray, list[dict]]:
        """(F_grip (6K,), conflicts): the rest grip; conflicts name the rows no grip meets
        ("timeout" or "solver_failed" when that could not be decided, F_grip = 0)."""
        y_scale = max(1.0, float(np.abs(f_o).max()))
        hess, A, h = self.grip_problem(L, g, f_plain, y_scale)
        n = self.grip_n
        if not len(h) or np.min(h) >= 0.0:
            return np.zeros(6 * self.k), []  # the plain share already holds
        deadline = None if self.time_limit_s is None else t0 + self.time_limit_s
        y = None
        if n:
            backend = self._backend(0)
            backend.deadline = deadline
            res = backend.solve(hess, self._grip_q, A, h, self._grip_lb, self._grip_ub)
            if res.status in ("optimal", "failed"):  # the exact finish, or the exact method
                y, self._grip_certified = finish(hess, self._grip_q, A, h, self._grip_lb, self._grip_ub,
                                                 res.x, deadline)
            if y is not None and not (np.isfinite(y).all() and np.max(A @ y - h) <= RESIDUAL_TOL):
                y = None
        if y is None:  # infeasible, or the backend failed: the least violation decides
            try:
                slack, y = self._diagnose_grip(A, h, self._grip_lb, self._grip_ub,
                                               hessian=hess if n else None, deadline=deadline)
            except DiagnosisTimeout:
                return np.zeros(6 * self.k), "timeout"  # solve answers with the nominal share
            except RuntimeError:  # neither diagnosis solver settled these numbers
                return np.zeros(6 * self.k), "solver_failed"
            conflicts = []
            for a_row in np.flatnonzero(slack > FEASIBILITY_TOL).tolist():
                r = int(self._grip_source[a_row])
                upper_side = a_row < len(self._grip_up)
                bound = float(self.row_upper[r]) if upper_side or self.row_symmetric[r] else float(self.row_lower[r])
                conflicts.append({"name": self.row_names[r], "limit": bound,
                                  "excess": float(slack[a_row] * self.row_scale[r])})
            if conflicts:
                return self._grip_z @ (y * y_scale) if n else np.zeros(6 * self.k), conflicts
        return self._grip_z @ (y * y_scale), []

    def _rows(self, tick: Tick, g, g_w, r6, f_ext) -> tuple[np.ndarray, np.ndarray]:
        """Every limit's rows as value = L F + c over the stacked F (6K)."""
        k = self.k
        n = len(self.row_names)
        L = np.zeros((n, 6 * k))
        c = np.zeros(n)
        projector = None
        for lim, rows in zip(self.limits, self._limit_slices):
            out = lim.compute_rows(tick)
            w, v, off = self._checked_rows(lim, out)
            a = slice(6 * lim.arm, 6 * lim.arm + 6)
            if w is not None:
                L[rows, a] = w
            if off is not None:
                c[rows] = off
            if v is not None:
                if projector is None:
                    projector = np.eye(6 * k) - g_w @ g
                # I_i = R6^T [P (F + F^ext)]_i
                internal_map = (v @ r6.T) @ projector[a]
                L[rows] += internal_map
                c[rows] += internal_map @ f_ext
        return L, c

    @staticmethod
    def _checked_rows(lim: Limit, out) -> tuple:
        who = f"limit {lim.names[0] if lim.names else type(lim).__name__}"
        if not isinstance(out, LimitRows):
            raise ValueError(f"{who}: compute_rows returned {type(out).__name__}, not LimitRows")
        if lim.reads_internal is False and out.internal is not None:
            raise ValueError(f"{who}: internal rows from a limit with reads_internal False")
        n = lim.n_rows
        parts = []
        for part, shape in ((out.wrench, (n, 6)), (out.internal, (n, 6)), (out.offset, (n,))):
            if part is None:
                parts.append(None)
                continue
            a = part if isinstance(part, np.ndarray) else np.asarray(part, dtype=float)
            if a.shape != shape or not np.isfinite(a).all():
                raise ValueError(f"{who}: rows of shape {a.shape} (expected {shape}, finite)")
            parts.append(a)
        return tuple(parts)

    def _null_basis(self, g: np.ndarray, r6: np.ndarray) -> np.ndarray:
        """Z (6K x ny); arm c0's block is -G_c0^-1 G_j = G_c0 - I - G_j. Reused next tick.

        A pressing arm i's column (after the internal ones): R6 press on arm i, and
        (G_c0 - I - G_i) R6 press on arm c0, so that G Z = 0 still.
        """
        z = self._z
        if not self.ny:
            return z
        c0 = self.comp_arms[0]
        g_c0 = g[:, 6 * c0 : 6 * c0 + 6]
        for col, j in enumerate(self.comp_arms[1:]):
            np.subtract(g_c0, self._eye6 + g[:, 6 * j : 6 * j + 6],
                        out=z[6 * c0 : 6 * c0 + 6, 6 * col : 6 * col + 6])
        for col, (i, d) in enumerate(self.press, start=self.ny_internal):
            v = r6 @ d
            z[6 * i : 6 * i + 6, col] = v
            z[6 * c0 : 6 * c0 + 6, col] = (g_c0 - self._eye6 - g[:, 6 * i : 6 * i + 6]) @ v
        return z

    def _fixed_excess(self, L, c, f0: np.ndarray) -> list[dict]:
        """The fixed checks (rows of arms outside C) at the nominal share f0."""
        nv = self.n_var
        if nv == len(self.row_names):
            return []
        value = L[nv:] @ f0 + c[nv:]
        over = self._ratios(value, slice(nv, None)) > 1 + RESIDUAL_TOL
        return [self._excess(nv + r, float(value[r])) for r in np.flatnonzero(over).tolist()]

    def _ratios(self, value: np.ndarray, rows: slice = slice(None)) -> np.ndarray:
        """Each row's value as a fraction of its limit: 1 + the larger excess over a side, per scale."""
        s = self.row_scale[rows]
        return 1.0 + np.maximum((value - self.row_upper[rows]) / s, (self.row_lower[rows] - value) / s)

    def _excess(self, r: int, v: float) -> dict:
        upper, lower = float(self.row_upper[r]), float(self.row_lower[r])
        over = v > upper
        limit = upper if over or self.row_symmetric[r] else lower
        return {"name": self.row_names[r], "value": v, "limit": limit,
                "excess": (v - upper) if over else (lower - v)}

    # -- the solve --------------------------------------------------------------

    def solve(self, problem: AllocationProblem) -> Allocation:
        """Solve a built problem: the largest alpha, then the nearest F (see the module doc)."""
        pb = problem
        if isinstance(pb.grip_conflicts, str):
            return self._fallback(pb, pb.grip_conflicts, 0)
        if pb.grip_conflicts:
            return self._grip_infeasible(pb)
        if self.method == "analytic":
            return _analytic_status(self._report(pb, "optimal", pb.offset, pb.alpha_fixed, 0, pb.grip_exact))
        if pb.fixed_excess:
            return self._infeasible(pb, 0)
        ny, iterations = self.ny, 0
        A, h = pb.A, pb.h
        if self.nx == 0 or (pb.alpha_fixed is not None and ny == 0):
            if self.m and np.max(-h) > RESIDUAL_TOL:
                return self._infeasible(pb, 0)
            return self._report(pb, "optimal", pb.offset, pb.alpha_fixed, 0, pb.grip_exact)
        if self._late(pb):
            return self._fallback(pb, "timeout", 0)
        exact = pb.grip_exact
        if pb.alpha_fixed is None and not self.m:
            x = np.concatenate([np.zeros(ny), np.ones(self.p)])  # nothing limits alpha
        elif pb.alpha_fixed is None:
            res = self._stage(1, None, pb.q1, A, h, pb.lb, pb.ub, pb)
            iterations += res.iterations
            if res.x is None:
                return self._failure(pb, res.status, iterations)
            x, exact = res.x, exact and res.status == "exact"
        else:
            x = np.zeros(ny)
        if ny:
            a_y = A[:, :ny]
            a_star = np.clip(x[ny:], 0.0, 1.0) if pb.alpha_fixed is None else None
            for back_off in (0.0, ALPHA_BAND):  # the second try absorbs a looser stage 1
                if self._late(pb):
                    return self._fallback(pb, "timeout", iterations)
                h2 = h if a_star is None else h - A[:, ny:] @ np.maximum(a_star - back_off, 0.0) + STAGE2_ROOM
                res = self._stage(2, pb.H2, self._q2, a_y, h2, self._lb2, self._ub2, pb,
                                  guess=x[:ny] if a_star is not None and back_off == 0.0 else None)
                iterations += res.iterations
                if res.x is not None or a_star is None:
                    break
            if res.x is None:
                return self._failure(pb, res.status, iterations)
            exact = exact and res.status == "exact" and back_off == 0.0
            x = res.x if a_star is None else np.concatenate([res.x, np.maximum(a_star - back_off, 0.0)])
        if not np.isfinite(x).all() or (self.m and np.max(A @ x - h) > RESIDUAL_TOL):
            return self._failure(pb, "failed", iterations)
        if self._late(pb):
            return self._fallback(pb, "timeout", iterations)
        f = pb.offset + pb.M @ x
        alpha_v = pb.alpha_fixed if pb.alpha_fixed is not None else np.clip(x[ny:], 0.0, 1.0)
        return self._report(pb, "optimal", f, alpha_v, iterations, exact)

    def _stage(self, stage: int, H, q, A, h, lb, ub, pb: AllocationProblem, guess=None) -> RawResult:
        """One stage through its backend, then the exact finish (coopload.core.solvers.crossover).

        RawResult status "exact" (certified) or "approximate" with x; x None: the backend's
        status (infeasible, timeout, or failed when the exact method failed too). ``guess``:
        stage 1's y for stage 2, its answer without a solve when it certifies.
        """
        if guess is not None:
            x = vertex_answer(H, q, A, h, lb, ub, guess)
            if x is not None:
                return RawResult(x, "exact", 0)
        if H is None and A.shape[1] == 1 and not self.per_axis:
            # alpha alone: the ratio test below is the LP's optimum whatever the backend answers;
            # no solve is needed when its alpha >= 0 meets every row
            alpha = _ratio_test(A, h, np.zeros(1))
            if alpha >= 0.0 and np.all(A[:, 0] * alpha - h <= PRIMAL_TOL):
                return RawResult(np.array([alpha]), "exact", 0)
        backend = self._backend(stage)
        backend.deadline = pb.deadline
        # the backends' retry, when one answered wrongly: the exact method alone (_infeasible)
        res = RawResult(None, "failed") if self._exact_only else backend.solve(H, q, A, h, lb, ub)
        if stage == 2 and res.status == "infeasible":  # stage 1's alpha* is feasible: a wrong refusal
            res = RawResult(None, "failed", res.iterations)
        if res.status not in ("optimal", "failed") or self._late(pb):
            return RawResult(None, res.status, res.iterations)
        x = res.x  # with "failed", a backend's last iterate (or None): the finish judges it
        if x is not None and H is None and not self.per_axis:
            x = x.copy()
            alpha = _ratio_test(A, h, x)  # exact alpha for this y (a certificate then often holds)
            if alpha >= 0.0:
                x[-1] = alpha
                if len(x) == 1:  # alpha alone: the ratio test is the LP's optimum
                    return RawResult(x, "exact", res.iterations)
        x, certified = finish(H, q, A, h, lb, ub, x, pb.deadline)
        if x is None:
            return RawResult(None, "failed", res.iterations)
        note = f"stage {stage}: {self.solver_name} did not converge; the exact finish (coopload.core.solvers.crossover) answered"
        if res.status == "failed" and not self._exact_only and note not in pb.warnings:  # said, never silent
            pb.warnings.append(note)
        return RawResult(x, "exact" if certified else "approximate", res.iterations)

    def _grip_infeasible(self, pb: AllocationProblem) -> Allocation:
        """No grip holds the object at rest: the least-violation grip, its conflicting rows."""
        alpha_v = pb.alpha_fixed if pb.alpha_fixed is not None else self._zero_alpha
        out = self._report(pb, "infeasible", pb.f0 + pb.B @ alpha_v, None, 0)
        out.conflicts = list(pb.grip_conflicts)
        out.active_limits = [c["name"] for c in pb.grip_conflicts]
        out.warnings.append("rest grip infeasible: no internal wrench holds the object at rest within "
                            "the contact rows named in conflicts")
        return out

    @staticmethod
    def _late(pb: AllocationProblem) -> bool:
        return pb.deadline is not None and time.perf_counter() > pb.deadline

    def _failure(self, pb: AllocationProblem, status: str, iterations: int) -> Allocation:
        """No acceptable point from the backend: infeasible, timeout or solver_failed?"""
        if status == "timeout" or self._late(pb):
            return self._fallback(pb, "timeout", iterations)
        return self._infeasible(pb, iterations, failed_status="solver_failed")

    def _exact_retry(self, pb: AllocationProblem) -> Allocation | None:
        """The stages by the exact method alone (coopload.core.solvers.crossover), once; None when it
        does not reach an optimal answer either."""
        if self._exact_only:
            return None
        self._exact_only = True
        try:
            out = self.solve(pb)
        finally:
            self._exact_only = False
        if out.status != "optimal":
            return None
        out.warnings.append(f"{self.solver_name} did not solve this feasible problem; the exact method "
                            "(coopload.core.solvers.crossover) answered")
        return out

    def _fallback(self, pb: AllocationProblem, status: str, iterations: int) -> Allocation:
        """Timeout or solver failure: the nominal share F_a(0) (or the fixed alpha)."""
        alpha_v = pb.alpha_fixed if pb.alpha_fixed is not None else self._zero_alpha
        f = pb.f0 + pb.B @ alpha_v
        return self._report(pb, status, f, alpha_v, iterations)

    def _infeasible(self, pb: AllocationProblem, iterations: int,
                    failed_status: str | None = None) -> Allocation:
        """The least-violation point, and the limits that must give way.

        ``failed_status``: when the rows turn out feasible (the backend failed on a
        feasible problem), answer the fallback with this status instead.
        """
        A, h = pb.A, pb.h
        n = A.shape[1]
        # among the least-violation points, the F closest to F_a(0) in the W^-1 metric:
        # F - F_a(0) = M x + (offset - f0)
        w_inv = (1.0 / self.w_diag)[:, None]
        d = pb.offset - pb.f0
        hess = pb.M.T @ (w_inv * pb.M)
        lin = pb.M.T @ (w_inv[:, 0] * d)
        top = float(np.max(np.diag(hess))) if n else 0.0
        if top > 0:
            hess, lin = hess / top, lin / top
        try:
            slack, x = self._diagnose(A, h, pb.lb, pb.ub, hessian=hess if n else None,
                                      linear=lin if n else None, deadline=pb.deadline)
        except DiagnosisTimeout:
            return self._fallback(pb, "timeout", iterations)
        except RuntimeError:  # neither solver could decide: name what is known
            if failed_status and not pb.fixed_excess:
                return self._fallback(pb, failed_status, iterations)
            slack, x = np.zeros(A.shape[0]), np.zeros(n)
        if failed_status and not pb.fixed_excess and np.sum(slack) <= FEASIBILITY_TOL:
            # feasible after all: the backend was wrong; the exact method answers, if it can
            return self._exact_retry(pb) or self._fallback(pb, failed_status, iterations)
        conflicts = list(pb.fixed_excess)
        seen = {c["name"] for c in conflicts}
        for a_row in np.flatnonzero(slack > FEASIBILITY_TOL).tolist():
            r = int(pb.a_row_source[a_row])
            name = self.row_names[r]
            if name in seen:
                continue
            seen.add(name)
            upper_side = a_row < len(self._up_rows)
            bound = float(self.row_upper[r]) if upper_side or self.row_symmetric[r] else float(self.row_lower[r])
            conflicts.append({"name": name, "limit": bound, "excess": float(slack[a_row] * self.row_scale[r])})
        f = pb.offset + pb.M @ x if n else pb.offset.copy()
        out = self._report(pb, "infeasible", f, None, iterations)
        out.conflicts = conflicts
        out.active_limits = [c["name"] for c in conflicts]
        return out

    def _report(self, pb: AllocationProblem, status: str, f: np.ndarray, alpha_v, iterations: int,
                exact: bool | None = None) -> Allocation:
        k = self.k
        tick = pb.tick
        f_a = pb.f0 + pb.B @ (alpha_v if alpha_v is not None else self._zero_alpha)
        wrenches = np.array(f, dtype=float).reshape(k, 6)
        torques = [None if tick.jacobians[i] is None else tick.jacobians[i].T @ wrenches[i] + tick.biases[i]
                   for i in range(k)]
        loaded = wrenches.ravel() + tick.disturbances.ravel()
        object_wrench = pb.grasp_matrix @ loaded
        # (I - G^W G)(F + F^ext) without forming the 6K x 6K projector
        internal = (loaded - pb.weighted_inverse @ object_wrench).reshape(k, 6) @ pb.rotation6
        active, violations, max_ratio = self._limit_report(pb.L @ wrenches.ravel() + pb.c)
        if alpha_v is None:
            alpha_out = None
        else:
            alpha_out = np.array(alpha_v, dtype=float) if self.per_axis else float(alpha_v[0])
        return Allocation(
            status=status, method=self.method,
            solver=self.solver_name if self.method == "qp" else None,
            alpha=alpha_out, wrenches=wrenches, torques=torques, internal=internal,
            object_wrench=object_wrench, residual=object_wrench - tick.desired_wrench,
            active_limits=active if status == "optimal" else [], violations=violations,
            analytic_wrenches=f_a.reshape(k, 6), solve_time_us=(time.perf_counter() - pb.t0) * 1e6,
            iterations=iterations, max_limit_ratio=max_ratio, warnings=list(pb.warnings),
            grip=None if pb.grip is None else pb.grip.reshape(k, 6),
            contact_data=(self._specs, tick.rotation.copy(), tick.disturbances.copy()) if self._specs else None,
            accuracy=None if status != "optimal" or exact is None else ("exact" if exact else "approximate"))

    def _limit_report(self, value: np.ndarray):
        """(active names, violations, max ratio) over every row, from the row values."""
        if not len(value):
            return [], [], 0.0
        ratio = self._ratios(value)
        max_ratio = float(ratio.max())
        active = [self.row_names[r] for r in np.flatnonzero(ratio >= 1 - ACTIVE_TOL).tolist()]
        violations = [self._excess(r, float(value[r])) for r in np.flatnonzero(ratio > 1 + RESIDUAL_TOL).tolist()]
        return active, violations, max_ratio


__all__ = ["Allocator", "ArmConfig", "Allocation", "AllocationProblem", "METHODS", "ALPHA_MODES", "STATUSES",
           "LIMIT_VIOLATED"]

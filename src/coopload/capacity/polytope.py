"""Compensation capacity (issue 13): how large a disturbance the arms can absorb.

Take a request whose arm d is the disturbed one and a unit direction u (6 numbers,
world axes at d's grasp point; 3 for a force-only direction, torque part 0). With
F_d^ext = s u everything in the allocation problem is affine in s: the rows
L F + c(F^ext) (c reads F^ext through the internal wrench and contact rows) and the
compensation N = B(F^ext) alpha. Writing F = f0 + B(s u) alpha + Z y as the engine
does (coopload.core.allocator: f0 = G^W F_o^d plus any rest grip, Z y the compensating arms' internal
wrenches and any pressing arm's lambda >= 0):

- s_full(u): the largest s >= 0 with the QP feasible at alpha = 1,
  an LP in (y, s):  lower <= L (f0 + s B(u) 1 + Z y) + c0 + s C u <= upper.
- s_any(u): the largest s >= 0 at which some alpha in [0, 1] (the QP's range; per
  axis in 'per_axis' mode) is feasible, i.e. where the QP does not answer
  'infeasible'. With beta = alpha s (beta in [0, s]) it is the LP in (y, beta, s):
  lower <= L (f0 + B(u) beta + Z y) + c0 + s C u <= upper, 0 <= beta <= s.
  At alpha = 0 the disturbance still loads the rows that read F^ext (internal and
  contact rows; a torque row reads only F_i), so s_any is infinite exactly where
  no row reads s at beta = 0 and nothing else stops it.

Both sets of s are intervals (projections of convex sets); s = 0 is in them
unless the nominal share alone breaks a limit (status 'nominal_infeasible').

Solved exactly. s_full: with no internal-wrench freedom (y empty: K = 2 with one
compensating arm) a ratio test over the rows (closed form, all directions at once);
otherwise, for force-only directions, from the force polytope's faces (below:
s_full = min over faces ahead of u of b_r / (A_r u), the polytope computed once per
model), and for 6-D directions an LP. s_any: an LP per direction. The LPs are
HiGHS's dual simplex through the highspy bindings SciPy ships
(core/solvers/direct.py: highs_core; scipy.optimize.linprog where they are missing), one
instance per LP kind kept warm between directions, tolerances 1e-10. A row binds
when its slack at the optimum is at most BINDING_TOL of its limit (a fraction, as
the engine's scaled rows read) and, from an LP, its multiplier is non-zero (the rows
that stop s, not every row an LP vertex happens to touch).

The force polytope P = {f in R^3 : the LP at alpha = 1 with F_d^ext = [f; 0] is
feasible} is the projection onto f of the polyhedron in (y, f). ``force_polytope``
computes it exactly by the support-point hull method: hull the support points
found so far, ask the support LP max n . f along every hull facet's normal n, add
the point when it lies beyond the facet, and stop when every facet's LP returns the
facet itself (then every facet plane supports P, so the hull is P). An unbounded
P (some direction no limit stops) is clipped by a box |f_k| <= box, and says so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linprog

from coopload.core.allocator import Allocator
from coopload.core.grasp import rotation_from_quaternion
from coopload.core.solvers.direct import highs_core, highs_version
from coopload.service.schemas.allocation import AllocationRequest
from coopload.service.allocate import RequestError, allocator_for, resolve, validated, wrench_vector

#: a row binds when its slack is at most this fraction of its limit
BINDING_TOL = 1e-9
#: a row whose scaled coefficient on s is below this [fraction of the limit per N or N*m] does not read s
#: (round-off in J^T B or (I - G^W G) would otherwise turn "never binds" into s ~ 1e16)
ZERO_COEF = 1e-12
#: the nominal share must meet every row to this fraction (the engine's RESIDUAL_TOL)
NOMINAL_TOL = 1e-6
#: a row makes a face when its multiplier in the face's support LP exceeds this, relative to the largest
DUAL_TOL = 1e-9
#: half-size of the box that clips an unbounded force polytope [N]
DEFAULT_BOX = 1e4
#: a facet is certified when its support LP exceeds its offset by at most this, relative to max(1, the
#: polytope's radius) [N]
FACET_TOL = 1e-8
#: from this many force directions on, ``evaluate`` builds the model's polytope for s_full (cheaper than
#: an LP per direction); fewer take an LP each unless the polytope is built already
POLYTOPE_DIRECTIONS = 128
#: most support LPs one polytope may use
MAX_POLYTOPE_LPS = 5000
#: the polytope's support LPs stop this many hull rounds' time before the deadline: the hull of the points
#: found and its faces' vertices are built after the last LP, and must be done by the deadline
FINISH_ROUNDS = 3.0
SOLVERS = ("highs",)
_HIGHS = {"presolve": True, "primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10}


class CapacityTimeout(Exception):
    """The time limit passed before the computation ended."""


class LPFailed(Exception):
    """HiGHS ended one LP without an answer it stands by (numerical trouble, a solve error), or its answer
    misses the rows: the caller reports the quantity as 'solver_failed' with this message."""


#: an LP's optimum must meet its rows (each normalised to a unit normal) to this, relative to max(1, |x|)
LP_RESIDUAL_TOL = 1e-7


#: HiGHS as SciPy ships it (core/solvers/direct.py): one instance kept warm between LPs; None: linprog,
#: cold, per LP
_highs = highs_core()


class _WarmLP:
    """max cost . x subject to a x <= b and lo <= x <= hi, by HiGHS, kept warm between solves.

    Between solves the cost (``cost``) and whole columns (``column``) may change; the basis of the
    previous solve is the next one's start. ``solve`` answers (status, x, row duals, slack) with status
    'optimal', 'unbounded', 'infeasible'; CapacityTimeout past the deadline; LPFailed where HiGHS gives no
    answer or its optimum misses the rows.

    HiGHS sees each row divided by ``row_scale`` (default: its norm; exact, the feasible set is the same):
    rows in fractions of limits can span many decades, which HiGHS's own scaling does not always survive.
    Duals and slacks come back on the caller's rows.
    """

    def __init__(self, a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 row_scale: np.ndarray | None = None):
        self.m, self.n = a.shape
        self.b = b
        self._a = a.copy()
        rs = np.linalg.norm(a, axis=1) if row_scale is None else np.asarray(row_scale, dtype=float)
        self.rs = np.where(np.isfinite(rs) & (rs > 0), rs, 1.0)
        self.lo, self.hi = lo, hi
        if _highs is None:  # pragma: no cover
            self.cost_vec = np.zeros(self.n)
            self.bounds = list(zip(np.where(np.isfinite(lo), lo, None), np.where(np.isfinite(hi), hi, None)))
            return
        inf = _highs.kHighsInf
        h = self.h = _highs._Highs()
        for key, value in (("output_flag", False), ("presolve", "off"), ("primal_feasibility_tolerance", 1e-10),
                           ("dual_feasibility_tolerance", 1e-10), ("threads", 1)):
            h.setOptionValue(key, value)
        lp = _highs.HighsLp()
        lp.num_col_, lp.num_row_ = self.n, self.m
        mat = lp.a_matrix_
        mat.num_col_, mat.num_row_ = self.n, self.m
        mat.format_ = _highs.MatrixFormat.kColwise
        mask = a != 0
        mat.start_ = np.concatenate([[0], np.cumsum(mask.sum(axis=0))]).astype(np.int32)
        _, row_index = np.nonzero(mask.T)  # column by column
        mat.index_ = row_index.astype(np.int32)
        mat.value_ = (a / self.rs[:, None]).T[mask.T]
        lp.col_cost_ = np.zeros(self.n)
        lp.col_lower_ = np.where(np.isfinite(lo), lo, -inf)
        lp.col_upper_ = np.where(np.isfinite(hi), hi, inf)
        lp.row_lower_ = np.full(self.m, -inf)
        lp.row_upper_ = b / self.rs
        lp.sense_ = _highs.ObjSense.kMaximize
        h.passModel(lp)
        self._all = np.arange(self.n, dtype=np.int32)

    def cost(self, c: np.ndarray) -> None:
        if _highs is None:  # pragma: no cover
            self.cost_vec = np.asarray(c, dtype=float)
            return
        self.h.changeColsCost(self.n, self._all, np.asarray(c, dtype=float))

    def column(self, j: int, values: np.ndarray) -> None:
        old = self._a[:, j]
        for r in np.flatnonzero(old != values).tolist():
            if _highs is not None:
                self.h.changeCoeff(r, j, float(values[r] / self.rs[r]))
        self._a[:, j] = values

    def solve(self, deadline: float | None):
        left = None
        if deadline is not None:
            left = deadline - time.perf_counter()
            if left <= 0:
                raise CapacityTimeout
        if _highs is None:  # pragma: no cover
            return self._linprog(left, deadline)
        h, ms = self.h, _highs.HighsModelStatus
        # HiGHS's clock runs on across the runs of one instance: the limit is on that clock
        h.setOptionValue("time_limit", h.getRunTime() + float(left) if left is not None else _highs.kHighsInf)
        h.run()
        status = h.getModelStatus()
        if status == ms.kTimeLimit or (deadline is not None and time.perf_counter() >= deadline):
            raise CapacityTimeout
        if status not in (ms.kOptimal, ms.kUnbounded, ms.kInfeasible):
            # undecided (unbounded or infeasible) or numerical trouble: decide from scratch, with presolve
            h.setOptionValue("presolve", "on")
            h.clearSolver()
            h.run()
            h.setOptionValue("presolve", "off")
            status = h.getModelStatus()
            if status == ms.kTimeLimit or (deadline is not None and time.perf_counter() >= deadline):
                raise CapacityTimeout
        if status == ms.kUnbounded:
            return "unbounded", None, None, None
        if status == ms.kInfeasible:
            return "infeasible", None, None, None
        if status != ms.kOptimal:
            h.clearSolver()  # no basis of a failed solve is the next one's start
            raise LPFailed(f"HiGHS model status {h.modelStatusToString(status)!r}")
        sol = h.getSolution()
        x = np.asarray(sol.col_value)
        return "optimal", x, np.abs(np.asarray(sol.row_dual)) / self.rs, self._checked(x)

    def _checked(self, x: np.ndarray) -> np.ndarray:
        """The slack b - a x of an optimum, LPFailed where x misses a row or a bound (never a wrong number)."""
        slack = self.b - self._a @ x
        tol = LP_RESIDUAL_TOL * max(1.0, float(np.abs(x).max(initial=0.0)))
        miss = max(float(np.max(-slack / self.rs, initial=0.0)), float(np.max(self.lo - x, initial=0.0)),
                   float(np.max(x - self.hi, initial=0.0)))
        if not (np.isfinite(x).all() and miss <= tol):
            if _highs is not None:
                self.h.clearSolver()
            raise LPFailed(f"HiGHS's optimum misses a row by {miss:.3g} (more than {tol:.3g}): ill-conditioned")
        return slack

    def _linprog(self, left, deadline):  # pragma: no cover - a SciPy without the highspy bindings
        opts = dict(_HIGHS, **({} if left is None else {"time_limit": left}))
        res = linprog(-self.cost_vec, A_ub=self._a / self.rs[:, None], b_ub=self.b / self.rs, bounds=self.bounds,
                      method="highs-ds", options=opts)
        if res.status == 1 and deadline is not None:
            raise CapacityTimeout
        if res.status in (2, 3):
            return ("infeasible" if res.status == 2 else "unbounded"), None, None, None
        if res.status != 0:
            raise LPFailed(f"HiGHS: {res.message}")
        return "optimal", res.x, np.abs(res.ineqlin.marginals) / self.rs, self._checked(res.x)


@dataclass(frozen=True)
class DirectionCapacity:
    """Capacity along one unit direction.

    direction: (6,) unit disturbance direction, world axes at arm d's grasp point
      (force-only: torque part 0).
    s_full: largest s >= 0 with the QP feasible at alpha = 1 for F_d^ext = s u [N, or N*m, along u];
      inf where no limit ever binds; nan where no s >= 0 is feasible (or on timeout).
    s_any: largest s at which some alpha in [0, 1] is feasible (the QP is not infeasible);
      math.inf where no limit ever binds; nan as s_full.
    binding: the limit rows that stop full compensation at s_full, by name: at their bound (slack <=
      BINDING_TOL of the limit) and, from an LP, with a non-zero multiplier (rows merely at their bound at
      the LP's vertex are left out); from the polytope, the rows of the faces the ray leaves through.
    status: 'ok'; 'nominal_infeasible' (s = 0 already breaks a limit: the numbers are the largest
      feasible s >= 0, if any); 'timeout' (not computed: nan); 'solver_failed' (HiGHS could not solve an
      LP of this direction: that quantity is nan, ``message`` says which and why).
    binding_any: the rows that stop s_any.
    method: how s_full was found: 'ratio_test' (closed form), 'polytope' (the force polytope's faces)
      or 'lp' ('' on timeout).
    message: why status is 'solver_failed' ('' otherwise).
    """

    direction: np.ndarray
    s_full: float
    s_any: float
    binding: tuple[str, ...]
    status: str = "ok"
    binding_any: tuple[str, ...] = ()
    method: str = "ratio_test"
    message: str = ""


@dataclass(frozen=True)
class Polytope:
    """The fully compensable force set {f : F_d^ext = [f; 0] is compensated at alpha = 1}, world axes [N].

    vertices: (v, 3) [N]. A (f, 3) unit outward normals and b (f,) [N]: the set is A f <= b.
    face_vertices: per face, the indices of its vertices in counter-clockwise order seen from outside.
    face_rows: per face, the limit rows that make it: those with a non-zero multiplier (> DUAL_TOL of the
      largest) in the face's support LP.
    bounded: False when some direction is never stopped; the set is then clipped by |f_k| <= box and
      box_faces marks the faces that are the box's, not a limit's. box: that half-size [N], or None.
    status: 'ok'; 'empty' (no force is compensable: the nominal share breaks a limit);
      'degenerate' (the set is flat: vertices are support points, no faces); 'timeout' (not finished:
      the hull so far, every face uncertified, ``certified`` False); 'solver_failed' (HiGHS could not
      solve a support LP, or MAX_POLYTOPE_LPS ran out: the hull so far, uncertified, as on timeout).
    lps: support LPs solved.
    message: why status is 'solver_failed' ('' otherwise).
    """

    vertices: np.ndarray
    A: np.ndarray
    b: np.ndarray
    face_vertices: tuple[tuple[int, ...], ...]
    face_rows: tuple[tuple[str, ...], ...]
    bounded: bool
    box: float | None
    box_faces: tuple[bool, ...]
    status: str
    lps: int
    certified: bool = True
    message: str = ""

    def capacity(self, directions: np.ndarray) -> np.ndarray:
        """s_full along each force direction (n, 3) from the faces: min over faces of b / (A u) [N].

        Valid when the origin is inside (status 'ok'); inf where no face is ahead of u. On a clipped
        (unbounded) set a ray that leaves through a box face reads the box: ``CapacityModel.evaluate``
        decides those by an LP.
        """
        u = _unit_rows(np.asarray(directions, dtype=float), 3)
        au = self.A @ u.T  # (f, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(au > 1e-15, self.b[:, None] / au, np.inf)
        return ratio.min(axis=0) if len(self.b) else np.full(len(u), np.inf)


def least_capacity(poly: Polytope) -> tuple[float, np.ndarray, tuple[str, ...]]:
    """The least s_full over every force direction, exactly: (s [N], the unit direction (3,), the rows).

    With the origin inside (status 'ok', nominal feasible) it is the distance to the nearest face
    (the normals are unit), attained along that face's normal. Box faces are left out (inf if no other).
    """
    if poly.status != "ok":
        raise ValueError(f"polytope: status {poly.status!r}; the least capacity needs a finished polytope")
    real = [j for j in range(len(poly.b)) if not poly.box_faces[j]]
    if not real:
        return math.inf, np.zeros(3), ()
    j = min(real, key=lambda k: poly.b[k])
    return float(poly.b[j]), poly.A[j].copy(), poly.face_rows[j]


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly on the sphere (the golden-angle spiral), deterministic."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n_directions: {n!r}; an integer >= 1 expected")
    i = np.arange(n, dtype=float)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _unit_rows(d: np.ndarray, width: int | None = None) -> np.ndarray:
    """Rows of ``d`` scaled to unit length; ValueError naming 'directions' for zero or non-finite rows."""
    if d.ndim == 1:
        d = d[None, :]
    if d.ndim != 2 or d.shape[1] not in ((width,) if width else (3, 6)):
        want = f"(n, {width})" if width else "(n, 3) or (n, 6)"
        raise ValueError(f"directions: shape {d.shape}; expected {want}")
    if not np.isfinite(d).all():
        raise ValueError("directions: contains NaN or infinity")
    norm = np.linalg.norm(d, axis=1)
    bad = np.flatnonzero(norm <= 1e-12)
    if len(bad):
        raise ValueError(f"directions.{int(bad[0])}: a zero vector has no direction")
    return d / norm[:, None]


def _arm_index(request: AllocationRequest, disturbed) -> int:
    names = [a.name or f"arm{i + 1}" for i, a in enumerate(request.arms)]
    if isinstance(disturbed, bool) or disturbed is None:
        raise RequestError("disturbed", "give the disturbed arm's index (0-based) or name")
    if isinstance(disturbed, (int, np.integer)):
        if not 0 <= disturbed < len(names):
            raise RequestError("disturbed", f"arm index {int(disturbed)} out of range (0 to {len(names) - 1})")
        return int(disturbed)
    if disturbed in names:
        return names.index(disturbed)
    raise RequestError("disturbed", f"no arm named {disturbed!r}; arms: {', '.join(names)}")


class CapacityModel:
    """The capacity problem of one request structure, built once and evaluated for many directions.

    request: an AllocationRequest (or its dict); arm ``disturbed`` (index, 0-based, or name) takes
      F_d^ext = s u and its own ``disturbance`` is ignored; the other arms may carry none. The request's
      limits (torque, internal, any other rows of its Allocator) all apply; ``alpha`` must be null.
    solver: 'highs' for the LPs (HiGHS through the highspy bindings SciPy ships; see the module doc).
    time_limit_s: default bound for each ``evaluate`` / ``polytope`` / ``force_polytope`` call [s];
      None: none (a ``deadline`` given to a call overrides it).

    Raises RequestError naming the field for requests that cannot define a capacity.
    Holds warm state (the Allocator): one per thread.
    """

    def __init__(self, request: AllocationRequest | dict, disturbed: int | str, *, solver: str = "highs",
                 time_limit_s: float | None = None):
        if isinstance(request, dict):
            request = AllocationRequest.model_validate(request)
        if solver not in SOLVERS:
            raise RequestError("solver", f"unknown LP solver {solver!r}; available: {', '.join(SOLVERS)}")
        if time_limit_s is not None and not (time_limit_s > 0 and math.isfinite(time_limit_s)):
            raise RequestError("time_limit_ms", f"{time_limit_s!r} s; a finite number > 0 expected")
        if request.alpha is not None:
            raise RequestError("alpha", "capacity chooses alpha itself (1 for s_full, any for s_any); "
                               "leave alpha null")
        if request.method != "qp":
            raise RequestError("method", "capacity is defined by the QP's limits; use 'qp'")
        self.request = request
        self.solver = solver
        self.time_limit_s = time_limit_s
        self.disturbed = d = _arm_index(request, disturbed)
        resolved = resolve(request)
        configs, grasps, disturbances = resolved.configs, resolved.grasps, resolved.disturbances
        for i in range(len(configs)):
            if i != d and np.any(disturbances[i]):
                raise RequestError(f"arms.{i}.disturbance", "capacity puts the disturbance on the disturbed "
                                   f"arm ({configs[d].name}) alone; remove this arm's disturbance")
        own = request.arms[d].compensates
        configs[d] = replace(configs[d], compensates=bool(own) if own is not None else False)
        if not any(c.compensates for c in configs):
            raise RequestError("disturbed", f"no arm compensates {configs[d].name}'s disturbance (every arm "
                               "has compensates false); nothing can be compensated")
        self.arm_names = tuple(c.name for c in configs)
        self.allocator: Allocator = allocator_for(request.model_copy(update={"time_limit_ms": None}), configs)
        self._args = (wrench_vector(request.desired_wrench), grasps, resolved.jacobians, resolved.biases,
                      rotation_from_quaternion(request.object_orientation))
        self._grasps = grasps
        self._polytope: Polytope | None = None
        self._polytope_deadline = -math.inf
        self._setup()

    # -- the affine structure --------------------------------------------------------------------

    def _build(self, f_ext6: np.ndarray):
        f_o, grasps, jac, bias, rot = self._args
        dist = np.zeros((len(self.arm_names), 6))
        dist[self.disturbed] = f_ext6
        try:
            with np.errstate(all="ignore"):
                return self.allocator.build(f_o, grasps, dist, jac, bias, rot)
        except ValueError as exc:
            raise RequestError("(request)", str(exc)) from None

    def _setup(self):
        p0 = self._build(np.zeros(6))
        names = p0.row_names
        L, c0 = p0.L.copy(), p0.c.copy()
        n_rows, p = len(names), p0.B.shape[1]
        dc = np.zeros((n_rows, 6))
        lb = np.zeros((n_rows, 6, p))  # L B(e_k)
        for k in range(6):
            pk = self._build(np.eye(6)[k])
            # rows affine in F^ext: L must not change with it (every kind so far: torque, internal, contact)
            if not (np.allclose(pk.L, L, rtol=1e-12, atol=1e-12) and np.allclose(pk.f0, p0.f0, rtol=1e-12, atol=1e-12)):
                raise RequestError("(request)", "a limit's coefficients on F depend on the disturbance; "
                                   "capacity needs rows affine in F^ext")
            dc[:, k] = pk.c - c0
            lb[:, k, :] = L @ pk.B
        sc = p0.scale
        self.row_names = names
        self.p = p
        self.ny = p0.Z.shape[1]
        y_scale = p0.y_scale
        # y's own bounds (free internal wrenches; lambda >= 0 for an arm that presses, Allocator.press)
        self._ylo, self._yhi = np.asarray(p0.lb[: self.ny], dtype=float), np.asarray(p0.ub[: self.ny], dtype=float)
        self._lower, self._upper, self._scale = p0.lower, p0.upper, sc
        # every quantity per unit of row scale ("fraction of the limit")
        self._v0 = (L @ p0.f0 + c0) / sc  # (n,) the nominal rows
        self._lz = (L @ p0.Z) * (y_scale / sc[:, None])  # (n, ny)
        self._dc = dc / sc[:, None]  # (n, 6): c's coefficients on F_d^ext
        self._lb = lb / sc[:, None, None]  # (n, 6, p): coefficients of beta, per component of u
        self._full = self._dc + self._lb.sum(axis=2)  # (n, 6): alpha = 1 (beta = s per axis)
        self._up = np.isfinite(p0.upper)
        self._lo = np.isfinite(p0.lower)
        self._hi = np.where(self._up, p0.upper / sc, np.inf)
        self._lw = np.where(self._lo, p0.lower / sc, -np.inf)
        self._src = np.concatenate([np.flatnonzero(self._up), np.flatnonzero(self._lo)])  # LP row -> limit row
        self._lps: dict[str, _WarmLP] = {}
        # each LP row's norm over every column any LP may give it (y, s_full's, s_any's): the LPs' fixed row
        # scale, whatever direction a column holds
        self._row_norm = np.linalg.norm(self._side(np.column_stack(
            [self._lz, self._full, self._dc, self._lb.reshape(len(self._v0), 6 * p)])), axis=1)
        over = np.maximum(self._v0 - self._hi, self._lw - self._v0)
        self.nominal_feasible = bool(np.all(over <= NOMINAL_TOL))

    # -- per direction ------------------------------------------------------------------------------

    def _deadline(self, deadline: float | None) -> float | None:
        if deadline is not None:
            return deadline
        return None if self.time_limit_s is None else time.perf_counter() + self.time_limit_s

    def evaluate(self, directions: np.ndarray, *, s_any: bool = True, method: str = "auto",
                 deadline: float | None = None, row_cost: float = 0.0) -> list[DirectionCapacity]:
        """Capacity along each direction: (n, 6) or (n, 3) force-only, any length (made unit).

        s_any: compute s_any (an LP per direction); False: nan, s_full alone (faster).
        method: how s_full is found. 'auto': the ratio test when y is empty; else, for force-only
          directions, the force polytope's faces (s_full = min b_r / (A_r u)) when the model's polytope
          is built (``polytope()``) or there are POLYTOPE_DIRECTIONS or more of them; else an LP each.
          'lp': an LP for every direction.
        deadline: absolute time.perf_counter() [s] (default: now + time_limit_s); directions not
          reached by then come back with status 'timeout'.
        row_cost: the caller's cost [s] of using one direction's result after this returns: the work stops
          that much per direction done before the deadline, so that the caller, too, is done by then.
        """
        if method not in ("auto", "lp"):
            raise ValueError(f"method: unknown {method!r}; 'auto' or 'lp'")
        u = _unit_rows(np.asarray(directions, dtype=float))
        if u.shape[1] == 3:
            u = np.hstack([u, np.zeros((len(u), 3))])
        out = self._reached(u, s_any, method, self._deadline(deadline), row_cost)
        return out + [DirectionCapacity(u[j], math.nan, math.nan, (), "timeout", method="")
                      for j in range(len(out), len(u))]

    def _reached(self, u, s_any, method, deadline, row_cost) -> list[DirectionCapacity]:
        """``evaluate`` on unit 6-D directions, up to the first one the deadline leaves undone."""
        n = len(u)
        bulk = None if deadline is None else deadline - row_cost * n  # the bulk phase may do every direction
        s_full = np.full(n, np.nan)
        binding: list = [None] * n
        how = ["lp"] * n
        status = "ok" if self.nominal_feasible else "nominal_infeasible"
        try:
            if method == "auto" and self.ny == 0:
                s_full[:], binding[:] = self._ratio(u, bulk)
                how = ["ratio_test"] * n
            elif method == "auto" and self.nominal_feasible:
                force = np.flatnonzero(~u[:, 3:].any(axis=1))
                # the polytope costs a few hundred support LPs: worth it for many directions, or once built
                if len(force) >= POLYTOPE_DIRECTIONS or (self._polytope is not None and self._polytope.status == "ok"):
                    sf, bf, ok = self._from_polytope(u[force, :3], bulk)
                    for j, i in enumerate(force.tolist()):
                        if ok[j]:
                            s_full[i], binding[i], how[i] = sf[j], bf[j], "polytope"
        except CapacityTimeout:
            pass
        out: list[DirectionCapacity] = []
        for i in range(n):
            due = None if deadline is None else deadline - row_cost * i  # i directions done so far
            try:
                if (binding[i] is None or s_any) and due is not None and time.perf_counter() > due:
                    raise CapacityTimeout  # (a direction with nothing left to solve does not read the clock)
                out.append(self._by_lp(u[i], s_full[i], binding[i], how[i], status, s_any, due))
            except CapacityTimeout:
                break
        return out

    def _by_lp(self, u6, s_full, binding, how, status, s_any, deadline) -> DirectionCapacity:
        """One direction's LPs (s_full unless known, s_any if asked); an LP HiGHS cannot solve leaves its
        quantity nan and the direction 'solver_failed', saying which and why."""
        failed = []
        if binding is None:  # (also where a bulk method was cut short by the deadline: then an LP decides)
            how = "lp"
            try:
                s_full, binding = self._lp_full(u6, deadline)
            except LPFailed as exc:
                s_full, binding = math.nan, ()
                failed.append(f"s_full LP: {exc}")
        sa, ba = math.nan, ()
        if s_any:
            try:
                sa, ba = self._lp_any(u6, deadline)
            except LPFailed as exc:
                failed.append(f"s_any LP: {exc}")
        return DirectionCapacity(u6.copy(), float(s_full), float(sa), binding, "solver_failed" if failed else status,
                                 ba, how, "; ".join(failed))

    def polytope(self, deadline: float | None = None) -> Polytope:
        """The force polytope with the default box, computed once per model (see ``force_polytope``)."""
        deadline = self._deadline(deadline)
        # a polytope cut short is tried again only with a later deadline (one query asks with one deadline)
        if self._polytope is None or (self._polytope.status == "timeout" and not _past(deadline)
                                      and (deadline is None or deadline > self._polytope_deadline)):
            self._polytope = force_polytope(self, deadline=deadline)
            self._polytope_deadline = math.inf if deadline is None else deadline
        return self._polytope

    def _from_polytope(self, u3: np.ndarray, deadline):
        """s_full along unit force directions from the polytope's faces; ok False where the polytope
        cannot tell (not finished, or the ray leaves through a box face: then an LP decides)."""
        poly = self.polytope(deadline)
        n = len(u3)
        if poly.status != "ok":
            if poly.status == "timeout":
                raise CapacityTimeout
            return np.full(n, np.nan), [()] * n, np.zeros(n, dtype=bool)
        au = poly.A @ u3.T  # (faces, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(au > 1e-12, poly.b[:, None] / au, np.inf)
        # the origin is inside (nominal feasible) and the (boxed) set is bounded: every ray leaves it
        s = ratio.min(axis=0)
        box = np.array(poly.box_faces, dtype=bool)
        ok = np.ones(n, dtype=bool)
        binding = []
        for j in range(n):
            if _past(deadline, j):  # the rest are left to the per-direction loop, which answers 'timeout'
                ok[j:] = False
                binding += [None] * (n - j)
                break
            hit = np.flatnonzero(ratio[:, j] <= s[j] * (1 + 1e-9))
            ok[j] = not box[hit].any()  # left through the box: the true set may go further
            binding.append(tuple(sorted({r for f in hit.tolist() for r in poly.face_rows[f]})))
        return s, binding, ok

    def _names(self, rows) -> tuple[str, ...]:
        return tuple(self.row_names[r] for r in sorted(set(int(r) for r in rows)))

    def _ratio(self, u: np.ndarray, deadline: float | None = None):
        """s_full for every direction when y is empty: rows v0 + s a within [lw, hi] (exact). Past the
        deadline the remaining directions' binding rows are None (not reached)."""
        a = self._full @ u.T  # (n_rows, n_dir)
        a = np.where(np.abs(a) > ZERO_COEF, a, 0.0)
        v0 = self._v0[:, None]
        # room to each bound; a nominal row at its bound to within NOMINAL_TOL counts as at it
        room_hi = self._hi[:, None] - v0
        room_lo = self._lw[:, None] - v0
        room_hi = np.where((room_hi < 0) & (room_hi >= -NOMINAL_TOL), 0.0, room_hi)
        room_lo = np.where((room_lo > 0) & (room_lo <= NOMINAL_TOL), 0.0, room_lo)
        with np.errstate(divide="ignore", invalid="ignore"):
            # the s at which each row reaches its upper (a > 0) or lower (a < 0) bound
            top = np.where(a > 0, room_hi / a, np.where(a < 0, room_lo / a, np.inf))
            bottom = np.where(a > 0, room_lo / a, np.where(a < 0, room_hi / a, -np.inf))
        top = np.where(np.isnan(top), np.inf, top)
        bottom = np.where(np.isnan(bottom), -np.inf, bottom)
        still = np.maximum(v0 - self._hi[:, None], self._lw[:, None] - v0)  # rows that do not read s
        dead = np.any((a == 0) & (still > NOMINAL_TOL), axis=0)
        s_hi = top.min(axis=0) if len(a) else np.full(u.shape[0], np.inf)
        s_lo = np.maximum(bottom.max(axis=0) if len(a) else -np.inf, 0.0)
        s_full = np.where(dead | (s_hi < s_lo - NOMINAL_TOL) | (s_hi < 0), np.nan, s_hi)
        binding = []
        for j in range(u.shape[0]):
            if _past(deadline, j):
                binding += [None] * (u.shape[0] - j)
                break
            if not math.isfinite(s_full[j]):
                binding.append(())
                continue
            val = self._v0 + s_full[j] * a[:, j]
            slack = np.minimum(self._hi - val, val - self._lw)
            binding.append(self._names(np.flatnonzero((slack <= BINDING_TOL) & (a[:, j] != 0))))
        return s_full, binding

    def _side(self, cols: np.ndarray) -> np.ndarray:
        """Columns on the scaled rows as A x <= b rows: the upper sides, then the lower sides negated."""
        a = np.concatenate([cols[self._up], -cols[self._lo]])
        return np.where(np.abs(a) > ZERO_COEF, a, 0.0)

    def _rhs(self) -> np.ndarray:
        """The room of every A x <= b row at the nominal share (upper sides, then lower sides)."""
        b = np.concatenate([self._hi[self._up] - self._v0[self._up], self._v0[self._lo] - self._lw[self._lo]])
        return np.where((b < 0) & (b >= -NOMINAL_TOL), 0.0, b)  # a nominal row at its bound is at it

    def _lp(self, key: str, cols: np.ndarray, extra: np.ndarray | None, lo, hi) -> _WarmLP:
        """The warm LP ``key`` over the rows lw <= v0 + cols @ x <= hi (+ ``extra`` rows <= 0)."""
        lp = self._lps.get(key)
        if lp is None:
            a, b = self._side(cols), self._rhs()
            if extra is not None:
                a, b = np.vstack([a, extra]), np.concatenate([b, np.zeros(len(extra))])
            rs = self._row_norm if extra is None else np.r_[self._row_norm, np.linalg.norm(extra, axis=1)]
            lp = self._lps[key] = _WarmLP(a, b, np.asarray(lo, dtype=float), np.asarray(hi, dtype=float), rs)
        return lp

    def _stop_names(self, x, dual, slack) -> tuple[str, ...]:
        # at their bound and with a non-zero multiplier: the rows that stop s (an LP vertex can have more
        # rows at their bound than limit s; those are not reported)
        m = len(self._src)
        dual, slack = dual[:m], slack[:m]
        stop = (slack <= BINDING_TOL) & (dual > DUAL_TOL * max(1.0, float(dual.max(initial=0.0))))
        return self._names(self._src[stop])

    def _max_s(self, lp: _WarmLP, deadline) -> tuple[float, tuple[str, ...]]:
        status, x, dual, slack = lp.solve(deadline)
        if status == "unbounded":
            return math.inf, ()
        if status == "infeasible":
            return math.nan, ()
        return float(x[-1]), self._stop_names(x, dual, slack)

    def _lp_full(self, u6: np.ndarray, deadline):
        """s_full by the LP max s over (y, s): lw <= v0 + Lz y + s a(u) <= hi."""
        ny = self.ny
        col = self._full @ u6
        lp = self._lp("full", np.column_stack([self._lz, col]), None,
                      np.r_[self._ylo, 0.0], np.r_[self._yhi, np.inf])
        lp.column(ny, self._side(col[:, None])[:, 0])
        lp.cost(np.r_[np.zeros(ny), 1.0])
        return self._max_s(lp, deadline)

    def _lp_any(self, u6: np.ndarray, deadline):
        """s_any by the LP max s over (y, beta, s): lw <= v0 + Lz y + LB(u) beta + s C u <= hi, 0 <= beta <= s."""
        p, ny = self.p, self.ny
        beta = np.einsum("nkp,k->np", self._lb, u6)
        s_col = self._dc @ u6
        extra = np.zeros((p, ny + p + 1))  # beta_j - s <= 0
        extra[:, ny : ny + p] = np.eye(p)
        extra[:, -1] = -1.0
        lp = self._lp("any", np.column_stack([self._lz, beta, s_col]), extra,
                      np.r_[self._ylo, np.zeros(p + 1)], np.r_[self._yhi, np.full(p + 1, np.inf)])
        for j in range(p):
            lp.column(ny + j, np.r_[self._side(beta[:, j : j + 1])[:, 0], extra[:, ny + j]])
        lp.column(ny + p, np.r_[self._side(s_col[:, None])[:, 0], extra[:, -1]])
        lp.cost(np.r_[np.zeros(ny + p), 1.0])
        return self._max_s(lp, deadline)

    # -- the allocation itself, for a magnitude -----------------------------------------------------

    def alpha(self, directions: np.ndarray, magnitude: float) -> np.ndarray:
        """alpha* of the QP for F_d^ext = magnitude u along each direction ((n, 6) or (n, 3)); nan where
        the QP answers 'infeasible' (or fails). Uses the request's own Allocator (the hot path)."""
        if not (isinstance(magnitude, (int, float, np.floating)) and math.isfinite(magnitude) and magnitude >= 0):
            raise ValueError(f"magnitude: {magnitude!r}; a finite number >= 0 expected [N]")
        u = _unit_rows(np.asarray(directions, dtype=float))
        if u.shape[1] == 3:
            u = np.hstack([u, np.zeros((len(u), 3))])
        f_o, grasps, jac, bias, rot = self._args
        dist = np.zeros((len(self.arm_names), 6))
        out = np.full(len(u), math.nan)
        for i in range(len(u)):
            dist[self.disturbed] = magnitude * u[i]
            with np.errstate(all="ignore"):
                r = self.allocator.allocate(f_o, grasps, dist, jac, bias, rot)
            if r.status == "optimal" and r.alpha is not None:
                out[i] = float(np.min(r.alpha))
        return out

    # -- the force polytope -------------------------------------------------------------------------

    def support(self, n: np.ndarray, box: float | None = None, deadline: float | None = None):
        """max n . f over the force polytope: (value [N], the point f (3,), the rows with a non-zero multiplier);
        value inf (point None) when unbounded, nan when empty."""
        ny = self.ny
        lo = np.r_[self._ylo, np.full(3, -box if box else -np.inf)]
        hi = np.r_[self._yhi, np.full(3, box if box else np.inf)]
        lp = self._lp(f"support{box}", np.column_stack([self._lz, self._full[:, :3]]), None, lo, hi)
        lp.cost(np.r_[np.zeros(ny), np.asarray(n, dtype=float)])
        status, x, dual, slack = lp.solve(deadline)
        if status == "unbounded":
            return math.inf, None, ()
        if status == "infeasible":
            return math.nan, None, ()
        f = x[ny:]
        # the rows with a non-zero multiplier: the limits whose combination makes this support plane
        m = len(self._src)
        dual = dual[:m]
        return float(n @ f), f, self._names(self._src[dual > DUAL_TOL * max(1.0, float(dual.max(initial=0.0)))])


def force_polytope(model: CapacityModel, *, box: float = DEFAULT_BOX, deadline: float | None = None) -> Polytope:
    """The exact set of fully compensable disturbance forces at arm d (see the module doc).

    box: half-size [N] of the box that clips an unbounded set. deadline: absolute perf_counter() [s]
    (default: now + the model's time_limit_s).
    """
    from scipy.spatial import ConvexHull, QhullError

    deadline = model._deadline(deadline)
    fast = _halfspace_polytope(model, box)
    if fast is not None:
        return fast
    lps = 0
    lp_deadline = deadline  # the support LPs stop early enough to hull and assemble what they found

    def support(n, clip):
        nonlocal lps
        lps += 1
        return model.support(n, clip, lp_deadline)

    empty = Polytope(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), (), (), True, None, (), "empty", 0)
    seeds = np.vstack([np.eye(3), -np.eye(3), _unit_rows(np.array(
        [[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=float))])
    clip: float | None = None
    pts = np.zeros((0, 3))
    try:
        while True:  # the seeds' support points; an unbounded one restarts them inside the box
            found = []
            for n in seeds:
                value, f, _ = support(n, clip)
                if math.isnan(value):
                    return replace(empty, lps=lps)
                if math.isinf(value):
                    break
                found.append(f)
            if len(found) == len(seeds):
                break
            clip = box
        pts = np.array(found)
        while True:  # ties can give the seeds coplanar points: probe across their affine hull
            tol = FACET_TOL * max(1.0, float(np.abs(pts).max()))
            centre = pts.mean(axis=0)
            _, sv, vt = np.linalg.svd(pts - centre)
            rank = int(np.sum(sv > tol))
            if rank == 3:
                break
            grew = False
            for d in vt[rank:]:
                for n in (d, -d):
                    value, f, _ = support(n, clip)
                    if value > n @ centre + tol:
                        pts, grew = np.vstack([pts, f]), True
            if not grew:  # the set is flat (or a point): no volume to hull
                return Polytope(_unique(pts, tol), np.zeros((0, 3)), np.zeros(0), (), (), clip is None, clip,
                                (), "degenerate", lps)
        cert_n, cert_b, cert_rows = np.zeros((0, 3)), np.zeros(0), []
        while True:
            t_round = time.perf_counter()
            tol = FACET_TOL * max(1.0, float(np.abs(pts).max()))
            hull = ConvexHull(pts)
            normals, offsets = _merge_planes(hull.equations, tol)
            if deadline is not None:  # finishing (a hull, its faces' vertices) costs about FINISH_ROUNDS rounds
                lp_deadline = deadline - FINISH_ROUNDS * (time.perf_counter() - t_round)
            known = _same_plane(normals, offsets, cert_n, cert_b, tol)
            added = False
            for normal, offset in zip(normals[~known.any(axis=1)], offsets[~known.any(axis=1)]):
                if lps >= MAX_POLYTOPE_LPS:
                    raise LPFailed(f"more than {MAX_POLYTOPE_LPS} support LPs")
                value, f, rows = support(normal, clip)
                if value <= offset + tol:  # the facet supports P: a face of P
                    cert_n, cert_b = np.vstack([cert_n, normal]), np.r_[cert_b, value]
                    cert_rows.append(rows)
                else:  # a point of P beyond this facet: the hull grows
                    pts = np.vstack([pts, f])
                    added = True
            if not added:
                break
        certified = list(zip(cert_n, cert_b, cert_rows))
    except CapacityTimeout:
        return _unfinished(pts, clip, "timeout", lps, "")
    except LPFailed as exc:
        return _unfinished(pts, clip, "solver_failed", lps, f"support LP {lps}: {exc}")
    return _assemble(pts[hull.vertices], certified, clip, "ok", lps, True)


def _unfinished(pts, clip, status, lps, message) -> Polytope:
    """The hull of the support points found so far, every face uncertified."""
    from scipy.spatial import ConvexHull, QhullError

    empty = Polytope(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), (), (), True, None, (), status, lps, False,
                     message)
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return empty
    faces = [(n, b, ()) for n, b in zip(*_merge_planes(hull.equations, FACET_TOL))]
    return replace(_assemble(pts[hull.vertices], faces, clip, status, lps, False), message=message)


def _halfspace_polytope(model: CapacityModel, box: float) -> Polytope | None:
    """The polytope when y is empty: then it is {f : a f <= b} outright (the rows' own half-spaces),
    and qhull's half-space intersection gives its vertices without an LP; each vertex is then solved
    exactly from the planes through it. None where this does not apply (y not empty, the origin not
    strictly inside, or a box plane would be a face): force_polytope's support method decides."""
    from scipy.spatial import HalfspaceIntersection, QhullError

    if model.ny or not model.nominal_feasible:
        return None
    full = model._full[:, :3]  # unrounded (_side drops coefficients below ZERO_COEF, for the ratio test)
    a, b = np.concatenate([full[model._up], -full[model._lo]]), model._rhs()
    norm = np.linalg.norm(a, axis=1)
    live = norm > ZERO_COEF  # a row that does not read f holds at the nominal share (nominal feasible)
    n, off, src = a[live] / norm[live, None], b[live] / norm[live], model._src[live]
    if not len(off) or np.min(off) <= FACET_TOL * max(1.0, float(np.max(off))):
        return None  # the origin on a face (or no face): no interior point for free
    box_n = np.vstack([np.eye(3), -np.eye(3)])
    n, off = np.vstack([n, box_n]), np.concatenate([off, np.full(6, float(box))])
    try:
        hs = HalfspaceIntersection(np.column_stack([n, -off]), np.zeros(3))
    except QhullError:
        return None
    facets = np.asarray(hs.dual_facets) if len({len(f) for f in hs.dual_facets}) == 1 else None
    if facets is None or facets.shape[1] != 3 or facets.max() >= len(src):
        return None  # a box plane bounds the set (unbounded, or larger than the box), or a merged facet
    try:  # exact: each vertex solved from the three planes qhull found through it
        points = np.linalg.solve(n[facets], off[facets][:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:
        return None
    tol = FACET_TOL * max(1.0, float(np.abs(points).max()))
    near = np.abs(points[:, None, :] - points[None, :, :]).max(axis=2) <= tol
    vertices = points[~np.triu(near, 1).any(axis=0)]  # the first of each cluster
    real_n, real_off = n[: len(src)], off[: len(src)]
    same = (np.abs(real_n[:, None, :] - real_n[None, :, :]).max(axis=2) < 1e-9) \
        & (np.abs(real_off[:, None] - real_off[None, :]) <= tol)
    carries = np.sum(np.abs(vertices @ real_n.T - real_off) <= tol, axis=0) >= 3
    faces = [(real_n[j], float(real_off[j]), model._names(src[same[j]]))
             for j in np.flatnonzero(carries & ~np.triu(same, 1).any(axis=0))]
    return _assemble(vertices, faces, None, "ok", 0, True)


def _past(deadline: float | None, j: int = 0, every: int = 64) -> bool:
    """The deadline has passed (read every ``every``-th step j of a loop: the clock costs more than a step)."""
    return deadline is not None and j % every == 0 and time.perf_counter() >= deadline


def _unique(pts: np.ndarray, tol: float) -> np.ndarray:
    keep: list[np.ndarray] = []
    for p in pts:
        if not any(np.abs(p - q).max() <= tol for q in keep):
            keep.append(p)
    return np.array(keep).reshape(-1, 3)


def _merge_planes(equations: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """qhull's triangles' planes (n . x + c <= 0) merged into distinct faces: normals (f, 3), offsets (f,)
    with n . x <= b."""
    norm = np.linalg.norm(equations[:, :3], axis=1)
    n, b = equations[:, :3] / norm[:, None], -equations[:, 3] / norm
    group = np.full(len(n), -1)
    keep = []
    for i in range(len(n)):
        if group[i] < 0:
            same = (group < 0) & (np.abs(n - n[i]).max(axis=1) < 1e-9) & (np.abs(b - b[i]) <= tol)
            group[same] = len(keep)
            keep.append(i)
    return n[keep], b[keep]


def _same_plane(n1, b1, n2, b2, tol) -> np.ndarray:
    """(len(n1), len(n2)): plane n1 . x <= b1 is plane n2 . x <= b2 (normals to 1e-9, offsets to tol)."""
    return (np.abs(n1[:, None, :] - n2[None]).max(axis=2, initial=0) < 1e-9) & (np.abs(b1[:, None] - b2[None]) <= tol)


def _assemble(vertices, faces, clip, status, lps, certified) -> Polytope:
    radius = max(1.0, float(np.abs(vertices).max())) if len(vertices) else 1.0
    tol = 1e-7 * radius
    A = np.array([n for n, _, _ in faces]).reshape(-1, 3)
    b = np.array([v for _, v, _ in faces], dtype=float)
    on = np.abs(vertices @ A.T - b) <= tol  # (vertices, faces)
    face_vertices = [_ccw(vertices, np.flatnonzero(on[:, j]), n) for j, n in enumerate(A)]
    box_faces = tuple(bool(clip is not None and np.abs(np.abs(n).max() - 1.0) < 1e-12 and abs(off - clip) <= tol)
                      for n, off in zip(A, b))
    return Polytope(vertices=np.asarray(vertices, dtype=float), A=A, b=b, face_vertices=tuple(face_vertices),
                    face_rows=tuple(tuple(r) for _, _, r in faces), bounded=clip is None, box=clip,
                    box_faces=box_faces, status=status, lps=lps, certified=certified)


def _ccw(vertices: np.ndarray, idx: np.ndarray, normal: np.ndarray) -> tuple[int, ...]:
    """The face's vertex indices ordered counter-clockwise about the outward normal."""
    if len(idx) < 3:
        return tuple(int(i) for i in idx)
    p = vertices[idx]
    centre = p.mean(axis=0)
    e1 = p[0] - centre
    e1 /= np.linalg.norm(e1)
    e2 = np.array([normal[1] * e1[2] - normal[2] * e1[1], normal[2] * e1[0] - normal[0] * e1[2],
                   normal[0] * e1[1] - normal[1] * e1[0]])  # normal x e1 (np.cross costs more than the rest)
    ang = np.arctan2((p - centre) @ e2, (p - centre) @ e1)
    return tuple(int(i) for i in idx[np.argsort(ang)])


def _disturbed_of(request) -> int | str:
    """The request's disturbed arm: ``disturbed``, else the one arm with a disturbance (or with a non-zero one)."""
    if request.disturbed is not None:
        return request.disturbed
    given = [i for i, a in enumerate(request.arms) if a.disturbance is not None]
    hit = [i for i in given if any(request.arms[i].disturbance.force + request.arms[i].disturbance.torque)]
    for candidates in (given, hit):
        if len(candidates) == 1:
            return candidates[0]
    raise RequestError("disturbed", "give the disturbed arm (index or name): " + (
        "no arm has a disturbance" if not given else f"arms {', '.join(map(str, hit or given))} have disturbances"))


def _least(p: Polytope) -> dict:
    if p.status != "ok" or not model_nominal(p):
        return {"least_s_full": None, "least_direction": None, "least_rows": []}
    s, u, rows = least_capacity(p)
    if not math.isfinite(s):
        return {"least_s_full": None, "least_direction": None, "least_rows": []}
    return {"least_s_full": s, "least_direction": [float(x) for x in u], "least_rows": list(rows)}


def model_nominal(p: Polytope) -> bool:
    """The origin (no disturbance) is in the polytope: the nominal share is feasible."""
    return bool(np.all(p.b >= -FACET_TOL * max(1.0, float(np.abs(p.vertices).max(initial=0.0)))))


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _row(r: DirectionCapacity, s_any: bool):
    """One direction's response row."""
    from coopload.service.schemas.capacity import DirectionResult

    return DirectionResult(
        direction=[float(x) for x in r.direction], s_full=_num(r.s_full), s_any=_num(r.s_any) if s_any else None,
        full_unbounded=bool(r.s_full == math.inf), any_unbounded=bool(s_any and r.s_any == math.inf),
        binding=list(r.binding), binding_any=list(r.binding_any), status=r.status, method=r.method or None,
        message=r.message or None)


def _polytope_result(p: Polytope):
    """The polytope's response part."""
    from coopload.service.schemas.capacity import PolytopeFace, PolytopeResult

    faces = [PolytopeFace(normal=[float(x) for x in n], offset=float(o), vertices=list(fv),
                                          rows=list(fr), box=bool(bx))
             for n, o, fv, fr, bx in zip(p.A, p.b, p.face_vertices, p.face_rows, p.box_faces)]
    return PolytopeResult(
        status=p.status, vertices=[[float(x) for x in v] for v in p.vertices], faces=faces, bounded=bool(p.bounded),
        box=None if p.box is None else float(p.box), certified=bool(p.certified), lps=int(p.lps),
        message=p.message or None, **_least(p))


def capacity(request) -> "CapacityResponse":
    """One capacity query (coopload.service.schemas.capacity.CapacityRequest, or a dict of its fields, validated
    as POST /v1/capacity validates its body) -> CapacityResponse.

    The whole query (model, directions, polytope) is bounded by ``time_limit_ms``. Raises RequestError
    naming the field for requests that cannot define a capacity.
    """
    from coopload.service.schemas.capacity import CapacityRequest, CapacityResponse

    request = validated(request, CapacityRequest, "POST /v1/capacity")
    t0 = time.perf_counter()
    d = _disturbed_of(request)
    model = CapacityModel(request, d)
    directions = (np.array([list(v) + [0.0] * (6 - len(v)) for v in request.directions], dtype=float)
                  if request.directions is not None
                  else fibonacci_directions(request.n_directions) if request.n_directions else np.zeros((0, 6)))
    try:
        directions = _unit_rows(directions) if len(directions) else np.zeros((0, 6))
        directions = np.hstack([directions, np.zeros((len(directions), 6 - directions.shape[1]))])
    except ValueError as exc:
        field, _, msg = str(exc).partition(": ")
        raise RequestError(field, msg) from None
    # every row as 'timeout' first: what the time limit leaves undone is answered from these, and building
    # them measures (on this clock, at this load) what building a computed row costs at the end, so the
    # work stops that much per computed direction before the limit
    t_rows = time.perf_counter()
    late = [_row(DirectionCapacity(u, math.nan, math.nan, (), "timeout", method=""), request.s_any)
            for u in directions]
    row_cost = (time.perf_counter() - t_rows) / max(1, len(late))
    deadline = t0 + request.time_limit_ms / 1e3
    poly = None
    if request.polytope:  # first: with internal-wrench freedom the directions then read s_full off it
        bulk = deadline - row_cost * len(directions)  # the polytope may give every direction its s_full
        p = (model.polytope(bulk) if request.box == DEFAULT_BOX
             else force_polytope(model, box=request.box, deadline=bulk))
        poly = _polytope_result(p)  # now, inside the limit: the directions have the time left
    # the directions reached (a prefix); the rest answer from the 'timeout' rows built above
    results = model._reached(directions, request.s_any, "auto", deadline, row_cost) if len(directions) else []
    rows = [_row(r, request.s_any) for r in results] + late[len(results):]
    finite = [r.s_full for r in results if math.isfinite(r.s_full)]
    statuses = ({r.status for r in results} | ({poly.status} if poly is not None else set())
                | ({"timeout"} if len(results) < len(directions) else set()))
    return CapacityResponse(
        status="timeout" if "timeout" in statuses else "incomplete" if "solver_failed" in statuses else "complete",
        disturbed=model.arm_names[model.disturbed],
        nominal_feasible=model.nominal_feasible, lp_solver=f"{model.solver} {highs_version()}", directions=rows,
        min_s_full=min(finite) if finite else None, polytope=poly, time_us=(time.perf_counter() - t0) * 1e6)


__all__ = ["DirectionCapacity", "CapacityModel", "Polytope", "fibonacci_directions", "force_polytope",
           "least_capacity",
           "CapacityTimeout", "LPFailed", "capacity", "highs_version", "BINDING_TOL", "DEFAULT_BOX",
           "POLYTOPE_DIRECTIONS", "SOLVERS"]

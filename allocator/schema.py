"""Request and response schema: one for the Python API, the CLI and HTTP.

Units are SI (m, N, N*m, rad, s). Unless a field says otherwise, vectors are in
world axes. A wrench is {"force": [fx, fy, fz], "torque": [tx, ty, tz]}, the
torque taken about the wrench's own point of application.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .robot import ROBOTS
from .solvers import DEFAULT_SOLVER, SOLVER_NAMES

MAX_ARMS = 16
MAX_JOINTS = 64
#: Largest magnitude accepted for any number (SI units). Far past any physical
#: cooperative-manipulation value, and small enough that every product the
#: allocator forms stays finite, so a request can never overflow to inf/NaN.
MAX_ABS = 1e6
#: Limits (torque and internal bounds) lie in [MIN_LIMIT, MAX_LIMIT].
MIN_LIMIT, MAX_LIMIT = 1e-6, 1e9
#: Longest time limit a request may ask for [ms].
MAX_TIME_LIMIT_MS = 60_000.0

Finite = Annotated[float, Field(ge=-MAX_ABS, le=MAX_ABS, allow_inf_nan=False)]
Positive = Annotated[float, Field(ge=1e-6, le=MAX_ABS, allow_inf_nan=False)]
Limit = Annotated[float, Field(ge=MIN_LIMIT, le=MAX_LIMIT, allow_inf_nan=False)]
Unit = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
#: Results are finite but not bounded (a wrench of the solution may exceed MAX_ABS).
Real = Annotated[float, Field(allow_inf_nan=False)]
RealVec3 = Annotated[list[Real], Field(min_length=3, max_length=3)]
Quat = Annotated[list[Finite], Field(min_length=4, max_length=4)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Wrench(Strict):
    """A wrench: force [N] and torque [N*m], in the frame stated by its field."""

    force: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="Force [N], (x, y, z).")
    torque: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                         description="Torque [N*m], (x, y, z), about the wrench's point of application.")


class ResultWrench(Strict):
    """A wrench in a result: force [N] and torque [N*m], in the frame stated by its field."""

    force: RealVec3 = Field(description="Force [N], (x, y, z).")
    torque: RealVec3 = Field(description="Torque [N*m], (x, y, z), about the wrench's point of application.")


def _unit_quaternion(v: list[float]) -> list[float]:
    if sum(c * c for c in v) < 1e-12:
        raise ValueError("quaternion must be non-zero (w, x, y, z)")
    return v


class Pose(Strict):
    """A rigid transform: position [m] and orientation quaternion (w, x, y, z)."""

    position: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="Translation [m].")
    orientation: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
                              description="Rotation as a quaternion (w, x, y, z); normalised before use.")

    _check_quat = field_validator("orientation")(_unit_quaternion)


class Share(Strict):
    """Load-share weights of one arm: W = blockdiag(mass I3, inertia I3)."""

    mass: Positive = Field(1.0, description="Force share weight m_i (1e-6 to 1e6, dimensionless).")
    inertia: Positive = Field(1.0, description="Torque share weight j_i (1e-6 to 1e6, dimensionless).")


class LimitVector(Strict):
    """Per-component bounds on the internal wrench, object axes; null = no bound."""

    force: Annotated[list[Limit | None], Field(min_length=3, max_length=3)] | Limit | None = Field(
        None, description="|internal force| bound per object axis [N]: 3 numbers (null = none) or one for all.")
    torque: Annotated[list[Limit | None], Field(min_length=3, max_length=3)] | Limit | None = Field(
        None, description="|internal torque| bound per object axis [N*m]: 3 numbers (null = none) or one for all.")


class ArmRequest(Strict):
    """One arm: where it grasps, what disturbs it, and its joint-space model.

    Give either an explicit model (``jacobian`` + ``bias``) or a bundled robot
    (``robot`` + ``q``); not both. Without either, torques are not computed.
    """

    name: str | None = Field(None, min_length=1, max_length=64,
                             description="Arm name used in results and limit names; default arm1, arm2, ...")
    grasp: Vec3 | None = Field(None, description="r_i: object COM to grasp point [m], world axes. "
                               "Required unless the arm gives a robot model (then from forward kinematics).")
    disturbance: Wrench | None = Field(None, description="F_i^ext: the collision's equivalent wrench at this "
                                       "arm's grasp point, world axes [N, N*m].")
    compensates: bool | None = Field(None, description="May this arm carry compensation? Default: false if "
                                     "the arm is disturbed (non-zero disturbance), true otherwise.")
    share: Share = Field(default_factory=Share, description="Load-share weights (default 1, 1: G^+).")
    jacobian: Annotated[list[Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)]],
                        Field(min_length=6, max_length=6)] | None = Field(
        None, description="J_i, 6 x n: grasp-point Jacobian, world-aligned axes (rows vx vy vz wx wy wz).")
    bias: Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)] | None = Field(
        None, description="b_i, n: gravity + Coriolis joint torques [N*m], so tau = J^T F + b.")
    torque_limit: Annotated[list[Limit | None], Field(min_length=1, max_length=MAX_JOINTS)] | None = Field(
        None, description="|tau_j| bound per joint [N*m] (null = none). Robot arms default to the ratings.")
    robot: Literal[tuple(ROBOTS)] | None = Field(None, description="Bundled robot model name (GET /v1/robots).")
    q: Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)] | None = Field(
        None, description="Joint positions [rad] (robot arms).")
    dq: Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)] | None = Field(
        None, description="Joint velocities [rad/s] (robot arms); default zero.")
    base: Pose | None = Field(None, description="Robot base pose in the world (robot arms); default identity.")
    tool: Pose | None = Field(None, description="Grasp frame relative to the flange (robot arms); default identity.")

    @model_validator(mode="after")
    def _consistent(self):
        robot_fields = [f for f in ("robot", "q", "dq", "base", "tool") if getattr(self, f) is not None]
        explicit = [f for f in ("jacobian", "bias") if getattr(self, f) is not None]
        if robot_fields and explicit:
            raise ValueError(f"give either the robot-model fields ({', '.join(robot_fields)}) or an explicit "
                             f"model ({', '.join(explicit)}), not both")
        if robot_fields:
            if self.robot is None or self.q is None:
                raise ValueError("a robot-model arm needs both 'robot' and 'q'")
            if self.grasp is not None:
                raise ValueError("'grasp' comes from forward kinematics for a robot-model arm; omit it")
            return self
        if self.grasp is None:
            raise ValueError("'grasp' is required (or give a robot model with 'robot' and 'q')")
        if (self.jacobian is None) != (self.bias is None):
            raise ValueError("'jacobian' and 'bias' go together")
        if self.jacobian is not None:
            n = len(self.jacobian[0])
            if any(len(row) != n for row in self.jacobian):
                raise ValueError(f"'jacobian' rows differ in length; all 6 must have n = {n} entries")
            if len(self.bias) != n:
                raise ValueError(f"'bias' has {len(self.bias)} entries; the jacobian has n = {n} columns")
            if self.torque_limit is not None and len(self.torque_limit) != n:
                raise ValueError(f"'torque_limit' has {len(self.torque_limit)} entries; n = {n} joints")
        elif self.torque_limit is not None:
            raise ValueError("'torque_limit' needs a joint model ('jacobian' + 'bias', or 'robot' + 'q')")
        return self


class AllocationRequest(Strict):
    """Allocate a desired object wrench to K arms, compensating disturbances."""

    method: Literal["qp", "analytic"] = Field("qp", description="'qp': largest alpha within the limits; "
                                              "'analytic': the paper's F = G^W F_o^d + alpha N.")
    solver: str = Field(DEFAULT_SOLVER, description=f"QP backend: one of {', '.join(SOLVER_NAMES)}.")
    desired_wrench: Wrench = Field(default_factory=Wrench, description="F_o^d at the object COM, world axes.")
    object_orientation: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
                                     description="Object orientation in the world, quaternion (w, x, y, z).")
    object_position: Vec3 | None = Field(None, description="Object COM in the world [m]; required when an arm "
                                         "gives a robot model (its grasp follows from forward kinematics).")
    alpha: Unit | Annotated[list[Unit], Field(min_length=6, max_length=6)] | None = Field(
        None, description="Compensation factor in [0, 1] (6 per object axis in per_axis mode). "
        "null: 1 for 'analytic', optimised for 'qp'; a number fixes it for both.")
    alpha_mode: Literal["scalar", "per_axis"] = Field("scalar", description="One alpha, or one per object "
                                                      "axis (force x y z, torque x y z).")
    internal_limit: LimitVector | None = Field(None, description="Bound on each arm's internal wrench, "
                                               "object axes (QP constraint; reported for analytic).")
    time_limit_ms: Annotated[float, Field(gt=0, le=MAX_TIME_LIMIT_MS, allow_inf_nan=False)] | None = Field(
        None, description="Time limit for this allocation [ms], solver stages included (QP only). Backends "
        "with a native limit (osqp, clarabel, casadi) stop at it; for every backend the allocator's time is "
        "checked after the solve. If it was exceeded the status is 'timeout' and the wrenches are the "
        "fallback (nominal share, alpha = 0 or the fixed alpha).")
    arms: Annotated[list[ArmRequest], Field(min_length=1, max_length=MAX_ARMS)] = Field(
        description=f"The arms holding the object (1 to {MAX_ARMS}).")

    @field_validator("solver")
    @classmethod
    def _known_solver(cls, v: str) -> str:
        if v not in SOLVER_NAMES:
            raise ValueError(f"unknown solver {v!r}; available: {', '.join(SOLVER_NAMES)}")
        return v

    _check_quat = field_validator("object_orientation")(_unit_quaternion)

    @model_validator(mode="after")
    def _consistent(self):
        if isinstance(self.alpha, list) and self.alpha_mode != "per_axis":
            raise ValueError("alpha is a list of 6 only in alpha_mode 'per_axis'")
        if any(a.robot for a in self.arms) and self.object_position is None:
            raise ValueError("'object_position' is required when an arm gives a robot model")
        names = [a.name for a in self.arms if a.name]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"arm names must be unique; repeated: {', '.join(dupes)}")
        return self


class LimitExcess(Strict):
    """One limit that is exceeded (or must give way), with its bound and the excess."""

    name: str = Field(description="Limit name, e.g. 'arm2.torque[3]' or 'arm1.internal.force[0]' "
                      "(0-based joint or object-axis index).")
    limit: float = Field(description="The bound [N*m for torques, N or N*m for internal wrenches].")
    value: float | None = Field(None, description="The value at the returned solution, same unit.")
    excess: float = Field(description="How far |value| is past the limit, same unit (>= 0).")


class ArmResult(Strict):
    """One arm's share of the allocation: its wrench, torques and internal wrench."""

    name: str = Field(description="Arm name.")
    grasp: RealVec3 = Field(description="r_i used: COM to grasp point [m], world axes.")
    wrench: ResultWrench = Field(description="F_i: wrench the end effector applies to the object at the grasp "
                           "point, world axes.")
    analytic_wrench: ResultWrench = Field(description="F_a,i(alpha): the paper's analytic wrench at the same alpha.")
    torque: list[float] | None = Field(description="tau_i = J_i^T F_i + b_i [N*m]; null without a joint model.")
    internal_wrench: ResultWrench = Field(description="This arm's block of (I - G^W G)(F + F^ext), object axes.")


class AllocationResponse(Strict):
    """The allocation: status, alpha, per-arm wrenches and torques, the object wrench and the limits."""

    status: Literal["optimal", "infeasible", "solver_failed", "timeout"] = Field(
        description="'optimal'; 'infeasible': no alpha >= 0 meets the limits (see conflicts); "
        "'solver_failed' or 'timeout': the backend gave no acceptable answer.")
    method: str = Field(description="'qp' or 'analytic'.")
    solver: str | None = Field(description="Backend used (null for analytic).")
    alpha: float | list[float] = Field(description="Compensation factor used (6 in per_axis mode).")
    arms: list[ArmResult] = Field(description="Per-arm results, in request order.")
    object_wrench: ResultWrench = Field(description="G (F + F^ext): net wrench on the object at the COM, world axes.")
    residual: ResultWrench = Field(description="object_wrench - desired_wrench, world axes.")
    active_limits: list[str] = Field(description="Limits at their bound (optimal), or in conflict (infeasible).")
    conflicts: list[LimitExcess] = Field(default_factory=list, description="Infeasible: limits that must "
                                         "give way, and by how much, in the least-violation (L1) sense.")
    violations: list[LimitExcess] = Field(default_factory=list, description="Limits the returned wrenches "
                                          "exceed (possible for 'analytic').")
    max_limit_ratio: float = Field(description="max |value| / limit over all limits (<= 1 means within).")
    solve_time_us: float = Field(description="Allocator time for this request [us], Python API side.")
    iterations: int = Field(description="Solver iterations (both stages).")
    frame: str = Field("world", description="Axes of wrenches and grasps ('world'); internal wrenches are "
                       "in object axes.")


# -- comparison of the analytic allocation with the QP (POST /v1/compare) ------------------


class Norms(Strict):
    """Euclidean norms of a wrench's two parts."""

    force: float = Field(description="|force| [N].")
    torque: float = Field(description="|torque| [N*m].")


class AlphaPair(Strict):
    """alpha of each method (6 per object axis in per_axis mode, dimensionless, in [0, 1])."""

    analytic: float | list[float] = Field(description="alpha of the analytic allocation (the request's, "
                                          "default 1).")
    qp: float | list[float] = Field(description="alpha of the QP (the largest the limits allow, or the "
                                    "request's when it fixes alpha).")


class WrenchPair(Strict):
    """One wrench per method, world axes, at the object COM."""

    analytic: ResultWrench = Field(description="Analytic allocation's value [N, N*m], world axes, at the COM.")
    qp: ResultWrench = Field(description="QP's value [N, N*m], world axes, at the COM.")


class NormsPair(Strict):
    """Norms of one wrench per method."""

    analytic: Norms = Field(description="Analytic allocation [N, N*m].")
    qp: Norms = Field(description="QP [N, N*m].")


class ArmDifference(Strict):
    """How the QP's wrench for one arm differs from the analytic one."""

    name: str = Field(description="Arm name.")
    wrench: ResultWrench = Field(description="F_i(QP) - F_i(analytic): at the grasp point, world axes [N, N*m].")
    norms: Norms = Field(description="Norms of that difference [N, N*m].")


class Comparison(Strict):
    """The differences between the analytic allocation and the QP on one request."""

    analytic_violations: list[LimitExcess] = Field(
        description="Limits the analytic allocation violates, with its value and the excess over the limit "
        "(N*m for torques; N or N*m, object axes, for internal wrenches). Empty when it is within all.")
    analytic_max_limit_ratio: float = Field(description="max |value| / limit of the analytic allocation "
                                            "(> 1: it violates a limit; dimensionless).")
    qp_max_limit_ratio: float = Field(description="max |value| / limit of the QP (<= 1 when optimal).")
    alpha: AlphaPair = Field(description="alpha used by each method.")
    wrench_difference: list[ArmDifference] = Field(description="Per arm, QP minus analytic, in request order.")
    residual: WrenchPair = Field(description="Residual disturbance on the object for each method: "
                                 "G (F + F^ext) - F_o^d at the COM, world axes [N, N*m]; zero when the "
                                 "disturbance is fully compensated.")
    residual_norm: NormsPair = Field(description="Norms of those residuals [N, N*m].")


class CompareResponse(Strict):
    """The analytic allocation (alpha from the request, default 1) and the QP on the same request."""

    analytic: AllocationResponse = Field(description="The request solved with method 'analytic'.")
    qp: AllocationResponse = Field(description="The request solved with method 'qp' (alpha optimised "
                                   "unless the request fixes it).")
    differences: Comparison = Field(description="What the QP changes, and which limits the analytic "
                                    "allocation breaks.")

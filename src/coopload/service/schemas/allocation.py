"""Request and response schema: one for the Python API, the CLI and HTTP.

Units are SI (m, N, N*m, rad, s). Unless a field says otherwise, vectors are in
world axes. A wrench is {"force": [fx, fy, fz], "torque": [tx, ty, tz]}, the
torque taken about the wrench's own point of application.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Annotated, Literal

from pydantic import (AfterValidator, ConfigDict, Discriminator, Field, Tag, ValidationInfo,
                      ValidatorFunctionWrapHandler, WithJsonSchema, field_validator, model_validator)
import numpy as np
from pydantic_core import PydanticCustomError, ValidationError

from coopload.core.grasp import rotation_from_quaternion
from coopload.core.object import (box_inertia, cylinder_inertia, inertia_problem, object_wrench,
                                  principal_inertia)

from coopload.robots.library import NAME_PATTERN, bundled, pinocchio_model
from coopload.service.schemas.common import (MAX_ABS, MAX_LIMIT, MAX_POSITION, MIN_LIMIT, Finite, Limit, Strict,
                                             Vec3)
from coopload.service.schemas.limits import MAX_LIMITS, Contact, LimitSpec
from coopload.core.solvers import DEFAULT_SOLVER, SOLVER_NAMES

# the numeric bounds (coopload/bounds.py), re-exported: the schema's fields are built from them
from coopload.bounds import (MAX_ABS, MAX_ARMS, MAX_JOINTS, MAX_LIMIT, MAX_POSITION, MAX_SHARE,
                             MAX_TIME_LIMIT_MS, MIN_LIMIT, MIN_SHARE, MIN_TIME_LIMIT_MS)


@lru_cache(maxsize=1)
def robot_joints() -> dict[str, int]:
    """Joints of each bundled robot (the length of its q, dq and torque_limit), built at first use (not
    at import: that builds every bundled robot's Pinocchio model). Registered robots are checked when a
    request is resolved (coopload/service/allocate.py)."""
    return {name: bundled_joint_count(name) for name in bundled()}


_JOINT_COUNTS: dict[str, int] = {}  # bundled names only: a request's names never grow it


def bundled_joint_count(name: str) -> int | None:
    """The bundled robot ``name``'s joint count (its model built at first use), None for other names."""
    n = _JOINT_COUNTS.get(name)
    if n is None:
        desc = bundled().get(name)
        if desc is None:
            return None
        n = _JOINT_COUNTS[name] = int(pinocchio_model(desc).nv)
    return n


@lru_cache(maxsize=1)
def robot_position_limits() -> dict[str, list[tuple[float, float]]]:
    """Position limits [rad or m] of each bundled robot's joints (lower, upper), for the schema's q:
    the service refuses q past them (coopload.robots.kinematics.ArmKinematics.joints_past_limits)."""
    return {name: [(float(lo), float(hi)) for lo, hi in zip(pinocchio_model(d).lowerPositionLimit,
                                                            pinocchio_model(d).upperPositionLimit)]
            for name, d in bundled().items()}


#: Heaviest tool an arm may carry [kg].
MAX_TOOL_MASS = 1000.0
#: Farthest a robot-model arm's grasp point may lie from the object's COM before a warning [m]: half
#: the length of a large hand-carried object (the paper's rod: 0.25 m).
DEFAULT_GRASP_DISTANCE = 0.5

ShareWeight = Annotated[float, Field(ge=MIN_SHARE, le=MAX_SHARE, allow_inf_nan=False)]
Unit = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
Coordinate = Annotated[float, Field(ge=-MAX_POSITION, le=MAX_POSITION, allow_inf_nan=False)]
Position = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
#: Results are finite but not bounded (a wrench of the solution may exceed MAX_ABS).
Real = Annotated[float, Field(allow_inf_nan=False)]
RealVec3 = Annotated[list[Real], Field(min_length=3, max_length=3)]
Joints = Annotated[list[Finite], Field(min_length=1, max_length=MAX_JOINTS)]
#: max_grasp_distance [m]: positive, at most the largest distance two positions can have.
GraspDistance = Annotated[float, Field(gt=0, le=4 * MAX_POSITION, allow_inf_nan=False)]
JointLimits = Annotated[list[Limit | None], Field(min_length=1, max_length=MAX_JOINTS)]


#: A quaternion whose norm differs from 1 by more than this is normalised with a warning (a typo,
#: or a rotation vector or Euler angles given as a quaternion).
QUATERNION_NORM_TOL = 1e-3


class UnitQuaternion(list):
    """A normalised quaternion (w, x, y, z) that keeps the norm it was given with (``given_norm``)."""

    __slots__ = ("given_norm",)


def _nonzero_quaternion(v: list[float]) -> UnitQuaternion:
    # Scale by the largest component first, so any non-zero finite quaternion normalises
    # (the schema says exactly this: not all four components zero).
    big = max(abs(c) for c in v)
    if big == 0:
        raise PydanticCustomError("quaternion", "quaternion must be non-zero (w, x, y, z)")
    u = [c / big for c in v]
    norm = math.sqrt(sum(c * c for c in u))
    out = UnitQuaternion(c / norm for c in u)
    out.given_norm = norm * big
    return out


def quaternion_warning(field: str, q) -> str | None:
    """A warning when the quaternion at ``field`` was not of unit norm as given; None otherwise."""
    n = getattr(q, "given_norm", 1.0)
    if -QUATERNION_NORM_TOL <= n - 1.0 <= QUATERNION_NORM_TOL:
        return None
    return (f"{field}: quaternion of norm {n:.6g}, normalised before use; a rotation's quaternion has norm 1 "
            "(w, x, y, z): check that it is not a rotation vector, Euler angles or a scaled copy")


#: A quaternion with at least one non-zero component (schema: "contains a number other than 0").
Quat = Annotated[list[Finite], Field(min_length=4, max_length=4, json_schema_extra={"contains": {"not": {"const": 0}}}),
                 AfterValidator(_nonzero_quaternion)]


class Wrench(Strict):
    """A wrench: force [N] and torque [N*m], in the frame stated by its field."""

    force: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="Force [N], (x, y, z).")
    torque: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                         description="Torque [N*m], (x, y, z), about the wrench's point of application.")


class ResultWrench(Strict):
    """A wrench in a result: force [N] and torque [N*m], in the frame stated by its field."""

    force: RealVec3 = Field(description="Force [N], (x, y, z).")
    torque: RealVec3 = Field(description="Torque [N*m], (x, y, z), about the wrench's point of application.")


class Pose(Strict):
    """A rigid transform: position [m] and orientation quaternion (w, x, y, z)."""

    position: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                               description=f"Translation [m], each coordinate within +-{MAX_POSITION:g}.")
    orientation: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
                              description="Rotation as a quaternion (w, x, y, z), any non-zero scale; "
                              "normalised before use.")


class Tool(Pose):
    """The grasp frame relative to the flange, and the tool's mass, so that the bias holds its weight."""

    mass: Annotated[float, Field(ge=0, le=MAX_TOOL_MASS, allow_inf_nan=False)] = Field(
        0.0, description=f"Tool mass [kg], 0 to {MAX_TOOL_MASS:g}; its weight joins the bias b.")
    com: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                          description="Tool centre of mass [m], in the tool (grasp) frame.")


#: Heaviest object [kg], largest object dimension [m], largest acceleration [m/s^2, rad/s^2] and angular
#: velocity [rad/s], largest gravity [m/s^2]: bounds that keep m (a - g) and the inertial torque
#: within MAX_ABS.
MAX_OBJECT_MASS = 1e4
MAX_OBJECT_SIZE = 2 * MAX_POSITION
MAX_ACCELERATION = 50.0
MAX_GRAVITY = 50.0
Length = Annotated[float, Field(gt=0, le=MAX_OBJECT_SIZE, allow_inf_nan=False)]
Bounded3 = Annotated[list[Annotated[float, Field(ge=-MAX_ACCELERATION, le=MAX_ACCELERATION, allow_inf_nan=False)]],
                     Field(min_length=3, max_length=3)]
Moment = Annotated[float, Field(ge=0, le=MAX_ABS, allow_inf_nan=False)]


class BoxShape(Strict):
    """A box centred on the shape frame's origin, edges along its axes."""

    size: Annotated[list[Length], Field(min_length=3, max_length=3)] = Field(
        description="Edge lengths (x, y, z) [m], object axes.")


class CylinderShape(Strict):
    """A solid cylinder centred on the shape frame's origin, its axis along z."""

    radius: Length = Field(description="Radius [m].")
    length: Length = Field(description="Length along the object's z axis [m].")


def _one_shape(schema: dict) -> None:
    # exactly one kind, given as an object (the schema states the model's rule)
    for prop in schema["properties"].values():
        branches = [b for b in prop.pop("anyOf", []) if b.get("type") != "null"]
        if branches:
            prop.update(branches[0])
        prop.pop("default", None)
    schema["minProperties"] = schema["maxProperties"] = 1


class Shape(Strict):
    """The object's shape (exactly one kind), for the simulation and the page, and the default inertia."""

    model_config = ConfigDict(json_schema_extra=_one_shape)

    box: BoxShape | None = Field(None, description="A box: {\"size\": [x, y, z]} [m].")
    cylinder: CylinderShape | None = Field(None, description="A cylinder: {\"radius\": r, \"length\": l} [m].")

    @model_validator(mode="after")
    def _one(self):
        if (self.box is None) == (self.cylinder is None):
            raise ValueError("give exactly one shape: {\"box\": {\"size\": [x, y, z]}} or "
                             "{\"cylinder\": {\"radius\": r, \"length\": l}}")
        return self


class PrincipalInertia(Strict):
    """Inertia by principal moments about the COM and the principal axes."""

    moments: Annotated[list[Moment], Field(min_length=3, max_length=3)] = Field(
        description="Principal moments of inertia [kg m^2] about the COM.")
    axes: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0], description="Principal axes in object "
                       "axes, as a rotation quaternion (w, x, y, z); default: the object axes.")


Inertia3x3 = Annotated[list[Annotated[list[Moment | Finite], Field(min_length=3, max_length=3)]],
                       Field(min_length=3, max_length=3)]


class ObjectModel(Strict):
    """The held object as a rigid body (coopload/core/object.py): its weight and inertia give the default
    desired_wrench. object_position is its COM; grasps are measured from the COM."""

    mass: Annotated[float, Field(gt=0, le=MAX_OBJECT_MASS, allow_inf_nan=False)] = Field(
        description=f"Mass [kg], > 0 and at most {MAX_OBJECT_MASS:g}.")
    com: Position = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="COM in the shape's frame, "
                          "object axes [m]: where the shape's centre lies is object_position - R com (the "
                          "object's frame is at its COM, with the shape's axes).")
    inertia: Inertia3x3 | PrincipalInertia | None = Field(
        None, description="Inertia about the COM [kg m^2], object axes: a symmetric positive-definite 3x3, or "
        "{moments, axes}. Default: the shape's, of uniform density (a point mass without a shape).")
    shape: Shape | None = Field(None, description="{\"box\": {\"size\": [x, y, z]}} or {\"cylinder\": "
                                "{\"radius\": r, \"length\": l}} [m]; for the simulation, the page and the "
                                "default inertia.")
    gravity: Annotated[list[Annotated[float, Field(ge=-MAX_GRAVITY, le=MAX_GRAVITY, allow_inf_nan=False)]],
                       Field(min_length=3, max_length=3)] = Field(
        default_factory=lambda: [0.0, 0.0, -9.81], description="Gravity for the object's weight [m/s^2], "
        "world axes; default 9.81 down -z.")

    @field_validator("inertia")
    @classmethod
    def _rigid(cls, v):
        if v is not None:
            problem = inertia_problem(_inertia_matrix(v))
            if problem:
                raise ValueError(f"the inertia {problem}")
        return v

    def inertia_matrix(self) -> np.ndarray:
        """Inertia [kg m^2] about the COM, object axes: the given one, else the shape's (uniform)."""
        if self.inertia is not None:
            return _inertia_matrix(self.inertia)
        if self.shape is None:
            return np.zeros((3, 3))
        if self.shape.box is not None:
            return box_inertia(self.mass, self.shape.box.size)
        return cylinder_inertia(self.mass, self.shape.cylinder.radius, self.shape.cylinder.length)


def _inertia_matrix(v) -> np.ndarray:
    if isinstance(v, PrincipalInertia):
        return principal_inertia(v.moments, rotation_from_quaternion(v.axes))
    return np.array(v, dtype=float)


class Acceleration(Strict):
    """The object's desired motion at its COM, world axes: its feed-forward joins desired_wrench."""

    linear: Bounded3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                             description=f"COM acceleration a [m/s^2], each within +-{MAX_ACCELERATION:g}.")
    angular: Bounded3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                              description=f"Angular acceleration alpha [rad/s^2], each within +-{MAX_ACCELERATION:g}.")
    angular_velocity: Bounded3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                                       description="Angular velocity omega [rad/s] (for omega x I omega), each "
                                       f"within +-{MAX_ACCELERATION:g}.")


#: A desired_wrench given with desired_acceleration must agree with the object's wrench within this
#: (relative to 1 + its norm, in N and N*m).
WRENCH_AGREEMENT = 1e-6


class Share(Strict):
    """Load-share weights of one arm: W = blockdiag(mass I3, inertia I3)."""

    mass: ShareWeight = Field(1.0, description=f"Force share weight m_i ({MIN_SHARE:g} to {MAX_SHARE:g}, "
                              "dimensionless).")
    inertia: ShareWeight = Field(1.0, description=f"Torque share weight j_i ({MIN_SHARE:g} to {MAX_SHARE:g}, "
                                 "dimensionless).")


class LimitVector(Strict):
    """Per-component bounds on the internal wrench, object axes; null = no bound."""

    force: Annotated[list[Limit | None], Field(min_length=3, max_length=3)] | Limit | None = Field(
        None, description="|internal force| bound per object axis [N]: 3 numbers (null = none) or one for all.")
    torque: Annotated[list[Limit | None], Field(min_length=3, max_length=3)] | Limit | None = Field(
        None, description="|internal torque| bound per object axis [N*m]: 3 numbers (null = none) or one for all.")


class _Arm(Strict):
    name: str | None = Field(None, min_length=1, max_length=64,
                             description="Arm name used in results and limit names; default arm1, arm2, ... "
                             "(1-based position). A name that repeats an earlier arm's is reported as "
                             "'<name>#<position>', so results and limit names stay unambiguous.")
    disturbance: Wrench | None = Field(None, description="F_i^ext: the collision's equivalent wrench at this "
                                       "arm's grasp point, world axes [N, N*m].")
    compensates: bool | None = Field(None, description="May this arm carry compensation? Default: false if "
                                     "the arm is disturbed (non-zero disturbance), true otherwise.")
    share: Share = Field(default_factory=Share, description="Load-share weights (default 1, 1: G^+).")
    internal_limit: LimitVector | None = Field(
        None, description="Bound on this arm's internal wrench, object axes; overrides the request's "
        "internal_limit for this arm (default: the request's).")
    contact: Contact | None = Field(None, description="A pad holding the object by friction (its cone rows "
                                    "join the limits, and a rest grip squeezes the object); null: rigid.")


_GRASP = Field(description=f"r_i: object COM to grasp point [m], world axes, each coordinate within "
               f"+-{MAX_POSITION:g}.")


class GraspArm(_Arm):
    """An arm known only by its grasp point: no joint model, so no torques and no torque limits."""

    grasp: Position = _GRASP

    @model_validator(mode="before")
    @classmethod
    def _explain(cls, data):
        if isinstance(data, dict):
            if "torque_limit" in data:
                raise ValueError("'torque_limit' needs a joint model ('jacobian' + 'bias', or 'robot' + 'q')")
            if "grasp" not in data:
                raise ValueError("'grasp' is required (or give a robot model with 'robot' and 'q')")
        return data


def _jacobian_widths(schema: dict) -> None:
    # One branch per joint count n: every Jacobian row, the bias and the torque limits have n entries.
    # (Inside allOf, so client generators read the model as one object, not a union.)
    schema["allOf"] = [{"anyOf": [{"properties": {
        "jacobian": {"items": {"minItems": n, "maxItems": n}},
        "bias": {"minItems": n, "maxItems": n},
        "torque_limit": {"anyOf": [{"type": "array", "minItems": n, "maxItems": n}, {"type": "null"}]}}}
        for n in range(1, MAX_JOINTS + 1)]}]


class JacobianArm(_Arm):
    """An arm with an explicit joint model: tau = J^T F + b, with J 6 x n and b of n entries."""

    model_config = ConfigDict(json_schema_extra=_jacobian_widths)

    grasp: Position = _GRASP
    jacobian: Annotated[list[Joints], Field(min_length=6, max_length=6)] = Field(
        description=f"J_i, 6 x n (n = 1 to {MAX_JOINTS}, the same in every row): grasp-point Jacobian, "
        "world-aligned axes (rows vx vy vz wx wy wz).")
    bias: Joints = Field(description="b_i, n entries: gravity + Coriolis joint torques [N*m], so tau = J^T F + b.")
    torque_limit: JointLimits | None = Field(None, description="|tau_j| bound per joint [N*m], n entries "
                                             "(null = none).")

    @field_validator("jacobian")
    @classmethod
    def _rectangular(cls, v):
        n = len(v[0])
        if any(len(row) != n for row in v):
            raise ValueError(f"'jacobian' rows differ in length ({[len(r) for r in v]}); all 6 must have "
                             f"n = {n} entries")
        return v

    @field_validator("bias", "torque_limit")
    @classmethod
    def _width(cls, v, info: ValidationInfo):
        jac = info.data.get("jacobian")
        if v is not None and jac is not None and len(v) != len(jac[0]):
            raise ValueError(f"'{info.field_name}' has {len(v)} entries; the jacobian has n = {len(jac[0])} "
                             "columns")
        return v


def _robot_joints(schema: dict) -> None:
    # One branch per bundled robot: q, dq and torque_limit have that robot's joint count. Registered
    # robots are not in the static document (it lists the bundled names); they are accepted by name.
    branches = []
    limits = robot_position_limits()
    for name, n in robot_joints().items():
        sized = {"minItems": n, "maxItems": n}
        within = {**sized, "prefixItems": [{"minimum": lo, "maximum": hi} for lo, hi in limits[name]]}
        branches.append({"properties": {"robot": {"const": name}, "q": within, "dq": sized,
                                        "torque_limit": {"anyOf": [{"type": "array", **sized}, {"type": "null"}]}}})
    schema["allOf"] = [{"anyOf": branches}]


class PlacementReport(Strict):
    """What ``coopload place`` (POST /v1/placements) found for this arm; informational: the allocation
    reads q, not this."""

    grasp: Position = Field(description="The grasp point it was placed on, from the object's COM [m], object axes.")
    grasp_orientation: Annotated[list[Real], Field(min_length=4, max_length=4)] | None = Field(
        None, description="The grasp orientation asked for, object axes (w, x, y, z); null: the default rule.")
    position_error: Real = Field(description="|grasp frame position - target| [m].")
    orientation_error: Real = Field(description="Angle of the rotation from the target to the grasp frame [rad].")
    joint_limit_margin: Real = Field(description="Least distance of a joint from its position limits [rad, or "
                                     "m for a prismatic joint].")
    manipulability: Real = Field(description="sqrt(det(J J^T)) of the grasp frame's 6 x n Jacobian (Yoshikawa; "
                                 "m^3 rad^3 scale for a 6-DOF arm: 0 at a singularity).")
    base_suggested: bool = Field(False, description="True: the request gave no base and the arm's base (its "
                                 "'base') was suggested by the simulation's base rule "
                                 "(coopload.robots.placement.suggested_base).")


class RobotArm(_Arm):
    """An arm given by a robot model, bundled or registered (GET /v1/robots): Pinocchio supplies J, b,
    the torque ratings and the grasp point (forward kinematics, so the request needs object_position)."""

    model_config = ConfigDict(json_schema_extra=_robot_joints)

    robot: Annotated[str, Field(pattern=NAME_PATTERN),
                     WithJsonSchema({"type": "string", "enum": list(bundled())})] = Field(
        description="Robot name (GET /v1/robots): a bundled one (listed here) or one registered with POST "
        "/v1/robots (accepted by name; checked when the request is resolved).")
    q: Joints = Field(description="Joint positions [rad, or m for a prismatic joint], one per joint of the "
                      "robot, each within its position limits (GET /v1/robots; a continuous joint has none): "
                      "422 otherwise, naming the arm, the joint and its limits.")
    dq: Joints | None = Field(None, description="Joint velocities [rad/s], one per joint; default zero.")
    torque_limit: JointLimits | None = Field(None, description="|tau_j| bound per joint [N*m], one per joint "
                                             "(null = none); default: the robot's ratings.")
    base: Pose | None = Field(None, description="Robot base pose in the world; default identity.")
    tool: Tool | None = Field(None, description="Grasp frame relative to the flange (default identity), and "
                              "the tool's mass and centre of mass (default none).")
    placement: PlacementReport | None = Field(None, description="The report of coopload place (POST "
                                              "/v1/placements) on this arm; not used by the allocation.")

    @model_validator(mode="before")
    @classmethod
    def _explain(cls, data):
        if isinstance(data, dict):
            explicit = [f for f in ("jacobian", "bias") if f in data]
            if explicit:
                robot_fields = [f for f in ("robot", "q", "dq", "base", "tool") if f in data]
                raise ValueError(f"give either the robot-model fields ({', '.join(robot_fields)}) or an "
                                 f"explicit model ({', '.join(explicit)}), not both")
            if "grasp" in data:
                raise ValueError("'grasp' comes from forward kinematics for a robot-model arm; omit it")
        return data

    @field_validator("q", "dq", "torque_limit")
    @classmethod
    def _joint_count(cls, v, info: ValidationInfo):
        robot = info.data.get("robot")
        n = None if v is None or not isinstance(robot, str) else bundled_joint_count(robot)
        if n is not None and len(v) != n:
            raise ValueError(f"{robot} has {n} joints; '{info.field_name}' needs {n} entries (got {len(v)})")
        return v


_ROBOT_KEYS = ("robot", "q", "dq", "base", "tool")
_EXPLICIT_KEYS = ("jacobian", "bias")


def _arm_kind(v) -> str | None:
    if isinstance(v, _Arm):
        return type(v).__name__
    if not isinstance(v, dict):
        return None
    if any(k in v for k in _ROBOT_KEYS):
        return "RobotArm"
    return "JacobianArm" if any(k in v for k in _EXPLICIT_KEYS) else "GraspArm"


#: One arm: robot model + q, explicit Jacobian + bias, or grasp-only (told apart by their fields;
#: listed most specific first, the order in which generated clients try them).
ArmRequest = Annotated[
    Annotated[RobotArm, Tag("RobotArm")] | Annotated[JacobianArm, Tag("JacobianArm")]
    | Annotated[GraspArm, Tag("GraspArm")],
    Discriminator(_arm_kind, custom_error_type="arm", custom_error_message=(
        "an arm is an object: grasp-only {grasp}, explicit model {grasp, jacobian, bias} or robot model "
        "{robot, q}"))]
#: Names of the arm kinds, as they appear (and are dropped) in validation error paths.
ARM_KINDS = ("RobotArm", "JacobianArm", "GraspArm")

SolverName = Literal[tuple(SOLVER_NAMES)]


def _request_rules(schema: dict) -> None:
    # The cross-field rules, in JSON Schema, so that every body the schema accepts is served.
    schema["allOf"] = [
        {"if": {"properties": {"alpha": {"type": "array"}}, "required": ["alpha"]},
         "then": {"properties": {"alpha_mode": {"const": "per_axis"}}, "required": ["alpha_mode"]}},
        {"if": {"properties": {"arms": {"contains": {"required": ["robot"]}}}, "required": ["arms"]},
         "then": {"properties": {"object_position": {"type": "array"}}, "required": ["object_position"]}},
        {"if": {"properties": {"desired_acceleration": {"type": "object"}}, "required": ["desired_acceleration"]},
         "then": {"properties": {"object": {"type": "object"}}, "required": ["object"]}},
    ]


class AllocationRequest(Strict):
    """Allocate a desired object wrench to K arms, compensating disturbances."""

    model_config = ConfigDict(json_schema_extra=_request_rules)

    method: Literal["qp", "analytic"] = Field("qp", description="'qp': largest alpha within the limits; "
                                              "'analytic': the paper's F = G^W F_o^d + alpha N.")
    solver: SolverName = Field(DEFAULT_SOLVER, description="QP backend (GET /v1/solvers).")
    desired_wrench: Wrench | None = Field(None, description="F_o^d at the object COM, world axes. Default: "
                                          "with 'object', the wrench that holds it (m (a - g), and I alpha + "
                                          "omega x I omega with desired_acceleration); without, zero.")
    object_orientation: Quat = Field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0],
                                     description="Object orientation in the world, quaternion (w, x, y, z), "
                                     "any non-zero scale; normalised before use.")
    object_position: Position | None = Field(None, description="Object COM in the world [m]; required when an "
                                             "arm gives a robot model (its grasp follows from forward "
                                             "kinematics).")
    max_grasp_distance: GraspDistance = Field(
        DEFAULT_GRASP_DISTANCE, description="A robot-model arm whose grasp point (forward kinematics) is "
        "farther than this from object_position [m] gets a warning naming the arm and the distance: the "
        "grasp should lie on the object (check the arm's base, tool and q, and object_position). Default "
        f"{DEFAULT_GRASP_DISTANCE:g} m; raise it for a larger object.")
    alpha: Unit | Annotated[list[Unit], Field(min_length=6, max_length=6)] | None = Field(
        None, description="Compensation factor in [0, 1]; a list of 6 (one per object axis) only in "
        "alpha_mode 'per_axis', where one number applies to all 6. null: 1 for 'analytic', optimised for "
        "'qp'; a value fixes it for both.")
    alpha_mode: Literal["scalar", "per_axis"] = Field("scalar", description="One alpha, or one per object "
                                                      "axis (force x y z, torque x y z).")
    internal_limit: LimitVector | None = Field(None, description="Bound on each arm's internal wrench, "
                                               "object axes (QP constraint; reported for analytic); an arm's "
                                               "own internal_limit overrides it.")
    time_limit_ms: Annotated[float, Field(ge=MIN_TIME_LIMIT_MS, le=MAX_TIME_LIMIT_MS, allow_inf_nan=False)] | None = Field(
        None, description=f"Time limit for this allocation [ms], {MIN_TIME_LIMIT_MS:g} to {MAX_TIME_LIMIT_MS:g}, solver stages "
        "included (QP only). Backends with a native limit (osqp, clarabel, casadi) stop at it; for every "
        "backend the allocator's time is checked after the solve. If it was exceeded the status is 'timeout' "
        "and the wrenches are the fallback (nominal share, alpha = 0 or the fixed alpha).")
    arms: Annotated[list[ArmRequest], Field(min_length=1, max_length=MAX_ARMS)] = Field(
        description=f"The arms holding the object (1 to {MAX_ARMS}): each grasp-only, with an explicit "
        "joint model, or a bundled robot model.")
    limits: Annotated[list[LimitSpec], Field(max_length=MAX_LIMITS)] = Field(
        default_factory=list, description=f"Further limits (at most {MAX_LIMITS}), each naming its arm, told "
        "apart by 'kind': 'wrench_box' (per-axis bounds on the arm's wrench, world axes [N, N*m]) or "
        "'contact' (a pad's cone, as arms[i].contact). QP constraints; reported for 'analytic'.")
    object: ObjectModel | None = Field(None, description="The held object (mass, COM, inertia, shape): "
                                       "without desired_wrench, its weight (and desired_acceleration's "
                                       "inertial wrench) is what the arms apply.")
    desired_acceleration: Acceleration | None = Field(
        None, validate_default=True, description="The object's desired acceleration (needs 'object'): "
        "m a and I alpha + omega x I omega join the default desired_wrench. With desired_wrench given too, "
        "the two must agree (422 otherwise).")

    @field_validator("desired_acceleration", mode="after")
    @classmethod
    def _motion(cls, v, info: ValidationInfo):
        obj = info.data.get("object")
        if v is not None and obj is None and "object" not in info.data:
            return v  # 'object' itself failed: its error is the one to report
        if v is not None and obj is None:
            raise ValueError("needs 'object' (its mass and inertia give the wrench)")
        if obj is None or v is None:
            return v
        w = held_wrench(obj, info.data.get("object_orientation"), v)
        if not np.abs(w).max() <= MAX_ABS:
            raise ValueError(f"the object's wrench for this motion (force {_fmt(w[:3])} N, torque {_fmt(w[3:])} "
                             f"N*m) exceeds +-{MAX_ABS:g}")
        given = info.data.get("desired_wrench")
        if given is None:
            return v
        diff = float(np.abs(np.array(given.force + given.torque) - w).max())
        if diff > WRENCH_AGREEMENT * (1.0 + float(np.linalg.norm(w))):
            raise ValueError(f"disagrees with desired_wrench by up to {diff:.6g} N or N*m (the object's wrench "
                             f"for this motion is force {_fmt(w[:3])} N, torque {_fmt(w[3:])} N*m); give one of "
                             "the two, or both in agreement")
        return v

    @field_validator("solver", mode="wrap")
    @classmethod
    def _known_solver(cls, v, handler: ValidatorFunctionWrapHandler):
        try:
            return handler(v)
        except ValidationError:
            raise ValueError(f"unknown solver {v!r}; available: {', '.join(SOLVER_NAMES)}") from None

    @model_validator(mode="after")
    def _consistent(self):
        if isinstance(self.alpha, list) and self.alpha_mode != "per_axis":
            raise ValueError("alpha is a list of 6 only in alpha_mode 'per_axis'")
        if any(isinstance(a, RobotArm) for a in self.arms) and self.object_position is None:
            raise ValueError("'object_position' is required when an arm gives a robot model")
        if self.desired_wrench is None:
            self.desired_wrench = default_wrench(self)
        return self


def held_wrench(obj: ObjectModel, orientation, motion: Acceleration | None) -> np.ndarray:
    """The wrench (6,) [N, N*m] at the COM, world axes, that holds ``obj`` at ``orientation`` (a
    quaternion, None: identity) with ``motion`` (None: at rest): coopload.core.object.object_wrench."""
    rot = np.eye(3) if orientation is None else rotation_from_quaternion(orientation)
    if motion is None:
        return object_wrench(obj.mass, obj.inertia_matrix(), rot, obj.gravity)
    return object_wrench(obj.mass, obj.inertia_matrix(), rot, obj.gravity, motion.linear, motion.angular,
                         motion.angular_velocity)


def default_wrench(request) -> Wrench:
    """desired_wrench when the request leaves it out: the object's (``held_wrench``), or zero."""
    obj = getattr(request, "object", None)
    if obj is None:
        return Wrench()
    w = held_wrench(obj, request.object_orientation, request.desired_acceleration).tolist()
    return Wrench.model_construct(force=w[:3], torque=w[3:])


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in v) + ")"


class LimitExcess(Strict):
    """One limit that is exceeded (or must give way), with its bound and the excess."""

    name: str = Field(description="Limit name, e.g. 'arm2.torque[3]', 'arm1.internal.force[0]' (0-based joint "
                      "or object-axis index), 'arm1.contact.friction_x+' or 'arm1.wrench_box.fz' (world axis).")
    limit: float = Field(description="The bound [N*m for torques, N or N*m for internal and wrench-box bounds "
                         "and contact rows].")
    value: float | None = Field(None, description="The value at the returned solution, same unit.")
    excess: float = Field(description="How far |value| is past the limit, same unit (>= 0).")


class ContactResult(Strict):
    """A contact arm's pad: its wrench on the object and how far inside its cone it is."""

    wrench: ResultWrench = Field(description="w_c = blockdiag(Rc^T, Rc^T)(F_i + F_i^ext): the pad's wrench on "
                                 "the object at its centre, contact axes (tangent, normal x tangent, normal) "
                                 "[N, N*m]; force[2] is the normal force.")
    margin: float = Field(description="Smallest slack over the cone's rows, in that row's unit (N for "
                          "min_normal and friction rows, N*m for cop and yaw rows); < 0: outside the cone.")
    margin_row: str = Field(description="That row's name, e.g. 'arm1.contact.friction_x+'.")


class ArmResult(Strict):
    """One arm's share of the allocation: its wrench, torques and internal wrench."""

    name: str = Field(description="Arm name.")
    grasp: RealVec3 = Field(description="r_i used: COM to grasp point [m], world axes.")
    wrench: ResultWrench = Field(description="F_i: wrench the end effector applies to the object at the grasp "
                           "point, world axes.")
    analytic_wrench: ResultWrench = Field(description="F_a,i(alpha): the paper's analytic wrench at the same alpha.")
    torque: list[float] | None = Field(description="tau_i = J_i^T F_i + b_i [N*m]; null without a joint model.")
    internal_wrench: ResultWrench = Field(description="This arm's block of (I - G^W G)(F + F^ext), object axes.")
    grip: ResultWrench | None = Field(None, description="This arm's part of the rest grip F_grip (included in "
                                      "wrench and analytic_wrench), world axes; null without contact arms.")
    contact: ContactResult | None = Field(None, description="Contact arms: the pad's wrench and its margin "
                                          "to the cone; null for a rigid arm.")


class AllocationResponse(Strict):
    """The allocation: status, alpha, per-arm wrenches and torques, the object wrench and the limits."""

    status: Literal["optimal", "limit_violated", "infeasible", "solver_failed", "timeout"] = Field(
        description="'optimal': within every limit; 'limit_violated' (method 'analytic'): the paper's "
        "wrenches break the limits listed in violations (do not command them as they are); 'infeasible': "
        "no alpha >= 0 meets the limits (see conflicts); 'solver_failed' or 'timeout': the backend gave no "
        "acceptable answer.")
    method: Literal["qp", "analytic"] = Field(description="'qp' or 'analytic'.")
    solver: SolverName | None = Field(description="Backend used (null for analytic).")
    alpha: float | list[float] | None = Field(
        description="Compensation factor (6 per object axis in per_axis mode), in [0, 1]. 'optimal': the "
        "alpha of the returned wrenches (the largest the limits allow for 'qp', the request's for "
        "'analytic' or a fixed alpha; 'limit_violated' too). 'timeout' and 'solver_failed': the "
        "fallback's (0, or the fixed alpha). 'infeasible': null, as no alpha >= 0 meets the limits.")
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
    accuracy: Literal["exact", "approximate"] | None = Field(
        None, description="'exact': every stage's answer passed its KKT certificate (alpha and the wrenches "
        "are the optimum of the problem as posed, to about 1e-9 relative); 'approximate': one could not be "
        "certified nor solved exactly, so they are as accurate as the backend (see GET /v1/solvers). null "
        "unless status is 'optimal'.")
    frame: str = Field("world", description="Axes of wrenches and grasps ('world'); internal wrenches are "
                       "in object axes.")
    warnings: list[str] = Field(default_factory=list, description="Things the caller should know about "
                                "this answer (e.g. a disturbance that no arm may compensate); empty if none.")


# -- comparison of the analytic allocation with the QP (POST /v1/compare) ------------------


class Norms(Strict):
    """Euclidean norms of a wrench's two parts."""

    force: float = Field(description="|force| [N].")
    torque: float = Field(description="|torque| [N*m].")


class AlphaPair(Strict):
    """alpha of each method (6 per object axis in per_axis mode, dimensionless, in [0, 1])."""

    analytic: float | list[float] | None = Field(description="alpha of the analytic allocation (the "
                                                 "request's, default 1).")
    qp: float | list[float] | None = Field(description="alpha of the QP (the largest the limits allow, or the "
                                           "request's when it fixes alpha; null when infeasible).")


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

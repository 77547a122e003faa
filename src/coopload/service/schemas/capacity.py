"""Request and response of a capacity query (POST /v1/capacity, ``coopload capacity``, Python).

The request is an allocation request plus which arm is disturbed and the directions to probe;
units and frames as in coopload/service/schemas/allocation.py (world axes, SI).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, StrictInt, StrictStr, ValidationInfo, field_validator

from coopload.service.schemas.allocation import MAX_ABS, MIN_TIME_LIMIT_MS, AllocationRequest, Finite, Real, RealVec3, Strict

#: Most directions one request may probe (explicit or Fibonacci): a fine sphere sampling, and bounded work.
MAX_DIRECTIONS = 4096
#: Default and largest time limit of a capacity request [ms]: one LP per direction and a polytope take
#: longer than an allocation; the largest stays well under the HTTP worker watchdog (10 s).
DEFAULT_CAPACITY_TIME_LIMIT_MS = 1000.0
MAX_CAPACITY_TIME_LIMIT_MS = 5000.0

#: a direction: 3 numbers (force only) or 6 (force, torque)
Direction = (Annotated[list[Finite], Field(min_length=3, max_length=3)]
             | Annotated[list[Finite], Field(min_length=6, max_length=6)])


class CapacityRequest(AllocationRequest):
    """How large a disturbance on one arm the others can absorb: s_full and s_any per direction, and
    the exact force polytope. The arm ``disturbed`` takes F_d^ext = s u (its own ``disturbance`` is
    ignored); ``alpha`` must stay null."""

    method: Literal["qp"] = Field("qp", description="Capacity is defined by the QP's limits: 'qp' only.")
    alpha: None = Field(None, description="Must stay null: capacity sets alpha itself (1 for s_full, any in "
                        "[0, 1] for s_any).")
    disturbed: StrictInt | StrictStr | None = Field(
        None, description="The disturbed arm: its index (0-based) or name. null: the one arm that has a "
        "'disturbance' (or, of several, the one with a non-zero one).")
    directions: Annotated[list[Direction], Field(min_length=1, max_length=MAX_DIRECTIONS)] | None = Field(
        None, description="Disturbance directions u, world axes at the disturbed arm's grasp point: 3 numbers "
        "(force only) or 6 (force, torque); any non-zero length (made unit).")
    n_directions: Annotated[int, Field(ge=1, le=MAX_DIRECTIONS)] | None = Field(
        None, description="Instead of 'directions': this many force directions on a Fibonacci sphere.")
    polytope: bool = Field(True, validate_default=True, description="Compute the exact polytope of fully "
                           "compensable forces (vertices and faces).")
    s_any: bool = Field(True, description="Compute s_any (one LP per direction); false: s_full alone.")
    box: Annotated[float, Field(gt=0, le=MAX_ABS, allow_inf_nan=False)] = Field(
        1e4, description="Half-size [N] of the box that clips an unbounded polytope.")
    time_limit_ms: Annotated[float, Field(ge=MIN_TIME_LIMIT_MS, le=MAX_CAPACITY_TIME_LIMIT_MS,
                                          allow_inf_nan=False)] = Field(
        DEFAULT_CAPACITY_TIME_LIMIT_MS, description=f"Time limit for the whole query [ms], "
        f"{MIN_TIME_LIMIT_MS:g} to {MAX_CAPACITY_TIME_LIMIT_MS:g}: directions not reached answer 'timeout', "
        "an unfinished polytope comes back uncertified with status 'timeout'.")

    @field_validator("alpha", mode="before")
    @classmethod
    def _no_alpha(cls, v):
        if v is not None:
            raise ValueError("capacity sets alpha itself (1 for s_full, any in [0, 1] for s_any); leave it null")
        return v

    @field_validator("method", mode="before")
    @classmethod
    def _qp(cls, v):
        if v != "qp":
            raise ValueError("capacity is defined by the QP's limits; 'qp' only")
        return v

    @field_validator("n_directions")
    @classmethod
    def _one_set(cls, v, info: ValidationInfo):
        if v is not None and info.data.get("directions") is not None:
            raise ValueError("give 'directions' or 'n_directions', not both")
        return v

    @field_validator("polytope")
    @classmethod
    def _something(cls, v, info: ValidationInfo):
        if not v and info.data.get("directions") is None and info.data.get("n_directions") is None:
            raise ValueError("nothing to compute: give 'directions' or 'n_directions', or leave polytope true")
        return v


class DirectionResult(Strict):
    """Capacity along one direction."""

    direction: Annotated[list[Real], Field(min_length=6, max_length=6)] = Field(
        description="u: the unit direction used (force, torque), world axes at the disturbed arm's grasp point.")
    s_full: Real | None = Field(description="Largest s >= 0 [N, or N*m along u] with F_d^ext = s u fully "
                                "compensated (the QP feasible at alpha = 1). null: unbounded (see "
                                "full_unbounded), no feasible s, or timeout.")
    s_any: Real | None = Field(description="Largest s at which some alpha in [0, 1] is feasible (the QP is "
                               "not 'infeasible'). null: unbounded (any_unbounded), not computed, or timeout.")
    full_unbounded: bool = Field(description="No limit ever stops full compensation along u.")
    any_unbounded: bool = Field(description="No limit ever makes the QP infeasible along u.")
    binding: list[str] = Field(description="Limits that stop full compensation at s_full: at their bound "
                               "(slack <= 1e-9 of the limit) with a non-zero multiplier.")
    binding_any: list[str] = Field(description="Limits that stop s_any.")
    status: Literal["ok", "nominal_infeasible", "timeout", "solver_failed"] = Field(
        description="'ok'; 'nominal_infeasible': the nominal share (s = 0) already breaks a limit; "
        "'timeout': not reached within time_limit_ms; 'solver_failed': HiGHS could not solve an LP of this "
        "direction (numerical trouble: the request's numbers span too many decades); that quantity is null "
        "and 'message' says which and why.")
    method: Literal["ratio_test", "polytope", "lp"] | None = Field(
        description="How s_full was found: 'ratio_test' (closed form: no internal-wrench freedom, e.g. K = 2 "
        "with one compensating arm), 'polytope' (from the force polytope's faces), 'lp' (one LP); null on "
        "timeout.")
    message: str | None = Field(None, description="Why status is 'solver_failed': the LP (s_full or s_any) "
                                "and HiGHS's model status; null otherwise.")


class PolytopeFace(Strict):
    """One face of the force polytope: normal . f <= offset."""

    normal: RealVec3 = Field(description="Unit outward normal, world axes.")
    offset: Real = Field(description="Offset [N]: the support value along the normal.")
    vertices: list[int] = Field(description="Indices into 'vertices', counter-clockwise seen from outside.")
    rows: list[str] = Field(description="Limits that make this face (non-zero multiplier in its support LP); "
                            "empty for a box face.")
    box: bool = Field(description="A face of the clipping box, not of a limit (unbounded polytope).")


class PolytopeResult(Strict):
    """The exact set of disturbance forces at the disturbed arm that are fully compensable [N], world axes."""

    status: Literal["ok", "empty", "degenerate", "timeout", "solver_failed"] = Field(
        description="'ok'; 'empty': no force is (the nominal share breaks a limit); 'degenerate': the set is "
        "flat (vertices only); 'timeout': unfinished (the hull so far, uncertified); 'solver_failed': "
        "unfinished because HiGHS could not solve a support LP, or the support-LP budget ran out (the hull "
        "so far, uncertified; 'message' says why).")
    vertices: list[RealVec3] = Field(description="Vertices [N].")
    faces: list[PolytopeFace] = Field(description="Faces, A f <= b.")
    bounded: bool = Field(description="false: some direction is never stopped; the set is clipped by the box.")
    box: Real | None = Field(description="Half-size of the clipping box [N] when unbounded.")
    certified: bool = Field(description="Every face checked by its support LP (exact).")
    least_s_full: Real | None = Field(description="The least s_full over every force direction [N], exactly: the "
                                      "distance to the nearest face (status 'ok'; null otherwise, or when only "
                                      "box faces remain).")
    least_direction: RealVec3 | None = Field(description="The unit force direction that attains it (that face's "
                                             "normal), world axes.")
    least_rows: list[str] = Field(description="The limits that make that face.")
    lps: int = Field(description="Support LPs solved.")
    message: str | None = Field(None, description="Why status is 'solver_failed'; null otherwise.")


class CapacityResponse(Strict):
    """Capacity of one configuration along the directions asked, and the force polytope if asked."""

    status: Literal["complete", "timeout", "incomplete"] = Field(
        description="'timeout': the time limit cut the query short; 'incomplete': HiGHS could not solve some "
        "LP (a direction or the polytope says 'solver_failed', with its message).")
    disturbed: str = Field(description="Name of the disturbed arm.")
    nominal_feasible: bool = Field(description="The nominal share (no disturbance) meets every limit.")
    lp_solver: str = Field(description="LP solver and version ('highs 1.12.0': HiGHS as SciPy ships it).")
    directions: list[DirectionResult] = Field(description="Per direction, in request order.")
    min_s_full: Real | None = Field(description="Least s_full over the directions [N] (null if none finite).")
    polytope: PolytopeResult | None = Field(description="The force polytope (when asked).")
    time_us: float = Field(description="Time of the query [us].")

"""What a sweep spec is (YAML or JSON): a base allocation request, the grid, the directions; the
pydantic models, the caps, and ``Sweep``, a checked spec (coopload/sweep/spec.py reads and checks one).

A bad spec raises ``SpecError`` with one ``(field, message)`` per problem, the field a dotted path
(``grid.object_position.x.num``, ``request.arms.1.q``). Units are SI; positions in world axes [m],
angles [rad].

Grid dimensions (each optional; cells are their Cartesian product, in this order, the last
varying fastest): ``object_position`` (x, y, z: a range or a list each), ``object_orientation``
(a list of quaternions, or roll/pitch/yaw ranges), ``grasp_spread`` (a list or range of scales s),
``base`` (per robot arm, a list of base poses), ``disturbed`` (arm names or 0-based indices).

Grasp spread s (dimensionless): each grasp point's offset from the object COM along the object's
x axis (object axes, the axis of a rod) is multiplied by s; its other two components, and the
grasp frame's orientation relative to the object, are unchanged. s = 1 is the request's grasp.
``bases: fixed`` keeps robot bases where they are (the arms reach by inverse kinematics);
``bases: follow`` moves each robot base by the same displacement as its grasp point.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, model_validator

from coopload.service.schemas.allocation import MAX_ABS, MAX_ARMS, AllocationRequest, Pose, Quat

#: Most values on one grid axis, and most cells and LPs in one sweep (a sweep past these is a
#: cluster job split into several specs, each still resumable). DEFAULT_MAX_CELLS: the cap unless
#: the caller (``coopload sweep --max-cells``) raises it; a spec's own max_cells only lowers it.
MAX_AXIS = 10_000
MAX_CELLS = 1_000_000
DEFAULT_MAX_CELLS = 100_000
MAX_LPS = 100_000_000
MAX_DIRECTIONS = 100_000


class SpecError(ValueError):
    """A spec that cannot run; ``errors`` is a list of (field path, message)."""

    def __init__(self, errors: list[tuple[str, str]]):
        self.errors = errors
        super().__init__("; ".join(f"{f}: {m}" for f, m in errors))


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Num = Annotated[float, Field(ge=-MAX_ABS, le=MAX_ABS, allow_inf_nan=False)]


class Range(_Strict):
    """``num`` evenly spaced values from ``start`` to ``stop``, both included (numpy.linspace)."""

    start: Num
    stop: Num
    num: int = Field(ge=1, le=MAX_AXIS, description="Number of values (1 gives start alone).")


def _kind(v) -> str:
    return "values" if isinstance(v, (list, tuple)) else "range"


#: A grid axis: a Range, or an explicit non-empty list of values (told apart by type, so an error
#: names the branch that was meant).
Axis = Annotated[Annotated[Range, Tag("range")]
                 | Annotated[list[Num], Field(min_length=1, max_length=MAX_AXIS), Tag("values")],
                 Discriminator(_kind)]


def axis_values(axis) -> np.ndarray:
    if isinstance(axis, Range):
        return np.linspace(axis.start, axis.stop, axis.num)
    return np.asarray(axis, dtype=float)


class PositionGrid(_Strict):
    """Object COM positions [m], world axes; an axis left out keeps the request's coordinate."""

    x: Axis | None = None
    y: Axis | None = None
    z: Axis | None = None

    @model_validator(mode="after")
    def _some(self):
        if self.x is None and self.y is None and self.z is None:
            raise ValueError("give at least one of x, y, z")
        return self


class RPYGrid(_Strict):
    """Object orientation R = Rz(yaw) Ry(pitch) Rx(roll) [rad], world axes; an angle left out is 0."""

    roll: Axis | None = None
    pitch: Axis | None = None
    yaw: Axis | None = None

    @model_validator(mode="after")
    def _some(self):
        if self.roll is None and self.pitch is None and self.yaw is None:
            raise ValueError("give at least one of roll, pitch, yaw")
        return self


class OrientationGrid(_Strict):
    """Object orientations: explicit quaternions (w, x, y, z) or roll/pitch/yaw ranges, not both."""

    quaternions: Annotated[list[Quat], Field(min_length=1, max_length=MAX_AXIS)] | None = None
    rpy: RPYGrid | None = None

    @model_validator(mode="after")
    def _one(self):
        if (self.quaternions is None) == (self.rpy is None):
            raise ValueError("give exactly one of 'quaternions' and 'rpy'")
        return self


class SpreadGrid(_Strict):
    """Grasp spread scales s (see the module docstring) and what the robot bases do."""

    scale: Axis
    bases: Literal["fixed", "follow"] = "fixed"

    @model_validator(mode="after")
    def _positive(self):
        if np.any(axis_values(self.scale) <= 0):
            raise ValueError("scale: every spread scale must be > 0")
        return self


class Grid(_Strict):
    object_position: PositionGrid | None = None
    object_orientation: OrientationGrid | None = None
    grasp_spread: SpreadGrid | None = None
    base: Annotated[dict[str, Annotated[list[Pose], Field(min_length=1, max_length=MAX_AXIS)]],
                    Field(max_length=MAX_ARMS)] | None = Field(None, description="Robot arm name -> list of base "
                                                                "poses (world).")
    disturbed: Annotated[list[str | Annotated[int, Field(ge=0)]],
                         Field(min_length=1, max_length=MAX_ARMS)] | None = Field(
        None, description="Disturbed arms: names or 0-based indices.")


class Fibonacci(_Strict):
    """N force-only directions on a Fibonacci sphere."""

    fibonacci: int = Field(ge=1, le=MAX_DIRECTIONS)


Direction = Annotated[list[Num], Field(min_length=3, max_length=6)]


class SweepSpec(_Strict):
    """What to sweep. ``request``: a path to a request file (JSON, or YAML; relative to the spec
    file's directory and inside it, see load_spec) or the request inline. ``directions``: unit
    disturbance directions at the disturbed arm's grasp point, world axes: 3 numbers (force only)
    or 6 (force, torque), normalised to unit Euclidean norm; or ``{fibonacci: N}``.
    ``disturbance_magnitude`` [N, or the norm of the 6-vector]: alpha* is the QP's answer to a
    disturbance of this size along each cell's least-capacity direction."""

    request: Annotated[str, Field(min_length=1, max_length=4096)] | dict
    grid: Grid = Field(default_factory=Grid)
    directions: Annotated[Annotated[list[Direction], Field(min_length=1, max_length=MAX_DIRECTIONS), Tag("values")]
                          | Annotated[Fibonacci, Tag("range")], Discriminator(_kind)]
    disturbance_magnitude: Annotated[float, Field(gt=0, le=MAX_ABS, allow_inf_nan=False)]
    max_cells: int | None = Field(None, ge=1, le=MAX_CELLS, description="Refuse a grid with more cells (this "
                                  "only lowers the caller's cap, DEFAULT_MAX_CELLS unless raised).")
    chunk_size: int | None = Field(None, ge=1, le=100_000, description="Cells per task (CLI overrides).")


def arm_names(request: AllocationRequest) -> list[str]:
    """The arms' result names (allocator.service.resolve's rule)."""
    names = []
    for i, arm in enumerate(request.arms):
        name = arm.name or f"arm{i + 1}"
        names.append(f"{name}#{i + 1}" if name in names else name)
    return names


class Sweep:
    """A checked spec: the spec, its base request, the disturbed arm(s) and the unit directions.

    directions: (n, 6) unit rows, world axes, force then torque (torque 0 for force-only input).
    force_only: whether every direction was given with 3 numbers (or Fibonacci).
    """

    def __init__(self, spec: SweepSpec, request: AllocationRequest, disturbed: list[int],
                 directions: np.ndarray, force_only: bool):
        self.spec, self.request, self.disturbed = spec, request, disturbed
        self.directions, self.force_only = directions, force_only
        self.names = arm_names(request)

    def document(self) -> dict:
        """The spec with the request inline: what the manifest fingerprints."""
        doc = self.spec.model_dump(mode="json", exclude={"chunk_size"})
        doc["request"] = self.request.model_dump(mode="json")
        return doc

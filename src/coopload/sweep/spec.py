"""The sweep spec (YAML or JSON): a base allocation request, the grid, the directions.

Everything is checked before any cell runs; a bad spec raises ``SpecError`` with one
``(field, message)`` per problem, the field a dotted path (``grid.object_position.x.num``,
``request.arms.1.q``). Units are SI; positions in world axes [m], angles [rad].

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

from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, model_validator

from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import MAX_ABS, MAX_ARMS, AllocationRequest, JacobianArm, Pose, Quat, RobotArm
from coopload.cli.input import InputError, load_document, shown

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


_TAGS = {"range", "values", "str", "int", "dict", "function-after", "constrained-float", "constrained-str"}


def _pydantic_errors(exc: ValidationError, prefix: str) -> list[tuple[str, str]]:
    merged: dict[str, list[str]] = {}
    for e in format_validation_error(exc, prefix=prefix):
        parts = [p for p in e["field"].split(".") if p not in _TAGS]
        msgs = merged.setdefault(".".join(parts) or "(spec)", [])
        if e["message"] not in msgs:
            msgs.append(e["message"])
    return [(f, "; or ".join(m)) for f, m in merged.items()]


def read_document(path: Path, under: Path | None = None, echo: bool = True):
    """The YAML or JSON document (``.json``) in the regular file ``path``, under the size cap
    (coopload.cli_input's rules; ``under``: the directory it must lie in). Raises SpecError."""
    try:
        return load_document(path, under=under, echo=echo)
    except InputError as exc:
        raise SpecError([(exc.where, exc.problem)]) from None


def _request_file(raw: str, base_dir: Path | None, allow_outside: bool):
    """The request document a spec names: a regular file inside ``base_dir`` unless allow_outside
    (base_dir None: the caller's own document, paths taken as given). Errors name the file and
    the problem, never its content."""
    confined = base_dir is not None and not allow_outside
    path = Path(raw) if confined or Path(raw).is_absolute() else (base_dir or Path(".")) / raw
    try:
        return load_document(path, under=base_dir if confined else None, echo=False)
    except InputError as exc:
        hint = (" (a spec names files in its own directory or below; coopload sweep --allow-outside reads "
                "others)") if exc.problem.startswith("outside") else ""
        raise SpecError([("request", f"{exc.where}: {exc.problem}{hint}")]) from None


def _schema_names(model) -> set[str]:
    """Every field name of ``model`` and the models inside it: what a field path may quote."""
    from typing import get_args

    names, models, seen = set(), [model], set()
    while models:
        m = models.pop()
        if m in seen:
            continue
        seen.add(m)
        for name, f in m.model_fields.items():
            names.update({name, f.alias} - {None})
            todo = [f.annotation]
            while todo:
                t = todo.pop()
                if isinstance(t, type) and issubclass(t, BaseModel):
                    models.append(t)
                todo.extend(get_args(t))
    return names


def _scrubbed(errors: list[tuple[str, str]], where: str) -> list[tuple[str, str]]:
    """A file's validation errors with every key the schema does not know left out of the field
    path (the file may be anything: its keys are its content)."""
    known = _schema_names(AllocationRequest)
    out: dict[str, list[str]] = {}
    for field, message in errors:
        parts = field.split(".")
        clean = [p if i == 0 or p.isdigit() or p in known else "?" for i, p in enumerate(parts)]
        if message == "Extra inputs are not permitted" and clean[-1] == "?":
            clean, message = clean[:-1], f"unknown key (the keys of {where} are not quoted)"
        msgs = out.setdefault(".".join(clean), [])
        if message not in msgs:
            msgs.append(message)
    return [(f, "; ".join(m)) for f, m in out.items()]


def arm_names(request: AllocationRequest) -> list[str]:
    """The arms' result names (coopload.service.allocate.resolve's rule)."""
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


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) unit force directions on a Fibonacci sphere (allocator.capacity's)."""
    from coopload.capacity.polytope import fibonacci_directions
    return np.asarray(fibonacci_directions(n), dtype=float)


def load_spec(source: Path | str | dict, base_dir: Path | None = None, *, allow_outside: bool = False,
              max_cells: int = DEFAULT_MAX_CELLS) -> Sweep:
    """Read and check a spec (a path to YAML/JSON, or the parsed document). Raises SpecError.

    A request path is read relative to the spec file's directory (or ``base_dir``) and must lie
    inside it, unless ``allow_outside``; a document given with no base_dir is the caller's own,
    its paths taken as given. ``max_cells``: the caller's cap on cells, which the spec's own
    ``max_cells`` can lower, never raise (at most MAX_CELLS)."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        data, base_dir = read_document(path), path.parent
    else:
        data = source
    if not isinstance(data, dict):
        raise SpecError([("(spec)", "the spec is a mapping with keys request, grid, directions, "
                                    "disturbance_magnitude")])
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise SpecError(_pydantic_errors(exc, "")) from None
    errors: list[tuple[str, str]] = []
    raw = spec.request
    from_file = isinstance(raw, str)
    if from_file:
        raw = _request_file(raw, base_dir, allow_outside)
    try:
        request = AllocationRequest.model_validate(raw)
    except ValidationError as exc:
        found = _pydantic_errors(exc, "request")
        raise SpecError(_scrubbed(found, shown(spec.request)) if from_file else found) from None
    if request.method != "qp":
        errors.append(("request.method", "capacity is the QP's question; use method 'qp'"))
    if request.alpha is not None:
        errors.append(("request.alpha", "alpha is what the sweep finds; leave it out"))
    names = arm_names(request)
    grid = spec.grid

    def arm_index(key, field) -> int | None:
        if isinstance(key, int):
            if key < len(request.arms):
                return key
            errors.append((field, f"arm index {key} is past the request's {len(request.arms)} arms"))
            return None
        if key in names:
            return names.index(key)
        errors.append((field, f"no arm named '{shown(key)}'; the request's arms are {', '.join(names)}"))
        return None

    if grid.disturbed is not None:
        disturbed = [arm_index(k, f"grid.disturbed.{i}") for i, k in enumerate(grid.disturbed)]
        if len(set(disturbed)) != len(disturbed) and None not in disturbed:
            errors.append(("grid.disturbed", "an arm is listed twice"))
    else:
        hit = [i for i, a in enumerate(request.arms)
               if a.disturbance is not None and any(a.disturbance.force + a.disturbance.torque)]
        if len(hit) != 1:
            errors.append(("grid.disturbed", f"the request has {len(hit)} disturbed arms; name the "
                                             "disturbed arm(s) here"))
        disturbed = hit
    robots = [i for i, a in enumerate(request.arms) if isinstance(a, RobotArm)]
    explicit = [i for i, a in enumerate(request.arms) if isinstance(a, JacobianArm)]
    moves = {"object_position": grid.object_position, "object_orientation": grid.object_orientation,
             "grasp_spread": grid.grasp_spread}
    for field, value in moves.items():
        if value is not None and explicit:
            errors.append((f"grid.{field}", f"arm {names[explicit[0]]} has an explicit Jacobian, which cannot "
                                            "follow a new pose; give robot-model or grasp-only arms"))
    if grid.object_position is not None and not robots:
        errors.append(("grid.object_position", "moving the object changes nothing without robot-model arms "
                                               "(a grasp is relative to the COM)"))
    if grid.base is not None:
        for key in grid.base:
            i = arm_index(key, f"grid.base.{shown(key)}")
            if i is not None and not isinstance(request.arms[i], RobotArm):
                errors.append((f"grid.base.{shown(key)}", "only a robot-model arm has a base pose"))
    # directions
    if isinstance(spec.directions, Fibonacci):
        dirs3 = fibonacci_sphere(spec.directions.fibonacci)
        directions, force_only = np.hstack([dirs3, np.zeros_like(dirs3)]), True
    else:
        lengths = {len(d) for d in spec.directions}
        rows = []
        for i, d in enumerate(spec.directions):
            if len(d) not in (3, 6):
                errors.append((f"directions.{i}", f"a direction has 3 (force) or 6 (force, torque) numbers, "
                                                  f"not {len(d)}"))
                continue
            v = np.array(d + [0.0] * (6 - len(d)))
            norm = np.linalg.norm(v)
            if norm == 0:
                errors.append((f"directions.{i}", "a direction must be non-zero"))
                continue
            rows.append(v / norm)
        if len(lengths) > 1:
            errors.append(("directions", "give every direction with 3 numbers or every one with 6"))
        directions = np.array(rows) if rows else np.zeros((0, 6))
        force_only = lengths == {3}
    if errors:
        raise SpecError(errors)
    sweep = Sweep(spec, request, disturbed, directions, force_only)
    from coopload.sweep.grid import cell_count  # the grid's dimensions need the checked spec
    n = cell_count(sweep)
    cap = min(max_cells, MAX_CELLS, spec.max_cells or MAX_CELLS)
    if n > cap:
        errors.append(("grid", f"{n} cells is more than max_cells = {cap} (the spec's max_cells can lower "
                               f"the cap, coopload sweep --max-cells raise it, up to {MAX_CELLS})"))
    if n * len(directions) > MAX_LPS:
        errors.append(("directions", f"{n} cells x {len(directions)} directions = {n * len(directions)} LPs, "
                                     f"more than {MAX_LPS:.0e} in one sweep"))
    if errors:
        raise SpecError(errors)
    return sweep


__all__ = ["DEFAULT_MAX_CELLS", "MAX_CELLS", "Axis", "Fibonacci", "Grid", "Range", "SpecError", "Sweep", "SweepSpec",
           "arm_names", "axis_values",
           "fibonacci_sphere", "load_spec"]

"""Reading and checking a sweep spec (YAML or JSON; what one holds: coopload/sweep/schema.py).

Everything is checked before any cell runs; a bad spec raises ``SpecError`` with one
``(field, message)`` per problem, the field a dotted path (``grid.object_position.x.num``,
``request.arms.1.q``). ``load_spec`` gives a ``Sweep``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ValidationError

from coopload.documents import InputError, load_document, shown
from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import AllocationRequest, JacobianArm, RobotArm
from coopload.sweep.dimensions import cell_count
from coopload.sweep.schema import (DEFAULT_MAX_CELLS, MAX_CELLS, MAX_LPS, Axis, Fibonacci, Grid, Range, SpecError,
                                   Sweep, SweepSpec, arm_names, axis_values)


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
    (coopload.documents' rules; ``under``: the directory it must lie in). Raises SpecError."""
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
    spec, base_dir = _parse(source, base_dir)
    request = _request(spec, base_dir, allow_outside)
    errors: list[tuple[str, str]] = []
    arms = _Arms(request, errors)
    _check_method(request, errors)
    disturbed = _disturbed(spec.grid, request, arms, errors)
    _check_moves(spec.grid, request, arms, errors)
    directions, force_only = _directions(spec, errors)
    if errors:
        raise SpecError(errors)
    sweep = Sweep(spec, request, disturbed, directions, force_only)
    _check_size(sweep, max_cells, errors)
    if errors:
        raise SpecError(errors)
    return sweep


def _parse(source: Path | str | dict, base_dir: Path | None) -> tuple[SweepSpec, Path | None]:
    """The spec's document, validated against the schema; the directory its request path is read in."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        data, base_dir = read_document(path), path.parent
    else:
        data = source
    if not isinstance(data, dict):
        raise SpecError([("(spec)", "the spec is a mapping with keys request, grid, directions, "
                                    "disturbance_magnitude")])
    try:
        return SweepSpec.model_validate(data), base_dir
    except ValidationError as exc:
        raise SpecError(_pydantic_errors(exc, "")) from None


def _request(spec: SweepSpec, base_dir: Path | None, allow_outside: bool) -> AllocationRequest:
    """The base request, inline or from its file (a file's errors name no key the schema does not know)."""
    raw = spec.request
    from_file = isinstance(raw, str)
    if from_file:
        raw = _request_file(raw, base_dir, allow_outside)
    try:
        return AllocationRequest.model_validate(raw)
    except ValidationError as exc:
        found = _pydantic_errors(exc, "request")
        raise SpecError(_scrubbed(found, shown(spec.request)) if from_file else found) from None


def _check_method(request: AllocationRequest, errors: list) -> None:
    if request.method != "qp":
        errors.append(("request.method", "capacity is the QP's question; use method 'qp'"))
    if request.alpha is not None:
        errors.append(("request.alpha", "alpha is what the sweep finds; leave it out"))


class _Arms:
    """The request's arms by name or 0-based index; an unknown one is an error in ``errors``."""

    def __init__(self, request: AllocationRequest, errors: list):
        self.request, self.errors, self.names = request, errors, arm_names(request)

    def index(self, key, field: str) -> int | None:
        n = len(self.request.arms)
        if isinstance(key, int):
            if key < n:
                return key
            self.errors.append((field, f"arm index {key} is past the request's {n} arms"))
            return None
        if key in self.names:
            return self.names.index(key)
        self.errors.append((field, f"no arm named '{shown(key)}'; the request's arms are {', '.join(self.names)}"))
        return None


def _disturbed(grid: Grid, request: AllocationRequest, arms: _Arms, errors: list) -> list:
    """The disturbed arms' indices: the grid's, or the request's one disturbed arm."""
    if grid.disturbed is not None:
        disturbed = [arms.index(k, f"grid.disturbed.{i}") for i, k in enumerate(grid.disturbed)]
        if len(set(disturbed)) != len(disturbed) and None not in disturbed:
            errors.append(("grid.disturbed", "an arm is listed twice"))
        return disturbed
    hit = [i for i, a in enumerate(request.arms)
           if a.disturbance is not None and any(a.disturbance.force + a.disturbance.torque)]
    if len(hit) != 1:
        errors.append(("grid.disturbed", f"the request has {len(hit)} disturbed arms; name the "
                                         "disturbed arm(s) here"))
    return hit


def _check_moves(grid: Grid, request: AllocationRequest, arms: _Arms, errors: list) -> None:
    """The grid's moves (object, grasps, bases) need arms that can follow them."""
    robots = [i for i, a in enumerate(request.arms) if isinstance(a, RobotArm)]
    explicit = [i for i, a in enumerate(request.arms) if isinstance(a, JacobianArm)]
    moves = {"object_position": grid.object_position, "object_orientation": grid.object_orientation,
             "grasp_spread": grid.grasp_spread}
    for field, value in moves.items():
        if value is not None and explicit:
            errors.append((f"grid.{field}", f"arm {arms.names[explicit[0]]} has an explicit Jacobian, which cannot "
                                            "follow a new pose; give robot-model or grasp-only arms"))
    if grid.object_position is not None and not robots:
        errors.append(("grid.object_position", "moving the object changes nothing without robot-model arms "
                                               "(a grasp is relative to the COM)"))
    if grid.base is not None:
        for key in grid.base:
            i = arms.index(key, f"grid.base.{shown(key)}")
            if i is not None and not isinstance(request.arms[i], RobotArm):
                errors.append((f"grid.base.{shown(key)}", "only a robot-model arm has a base pose"))


def _directions(spec: SweepSpec, errors: list) -> tuple[np.ndarray, bool]:
    """(n, 6) unit directions, force then torque, and whether every one was given as a force alone."""
    if isinstance(spec.directions, Fibonacci):
        dirs3 = fibonacci_sphere(spec.directions.fibonacci)
        return np.hstack([dirs3, np.zeros_like(dirs3)]), True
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
    return (np.array(rows) if rows else np.zeros((0, 6))), lengths == {3}


def _check_size(sweep: Sweep, max_cells: int, errors: list) -> None:
    """The grid's cells under the cap, and cells x directions under MAX_LPS."""
    n = cell_count(sweep)
    cap = min(max_cells, MAX_CELLS, sweep.spec.max_cells or MAX_CELLS)
    if n > cap:
        errors.append(("grid", f"{n} cells is more than max_cells = {cap} (the spec's max_cells can lower "
                               f"the cap, coopload sweep --max-cells raise it, up to {MAX_CELLS})"))
    k = len(sweep.directions)
    if n * k > MAX_LPS:
        errors.append(("directions", f"{n} cells x {k} directions = {n * k} LPs, "
                                     f"more than {MAX_LPS:.0e} in one sweep"))


__all__ = ["DEFAULT_MAX_CELLS", "MAX_CELLS", "Axis", "Fibonacci", "Grid", "Range", "SpecError", "Sweep", "SweepSpec",
           "arm_names", "axis_values", "fibonacci_sphere", "load_spec", "read_document"]

"""Turn validation failures into messages that name the field path."""

from __future__ import annotations

from pydantic import ValidationError

_UNION_TAGS = {"float", "int", "str", "bool", "list", "function-after", "constrained-float",
               "GraspArm", "JacobianArm", "RobotArm"}  # the arm kinds (allocator.schema.ARM_KINDS)


def field_path(loc) -> str:
    return ".".join(str(p) for p in loc) or "(request)"


def format_validation_error(exc: ValidationError, prefix: str = "") -> list[dict]:
    """[{field, message}] with paths like 'arms.0.jacobian'. Union branches that
    pydantic tags onto the path (e.g. 'float', 'list[...]') are dropped, and the
    branches' messages for one field are joined into one ("... or ...")."""
    out: dict[str, list[str]] = {}
    for err in exc.errors(include_url=False):
        loc = [p for p in err.get("loc", ()) if not (isinstance(p, str) and ("[" in p or p in _UNION_TAGS))]
        path = field_path(([prefix] if prefix else []) + loc)
        msg = err.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        msgs = out.setdefault(path, [])
        if msg not in msgs:
            msgs.append(msg)
    return [{"field": path, "message": msgs[0] if len(msgs) == 1 else "; or ".join(msgs)}
            for path, msgs in out.items()]

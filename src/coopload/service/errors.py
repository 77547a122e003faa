"""Turn validation failures into messages that name the field path."""

from __future__ import annotations

from pydantic import ValidationError

_UNION_TAGS = {"float", "int", "str", "bool", "list", "function-after", "constrained-float",
               "GraspArm", "JacobianArm", "RobotArm",  # the arm kinds (schemas.allocation.ARM_KINDS)
               "ContactLimit", "WrenchBox"}  # the limit kinds (schemas.limits.LIMIT_KINDS)


def field_path(loc) -> str:
    return ".".join(str(p) for p in loc) or "(request)"


#: longest field path quoted back (a huge dict key, e.g. locked_joints.<name>, is cut short)
MAX_FIELD = 200


def format_validation_error(exc: ValidationError, prefix: str = "", document: str | None = None,
                            hint: str = "") -> list[dict]:
    """[{field, message}] with paths like 'arms.0.jacobian'. Union branches that
    pydantic tags onto the path (e.g. 'float', 'list[...]') are dropped, and the
    branches' messages for one field are joined into one ("... or ...").

    document: what was parsed ("body", "frame"): pydantic's "Invalid JSON: ..." then reads
    "the <document> is not valid JSON (...)" followed by ``hint``."""
    out: dict[str, list[str]] = {}
    for err in exc.errors(include_url=False):
        loc = [p for p in err.get("loc", ()) if not (isinstance(p, str) and ("[" in p or p in _UNION_TAGS))]
        path = field_path(([prefix] if prefix else []) + loc)
        if len(path) > MAX_FIELD:
            path = f"{path[:MAX_FIELD]}... ({len(path)} characters)"
        msg = err.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        elif document is not None and msg.startswith("Invalid JSON"):
            msg = f"the {document} is not valid JSON ({msg[len('Invalid JSON: '):]}){hint}"
        msgs = out.setdefault(path, [])
        if msg not in msgs:
            msgs.append(msg)
    return [{"field": path, "message": msgs[0] if len(msgs) == 1 else "; or ".join(msgs)}
            for path, msgs in out.items()]

"""Turn validation failures into messages that name the field path."""

from __future__ import annotations

from pydantic import ValidationError


def field_path(loc) -> str:
    return ".".join(str(p) for p in loc) or "(request)"


def format_validation_error(exc: ValidationError, prefix: str = "") -> list[dict]:
    """[{field, message}] with paths like 'arms.0.jacobian'. Union branches that
    pydantic tags onto the path (e.g. 'float', 'list[...]') are dropped."""
    out, seen = [], set()
    for err in exc.errors(include_url=False):
        loc = [p for p in err.get("loc", ()) if not (isinstance(p, str) and ("[" in p or p in {
            "float", "int", "str", "bool", "list", "function-after", "constrained-float"}))]
        path = field_path(([prefix] if prefix else []) + loc)
        msg = err.get("msg", "invalid")
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if (path, msg) not in seen:
            seen.add((path, msg))
            out.append({"field": path, "message": msg})
    return out

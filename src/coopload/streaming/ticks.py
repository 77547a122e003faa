"""A session tick's typed decoder (msgspec): JSON text, msgpack bytes or a Python dict -> ``TickFrame``.

The structs below state the same fields, types and bounds as the ``SessionTick`` model
(coopload/service/schemas/sessions.py, which documents them and stays the schema the docs and the
tests compare against). msgspec decides in one pass, straight from the bytes, whether a tick is
accepted: strictly (a number is an int or a float, never a bool or a string; no unknown field;
NaN and inf fail the bounds). It stops at the first problem, so a refused tick is explained by the
model, which names every bad field (``Session`` does that: the error path only).

Checks that need the session (joint counts, t increasing, q within the joint limits) and the
quaternion's normalisation are the session's.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

import msgspec
from msgspec import UNSET, Meta, Struct, UnsetType, field

from coopload.bounds import MAX_ABS, MAX_ARMS, MAX_JOINTS, MAX_POSITION, MAX_SEQ, MAX_TICK_TIME

Finite = Annotated[float, Meta(ge=-MAX_ABS, le=MAX_ABS)]
Vec3 = Annotated[list[Finite], Meta(min_length=3, max_length=3)]
Joints = Annotated[list[Finite], Meta(min_length=1, max_length=MAX_JOINTS)]
Position = Annotated[list[Annotated[float, Meta(ge=-MAX_POSITION, le=MAX_POSITION)]], Meta(min_length=3, max_length=3)]
Quat = Annotated[list[Finite], Meta(min_length=4, max_length=4)]


def _zeros3() -> list[float]:
    return [0.0, 0.0, 0.0]


class WrenchFrame(Struct, forbid_unknown_fields=True):
    """A wrench [N, N*m]; a missing part is zero."""

    force: Vec3 = field(default_factory=_zeros3)
    torque: Vec3 = field(default_factory=_zeros3)


class ArmFrame(Struct, forbid_unknown_fields=True):
    """One arm's measurements: q [rad], dq [rad/s], tau [N*m]; wrist_wrench or None."""

    q: Joints
    dq: Joints
    tau: Joints
    wrist_wrench: WrenchFrame | None = None


class TickFrame(Struct, forbid_unknown_fields=True):
    """One tick (``SessionTick``'s fields). desired_wrench and object_orientation: UNSET when not given."""

    seq: Annotated[int, Meta(ge=0, le=MAX_SEQ)]
    t: Annotated[float, Meta(ge=-MAX_TICK_TIME, le=MAX_TICK_TIME)]
    object_position: Position
    arms: Annotated[list[ArmFrame], Meta(min_length=1, max_length=MAX_ARMS)]
    type: Literal["tick"] = "tick"
    desired_wrench: WrenchFrame | UnsetType = UNSET
    object_orientation: Quat | UnsetType = UNSET


_JSON = msgspec.json.Decoder(TickFrame)
_MSGPACK = msgspec.msgpack.Decoder(TickFrame)

#: What every decoder raises for a refused tick (msgspec's ValidationError is a DecodeError).
Refused = msgspec.DecodeError


def from_json(data: bytes | bytearray | str) -> TickFrame:
    """A tick from JSON text (Refused when it is not one)."""
    return _JSON.decode(data)


def from_msgpack(data: bytes | bytearray) -> TickFrame:
    """A tick from exactly one msgpack map (Refused when it is not one, or has bytes after it)."""
    return _MSGPACK.decode(data)


def from_python(data: dict) -> TickFrame:
    """A tick from a dict of plain Python values, as JSON would give them (Refused when it is not one)."""
    return msgspec.convert(data, TickFrame)


def decode(data) -> TickFrame:
    """A tick from a dict, JSON text (str, or bytes) or a TickFrame as it is (Refused when it is not one)."""
    if type(data) is TickFrame:
        return data
    if type(data) is dict:
        return from_python(data)
    if isinstance(data, (bytes, bytearray, str)):
        return from_json(data)
    raise Refused(f"Expected a tick (a dict, JSON text or a SessionTick), got `{type(data).__name__}`")


_AT = re.compile(r" - at `\$(.*)`$")
_UNKNOWN = re.compile(r"^Object contains unknown field `(.*)`$")
_MISSING = re.compile(r"^Object missing required field `(.*)`$")


def error(exc: msgspec.DecodeError) -> dict:
    """msgspec's refusal as {field, message}: its path as 'arms.0.q.2' ('(frame)' for the whole
    frame); an unknown or missing field is named itself."""
    text = str(exc)
    m = _AT.search(text)
    path = m.group(1) if m else ""
    message = text[:m.start()] if m else text
    parts = [p for p in re.split(r"[.\[\]]", path) if p]
    for pattern, what in ((_UNKNOWN, "not a field of this object"), (_MISSING, "missing (required)")):
        named = pattern.match(message)
        if named:
            parts.append(named.group(1))
            message = what
    return {"field": ".".join(parts) or "(frame)", "message": message}

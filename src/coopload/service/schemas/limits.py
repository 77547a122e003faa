"""Limit kinds in a request: ``LimitSpec``, a union told apart by its field ``kind``.

Each variant names its arm (``arm``: the arm's name as results give it, default
arm1, arm2, ...) and builds its core limit (coopload/core/limits/) with ``build``;
the service passes what they build to the Allocator as ``limits=``. A new kind is
one file in coopload/core/limits/ and one variant here, added to ``LimitSpec``.

An arm's ``contact`` field (arms[i].contact) is the contact kind without ``kind``
and ``arm``: the service builds it through the same ``build``.
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal

from pydantic import ConfigDict, Discriminator, Field, Tag, ValidationInfo, field_validator, model_validator

from coopload.core.contact import ContactSpec
from coopload.core.limits import ContactWrenchCone, WrenchBoxLimit
from coopload.core.limits import Limit as CoreLimit
from coopload.service.schemas.common import MAX_ABS, MAX_POSITION, Limit, Strict, Vec3

#: Most entries in a request's ``limits``: a few kinds per arm.
MAX_LIMITS = 32
ArmName = Annotated[str, Field(min_length=1, max_length=64)]
_ARM = Field(description="The arm the limit belongs to, by its name in the results (default names arm1, arm2, "
             "... by 1-based position; a repeated name is '<name>#<position>').")
Bounds3 = Annotated[list[Limit | None], Field(min_length=3, max_length=3)] | Limit | None


#: Largest friction coefficient a contact may declare (rubber on rubber is ~1-2).
MAX_MU = 10.0
_UNIT_TOL = 1e-6  # unit length and perpendicularity of a contact's axes


class Contact(Strict):
    """A flat rectangular pad pressed against the object (issue 12); object axes.

    The contact frame is (tangent, normal x tangent, normal); the grasp point is the
    pad's centre. The pad's wrench on the object must stay in its friction /
    centre-of-pressure cone (coopload/core/contact.py, 17 rows 'armN.contact.<row>').
    """

    normal: Vec3 = Field(description="Unit vector from the pad into the object, object axes.")
    tangent: Vec3 = Field(description="Unit vector perpendicular to normal, object axes: the contact "
                          "frame's x (y = normal x tangent).")
    mu: Annotated[float, Field(gt=0, le=MAX_MU, allow_inf_nan=False)] = Field(
        description=f"Friction coefficient (> 0, at most {MAX_MU:g}).")
    half_size: Annotated[list[Annotated[float, Field(gt=0, le=MAX_POSITION, allow_inf_nan=False)]],
                         Field(min_length=2, max_length=2)] = Field(
        description="[X, Y]: the pad's half extents along the contact frame's x and y [m].")
    min_normal_force: Annotated[float, Field(ge=0, le=MAX_ABS, allow_inf_nan=False)] = Field(
        0.0, description="Least normal force the pad must keep [N].")

    @field_validator("normal", "tangent")
    @classmethod
    def _unit(cls, v, info: ValidationInfo):
        n = math.sqrt(sum(c * c for c in v))
        if abs(n - 1.0) > _UNIT_TOL:
            raise ValueError(f"length {n:.6g}; a unit vector expected")
        if info.field_name == "tangent" and "normal" in info.data:
            dot = sum(a * b for a, b in zip(v, info.data["normal"]))
            if abs(dot) > _UNIT_TOL:
                raise ValueError(f"not perpendicular to the normal (dot product {dot:.3g})")
        return v

    #: the cone's rows are scaled by the request's force scale (ContactWrenchCone's force_scale)
    uses_force_scale: ClassVar[bool] = True

    def build(self, arm: int, arm_name: str, where: str, force_scale: float) -> CoreLimit:
        """The cone's limit for arm ``arm`` (index) named ``arm_name``; ``where``: this spec's field."""
        spec = ContactSpec(self.normal, self.tangent, self.mu, tuple(self.half_size), self.min_normal_force,
                           where=where)
        return ContactWrenchCone(arm, arm_name, spec, force_scale)


class ContactLimit(Contact):
    """A pad's contact wrench cone as an entry of ``limits`` (the same as arms[i].contact)."""

    kind: Literal["contact"] = Field(description="'contact'.")
    arm: ArmName = _ARM


def _some_bound(schema: dict) -> None:
    # "at least one axis bounded", in JSON Schema: force or torque neither null nor only nulls
    unbounded = {"anyOf": [{"type": "null"}, {"type": "array", "items": {"type": "null"}}]}
    schema["anyOf"] = [{"required": [f], "properties": {f: {"not": unbounded}}} for f in ("force", "torque")]


class WrenchBox(Strict):
    """Per-axis bounds on the wrench arm i applies to the object, world axes (a force-limited arm).

    |f_x|, |f_y|, |f_z| <= force and |m_x|, |m_y|, |m_z| <= torque, on F_i as the response's
    arms[i].wrench gives it (at the grasp point, world axes): rows '<arm>.wrench_box.fx' ... '.mz'.
    """

    model_config = ConfigDict(json_schema_extra=_some_bound)

    kind: Literal["wrench_box"] = Field(description="'wrench_box'.")
    arm: ArmName = _ARM
    force: Bounds3 = Field(None, description="|force| bound per world axis [N]: one number for x, y, z, or "
                           "3 (null = none).")
    torque: Bounds3 = Field(None, description="|torque| bound per world axis [N*m], about the grasp point: "
                            "one number for x, y, z, or 3 (null = none).")

    uses_force_scale: ClassVar[bool] = False

    @model_validator(mode="after")
    def _bounded(self):
        if all(_none(v) for v in (self.force, self.torque)):
            raise ValueError("a wrench_box bounds at least one axis: give force or torque")
        return self

    def build(self, arm: int, arm_name: str, where: str, force_scale: float) -> CoreLimit:
        """The box's limit for arm ``arm`` (index) named ``arm_name``."""
        return WrenchBoxLimit(arm, arm_name, self.force, self.torque)


def _none(v) -> bool:
    return v is None or (isinstance(v, list) and all(x is None for x in v))


#: kind -> the variant's tag (its class name), which error paths drop (service/errors.py), so that a
#: bad field reads 'limits.0.force', as the body spells it
_KINDS = {"contact": "ContactLimit", "wrench_box": "WrenchBox"}
#: The tags, as they appear (and are dropped) in validation error paths.
LIMIT_KINDS = tuple(_KINDS.values())


def _limit_kind(v) -> str | None:
    kind = v.get("kind") if isinstance(v, dict) else getattr(v, "kind", None)
    return _KINDS.get(kind) if isinstance(kind, str) else None


#: One limit of a request, by ``kind``: 'contact' (ContactLimit) or 'wrench_box' (WrenchBox).
LimitSpec = Annotated[
    Annotated[ContactLimit, Tag("ContactLimit")] | Annotated[WrenchBox, Tag("WrenchBox")],
    Discriminator(_limit_kind, custom_error_type="limit_kind", custom_error_message=(
        f"a limit is an object with 'arm' and 'kind': one of {', '.join(repr(k) for k in _KINDS)}"))]

__all__ = ["LimitSpec", "LIMIT_KINDS", "Contact", "ContactLimit", "WrenchBox", "MAX_LIMITS", "MAX_MU"]

"""The schema's shared pieces: the strict base model, number ranges, 3-vectors and limit bounds.

Kept apart from allocation.py so that limits.py (the limit kinds) and allocation.py
(the request, which lists limits) both import them without a circle.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

#: Largest magnitude accepted for any number (SI units). Far past any physical
#: cooperative-manipulation value, and small enough that every product the
#: allocator forms stays finite, so a request can never overflow to inf/NaN.
MAX_ABS = 1e6
#: Largest |coordinate| of a position [m] (grasp vectors, object and base positions, tool offsets):
#: a work cell, not a planet. With share weights in [MIN_SHARE, MAX_SHARE] this bounds the
#: condition number of G W G^T, so every request the schema accepts has a well-defined G^W.
MAX_POSITION = 10.0
#: Limits (torque, internal and wrench-box bounds) lie in [MIN_LIMIT, MAX_LIMIT].
MIN_LIMIT, MAX_LIMIT = 1e-6, 1e9

Finite = Annotated[float, Field(ge=-MAX_ABS, le=MAX_ABS, allow_inf_nan=False)]
Limit = Annotated[float, Field(ge=MIN_LIMIT, le=MAX_LIMIT, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


__all__ = ["MAX_ABS", "MAX_POSITION", "MIN_LIMIT", "MAX_LIMIT", "Finite", "Limit", "Vec3", "Strict"]

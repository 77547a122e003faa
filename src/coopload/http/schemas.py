"""Response models of the service's own endpoints (the allocation schema lives in coopload.service.schemas.allocation)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


HOT_PATH = ("Which path the allocator's per-tick arithmetic takes in this process: 'compiled' "
            "(coopload/core/_fastpath.c) or 'numpy: <why the compiled one is not loaded>'.")


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorItem(_Model):
    """One problem with a request."""

    field: str = Field(description="Path of the offending field, e.g. 'arms.0.jacobian' (0-based list "
                       "indices); '(request)' for the body as a whole, or a header name.")
    message: str = Field(description="What is wrong and what is expected, in words.")


class ErrorResponse(_Model):
    """Every error (401, 404, 405, 413, 422, 500) has this shape."""

    detail: list[ErrorItem] = Field(description="The problems found, at least one.")


class SolverInfo(_Model):
    """One QP backend."""

    name: str = Field(description="Backend name, the value of the request's 'solver'.")
    package: str = Field(description="Python distribution that provides it.")
    version: str | None = Field(description="Installed version of that distribution (null if missing).")
    available: bool = Field(description="Whether it imports and can be used.")
    tolerance: float | None = Field(description="Accuracy it is set to reach, as a fraction of each "
                                    "limit (dimensionless; null if unavailable).")
    native_time_limit: bool = Field(description="Whether the backend itself stops at the request's "
                                    "time_limit_ms (otherwise the service checks the time after the solve).")
    error: str | None = Field(description="Why it is unavailable (null if available).")


class SolversResponse(_Model):
    """The QP backends."""

    default: str = Field(description="Backend used when a request names none.")
    hot_path: str = Field(description=HOT_PATH)
    solvers: list[SolverInfo] = Field(description="All backends, available or not.")


class Health(_Model):
    """Liveness."""

    status: Literal["ok"] = Field(description="'ok' while the process serves requests.")
    version: str = Field(description="coopload version.")
    auth: bool = Field(description="Whether /v1 requests need a bearer token (COOPLOAD_TOKEN is set).")
    hot_path: str = Field(description=HOT_PATH)

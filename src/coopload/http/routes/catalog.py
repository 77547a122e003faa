"""GET /v1/solvers: what the allocator can use (the robots are in ``coopload/http/routes/robots.py``)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from coopload.core.solvers import DEFAULT_SOLVER, solver_info

from coopload.http.deps import settings
from coopload.http.errors import AUTH_ERRORS
from coopload.http.schemas import SolversResponse

router = APIRouter()


@router.get("/v1/solvers", response_model=SolversResponse, responses=AUTH_ERRORS, tags=["catalog"],
            summary="QP backends", operation_id="list_solvers")
async def solvers(request: Request):
    """Every backend with its package version, availability and accuracy, and which path the
    allocator's per-tick arithmetic takes."""
    return SolversResponse(default=DEFAULT_SOLVER, hot_path=settings(request).hot_path, solvers=solver_info())

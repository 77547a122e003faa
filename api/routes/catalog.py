"""GET /v1/solvers: what the allocator can use (the robots are in ``api/routes/robots.py``)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from allocator import service
from allocator.solvers import DEFAULT_SOLVER, solver_info

from ..deps import settings
from ..errors import AUTH_ERRORS
from ..schemas import SolversResponse

router = APIRouter()


@router.get("/v1/solvers", response_model=SolversResponse, responses=AUTH_ERRORS, tags=["catalog"],
            summary="QP backends", operation_id="list_solvers")
async def solvers(request: Request):
    """Every backend with its package version, availability and accuracy, and which path the
    allocator's per-tick arithmetic takes."""
    return SolversResponse(default=DEFAULT_SOLVER, hot_path=settings(request).hot_path, solvers=[
        {**s, "native_time_limit": s["name"] in service.NATIVE_TIME_LIMIT} for s in solver_info()])

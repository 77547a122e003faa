"""GET /v1/solvers and /v1/robots: what the allocator can use."""

from __future__ import annotations

from fastapi import APIRouter, Request

from allocator import service
from allocator.robot import robot_catalog
from allocator.solvers import DEFAULT_SOLVER, solver_info

from ..deps import settings
from ..errors import AUTH_ERRORS
from ..schemas import RobotsResponse, SolversResponse

router = APIRouter()


@router.get("/v1/solvers", response_model=SolversResponse, responses=AUTH_ERRORS, tags=["catalog"],
            summary="QP backends", operation_id="list_solvers")
async def solvers(request: Request):
    """Every backend with its package version, availability and accuracy, and which path the
    allocator's per-tick arithmetic takes."""
    return SolversResponse(default=DEFAULT_SOLVER, hot_path=settings(request).hot_path, solvers=[
        {**s, "native_time_limit": s["name"] in service.NATIVE_TIME_LIMIT} for s in solver_info()])


@router.get("/v1/robots", response_model=RobotsResponse, responses=AUTH_ERRORS, tags=["catalog"],
            summary="Bundled robot models", operation_id="list_robots")
async def robots():
    """Joints (position limits in rad, torque ratings in N*m), frames and end-effector frame of each
    bundled robot model."""
    return RobotsResponse(robots=robot_catalog())

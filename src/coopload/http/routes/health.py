"""GET /healthz: liveness."""

from __future__ import annotations

from fastapi import APIRouter, Request

from coopload.http.deps import settings
from coopload.http.schemas import Health

router = APIRouter()


@router.get("/healthz", response_model=Health, tags=["service"], summary="Liveness", operation_id="health")
async def healthz(request: Request):
    s = settings(request)
    return Health(status="ok", version=request.app.version, auth=s.auth, hot_path=s.hot_path)

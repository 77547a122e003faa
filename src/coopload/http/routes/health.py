"""GET /healthz (kept for compatibility), /livez, /readyz and /metrics: not under /v1, so no token."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response

from coopload import settings as library

from coopload.http import metrics, readiness
from coopload.http.deps import settings
from coopload.http.errors import error_response
from coopload.http.schemas import Health

router = APIRouter()


@router.get("/healthz", response_model=Health, tags=["service"], summary="Liveness", operation_id="health")
async def healthz(request: Request):
    s = settings(request)
    return Health(status="ok", version=request.app.version, auth=s.auth, hot_path=s.hot_path)


@router.get("/livez", tags=["service"], summary="Liveness (the process serves)", operation_id="livez")
async def livez():
    """200 while this worker's event loop answers; nothing else is checked (a restart would not help)."""
    return {"status": "ok"}


@router.get("/readyz", tags=["service"], summary="Readiness", operation_id="readyz",
            responses={503: {"description": "Not ready: 'reasons' says why"}})
async def readyz():
    """200 when work may be sent here: the robot registry answers, every worker is serving and this
    one is not draining; else 503 with the reasons."""
    reasons = await readiness.problems()
    if reasons:
        return JSONResponse({"status": "unready", "reason": "; ".join(reasons), "reasons": reasons},
                            status_code=503, headers={"cache-control": "no-store"})
    return JSONResponse({"status": "ready"}, headers={"cache-control": "no-store"})


@router.get("/metrics", tags=["service"], summary="Prometheus metrics", operation_id="metrics",
            response_class=Response, responses={200: {"content": {"text/plain": {}}}})
async def prometheus():
    """The whole service's metrics in Prometheus' text format (coopload/http/metrics.py lists them); 404
    when they are served on a port of their own (COOPLOAD_METRICS_PORT)."""
    apart = library.get(library.METRICS_PORT)
    if apart:
        return error_response(404, [{"field": "(request)", "message": f"GET /metrics is served on port {apart} "
                                     f"({library.METRICS_PORT})"}])
    robots, _ = await readiness.registry()
    return Response(metrics.scrape(robots), media_type=metrics.CONTENT_TYPE)

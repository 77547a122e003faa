"""POST /v1/capacity: how large a disturbance the arms can absorb (``allocator.capacity``).

The body is parsed like the allocation routes' (pydantic's JSON parser: JSON ``NaN`` fails on its
field) and errors are answered in the service's one shape. A query takes up to its
``time_limit_ms`` (default 1 s), so it runs in the threadpool, never on the event loop.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from allocator import service
from allocator.capacity import capacity as run_capacity
from allocator.capacity_schema import CapacityRequest, CapacityResponse
from allocator.errors import format_validation_error

from ..errors import BODY_ERRORS, INTERNAL, error_bytes
from ..openapi import JSON

CAPACITY = "/v1/capacity"
log = logging.getLogger("coopload.api")
router = APIRouter()


def _request_schema() -> dict:
    # the request's models are the AllocationRequest's components (api/openapi.py adds them)
    schema = CapacityRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    schema.pop("$defs", None)
    return schema


BODY = {"requestBody": {"required": True, "content": {JSON: {
    "schema": _request_schema(),
    "example": {"desired_wrench": {"force": [0.0, 0.0, 33.9], "torque": [0.0, 0.0, 0.0]},
                "arms": [{"name": "arm1", "grasp": [-0.25, 0.0, 0.0],
                          "jacobian": [[1.0 if r == c else 0.0 for c in range(6)] for r in range(6)],
                          "bias": [0.0] * 6},
                         {"name": "arm2", "grasp": [0.25, 0.0, 0.0],
                          "jacobian": [[1.0 if r == c else 0.0 for c in range(6)] for r in range(6)],
                          "bias": [0.0] * 6, "torque_limit": [40.0, 40.0, 40.0, 20.0, 20.0, 20.0]}],
                "disturbed": "arm1", "n_directions": 8, "polytope": True}}}}}


def handle(body: bytes) -> tuple[int, bytes]:
    """One POST body -> (HTTP status, JSON bytes): 200, 422 naming each bad field, or 500 without details."""
    if not body.strip():
        return 422, error_bytes([{"field": "(request)", "message": "the body is empty: send one capacity "
                                  "request as a JSON object (see /docs)"}])
    try:
        request = CapacityRequest.model_validate_json(body)
    except ValidationError as exc:
        return 422, error_bytes(format_validation_error(exc))
    try:
        return 200, run_capacity(request).model_dump_json().encode()
    except service.RequestError as exc:
        return 422, error_bytes([{"field": exc.field, "message": exc.message}])
    except Exception:  # never a traceback to the client
        log.exception("capacity failed")
        return 500, error_bytes(INTERNAL)


@router.post(CAPACITY, response_model=CapacityResponse, responses=BODY_ERRORS, openapi_extra=BODY,
             tags=["capacity"], summary="Compensation capacity and force polytope", operation_id="capacity")
async def capacity(request: Request):
    """For the disturbed arm d and each direction u: s_full, the largest disturbance s u that is fully
    compensated (the QP feasible at alpha = 1), s_any, the largest at which the QP is feasible at all,
    and the limits that bind; and the exact polytope of fully compensable forces (vertices, faces).
    Bounded by time_limit_ms (default 1000): what is not reached answers 'timeout'."""
    status, payload = await run_in_threadpool(handle, await request.body())
    return Response(payload, status_code=status, media_type=JSON)

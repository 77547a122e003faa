"""POST /v1/capacity: how large a disturbance the arms can absorb (``coopload.capacity.polytope``).

The body is parsed like the allocation routes' (pydantic's JSON parser: JSON ``NaN`` fails on its
field) and errors are answered in the service's one shape. A query takes up to its
``time_limit_ms`` (default 1 s), so it is admitted as expensive work (``coopload/http/admission.py``): parsed
and run on the worker's expensive threads, never on the event loop; 503 with ``Retry-After`` when
their queue is full.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError

from coopload.service import allocate as service
from coopload.capacity.polytope import capacity as run_capacity
from coopload.service.schemas.capacity import MAX_CAPACITY_TIME_LIMIT_MS, CapacityRequest, CapacityResponse
from coopload.service.errors import format_validation_error

from coopload.http.admission import Busy, admission, text_headers
from coopload.http.errors import BODY_ERRORS, BUSY_ERRORS, INTERNAL, error_bytes
from coopload.http.openapi import JSON

CAPACITY = "/v1/capacity"
log = logging.getLogger("coopload.api")
router = APIRouter()


def _request_schema() -> dict:
    # the request's models are the AllocationRequest's components (coopload/http/openapi.py adds them)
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


#: bodies up to this size are parsed on the event loop, before admission, for their time limit
INLINE_PARSE = 64 << 10


def parse(body: bytes) -> CapacityRequest | tuple[int, bytes]:
    """Body bytes -> CapacityRequest, or (422, JSON bytes naming each bad field)."""
    if not body.strip():
        return 422, error_bytes([{"field": "(request)", "message": "the body is empty: send one capacity "
                                  "request as a JSON object (see /docs)"}])
    try:
        return CapacityRequest.model_validate_json(body)
    except ValidationError as exc:
        return 422, error_bytes(format_validation_error(exc))


def compute(request: CapacityRequest | bytes) -> tuple[int, bytes]:
    """A request (or its body) -> (HTTP status, JSON bytes): 200, 422 naming each bad field, or 500
    without details."""
    if isinstance(request, bytes):
        request = parse(request)
        if isinstance(request, tuple):
            return request
    try:
        return 200, run_capacity(request).model_dump_json().encode()
    except service.RequestError as exc:
        return 422, error_bytes([{"field": exc.field, "message": exc.message}])
    except Exception:  # never a traceback to the client
        log.exception("capacity failed")
        return 500, error_bytes(INTERNAL)


@router.post(CAPACITY, response_model=CapacityResponse, responses={**BODY_ERRORS, **BUSY_ERRORS}, openapi_extra=BODY,
             tags=["capacity"], summary="Compensation capacity and force polytope", operation_id="capacity")
async def capacity(request: Request):
    """For the disturbed arm d and each direction u: s_full, the largest disturbance s u that is fully
    compensated (the QP feasible at alpha = 1), s_any, the largest at which the QP is feasible at all,
    and the limits that bind; and the exact polytope of fully compensable forces (vertices, faces).
    Bounded by time_limit_ms (default 1000): what is not reached answers 'timeout'. The time waited in
    this worker's queue of expensive requests comes in the Server-Timing header (queue;dur= [ms])."""
    try:
        admission().admit()  # a refusal costs no parsing
        query, bound = await request.body(), MAX_CAPACITY_TIME_LIMIT_MS
        if len(query) <= INLINE_PARSE:  # a small body is parsed here, for its own time limit
            query = parse(query)
            if isinstance(query, tuple):
                return Response(query[1], status_code=query[0], media_type=JSON)
            bound = query.time_limit_ms
        (status, payload), timing = await admission().run(request.scope, bound / 1e3, compute, query)
    except Busy as busy:
        status, payload, headers = busy.response()
        return Response(payload, status_code=status, media_type=JSON, headers=text_headers(headers))
    return Response(payload, status_code=status, media_type=JSON, headers=text_headers([timing]))

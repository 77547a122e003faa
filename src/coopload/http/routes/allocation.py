"""POST /v1/allocate and /v1/compare: thin routes over ``coopload.service.allocate``.

Both parse and validate the body in one step with pydantic's JSON parser
(``model_validate_json``: JSON ``NaN`` / ``Infinity`` literals reach the schema and
fail on their field) and write the response with pydantic's JSON serialiser; both
measured faster than the generic FastAPI body path or orjson over ``model_dump()``.
``answer`` is the whole of a request; ``HANDLERS`` gives it to ``coopload.http.hotpath.HotPath``
too, so the routes here document the endpoints and are the fallback.
"""

from __future__ import annotations

import logging

import orjson

from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from coopload.service import allocate as service
from coopload.service.errors import format_validation_error
from coopload.service.schemas.allocation import AllocationRequest, AllocationResponse, CompareResponse

from coopload.http import metrics
from coopload.http.admission import INLINE_TIME_LIMIT_MS, Busy, admission, text_headers
from coopload.http.deps import settings
from coopload.http.errors import BODY_ERRORS, BUSY_ERRORS, INTERNAL, ApiError, error_bytes
from coopload.http.openapi import JSON, REQUEST_BODY

ALLOCATE, COMPARE = "/v1/allocate", "/v1/compare"
log = logging.getLogger("coopload.api")
router = APIRouter()


def parse_request(body: bytes) -> AllocationRequest:
    """Body bytes -> AllocationRequest, or ApiError(422) naming each bad field."""
    if not body.strip():
        raise ApiError(422, [{"field": "(request)", "message": "the body is empty: send one allocation "
                              "request as a JSON object (see /docs and examples/paper.json)"}])
    try:
        return AllocationRequest.model_validate_json(body)
    except ValidationError as exc:
        raise ApiError(422, format_validation_error(
            exc, document="body", hint="; send one allocation request as a JSON object")) from None


def handle(body: bytes, run) -> tuple[int, bytes]:
    """One POST body -> (HTTP status, JSON bytes): 200, 422 with field paths, or 500 without
    details. ``run`` maps an AllocationRequest to JSON bytes."""
    try:
        req = parse_request(body)
    except ApiError as exc:
        return exc.status, error_bytes(exc.errors)
    return solve(req, run)


async def answer(scope, body: bytes, run, offload: bool = False) -> tuple[int, bytes, list]:
    """``handle`` as the routes and the hot path serve it -> (status, JSON bytes, extra headers): a
    request whose time limit is over ``INLINE_TIME_LIMIT_MS`` is expensive work (``coopload/http/admission.py``:
    503 with Retry-After when its queue is full; Server-Timing with its queue wait), any other runs here
    (or in the threadpool with ``offload``)."""
    try:
        req = parse_request(body)
    except ApiError as exc:
        return exc.status, error_bytes(exc.errors), []
    if (req.time_limit_ms or 0.0) > INLINE_TIME_LIMIT_MS:
        try:
            (status, payload), timing = await admission().run(scope, req.time_limit_ms / 1e3, solve, req, run)
        except Busy as busy:
            return busy.response()
        return status, payload, [timing]
    status, payload = await run_in_threadpool(solve, req, run) if offload else solve(req, run)
    return status, payload, []


def solve(req: AllocationRequest, run) -> tuple[int, bytes]:
    """A parsed request -> (200, JSON bytes), 422 for a request the service refuses, or 500."""
    try:
        return 200, run(req)
    except ApiError as exc:
        return exc.status, error_bytes(exc.errors)
    except service.RequestError as exc:
        return 422, error_bytes([{"field": exc.field, "message": exc.message}])
    except Exception:  # never a traceback to the client
        log.exception("allocation failed")
        return 500, error_bytes(INTERNAL)


def _allocate_json(req: AllocationRequest) -> bytes:
    result, configs, grasps = service.solve(req)  # service.allocate_json, counted in the metrics
    metrics.allocated("allocate", result)
    return orjson.dumps(service.response_dict(result, configs, grasps))


def _compare_json(req: AllocationRequest) -> bytes:
    response = service.compare(req)
    for r in (response.analytic, response.qp):
        metrics.allocated("compare", r)
    return response.model_dump_json().encode()


# path -> what turns its AllocationRequest into JSON bytes (the hot path's map as well)
HANDLERS = {ALLOCATE: _allocate_json, COMPARE: _compare_json}


async def _answer(request: Request, run) -> Response:
    status, payload, headers = await answer(request.scope, await request.body(), run, settings(request).offload)
    return Response(payload, status_code=status, media_type=JSON, headers=text_headers(headers))


@router.post(ALLOCATE, response_model=AllocationResponse, responses={**BODY_ERRORS, **BUSY_ERRORS},
             openapi_extra=REQUEST_BODY, tags=["allocation"], summary="Allocate a desired object wrench", operation_id="allocate")
async def allocate(request: Request):
    """The allocator's request in, its response out (as `coopload allocate`). Infeasible limits give
    200 with status 'infeasible' and the conflicting limits; a time limit that is hit gives 'timeout';
    an analytic answer past a limit gives 'limit_violated' with the broken limits in 'violations'.
    A robot arm's q past a joint's position limits gives 422 naming the arm, the joint and its limits."""
    return await _answer(request, _allocate_json)


@router.post(COMPARE, response_model=CompareResponse, responses={**BODY_ERRORS, **BUSY_ERRORS},
             openapi_extra=REQUEST_BODY, tags=["allocation"], summary="Analytic allocation against the QP", operation_id="compare")
async def compare(request: Request):
    """The analytic allocation (alpha from the request, default 1) and the QP on the same request
    (the request's 'method' is ignored), with the limits the analytic one violates and by how much,
    alpha for each, the wrench difference per arm and the residual disturbance on the object. The
    analytic answer's status is 'limit_violated' when it breaks a limit, never 'optimal'."""
    return await _answer(request, _compare_json)

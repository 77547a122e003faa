"""POST /v1/placements: joint angles per arm that put each flange (or tool frame) on its grasp
(``coopload.service.placement``); the answer is the complete allocation request.

IK takes up to about a second per arm (up to three tries for an arm whose base is suggested), so a placement is admitted as expensive work
(``coopload/http/admission.py``), like a capacity query: run on the worker's expensive threads,
503 with ``Retry-After`` when their queue is full; 422 naming the field (an unreachable grasp:
the arm and how far short it falls [m]).
"""

from __future__ import annotations

import logging

import orjson
from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import ValidationError

from coopload.errors import RequestError
from coopload.service.errors import format_validation_error
from coopload.service.placement import placed
from coopload.service.schemas.allocation import AllocationRequest
from coopload.service.schemas.placement import PlacementRequest

from coopload.http.admission import Busy, admission, text_headers
from coopload.http.errors import BODY_ERRORS, BUSY_ERRORS, INTERNAL, error_bytes
from coopload.http.openapi import JSON

PLACEMENTS = "/v1/placements"
#: How long one arm's placement may take at most [s] (for the admission's Retry-After).
SECONDS_PER_ARM = 2.0
log = logging.getLogger("coopload.api")
router = APIRouter()


def _request_schema() -> dict:
    # the request's models are the AllocationRequest's components (coopload/http/openapi.py adds them),
    # but for PlacementArm, inlined here
    schema = PlacementRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    arm = schema.pop("$defs")["PlacementArm"]
    schema["properties"]["arms"]["items"] = arm
    return schema


BODY = {"requestBody": {"required": True, "content": {JSON: {
    "schema": _request_schema(),
    "example": {"object": {"mass": 2.0, "shape": {"box": {"size": [0.3, 0.1, 0.1]}}},
                "object_position": [0.5, 0.0, 0.4],
                "arms": [{"robot": "panda", "base": {"position": [0.0, -0.6, 0.0]}, "grasp": [0.0, -0.15, 0.0]},
                         {"robot": "panda", "base": {"position": [0.0, 0.6, 0.0]}, "grasp": [0.0, 0.15, 0.0]}]}}}}}


def parse(body: bytes) -> tuple[PlacementRequest, dict] | tuple[int, bytes]:
    """Body bytes -> (the validated request, its JSON as a dict), or (422, JSON bytes naming each bad field)."""
    if not body.strip():
        return 422, error_bytes([{"field": "(request)", "message": "the body is empty: send one placement "
                                  "request as a JSON object (see /docs)"}])
    try:
        return PlacementRequest.model_validate_json(body), orjson.loads(body)
    except ValidationError as exc:
        return 422, error_bytes(format_validation_error(exc))


def compute(raw: dict) -> tuple[int, bytes]:
    """A validated body's dict -> (HTTP status, JSON bytes): 200 with the placed request, 422 naming
    the field, or 500 without details."""
    try:
        return 200, orjson.dumps(placed(raw))
    except RequestError as exc:
        return 422, error_bytes([{"field": exc.field, "message": exc.message}])
    except ValidationError as exc:
        return 422, error_bytes(format_validation_error(exc))
    except Exception:  # never a traceback to the client
        log.exception("placement failed")
        return 500, error_bytes(INTERNAL)


@router.post(PLACEMENTS, response_model=AllocationRequest, responses={**BODY_ERRORS, **BUSY_ERRORS},
             openapi_extra=BODY, tags=["placement"], summary="Place the arms on their grasps (IK)",
             operation_id="placements")
async def placements(request: Request):
    """Joint angles per arm (pink IK on the robot's Pinocchio model) that put each grasp frame on its
    grasp (object axes, from the COM; grasp_orientation, or from above), each joint at least
    joint_limit_margin inside its limits. The answer is the request as an allocation request: each arm
    with q and a placement report (position error [m], orientation error [rad], joint-limit margin,
    manipulability). 422 naming the field; an unreachable grasp names the arm and how far short it falls."""
    try:
        admission().admit()
        parsed = parse(await request.body())
        if isinstance(parsed[0], int):
            return Response(parsed[1], status_code=parsed[0], media_type=JSON)
        req, raw = parsed
        (status, payload), timing = await admission().run(request.scope, SECONDS_PER_ARM * len(req.arms),
                                                          compute, raw)
    except Busy as busy:
        status, payload, headers = busy.response()
        return Response(payload, status_code=status, media_type=JSON, headers=text_headers(headers))
    return Response(payload, status_code=status, media_type=JSON, headers=text_headers([timing]))

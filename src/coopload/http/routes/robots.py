"""/v1/robots: the robot catalog (bundled and registered robots) and the registry's writes.

POST registers a URDF/MJCF robot (201 with its catalog entry; 409 for a taken name, bundled names
included, compared ignoring case; 422 naming the field for a refused description, caps included;
413 over the body cap or when the store holds COOPLOAD_MAX_ROBOTS robots). GET lists
(``?source=bundled|user``, from the entries stored at registration: no model is built) or shows
one (404 if unknown; 422 for a robot stored before today's checks that they refuse). DELETE removes a registered robot
(204; 404 if unknown; 403 for a bundled one, which is part of the package and cannot be
removed). With ``COOPLOAD_TOKEN`` set every /v1 call, these included, needs the bearer token.
"""

from __future__ import annotations

import logging
from typing import Literal

import orjson
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from coopload.robots import store as registry
from coopload.robots.description import DescriptionError
from coopload.service.errors import format_validation_error
from coopload.robots.library import RefusedRobot, UnknownRobot, catalog_entry, describe, quote
from coopload.robots.kinematics import robot_catalog
from coopload.service.schemas.robots import RobotEntry, RobotList, RobotRegistration

from coopload.http.admission import REGISTER_BOUND_S, Busy, admission, text_headers
from coopload.http.errors import AUTH_ERRORS, BODY_ERRORS, BUSY_ERRORS, ApiError
from coopload.http.openapi import JSON
from coopload.http.schemas import ErrorResponse

log = logging.getLogger("coopload.api")
RETRY_AFTER_S = 5  # [s] a write refused while the registry's database is down
_UNAVAILABLE = {503: {"model": ErrorResponse, "description": "The registry's database does not answer: registering "
                      "and removing robots is refused until it returns (registered robots are still served)."}}


def _warm() -> None:
    """Open the store and read its catalog as the worker starts, not on its first request."""
    try:
        robot_catalog()
    except Exception:  # noqa: BLE001 - the first request then says what is wrong
        log.exception("robots: the store could not be read at start")


router = APIRouter(on_startup=[_warm])

BUSY_ERRORS_OR_DOWN = {503: {"model": ErrorResponse, "description": BUSY_ERRORS[503]["description"] + " Also: "
                             + _UNAVAILABLE[503]["description"]}}
_NOT_FOUND = {404: {"model": ErrorResponse, "description": "No bundled or registered robot of that name."}}
_BAD_PARAM = {422: {"model": ErrorResponse, "description": "A query or path parameter out of its range; a robot "
                    "stored before today's checks that they refuse."}}


def _inline(schema: dict) -> dict:
    """A JSON Schema with its $defs written in place (the registration's are small, not recursive)."""
    defs = schema.pop("$defs", {})

    def walk(node):
        if isinstance(node, dict):
            ref = node.get("$ref", "")
            if ref.startswith("#/$defs/"):
                return walk({**defs[ref.split("/")[-1]], **{k: v for k, v in node.items() if k != "$ref"}})
            return {k: walk(v) for k, v in node.items()}
        if isinstance(node, list):
            return [walk(v) for v in node]
        return node

    return walk(schema)


REGISTRATION_BODY = {"requestBody": {"required": True, "content": {JSON: {
    "schema": _inline(RobotRegistration.model_json_schema())}}}}


def _parse(body: bytes) -> RobotRegistration:
    """Body bytes -> RobotRegistration, or ApiError(422) naming each bad field (as /v1/allocate)."""
    if not body.strip():
        raise ApiError(422, [{"field": "(request)", "message": "the body is empty: send a JSON object with name, "
                              "format, description and end_effector"}])
    try:
        return RobotRegistration.model_validate_json(body)
    except ValidationError as exc:
        raise ApiError(422, format_validation_error(exc, document="body")) from None


def _register(reg: RobotRegistration) -> dict:
    try:
        return registry.register(reg)
    except DescriptionError as exc:
        raise ApiError(422, [{"field": exc.field, "message": exc.message}]) from None
    except registry.NameTaken as exc:
        raise ApiError(409, [{"field": "name", "message": str(exc).partition(": ")[2]}]) from None
    except registry.StoreFull as exc:
        field, _, message = str(exc).partition(": ")
        raise ApiError(413, [{"field": field, "message": message}]) from None
    except registry.RegistryUnavailable as exc:
        raise _unavailable(exc) from None


def _unavailable(exc: Exception) -> ApiError:
    """503 for a write while the registry's database does not answer (reads go on from the catalog)."""
    field, _, message = str(exc).partition(": ")
    return ApiError(503, [{"field": field, "message": message}], headers={"retry-after": str(RETRY_AFTER_S)})


@router.post("/v1/robots", status_code=201, response_model=RobotEntry, tags=["robots"],
             summary="Register a robot (URDF or MJCF)", operation_id="add_robot", openapi_extra=REGISTRATION_BODY,
             responses={**BODY_ERRORS, **BUSY_ERRORS_OR_DOWN,
                        409: {"model": ErrorResponse, "description": "The name is taken (a bundled or registered "
                                                                     "robot, ignoring case)."},
                        413: {"model": ErrorResponse, "description": "Body over the cap, or the store holds "
                              "COOPLOAD_MAX_ROBOTS robots already."}})
async def add_robot(request: Request):
    """Register a robot from its description text: checked (no DTD/entities, no file references,
    inertials and effort limits present, end effector known), stripped of geometry, built with
    Pinocchio and stored. Answers its catalog entry."""
    try:  # parsing and building are expensive work (coopload/http/admission.py): 503 when its queue is full
        admission().admit()
        reg = _parse(await request.body())
        entry, timing = await admission().run(request.scope, REGISTER_BOUND_S, _register, reg, here=True)
    except Busy as busy:
        status, payload, headers = busy.response()
        return Response(payload, status_code=status, media_type=JSON, headers=text_headers(headers))
    return Response(RobotEntry.model_validate(entry).model_dump_json(), status_code=201, media_type=JSON,
                    headers=text_headers([timing]))


@router.get("/v1/robots", response_model=RobotList, responses={**AUTH_ERRORS, **_BAD_PARAM}, tags=["robots"],
            summary="Bundled and registered robots", operation_id="list_robots")
async def list_robots(source: Literal["bundled", "user"] | None = Query(
        None, description="Only bundled robots or only registered ('user') ones; default both.")):
    """Joints (position limits in rad, torque ratings in N*m), frames, end effector and mass of each
    robot, with its source."""
    entries = await run_in_threadpool(robot_catalog)
    # entries were held to RobotEntry when stored: serialised as they are, not validated again
    body = orjson.dumps({"robots": [e for e in entries if source is None or e["source"] == source]})
    return Response(body, media_type=JSON)


def _entry(name: str) -> dict:
    try:
        return catalog_entry(describe(name))
    except RefusedRobot as exc:
        raise ApiError(422, [{"field": "name", "message": str(exc)}]) from None
    except UnknownRobot as exc:
        raise ApiError(404, [{"field": "name", "message": str(exc)}]) from None


@router.get("/v1/robots/{name}", response_model=RobotEntry, responses={**AUTH_ERRORS, **_NOT_FOUND, **_BAD_PARAM},
            tags=["robots"], summary="One robot", operation_id="get_robot")
async def get_robot(name: str):
    """The catalog entry of one bundled or registered robot."""
    return Response(orjson.dumps(await run_in_threadpool(_entry, name)), media_type=JSON)


def _remove(name: str) -> None:
    try:
        removed = registry.default_store().remove(name)
    except registry.BundledRobot as exc:
        raise ApiError(403, [{"field": "name", "message": str(exc).partition(": ")[2]}]) from None
    except registry.RegistryUnavailable as exc:
        raise _unavailable(exc) from None
    if not removed:
        raise ApiError(404, [{"field": "name", "message": f"no registered robot {quote(name)}"}])


@router.delete("/v1/robots/{name}", status_code=204, tags=["robots"], summary="Remove a registered robot",
               operation_id="remove_robot", response_class=Response,
               responses={**AUTH_ERRORS, **_NOT_FOUND, **_BAD_PARAM, **_UNAVAILABLE,
                          403: {"model": ErrorResponse, "description": "A bundled robot cannot be removed."}})
async def remove_robot(name: str):
    """Remove a registered (user) robot. Requests that name it afterwards get 422."""
    await run_in_threadpool(_remove, name)
    return Response(status_code=204)

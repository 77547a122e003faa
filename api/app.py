"""The FastAPI application: thin routes over ``allocator.service``.

``create_app()`` builds it (uvicorn runs it as a factory: ``api.app:create_app``).
The hot endpoints (/v1/allocate, /v1/compare) parse and validate the body in
one step with pydantic's JSON parser (``model_validate_json``: JSON ``NaN`` /
``Infinity`` literals reach the schema and fail on their field) and write the
response with pydantic's JSON serialiser; both measured faster than the
generic FastAPI body path or orjson over ``model_dump()``.
"""

from __future__ import annotations

import logging
from importlib import metadata

import orjson

from fastapi import FastAPI, Request
from fastapi_offline import FastAPIOffline
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from allocator import service
from allocator.errors import format_validation_error
from allocator.native import kernel_state
from allocator.schema import MAX_ARMS, MAX_JOINTS, AllocationRequest, AllocationResponse, CompareResponse
from allocator.robot import robot_catalog
from allocator.solvers import DEFAULT_SOLVER, solver_info

from .schemas import ErrorResponse, Health, RobotsResponse, SolversResponse
from .security import MAX_BODY, TOKEN_ENV, Guard, token_from_env

_FROM_ENV = object()
JSON = "application/json"
log = logging.getLogger("coopload.api")
_INTERNAL = [{"field": "(server)", "message": "internal error; the server log has the details"}]


def _version() -> str:
    try:
        return metadata.version("coopload")
    except metadata.PackageNotFoundError:  # pragma: no cover - source tree without install
        return "0"


class ApiError(Exception):
    """An error answered with ``status`` and {"detail": [{"field", "message"}]}."""

    def __init__(self, status: int, errors: list[dict], headers: dict | None = None):
        super().__init__(errors)
        self.status, self.errors, self.headers = status, errors, headers


def _error(status: int, errors: list[dict], headers=None) -> JSONResponse:
    return JSONResponse({"detail": errors}, status_code=status, headers=headers)


def parse_request(body: bytes) -> AllocationRequest:
    """Body bytes -> AllocationRequest, or ApiError(422) naming each bad field."""
    if not body.strip():
        raise ApiError(422, [{"field": "(request)", "message": "the body is empty: send one allocation "
                              "request as a JSON object (see /docs and examples/paper.json)"}])
    try:
        return AllocationRequest.model_validate_json(body)
    except ValidationError as exc:
        errors = format_validation_error(exc)
        for e in errors:
            if e["message"].startswith("Invalid JSON"):
                e["message"] = (f"the body is not valid JSON ({e['message'][len('Invalid JSON: '):]}); "
                                "send one allocation request as a JSON object")
        raise ApiError(422, errors) from None


def _error_bytes(errors: list[dict]) -> bytes:
    return orjson.dumps({"detail": errors})


def handle(body: bytes, run) -> tuple[int, bytes]:
    """One POST body -> (HTTP status, JSON bytes): 200, 422 with field paths, or 500 without
    details. ``run`` maps an AllocationRequest to JSON bytes. Shared by the FastAPI routes and
    the hot path, so both answer alike."""
    try:
        return 200, run(parse_request(body))
    except ApiError as exc:
        return exc.status, _error_bytes(exc.errors)
    except service.RequestError as exc:
        return 422, _error_bytes([{"field": exc.field, "message": exc.message}])
    except Exception:  # never a traceback to the client
        log.exception("allocation failed")
        return 500, _error_bytes(_INTERNAL)


def _compare_json(req: AllocationRequest) -> bytes:
    return service.compare(req).model_dump_json().encode()


HANDLERS = {"/v1/allocate": service.allocate_json, "/v1/compare": _compare_json}


class HotPath:
    """POST /v1/allocate and /v1/compare straight to ``handle``, past FastAPI's routing and
    dependency machinery (measured at about 130 us a request on the benchmark machine). The
    FastAPI routes run the same ``handle``; they document the endpoints and are the fallback.
    Sits inside ``Guard``, so the token and size checks come first."""

    def __init__(self, app, offload: bool = False):
        self.app, self.offload = app, offload

    async def __call__(self, scope, receive, send):
        run = HANDLERS.get(scope["path"]) if scope["type"] == "http" and scope["method"] == "POST" else None
        if run is None:
            return await self.app(scope, receive, send)
        chunks = []
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if self.offload:
            status, payload = await run_in_threadpool(handle, body, run)
        else:
            status, payload = handle(body, run)
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})


_ERRORS = {
    401: {"model": ErrorResponse, "description": f"Missing or wrong bearer token (only when {TOKEN_ENV} "
          "is set)."},
}
_BODY_ERRORS = {
    **_ERRORS,
    413: {"model": ErrorResponse, "description": f"Body over {MAX_BODY} bytes."},
    422: {"model": ErrorResponse, "description": "Invalid request: each problem with its field path, e.g. "
          f"'arms.0.jacobian'. Also: more than {MAX_ARMS} arms, more than {MAX_JOINTS} joints per arm, "
          "non-finite numbers (JSON NaN/Infinity), a body that is not JSON."},
}
_REQUEST_BODY = {"requestBody": {"required": True, "content": {JSON: {
    "schema": {"$ref": "#/components/schemas/AllocationRequest"},
    "example": {"method": "qp", "solver": DEFAULT_SOLVER,
                "desired_wrench": {"force": [0.0, 0.0, 33.9], "torque": [0.0, 0.0, 0.0]},
                "arms": [{"name": "arm1", "grasp": [-0.25, 0.0, 0.0],
                          "disturbance": {"force": [0.0, 0.0, 25.0], "torque": [0.0, 0.0, 0.0]}},
                         {"name": "arm2", "grasp": [0.25, 0.0, 0.0]}]}}}}}


def create_app(token: str | None = _FROM_ENV, *, max_body: int = MAX_BODY, offload: bool = False,
               hot_path: bool = True) -> FastAPI:
    """The service.

    token: bearer token for /v1 (default: ``COOPLOAD_TOKEN``; None or "" for none).
    offload: run allocations in the threadpool (True) or on the event loop (False, the
      default: an allocation is short CPU work under the GIL, and the thread hop measured
      about 200 us a request). Warm solvers are cached per thread either way.
    hot_path: serve the POST endpoints through ``HotPath`` (False: through FastAPI only).
    """
    if token is _FROM_ENV:
        token = token_from_env()
    token = token or None
    hot = kernel_state()  # load the compiled allocator now, not on the first request
    # Swagger UI and ReDoc served from the package's own copies (fastapi-offline): /docs works
    # without internet access; the validator badge (an external request) is off.
    app = FastAPIOffline(
        title="coopload", version=_version(), separate_input_output_schemas=False,
        swagger_ui_parameters={"validatorUrl": None},
        description="Load distribution for K arms rigidly holding one object, with collision compensation "
        "through internal stress (Aladele & Hutchinson, recast as a QP). SI units (m, N, N*m, rad, s); "
        "vectors in world axes unless a field says otherwise; internal wrenches and internal limits in "
        "object axes. Errors: {\"detail\": [{\"field\", \"message\"}]}.")
    call = run_in_threadpool if offload else _inline

    @app.get("/healthz", response_model=Health, tags=["service"], summary="Liveness", operation_id="health")
    async def healthz():
        return Health(status="ok", version=app.version, auth=token is not None, hot_path=hot)

    @app.post("/v1/allocate", response_model=AllocationResponse, responses=_BODY_ERRORS,
              openapi_extra=_REQUEST_BODY, tags=["allocation"], summary="Allocate a desired object wrench",
              operation_id="allocate")
    async def allocate(request: Request):
        """The allocator's request in, its response out (as `coopload allocate`). Infeasible limits give
        200 with status 'infeasible' and the conflicting limits; a time limit that is hit gives 'timeout'."""
        status, payload = await call(handle, await request.body(), service.allocate_json)
        return Response(payload, status_code=status, media_type=JSON)

    @app.post("/v1/compare", response_model=CompareResponse, responses=_BODY_ERRORS,
              openapi_extra=_REQUEST_BODY, tags=["allocation"], summary="Analytic allocation against the QP",
              operation_id="compare")
    async def compare(request: Request):
        """The analytic allocation (alpha from the request, default 1) and the QP on the same request
        (the request's 'method' is ignored), with the limits the analytic one violates and by how much,
        alpha for each, the wrench difference per arm and the residual disturbance on the object."""
        status, payload = await call(handle, await request.body(), _compare_json)
        return Response(payload, status_code=status, media_type=JSON)

    @app.get("/v1/solvers", response_model=SolversResponse, responses=_ERRORS, tags=["catalog"],
             summary="QP backends", operation_id="list_solvers")
    async def solvers():
        """Every backend with its package version, availability and accuracy, and which path the
        allocator's per-tick arithmetic takes."""
        return SolversResponse(default=DEFAULT_SOLVER, hot_path=hot, solvers=[
            {**s, "native_time_limit": s["name"] in service.NATIVE_TIME_LIMIT} for s in solver_info()])

    @app.get("/v1/robots", response_model=RobotsResponse, responses=_ERRORS, tags=["catalog"],
             summary="Bundled robot models", operation_id="list_robots")
    async def robots():
        """Joints (position limits in rad, torque ratings in N*m), frames and end-effector frame of each
        bundled robot model."""
        return RobotsResponse(robots=robot_catalog())

    @app.exception_handler(ApiError)
    async def _api_error(_request, exc: ApiError):
        return _error(exc.status, exc.errors, exc.headers)

    @app.exception_handler(service.RequestError)
    async def _request_error(_request, exc: service.RequestError):
        return _error(422, [{"field": exc.field, "message": exc.message}])

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request, exc: RequestValidationError):
        errors = []
        for e in exc.errors():
            loc = [p for p in e.get("loc", ()) if p not in ("body", "query", "path", "header")]
            errors.append({"field": ".".join(map(str, loc)) or "(request)", "message": e.get("msg", "invalid")})
        return _error(422, errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request, exc: StarletteHTTPException):
        message = {404: f"no such endpoint: {request.url.path} (see /docs)",
                   405: f"{request.method} is not allowed on {request.url.path}"}.get(exc.status_code, exc.detail)
        return _error(exc.status_code, [{"field": "(request)", "message": str(message)}],
                      getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _server_error(_request, _exc: Exception):  # never a traceback to the client
        return _error(500, _INTERNAL)

    def openapi():
        if app.openapi_schema is None:
            spec = get_openapi(title=app.title, version=app.version, description=app.description,
                               routes=app.routes)
            components = spec.setdefault("components", {}).setdefault("schemas", {})
            schema = AllocationRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, definition in schema.pop("$defs", {}).items():
                components.setdefault(name, definition)
            components["AllocationRequest"] = schema
            spec["components"]["securitySchemes"] = {"bearer": {
                "type": "http", "scheme": "bearer",
                "description": f"The token the server was started with ({TOKEN_ENV}); required on /v1 when "
                "set. A server started without one lists no requirement and ignores the header."}}
            if token is not None:
                for path, item in spec["paths"].items():
                    if path.startswith("/v1/"):
                        for op in item.values():
                            op["security"] = [{"bearer": []}]
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi
    if hot_path:
        app.add_middleware(HotPath, offload=offload)
    app.add_middleware(Guard, token=token, max_body=max_body)  # outermost: auth and size first
    return app


async def _inline(fn, *args):
    return fn(*args)

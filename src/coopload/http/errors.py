"""The service's one error shape, {"detail": [{"field", "message"}]}: the exception that carries
it, its JSON forms, the handlers that map every failure onto it, and its OpenAPI descriptions."""

from __future__ import annotations

import orjson

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from coopload.service import allocate as service
from coopload.service.schemas.allocation import MAX_ARMS, MAX_JOINTS

from coopload.http.schemas import ErrorResponse
from coopload.http.security import MAX_BODY, TOKEN_ENV

INTERNAL = [{"field": "(server)", "message": "internal error; the server log has the details"}]

# Documented error responses (the `responses=` of a route)
AUTH_ERRORS = {
    401: {"model": ErrorResponse, "description": f"Missing or wrong bearer token (only when {TOKEN_ENV} "
          "is set)."},
}
BODY_ERRORS = {
    **AUTH_ERRORS,
    413: {"model": ErrorResponse, "description": f"Body over {MAX_BODY} bytes."},
    415: {"model": ErrorResponse, "description": "Content-Type is not application/json (a charset, if any, utf-8)."},
    422: {"model": ErrorResponse, "description": "Invalid request: each problem with its field path, e.g. "
          f"'arms.0.jacobian'. Also: more than {MAX_ARMS} arms, more than {MAX_JOINTS} joints per arm, "
          "non-finite numbers (JSON NaN/Infinity), a body that is not JSON."},
}

BUSY_ERRORS = {
    503: {"model": ErrorResponse, "description": "This worker's queue of expensive requests is full: retry after "
          "the Retry-After header's seconds."},
}


class ApiError(Exception):
    """An error answered with ``status`` and {"detail": [{"field", "message"}]}."""

    def __init__(self, status: int, errors: list[dict], headers: dict | None = None):
        super().__init__(errors)
        self.status, self.errors, self.headers = status, errors, headers


def error_response(status: int, errors: list[dict], headers=None) -> JSONResponse:
    return JSONResponse({"detail": errors}, status_code=status, headers=headers)


def error_bytes(errors: list[dict]) -> bytes:
    return orjson.dumps({"detail": errors})


async def _api_error(_request, exc: ApiError):
    return error_response(exc.status, exc.errors, exc.headers)


async def _request_error(_request, exc: service.RequestError):
    return error_response(422, [{"field": exc.field, "message": exc.message}])


async def _validation_error(_request, exc: RequestValidationError):
    errors = []
    for e in exc.errors():
        loc = [p for p in e.get("loc", ()) if p not in ("body", "query", "path", "header")]
        errors.append({"field": ".".join(map(str, loc)) or "(request)", "message": e.get("msg", "invalid")})
    return error_response(422, errors)


async def _http_error(request, exc: StarletteHTTPException):
    message = {404: f"no such endpoint: {request.url.path} (see /docs)",
               405: f"{request.method} is not allowed on {request.url.path}"}.get(exc.status_code, exc.detail)
    return error_response(exc.status_code, [{"field": "(request)", "message": str(message)}],
                          getattr(exc, "headers", None))


async def _server_error(_request, _exc: Exception):  # never a traceback to the client
    return error_response(500, INTERNAL)


HANDLERS = {
    ApiError: _api_error,
    service.RequestError: _request_error,
    RequestValidationError: _validation_error,
    StarletteHTTPException: _http_error,
    Exception: _server_error,
}


def add_error_handlers(app: FastAPI) -> None:
    """Every failure of ``app`` answered in the error shape."""
    for exc_class, handler in HANDLERS.items():
        app.add_exception_handler(exc_class, handler)

"""The FastAPI application, assembled: one router per resource (``coopload/http/routes/``), the error
handlers (``coopload/http/errors.py``), the OpenAPI document (``coopload/http/openapi.py``) and the ASGI middleware
(``coopload/http/observe.py``, ``coopload/http/hotpath.py``, ``coopload/http/security.py``).

``create_app()`` builds it (``coopload serve`` runs ``coopload.http.server:create_app``, which wraps it).
"""

from __future__ import annotations

from importlib import metadata

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from coopload.core.native import kernel_state

from coopload.http.deps import Settings
from coopload.http.errors import ApiError, add_error_handlers
from coopload.http.hotpath import HotPath
from coopload.http.observe import Observe
from coopload.http.openapi import use_openapi
from coopload.http.routes import allocation
from coopload.http.routes import capacity
from coopload.http.routes import catalog
from coopload.http.routes import health
from coopload.http.routes import page
from coopload.http.routes import placements
from coopload.http.routes import robots
from coopload.http.routes import sessions
from coopload.http.routes.allocation import HANDLERS, handle, parse_request
from coopload.http.security import MAX_BODY, EdgeSettings, Guard, edge_settings, tokens_from_env

__all__ = ["create_app", "ApiError", "HotPath", "HANDLERS", "handle", "parse_request"]  # earlier homes kept

_FROM_ENV = object()


def _version() -> str:
    try:
        return metadata.version("coopload")
    except metadata.PackageNotFoundError:  # pragma: no cover - source tree without install
        return "0"


def _paths(routes):
    """Every route's path, included routers' too."""
    for r in routes:
        inner = getattr(r, "original_router", None)
        if inner is not None:
            yield from _paths(inner.routes)
        elif getattr(r, "path", None):
            yield r.path


def create_app(token=_FROM_ENV, *, max_body: int = MAX_BODY, offload: bool = False,
               hot_path: bool = True, edge: EdgeSettings | None = None) -> FastAPI:
    """The service.

    token: bearer token for /v1, or a sequence of them (a rotation: any is accepted); default:
      ``COOPLOAD_TOKEN`` / ``COOPLOAD_TOKEN_FILE``; None, "" or () for none.
    offload: run allocations in the threadpool (True) or on the event loop (False, the
      default: an allocation is short CPU work under the GIL, and the thread hop costs more
      than it saves). Warm solvers are cached per thread either way.
    hot_path: serve the POST endpoints through ``HotPath`` (False: through FastAPI only).
    edge: allowed origins and hosts (default: ``edge_settings()``, from the environment).
    """
    if token is _FROM_ENV:
        token = tokens_from_env()
    token = token or None
    # Swagger UI and ReDoc served from the package's own copies (fastapi-offline): /docs works
    # without internet access; the validator badge (an external request) is off.
    app = FastAPIOffline(
        title="coopload", version=_version(), separate_input_output_schemas=False,
        swagger_ui_parameters={"validatorUrl": None},
        description="Load distribution for K arms rigidly holding one object, with collision compensation "
        "through internal stress (Aladele & Hutchinson, recast as a QP). SI units (m, N, N*m, rad, s); "
        "vectors in world axes unless a field says otherwise; internal wrenches and internal limits in "
        "object axes. Errors: {\"detail\": [{\"field\", \"message\"}]}.")
    # kernel_state() loads the compiled allocator now, not on the first request
    app.state.settings = Settings(auth=token is not None, hot_path=kernel_state(), offload=offload)

    app.include_router(health.router)
    app.include_router(allocation.router)
    app.include_router(catalog.router)
    app.include_router(capacity.router)  # POST /v1/capacity (issue 13)
    app.include_router(robots.router)  # /v1/robots: the catalog and the registry
    app.include_router(page.router)  # the compare page at / and GET /v1/examples
    app.include_router(sessions.router)  # WebSocket /v1/sessions (issue 11)
    app.include_router(placements.router)  # POST /v1/placements (issue 21)

    add_error_handlers(app)
    use_openapi(app, secured=token is not None)
    if hot_path:
        app.add_middleware(HotPath, offload=offload)
    # outermost: Host, Origin, token, Content-Type and size first; security headers on every answer
    app.add_middleware(Guard, token=token, max_body=max_body, edge=edge or edge_settings())
    # outermost of all: request id, latency metrics and the request log, refusals included
    app.add_middleware(Observe, known=[p for p in _paths(app.routes) if "{" not in p])
    return app

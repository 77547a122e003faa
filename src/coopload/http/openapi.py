"""The OpenAPI document: FastAPI's, plus the AllocationRequest component (the allocation routes
read their body themselves, so FastAPI does not see it), the bearer security scheme, and the
/v1 operations marked as secured when the server has a token."""

from __future__ import annotations

import copy

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from coopload.service.schemas.allocation import AllocationRequest
from coopload.core.solvers import DEFAULT_SOLVER

from coopload.http.security import PROTECTED_PREFIX, TOKEN_ENV

JSON = "application/json"

# `openapi_extra` of the routes that take an AllocationRequest body
REQUEST_BODY = {"requestBody": {"required": True, "content": {JSON: {
    "schema": {"$ref": "#/components/schemas/AllocationRequest"},
    "example": {"method": "qp", "solver": DEFAULT_SOLVER,
                "desired_wrench": {"force": [0.0, 0.0, 33.9], "torque": [0.0, 0.0, 0.0]},
                "arms": [{"name": "arm1", "grasp": [-0.25, 0.0, 0.0],
                          "disturbance": {"force": [0.0, 0.0, 25.0], "torque": [0.0, 0.0, 0.0]}},
                         {"name": "arm2", "grasp": [0.25, 0.0, 0.0]}]}}}}}

BEARER = {"bearer": {
    "type": "http", "scheme": "bearer",
    "description": f"The token the server was started with ({TOKEN_ENV}); required on /v1 when "
    "set. A server started without one lists no requirement and ignores the header."}}


def build_openapi(app: FastAPI, secured: bool) -> dict:
    """The document for ``app``'s routes; ``secured``: the server has a bearer token."""
    spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = spec.setdefault("components", {}).setdefault("schemas", {})
    schema = AllocationRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, definition in schema.pop("$defs", {}).items():
        components.setdefault(name, definition)
    components["AllocationRequest"] = schema
    spec["components"]["securitySchemes"] = copy.deepcopy(BEARER)  # each document its own
    if secured:
        for path, item in spec["paths"].items():
            if path.startswith(PROTECTED_PREFIX + "/"):
                for op in item.values():
                    op["security"] = [{"bearer": []}]
    return spec


def use_openapi(app: FastAPI, secured: bool) -> None:
    """Serve ``build_openapi`` as ``app.openapi()`` (built on first use, then cached, as FastAPI's own)."""

    def openapi():
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app, secured)
        return app.openapi_schema

    app.openapi = openapi

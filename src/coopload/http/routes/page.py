"""The compare page: GET / and its assets (open, like /docs), and GET /v1/examples (the
requests it offers, under the token like every /v1 route).

The page is plain HTML, CSS and JavaScript from ``coopload/http/static/``, served by the service
itself: no CDN, no external URL, so it works offline. A Content-Security-Policy limits it
to this origin, so the browser refuses any request to another host.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field

from coopload.http.errors import AUTH_ERRORS, ApiError

STATIC = Path(__file__).resolve().parents[1] / "static"
# The example requests: an installed package's coopload/examples (setup.py copies the repository's
# examples/ there), else the checkout's examples/ (an editable install); if neither is there, the list
# is empty and the page offers pasting a request.
_HERE = Path(__file__).resolve()
EXAMPLES = next((d for d in (_HERE.parents[2] / "examples", _HERE.parents[4] / "examples") if d.is_dir()),
                _HERE.parents[2] / "examples")
DEFAULT_EXAMPLE = "paper_iiwa_limits"  # robot arms, limits that bind: the QP and analytic differ

# Only these files are served (no path from the URL ever reaches the file system).
ASSETS = {"app.js": "text/javascript; charset=utf-8", "style.css": "text/css; charset=utf-8"}
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
       "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
HEADERS = {"content-security-policy": CSP, "cache-control": "no-cache", "x-content-type-options": "nosniff"}

router = APIRouter()


def _static(name: str, media_type: str) -> Response:
    return Response((STATIC / name).read_bytes(), media_type=media_type, headers=HEADERS)


@router.get("/", include_in_schema=False)
async def page():
    return _static("index.html", "text/html; charset=utf-8")


@router.get("/page/{name}", include_in_schema=False)
async def asset(name: str):
    if name not in ASSETS:
        raise ApiError(404, [{"field": "(request)", "message": f"no such page asset: {name}"}])
    return _static(name, ASSETS[name])


class Example(BaseModel):
    """One example request."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="File name without '.json', e.g. 'paper_iiwa_limits'.")
    request: dict = Field(description="An AllocationRequest (components/schemas/AllocationRequest), as in "
                          "the file.")


class ExamplesResponse(BaseModel):
    """The example requests shipped with the package (coopload/examples)."""

    model_config = ConfigDict(extra="forbid")

    default: str | None = Field(description="The example the compare page opens with (null: none listed).")
    examples: list[Example] = Field(description="Every example, by name (empty when examples/ is not "
                                    "installed).")


def load_examples() -> list[Example]:
    if not EXAMPLES.is_dir():
        return []
    return [Example(name=p.stem, request=json.loads(p.read_text())) for p in sorted(EXAMPLES.glob("*.json"))]


@router.get("/v1/examples", response_model=ExamplesResponse, responses=AUTH_ERRORS, tags=["catalog"],
            summary="Example allocation requests", operation_id="list_examples")
async def examples():
    """The example requests (examples/*.json), each a valid AllocationRequest to post to
    /v1/allocate or /v1/compare; the compare page at / offers them."""
    found = load_examples()
    names = [e.name for e in found]
    default = DEFAULT_EXAMPLE if DEFAULT_EXAMPLE in names else (names[0] if names else None)
    return ExamplesResponse(default=default, examples=found)

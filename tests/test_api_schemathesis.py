"""Property-based tests of the OpenAPI spec (schemathesis).

- Every operation: generated requests (valid and invalid) never get a 5xx, and every
  response matches the spec.
- The POST endpoints, schema-valid bodies only: every body the spec accepts is served
  (200), i.e. the spec states every rule the service enforces (schemathesis's positive-data
  acceptance check, ST202).
"""

from __future__ import annotations

import json
import re
import warnings

import pytest
from hypothesis import HealthCheck, given, settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import schemathesis
    from fastapi.testclient import TestClient
    from schemathesis.checks import not_a_server_error
    from schemathesis.generation import GenerationMode
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        positive_data_acceptance,
        response_schema_conformance,
        status_code_conformance,
    )

from coopload.http.app import create_app

APP = create_app(token=None)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)

CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance,
          positive_data_acceptance]
POSITIVE_EXAMPLES = 150
# A schema-valid POST /v1/robots body carries arbitrary text as its URDF/MJCF description, which the
# service checks past what JSON Schema can state (XML, inertials, effort limits): 422 is its answer.
# A schema-valid POST /v1/capacity body can name an arm that is not there, or put disturbances on
# several arms: cross-field checks JSON Schema cannot state; 422 with the field is its answer.
# A schema-valid POST /v1/placements body may put a grasp out of an arm's reach: 422 naming the arm.
CONTENT_CHECKED = {("POST", "/v1/robots"), ("POST", "/v1/capacity"), ("POST", "/v1/placements")}
# A pad's axes (arms.N.contact.normal, .tangent) must be unit and perpendicular, which JSON Schema cannot
# state: for a body with a contact, 422 naming those axes is the answer (issue 12).
# A ``limits`` entry names its arm (limits.N.arm: an arm of the request; limits.N: one limit per kind and
# arm) and a contact entry has a pad's axes: cross-field rules too, answered with 422 naming those fields.
CONTACT_AXES = re.compile(r"^(arms\.\d+\.contact\.(normal|tangent)|limits\.\d+(\.arm|\.normal|\.tangent)?)$")
# An object's inertia must be a rigid body's (positive definite, the triangle inequality), and a
# desired_acceleration's wrench must stay within +-MAX_ABS and agree with a desired_wrench given with it
# (docs/objects.md): rules on numbers that JSON Schema cannot state, answered with 422 naming the field.
OBJECT_RULES = re.compile(r"^(object\.inertia|desired_acceleration)$")


def _has_object_rules(body) -> bool:
    """A body whose object gives its inertia, or that asks for a desired_acceleration: OBJECT_RULES apply."""
    obj = body.get("object") if isinstance(body, dict) else None
    return isinstance(body, dict) and ((isinstance(obj, dict) and obj.get("inertia") is not None)
                                       or body.get("desired_acceleration") is not None)


def _has_contact(body) -> bool:
    return isinstance(body, dict) and (bool(body.get("limits")) or any(
        isinstance(a, dict) and a.get("contact") for a in body.get("arms") or []))


@pytest.mark.timeout(120)
@schema.parametrize()
@settings(max_examples=100, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_openapi_conformance(case):
    checks = CHECKS
    if (case.method.upper(), case.path) in CONTENT_CHECKED or _has_contact(case.body) or _has_object_rules(case.body):
        checks = [c for c in CHECKS if c is not positive_data_acceptance]
    case.call_and_validate(checks=checks)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("path", ["/v1/allocate", "/v1/compare"])
def test_every_schema_valid_body_is_served(path):
    """Schema-valid bodies only (positive mode), sent as JSON text: each must get 200 with a body
    that matches the response schema. Counts what it checked."""
    operation = schema[path]["POST"]
    statuses: dict[int, int] = {}
    rejected: list[tuple[int, str, str]] = []
    with TestClient(APP) as client:

        @settings(max_examples=POSITIVE_EXAMPLES, derandomize=True, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(operation.as_strategy(generation_mode=GenerationMode.POSITIVE))
        def check(case):
            body = json.dumps(case.body, allow_nan=False)
            r = client.post(path, content=body, headers={"content-type": "application/json"})
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            if r.status_code == 422 and all(
                    (_has_contact(case.body) and CONTACT_AXES.match(e["field"])) or OBJECT_RULES.match(e["field"])
                    for e in r.json()["detail"]):
                pass  # the axes' and the object's rules, which JSON Schema cannot state
            elif r.status_code != 200:
                rejected.append((r.status_code, r.text[:300], body[:300]))
            else:
                operation.validate_response(r)

        check()
    assert not rejected, f"{len(rejected)} schema-valid bodies refused; first: {rejected[0]}"
    assert sum(statuses.values()) >= POSITIVE_EXAMPLES, statuses

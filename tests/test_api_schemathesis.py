"""Property-based test of the OpenAPI spec (schemathesis): for every operation, generated
requests (valid and invalid) never get a 5xx and every response matches the spec."""

from __future__ import annotations

import warnings

import pytest
from hypothesis import HealthCheck, settings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import schemathesis
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import (
        content_type_conformance,
        response_schema_conformance,
        status_code_conformance,
    )

from api.app import create_app

schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(token=None))

CHECKS = [not_a_server_error, response_schema_conformance, status_code_conformance, content_type_conformance]


@pytest.mark.timeout(120)
@schema.parametrize()
@settings(max_examples=100, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_openapi_conformance(case):
    case.call_and_validate(checks=CHECKS)

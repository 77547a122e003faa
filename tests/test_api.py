"""In-process tests of the HTTP service (FastAPI TestClient): every endpoint, every error class."""

from __future__ import annotations

import asyncio
import copy
import json
import math
import warnings
from pathlib import Path

import httpx
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # starlette's note about httpx2
    from fastapi.testclient import TestClient

from coopload.service.schemas.allocation import MAX_ARMS, MAX_JOINTS, MAX_TIME_LIMIT_MS, MIN_TIME_LIMIT_MS, AllocationRequest
from coopload.service.allocate import allocate as service_allocate
from coopload.core.solvers import SOLVER_NAMES, available_solvers
from coopload.http.app import create_app
from benchmarks.api_latency import k2_request

ROOT = Path(__file__).resolve().parents[1]
PAPER = json.loads((ROOT / "examples" / "paper.json").read_text())
IIWA_Q = [0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0]
JSON_BODY = {"content-type": "application/json"}  # bodies are JSON only (415 otherwise: tests/test_edge_web.py)


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(token=None)) as c:
        yield c


def _strip(resp: dict) -> dict:
    """Response without what depends on the run: time, and iterations (warm-start history)."""
    out = copy.deepcopy(resp)
    for r in (out, out.get("analytic"), out.get("qp")):
        if isinstance(r, dict):
            r.pop("solve_time_us", None)
            r.pop("iterations", None)
    return out


def _close(a, b, tol=1e-6):
    """Recursive equality of JSON values, floats to a relative/absolute tolerance."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(a, b, rel_tol=tol, abs_tol=tol)
    return a == b


def _errors(r) -> dict[str, str]:
    body = r.json()
    assert set(body) == {"detail"} and body["detail"], body
    for e in body["detail"]:
        assert set(e) == {"field", "message"} and e["message"], e
    return {e["field"]: e["message"] for e in body["detail"]}


def robot_request() -> dict:
    return {"object_position": [0.0, 0.0, 0.9],
            "desired_wrench": {"force": [0.0, 0.0, 40.0], "torque": [0.0, 0.0, 0.0]},
            "arms": [{"robot": "iiwa14", "q": IIWA_Q, "base": {"position": [-0.8, 0.0, 0.0]},
                      "disturbance": {"force": [0.0, 0.0, 20.0], "torque": [0.0, 0.0, 0.0]}},
                     {"robot": "iiwa14", "q": IIWA_Q,
                      "base": {"position": [0.8, 0.0, 0.0], "orientation": [0.0, 0.0, 0.0, 1.0]}}]}


def infeasible_request() -> dict:
    req = k2_request()
    req["arms"][0]["torque_limit"] = [1.0] * 7  # the hit arm cannot even hold its nominal share
    return req


# -- liveness, catalogues, docs ------------------------------------------------------------


def test_healthz(client):
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json()["status"] == "ok" and r.json()["auth"] is False


def test_solvers_lists_every_backend(client):
    r = client.get("/v1/solvers")
    assert r.status_code == 200
    body = r.json()
    assert body["default"] in SOLVER_NAMES
    assert [s["name"] for s in body["solvers"]] == list(SOLVER_NAMES)
    for s in body["solvers"]:
        assert s["available"] is (s["name"] in available_solvers())
        if s["available"]:
            assert s["version"] and s["tolerance"] > 0 and s["error"] is None
    assert {s["name"] for s in body["solvers"] if s["native_time_limit"]} == {"daqp", "osqp", "clarabel", "casadi"}


def test_robots_lists_joints_limits_frames(client):
    r = client.get("/v1/robots")
    assert r.status_code == 200
    (iiwa,) = [b for b in r.json()["robots"] if b["name"] == "iiwa14"]
    assert iiwa["n_joints"] == 7 and len(iiwa["joints"]) == 7
    assert [j["torque_limit"] for j in iiwa["joints"]] == [320, 320, 176, 176, 110, 40, 40]
    for j in iiwa["joints"]:
        lo, hi = j["position_limit"]
        assert lo < 0 < hi
    assert iiwa["end_effector_frame"] in iiwa["frames"]


def test_openapi_and_docs(client):
    spec = client.get("/openapi.json").json()
    assert {"/v1/allocate", "/v1/compare", "/v1/solvers", "/v1/robots", "/healthz"} <= set(spec["paths"])
    body = spec["paths"]["/v1/allocate"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/AllocationRequest"}
    assert client.get("/docs").status_code == 200


def test_every_schema_field_is_documented(client):
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    assert {"AllocationRequest", "AllocationResponse", "CompareResponse", "GraspArm", "JacobianArm", "RobotArm",
            "Wrench"} <= set(schemas)
    missing = [f"{name}.{prop}" for name, s in schemas.items()
               for prop, p in s.get("properties", {}).items() if not p.get("description")]
    assert not missing, f"fields without a description: {missing}"
    for name, s in schemas.items():
        assert s.get("description"), f"schema {name} has no description"


def test_no_cors_by_default(client):
    r = client.options("/v1/allocate", headers={"Origin": "https://evil.example",
                                                "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in r.headers
    r = client.get("/v1/solvers", headers={"Origin": "https://evil.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


# -- allocation ----------------------------------------------------------------------------


def test_allocate_matches_the_python_api_and_cli(client):
    r = client.post("/v1/allocate", json=PAPER)
    assert r.status_code == 200, r.text
    expected = service_allocate(AllocationRequest.model_validate(PAPER)).model_dump(mode="json")
    assert _close(_strip(r.json()), _strip(expected))
    assert r.json()["status"] == "optimal" and r.json()["alpha"] == pytest.approx(1.0)


@pytest.mark.parametrize("solver", available_solvers())
def test_allocate_every_solver(client, solver):
    r = client.post("/v1/allocate", json=k2_request(solver))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "optimal" and body["solver"] == solver
    assert body["max_limit_ratio"] <= 1 + 1e-6
    reference = client.post("/v1/allocate", json=k2_request("proxsuite")).json()
    assert body["alpha"] == pytest.approx(reference["alpha"], abs=1e-6)
    assert 0 < body["alpha"] < 1 and body["active_limits"]


def test_allocate_analytic_and_per_axis(client):
    req = k2_request()
    req["method"] = "analytic"
    body = client.post("/v1/allocate", json=req).json()
    assert body["method"] == "analytic" and body["solver"] is None and body["alpha"] == 1.0
    assert body["violations"]  # the analytic allocation breaks the internal limits here

    req = k2_request()
    req["alpha_mode"] = "per_axis"
    body = client.post("/v1/allocate", json=req).json()
    assert body["status"] == "optimal" and len(body["alpha"]) == 6
    assert all(0 <= a <= 1 for a in body["alpha"])

    req["method"], req["alpha"] = "analytic", [1, 0.5, 0, 1, 1, 1]
    body = client.post("/v1/allocate", json=req).json()
    assert body["alpha"] == [1, 0.5, 0, 1, 1, 1]


def test_allocate_robot_model_arms(client):
    req = robot_request()
    r = client.post("/v1/allocate", json=req)
    assert r.status_code == 200, r.text
    body = r.json()
    expected = service_allocate(AllocationRequest.model_validate(req)).model_dump(mode="json")
    assert _close(_strip(body), _strip(expected))
    assert all(len(a["torque"]) == 7 for a in body["arms"])


def test_infeasible_is_200_with_conflicts(client):
    req = infeasible_request()
    r = client.post("/v1/allocate", json=req)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "infeasible"
    assert body["conflicts"] and all(c["excess"] > 0 for c in body["conflicts"])
    assert all(c["name"].startswith("arm1.torque[") for c in body["conflicts"])
    expected = service_allocate(AllocationRequest.model_validate(req)).model_dump(mode="json")
    assert [c["name"] for c in body["conflicts"]] == [c["name"] for c in expected["conflicts"]]


@pytest.mark.parametrize("solver", ["proxsuite", "daqp", "osqp"])
def test_time_limit_reports_timeout(client, solver):
    req = k2_request(solver)
    req["time_limit_ms"] = MIN_TIME_LIMIT_MS  # 1 us: no backend can meet it
    r = client.post("/v1/allocate", json=req)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "timeout" and body["method"] == "qp" and body["solver"] == solver
    assert body["alpha"] == 0.0  # the fallback: nominal share, no compensation
    req["time_limit_ms"] = MAX_TIME_LIMIT_MS
    assert client.post("/v1/allocate", json=req).json()["status"] == "optimal"
    req["time_limit_ms"] = MAX_TIME_LIMIT_MS * 1.001
    assert "time_limit_ms" in _errors(client.post("/v1/allocate", json=req))


def test_compare(client):
    req = k2_request()
    r = client.post("/v1/compare", json=req)
    assert r.status_code == 200, r.text
    body = r.json()
    a, q, d = body["analytic"], body["qp"], body["differences"]
    assert a["method"] == "analytic" and q["method"] == "qp"
    assert d["alpha"] == {"analytic": 1.0, "qp": q["alpha"]} and q["alpha"] < 1
    assert d["analytic_violations"] == a["violations"] and d["analytic_violations"]
    assert d["analytic_max_limit_ratio"] > 1 >= d["qp_max_limit_ratio"] - 1e-6
    for diff, aa, qa in zip(d["wrench_difference"], a["arms"], q["arms"]):
        got = diff["wrench"]["force"] + diff["wrench"]["torque"]
        want = [x - y for x, y in zip(qa["wrench"]["force"] + qa["wrench"]["torque"],
                                      aa["wrench"]["force"] + aa["wrench"]["torque"])]
        assert got == pytest.approx(want, abs=1e-9)
        assert diff["norms"]["force"] == pytest.approx(math.hypot(*got[:3]), abs=1e-9)
    assert d["residual"] == {"analytic": a["residual"], "qp": q["residual"]}
    assert d["residual_norm"]["analytic"]["force"] == pytest.approx(0.0, abs=1e-9)  # alpha = 1 compensates
    assert d["residual_norm"]["qp"]["force"] > 0

    req["alpha"] = 0.25  # alpha from the request: fixed for both methods
    d = client.post("/v1/compare", json=req).json()["differences"]
    assert d["alpha"] == {"analytic": 0.25, "qp": 0.25}


def test_compare_infeasible(client):
    body = client.post("/v1/compare", json=infeasible_request()).json()
    assert body["qp"]["status"] == "infeasible" and body["qp"]["conflicts"]
    assert body["differences"]["analytic_violations"]


# -- errors --------------------------------------------------------------------------------


@pytest.mark.parametrize("path", ["/v1/allocate", "/v1/compare"])
def test_invalid_field_is_422_with_path(client, path):
    req = k2_request()
    req["arms"][0]["jacobian"][2] = req["arms"][0]["jacobian"][2][:5]
    r = client.post(path, json=req)
    assert r.status_code == 422
    errors = _errors(r)
    assert "arms.0.jacobian" in errors and "rows differ" in errors["arms.0.jacobian"]


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_literals_name_the_field(client, literal):
    req = k2_request()
    req["arms"][1]["bias"][3] = "__X__"
    text = json.dumps(req).replace('"__X__"', literal)
    r = client.post("/v1/allocate", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert _errors(r) == {"arms.1.bias.3": "Input should be a finite number"}


@pytest.mark.parametrize("body", [b"not json", b'{"arms": [', b"\xff\xfe", b"{'arms': []}"])
def test_not_json_is_422(client, body):
    r = client.post("/v1/allocate", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    (message,) = _errors(r).values()
    assert "not valid JSON" in message


@pytest.mark.parametrize("body,needle", [(b"", "empty"), (b"[]", "object"), (b"42", "object"),
                                         (b"{}", "Field required")])
def test_wrong_top_level_is_422(client, body, needle):
    r = client.post("/v1/allocate", content=body, headers=JSON_BODY)
    assert r.status_code == 422
    assert any(needle in m for m in _errors(r).values())


def test_schema_errors_are_actionable(client):
    cases = [
        ({"solver": "gurobi"}, "solver", "unknown solver"),
        ({"method": "magic"}, "method", "'qp' or 'analytic'"),
        ({"bogus": 1}, "bogus", "Extra inputs"),
        ({"alpha": 2}, "alpha", "less than or equal to 1"),
        ({"time_limit_ms": -1}, "time_limit_ms", f"greater than or equal to {MIN_TIME_LIMIT_MS}"),
        ({"desired_wrench": {"force": [1, 2]}}, "desired_wrench.force", "at least 3"),
    ]
    for patch, field, needle in cases:
        req = {**k2_request(), **patch}
        r = client.post("/v1/allocate", json=req)
        assert r.status_code == 422, patch
        errors = _errors(r)
        assert field in errors and needle in errors[field], (patch, errors)


def test_too_many_arms_or_joints_is_422(client):
    arm = {"grasp": [0.1, 0.0, 0.0]}
    r = client.post("/v1/allocate", json={"arms": [arm] * (MAX_ARMS + 1)})
    assert r.status_code == 422 and "arms" in _errors(r)
    assert client.post("/v1/allocate", json={"arms": [arm] * MAX_ARMS}).status_code == 200

    n = MAX_JOINTS + 1
    wide = {"grasp": [0.1, 0.0, 0.0], "jacobian": [[0.0] * n for _ in range(6)], "bias": [0.0] * n}
    r = client.post("/v1/allocate", json={"arms": [wide, arm]})
    assert r.status_code == 422
    assert any(f.startswith("arms.0.jacobian") or f.startswith("arms.0.bias") for f in _errors(r))


def test_post_schema_request_error_is_422(client):
    req = robot_request()
    req["arms"][0]["q"] = IIWA_Q[:5]
    r = client.post("/v1/allocate", json=req)
    assert r.status_code == 422
    errors = _errors(r)
    assert "arms.0.q" in errors and "7 joints" in errors["arms.0.q"]


def test_oversized_body_is_413(client):
    big = b'{"arms": [], "pad": "' + b"x" * (1 << 20) + b'"}'
    r = client.post("/v1/allocate", content=big, headers=JSON_BODY)
    assert r.status_code == 413
    assert "limit" in _errors(r)["(request)"]

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(20):
            yield b"x" * 65536

    r = client.post("/v1/allocate", content=chunks(), headers=JSON_BODY)
    assert r.status_code == 413


def test_unknown_path_and_method(client):
    r = client.get("/v1/nothing")
    assert r.status_code == 404 and "no such endpoint" in _errors(r)["(request)"]
    r = client.put("/v1/allocate", json=PAPER)
    assert r.status_code == 405 and r.headers["allow"] == "POST"
    _errors(r)


def test_internal_error_has_no_traceback(monkeypatch):
    import coopload.service.allocate as svc

    def boom(_req, method=None):
        raise RuntimeError("secret internals")

    monkeypatch.setattr(svc, "solve", boom)
    with TestClient(create_app(token=None), raise_server_exceptions=False) as c:
        r = c.post("/v1/allocate", json=PAPER)
    assert r.status_code == 500
    assert "secret" not in r.text and "Traceback" not in r.text
    _errors(r)


# -- tokens ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def secured():
    with TestClient(create_app(token="s3cret-token")) as c:
        yield c


@pytest.mark.parametrize("headers", [{}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret-token"},
                                     {"Authorization": "Basic s3cret-token"}, {"Authorization": "Bearer "},
                                     {"Authorization": "Bearer s3cret-token-and-more"}])
def test_token_rejects_missing_and_wrong(secured, headers):
    for method, path in [("GET", "/v1/solvers"), ("GET", "/v1/robots"), ("POST", "/v1/allocate"),
                         ("POST", "/v1/compare"), ("GET", "/v1/unknown")]:
        r = secured.request(method, path, json=PAPER if method == "POST" else None, headers=headers)
        assert r.status_code == 401, (method, path, headers)
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert "authorization" in _errors(r)


def test_token_accepts_the_right_one(secured):
    auth = {"Authorization": "Bearer s3cret-token"}
    assert secured.post("/v1/allocate", json=PAPER, headers=auth).status_code == 200
    assert secured.get("/v1/solvers", headers={"authorization": "bearer s3cret-token"}).status_code == 200
    assert secured.get("/healthz").status_code == 200  # liveness and docs stay open
    assert secured.get("/openapi.json").status_code == 200
    assert secured.get("/healthz").json()["auth"] is True


def test_token_from_environment(monkeypatch):
    monkeypatch.setenv("COOPLOAD_TOKEN", "from-env")
    with TestClient(create_app()) as c:
        assert c.get("/v1/solvers").status_code == 401
        assert c.get("/v1/solvers", headers={"Authorization": "Bearer from-env"}).status_code == 200
    monkeypatch.setenv("COOPLOAD_TOKEN", "")
    with TestClient(create_app()) as c:
        assert c.get("/v1/solvers").status_code == 200


def test_token_check_is_constant_time_compare():
    from coopload.http import security

    digest = security._digest(b"abc")
    assert security.token_matches(b"Bearer abc", digest)
    assert not security.token_matches(b"Bearer abd", digest)
    assert not security.token_matches(None, digest)


# -- concurrency -----------------------------------------------------------------------------


def _variants() -> list[dict]:
    out = []
    for solver in ("proxsuite", "daqp", "osqp"):
        for scale in (0.5, 1.0, 1.5):
            req = k2_request(solver)
            req["desired_wrench"]["force"][2] *= scale
            req["arms"][0]["disturbance"]["force"][2] *= 2 - scale
            out.append(req)
    out.append(robot_request())
    out.append(infeasible_request())
    return out


@pytest.mark.parametrize("offload,hot_path", [(True, True), (False, True), (True, False)])
def test_concurrent_requests_equal_sequential(offload, hot_path):
    app = create_app(token=None, offload=offload, hot_path=hot_path)
    variants = _variants()
    with TestClient(app) as c:
        sequential = [_strip(c.post("/v1/allocate", json=v).json()) for v in variants]

    async def burst():
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as ac:
            jobs = [ac.post("/v1/allocate", json=variants[i % len(variants)]) for i in range(8 * len(variants))]
            return await asyncio.gather(*jobs)

    responses = asyncio.run(burst())
    for i, r in enumerate(responses):
        assert r.status_code == 200
        assert _close(_strip(r.json()), sequential[i % len(variants)], tol=1e-6), i


def test_serve_binds_loopback_by_default(monkeypatch):
    from typer.testing import CliRunner

    import coopload.cli.serve
    from coopload.cli.main import app

    seen = {}
    monkeypatch.setattr(coopload.cli.serve, "run_server", lambda config: seen.update(config=config))
    monkeypatch.delenv("COOPLOAD_TOKEN", raising=False)
    r = CliRunner().invoke(app, ["serve", "--port", "8765"])
    assert r.exit_code == 0, r.output
    config = seen["config"]
    assert config.host == "127.0.0.1" and config.port == 8765 and config.workers == 1
    assert config.app == "coopload.http.server:create_app" and config.factory is True
    assert "http://127.0.0.1:8765/docs" in r.output


def test_hot_path_answers_like_the_fastapi_routes():
    bodies = [json.dumps(PAPER).encode(), json.dumps(k2_request()).encode(), json.dumps(robot_request()).encode(),
              json.dumps(infeasible_request()).encode(), b"nope", b"", b"[]", b'{"arms": [{"grasp": [NaN, 0, 0]}]}',
              json.dumps({**robot_request(), "arms": [{**robot_request()["arms"][0], "q": [0.0]}]}).encode()]
    with TestClient(create_app(token=None)) as hot, TestClient(create_app(token=None, hot_path=False)) as plain:
        for path in ("/v1/allocate", "/v1/compare"):
            for body in bodies:
                a, b = hot.post(path, content=body, headers=JSON_BODY), plain.post(path, content=body, headers=JSON_BODY)
                assert a.status_code == b.status_code, (path, body[:40])
                assert a.headers["content-type"] == b.headers["content-type"] == "application/json"
                assert _close(_strip(a.json()), _strip(b.json())), (path, body[:40])


def test_backend_exception_is_solver_failed_not_500(client, monkeypatch):
    from coopload.core.allocator import Allocator

    real = Allocator.allocate

    def flaky(self, *args, **kwargs):
        if self.method == "qp":
            raise IndexError("Out of bounds on buffer access (axis 0)")  # as quadprog once did
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Allocator, "allocate", flaky)
    r = client.post("/v1/allocate", json=k2_request())
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "solver_failed" and body["alpha"] == 0.0 and body["method"] == "qp"


# -- the spec states the rules (issue #9) ------------------------------------------------------


def _spec(token=None) -> dict:
    with TestClient(create_app(token=token)) as c:
        return c.get("/openapi.json").json()


def test_spec_types_solver_arms_quaternion_and_ids():
    spec = _spec()
    schemas = spec["components"]["schemas"]
    props = schemas["AllocationRequest"]["properties"]
    assert props["solver"]["enum"] == list(SOLVER_NAMES)
    arm_refs = [b["$ref"].rsplit("/", 1)[1] for b in props["arms"]["items"]["oneOf"]]
    assert arm_refs == ["RobotArm", "JacobianArm", "GraspArm"]  # most specific first, for generated clients
    for name in arm_refs:
        assert schemas[name]["additionalProperties"] is False, name
    assert schemas["JacobianArm"]["required"] == ["grasp", "jacobian", "bias"]
    assert schemas["RobotArm"]["required"] == ["robot", "q"]
    for quat in (props["object_orientation"], schemas["Pose"]["properties"]["orientation"]):
        assert quat["contains"] == {"not": {"const": 0}} and quat["minItems"] == quat["maxItems"] == 4
    widths = schemas["JacobianArm"]["allOf"][0]["anyOf"]
    assert len(widths) == MAX_JOINTS
    assert widths[6]["properties"]["bias"] == {"minItems": 7, "maxItems": 7}
    ids = {op["operationId"] for item in spec["paths"].values() for op in item.values()}
    assert ids == {"allocate", "compare", "list_solvers", "list_robots", "list_examples", "health", "add_robot",
                   "get_robot", "remove_robot", "capacity", "placements", "metrics", "livez", "readyz"}
    response = schemas["AllocationResponse"]["properties"]
    assert {"type": "null"} in response["alpha"]["anyOf"] and "infeasible" in response["alpha"]["description"]
    assert response["warnings"]["type"] == "array"


def test_spec_declares_the_bearer_scheme():
    for token in (None, "s3cret-token"):
        spec = _spec(token)
        assert spec["components"]["securitySchemes"] == {"bearer": {
            "type": "http", "scheme": "bearer",
            "description": spec["components"]["securitySchemes"]["bearer"]["description"]}}
        checked = 0
        for path, item in spec["paths"].items():
            for op in item.values():
                if path.startswith("/v1/") and token is not None:
                    assert op["security"] == [{"bearer": []}], path
                else:  # no token: nothing required; /healthz is always open
                    assert "security" not in op, path
                checked += 1
        # + POST /v1/robots, GET and DELETE /v1/robots/{name} (issue 10), POST /v1/capacity (issue 13),
        # POST /v1/placements (issue 21), GET /metrics, /livez, /readyz (issue 23)
        assert checked == 6 + 3 + 1 + 1 + 3


def test_spec_rules_agree_with_the_validator():
    """Each cross-field rule: a body the schema refuses is refused by the service with the field
    named, and the same body with the rule met is served."""
    import jsonschema_rs

    spec = _spec()
    # the request schema with the components beside it, so its "#/components/..." refs resolve
    request_schema = {**spec["components"]["schemas"]["AllocationRequest"], "components": spec["components"]}
    validator = jsonschema_rs.validator_for(request_schema)
    req = k2_request()
    arm = req["arms"][0]
    cases = [  # (bad body, field named, fix)
        ({**req, "alpha": [1.0] * 6}, "(request)", {"alpha_mode": "per_axis"}),
        ({**req, "object_orientation": [0.0, -0.0, 0.0, 0.0]}, "object_orientation",
         {"object_orientation": [0.0, 0.0, 0.0, 1e-300]}),
        ({**req, "arms": [{**arm, "bias": arm["bias"][:6]}, req["arms"][1]]}, "arms.0.bias",
         {"arms": req["arms"]}),
        ({**req, "arms": [{**arm, "torque_limit": [100.0] * 8}, req["arms"][1]]}, "arms.0.torque_limit",
         {"arms": req["arms"]}),
        ({**robot_request(), "object_position": None}, "(request)", {"object_position": [0.0, 0.0, 0.9]}),
        ({**robot_request(), "arms": [{"robot": "iiwa14", "q": IIWA_Q[:6]}, robot_request()["arms"][1]]},
         "arms.0.q", {"arms": robot_request()["arms"]}),
    ]
    checked = 0
    with TestClient(create_app(token=None)) as c:
        for bad, field, fix in cases:
            assert not validator.is_valid(bad), field
            r = c.post("/v1/allocate", json=bad)
            assert r.status_code == 422 and field in _errors(r), (field, r.text)
            good = {**bad, **fix}
            assert validator.is_valid(good), field
            assert c.post("/v1/allocate", json=good).status_code == 200, field
            checked += 1
    assert checked == len(cases)


def test_any_nonzero_quaternion_scale(client):
    req = k2_request()
    req["object_orientation"] = [0.0, 0.0, 0.0, 1.0]  # 180 degrees about z
    want = _strip(client.post("/v1/allocate", json=req).json())
    assert not want["warnings"]
    for scale in (1e-300, 5e-324, 1e6):
        req["object_orientation"] = [0.0, 0.0, 0.0, scale]
        r = client.post("/v1/allocate", json=req)
        got = _strip(r.json())
        # the same answer, and a warning that the quaternion was not of unit norm
        warned = got.pop("warnings")
        assert len(warned) == 1 and warned[0].startswith("object_orientation: quaternion of norm"), warned
        assert r.status_code == 200 and _close(got, {k: v for k, v in want.items() if k != "warnings"}), scale


def test_per_arm_internal_limit_overrides_the_request_one(client):
    req = k2_request()
    assert req["internal_limit"]  # the benchmark request binds one internal limit
    base = client.post("/v1/allocate", json=req).json()
    assert base["status"] == "optimal" and 0 < base["alpha"] < 1
    loose = {"force": 1e6, "torque": 1e6}
    same = copy.deepcopy(req)
    for arm in same["arms"]:
        arm["internal_limit"] = req["internal_limit"]
    assert _close(_strip(client.post("/v1/allocate", json=same).json()), _strip(base))
    freed = copy.deepcopy(req)
    for arm in freed["arms"]:
        arm["internal_limit"] = loose
    body = client.post("/v1/allocate", json=freed).json()
    assert body["status"] == "optimal" and body["alpha"] > base["alpha"]
    assert not any(".internal." in name for name in body["active_limits"])
    one = copy.deepcopy(req)  # only arm2 freed: arm1 keeps the request's limit
    one["arms"][1]["internal_limit"] = loose
    body = client.post("/v1/allocate", json=one).json()
    assert all(not n.startswith("arm2.internal.") for n in body["active_limits"]), body["active_limits"]


def test_repeated_arm_names_stay_unambiguous(client):
    req = k2_request()
    req["arms"][0]["name"] = req["arms"][1]["name"] = "left"
    body = client.post("/v1/allocate", json=req).json()
    assert [a["name"] for a in body["arms"]] == ["left", "left#2"]
    assert body["warnings"] == ["arms.1.name: 'left' repeats an earlier arm's name; this arm is 'left#2' in "
                                "the results and limit names"]
    req["arms"][0]["name"], req["arms"][1]["name"] = "arm2", None  # collides with the default of arm 2
    body = client.post("/v1/allocate", json=req).json()
    assert [a["name"] for a in body["arms"]] == ["arm2", "arm2#2"]
    assert body["warnings"] == []  # the second arm gave no name: nothing it asked for was changed


def test_infeasible_alpha_is_null(client):
    body = client.post("/v1/allocate", json=infeasible_request()).json()
    assert body["status"] == "infeasible" and body["alpha"] is None
    assert body["warnings"] == [] or all(isinstance(w, str) for w in body["warnings"])


def test_union_errors_name_the_field(client):
    arm = k2_request()["arms"][0]
    cases = [
        ({"grasp": [0.1, 0.0, 0.0], "torque_limit": [1.0]}, "arms.0", "needs a joint model"),
        ({"robot": "iiwa14", "q": IIWA_Q, "jacobian": arm["jacobian"]}, "arms.0", "not both"),
        ({"robot": "iiwa14", "q": IIWA_Q, "grasp": [0.0, 0.0, 0.0]}, "arms.0", "forward kinematics"),
        ({"disturbance": {"force": [0.0, 0.0, 1.0]}}, "arms.0", "'grasp' is required"),
        ({"grasp": [0.1, 0.0, 0.0], "jacobian": arm["jacobian"]}, "arms.0.bias", "Field required"),
        ("arm1", "arms.0", "an arm is an object"),
        ({"grasp": [11.0, 0.0, 0.0]}, "arms.0.grasp.0", "less than or equal to 10"),
    ]
    checked = 0
    for bad, field, needle in cases:
        r = client.post("/v1/allocate", json={"object_position": [0.0, 0.0, 0.0], "arms": [bad]})
        errors = _errors(r)
        assert r.status_code == 422 and field in errors and needle in errors[field], (bad, errors)
        checked += 1
    assert checked == len(cases)


# -- /docs offline, and which allocator path runs ---------------------------------------------


def test_docs_are_served_offline(client):
    import re

    checked = 0
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", r.text, re.IGNORECASE), page  # no external host
        assets = re.findall(r'(?:src|href)="([^"]+)"', r.text) + re.findall(r"url: '([^']+)'", r.text)
        assert assets, page
        for url in assets:
            asset = client.get(url)
            assert asset.status_code == 200 and asset.content, (page, url)
            checked += 1
    assert checked >= 5  # swagger js, css, favicon, openapi.json; redoc js


def test_health_and_solvers_say_which_path_runs(client):
    from coopload.core.native import kernel_state

    state = kernel_state()
    assert state == "compiled" or state.startswith("numpy: ")
    assert client.get("/healthz").json()["hot_path"] == state
    assert client.get("/v1/solvers").json()["hot_path"] == state

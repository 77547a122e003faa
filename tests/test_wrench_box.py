"""The wrench box (coopload/core/limits/wrench_box.py): per-axis bounds on an arm's own wrench,
world axes, reached as a ``limits`` entry of kind 'wrench_box' from Python, HTTP, the CLI and
sessions; contact as a ``limits`` entry gives exactly what arms[i].contact gives.

The hand case: a rod held at x = -0.25 m (arm1) and x = +0.25 m (arm2), desired force 40 N up,
so each arm's nominal share is 20 N up. A disturbance of 10 N down at arm2 makes arm2 a
non-compensating arm; arm1 compensates with N(alpha) = alpha (0, 0, 10, 0, -5, 0) (the 10 N, and
the moment of the disturbance and of the compensation about the centre, 2 x 0.25 m x 10 N).
So arm1's wrench is (0, 0, 20 + 10 alpha, 0, -5 alpha, 0): a box |f_z| <= 25 N stops alpha at
0.5, a box |m_y| <= 2 N*m at 0.4.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from coopload.core import Allocator, ArmConfig
from coopload.core.contact import ContactSpec
from coopload.core.limits import WrenchBoxLimit
from coopload.core.solvers import available_solvers
from coopload.service import allocate as service
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming.session import Session, SessionError
from tests.test_session import session_spec, static_ticks


def rod(box: dict | None = None, **request) -> dict:
    """The hand case's request (module docstring), with a wrench box on arm1 (``box``'s fields)."""
    body = {"desired_wrench": {"force": [0, 0, 40]},
            "arms": [{"grasp": [-0.25, 0, 0]}, {"grasp": [0.25, 0, 0], "disturbance": {"force": [0, 0, -10]}}],
            **request}
    if box is not None:
        body["limits"] = [{"kind": "wrench_box", "arm": "arm1", **box}]
    return body


@pytest.mark.parametrize("box, alpha, row, arm1", [
    ({"force": 25}, 0.5, "arm1.wrench_box.fz", [0, 0, 25, 0, -2.5, 0]),
    ({"torque": 2}, 0.4, "arm1.wrench_box.my", [0, 0, 24, 0, -2, 0]),
    ({"force": [None, None, 25], "torque": [None, 2, None]}, 0.4, "arm1.wrench_box.my", [0, 0, 24, 0, -2, 0]),
])
def test_the_box_binds_where_the_hand_calculation_says(box, alpha, row, arm1):
    r = service.allocate(rod(box))
    assert r.status == "optimal" and r.accuracy == "exact"
    assert r.alpha == pytest.approx(alpha, abs=1e-12)
    assert r.active_limits == [row]
    got = r.arms[0].wrench.force + r.arms[0].wrench.torque
    np.testing.assert_allclose(got, arm1, atol=1e-12)
    np.testing.assert_allclose(r.arms[1].wrench.force + r.arms[1].wrench.torque, [0, 0, 20, 0, 0, 0], atol=1e-12)
    assert r.max_limit_ratio == pytest.approx(1.0, abs=1e-12)


def test_without_a_binding_box_the_answer_is_the_unboxed_one():
    free = service.allocate(rod())
    loose = service.allocate(rod({"force": 1000, "torque": 1000}))
    assert free.alpha == loose.alpha == 1.0 and loose.active_limits == []
    assert loose.model_dump(exclude={"solve_time_us", "iterations", "max_limit_ratio"}) == \
        free.model_dump(exclude={"solve_time_us", "iterations", "max_limit_ratio"})
    assert loose.max_limit_ratio == pytest.approx(30 / 1000)  # arm1's f_z at alpha 1


def test_analytic_reports_the_box_it_breaks():
    r = service.allocate(rod({"force": 25}, method="analytic"))
    assert r.status == "limit_violated"
    assert [(v.name, v.limit, v.value, v.excess) for v in r.violations] == [
        ("arm1.wrench_box.fz", 25.0, pytest.approx(30.0), pytest.approx(5.0))]


def test_infeasible_names_the_box():
    # a compensating arm whose box is below its nominal share: no alpha >= 0 helps (least excess 5 N at 0)
    r = service.allocate(rod({"force": 15}))
    assert r.status == "infeasible" and r.alpha is None
    assert [(c.name, c.limit, c.excess) for c in r.conflicts] == [("arm1.wrench_box.fz", 15.0, pytest.approx(5.0))]
    # a box on the arm that does not compensate is a fixed check at its nominal share (20 N)
    body = rod()
    body["limits"] = [{"kind": "wrench_box", "arm": "arm2", "force": 15}]
    r = service.allocate(body)
    assert r.status == "infeasible"
    assert [(c.name, c.limit, c.excess) for c in r.conflicts] == [("arm2.wrench_box.fz", 15.0, pytest.approx(5.0))]


def _three_arm(solver: str) -> dict:
    # three arms, two compensating (so stage 2 has internal wrenches to choose), a box on each of them
    return {"solver": solver, "desired_wrench": {"force": [2, -1, 30], "torque": [0.3, 0, 0.1]},
            "object_orientation": [0.9, 0.1, -0.2, 0.3],
            "arms": [{"grasp": [-0.3, 0.05, 0]}, {"grasp": [0.25, 0.2, 0.02]},
                     {"grasp": [0.1, -0.25, 0], "disturbance": {"force": [4, 3, -12], "torque": [0.2, 0, -0.3]}}],
            "internal_limit": {"force": 40, "torque": 8},
            "limits": [{"kind": "wrench_box", "arm": "arm1", "force": [None, None, 14], "torque": 3},
                       {"kind": "wrench_box", "arm": "arm2", "force": 16}]}


def test_every_backend_agrees_to_1e_9():
    ref = service.allocate(_three_arm("daqp"))
    assert ref.status == "optimal" and 0 < ref.alpha < 1 and ref.accuracy == "exact"
    assert any(".wrench_box." in n for n in ref.active_limits), ref.active_limits
    want = np.array([a.wrench.force + a.wrench.torque for a in ref.arms])
    solvers = available_solvers()
    assert len(solvers) == 7, solvers
    for solver in solvers:
        r = service.allocate(_three_arm(solver))
        assert r.status == "optimal" and r.accuracy == "exact", solver
        assert r.alpha == pytest.approx(ref.alpha, abs=1e-9), solver
        assert r.active_limits == ref.active_limits, solver
        np.testing.assert_allclose([a.wrench.force + a.wrench.torque for a in r.arms], want, atol=1e-9, rtol=0,
                                   err_msg=solver)


def test_compiled_and_numpy_paths_agree():
    request = AllocationRequest.model_validate(_three_arm("daqp"))
    r = service.resolve(request)
    configs, grasps, jacobians, biases, disturbances = r.configs, r.grasps, r.jacobians, r.biases, r.disturbances
    alloc = service.allocator_for(request, configs)
    assert alloc._kernel is not None
    args = (np.array([2, -1, 30, 0.3, 0, 0.1]), grasps, disturbances, jacobians, biases,
            service.rotation_from_quaternion(request.object_orientation))
    built = []
    inner = alloc.build
    alloc.build = lambda *a, **kw: built.append(1) or inner(*a, **kw)
    got = alloc.allocate(*args)
    assert not built  # the kernel answered
    want = alloc.solve(inner(*args))  # the numpy path
    assert got.status == want.status == "optimal" and got.active_limits == want.active_limits
    assert got.alpha == pytest.approx(want.alpha, abs=1e-12)
    np.testing.assert_allclose(got.wrenches, want.wrenches, atol=1e-9, rtol=0)


def test_the_core_limit_directly():
    arms = [ArmConfig("a", True), ArmConfig("b", False)]
    box = WrenchBoxLimit(0, "a", force=25)
    assert box.names == ("a.wrench_box.fx", "a.wrench_box.fy", "a.wrench_box.fz")
    r = Allocator(arms, limits=[box]).allocate([0, 0, 40, 0, 0, 0], [[-0.25, 0, 0], [0.25, 0, 0]],
                                                [[0] * 6, [0, 0, -10, 0, 0, 0]])
    assert r.alpha == pytest.approx(0.5, abs=1e-12) and r.active_limits == ["a.wrench_box.fz"]
    for bad in (dict(), dict(force=-1), dict(force=math.nan), dict(torque=[1, 2]), dict(force=0.0)):
        with pytest.raises(ValueError, match="wrench_box"):
            WrenchBoxLimit(0, "a", **bad)


# -- the schema's errors ------------------------------------------------------------------


@pytest.mark.parametrize("entry, field", [
    ({"force": -1}, "limits.0.force"),
    ({"force": [1, -2, None]}, "limits.0.force"),
    ({"torque": 0}, "limits.0.torque"),
    ({"force": "lots"}, "limits.0.force"),
    ({}, "limits.0"),
    ({"force": [None, None, None]}, "limits.0"),
    ({"force": 10, "extra": 1}, "limits.0.extra"),
])
def test_bad_boxes_are_refused_naming_the_field(entry, field):
    from pydantic import ValidationError

    from coopload.service.errors import format_validation_error

    with pytest.raises(ValidationError) as exc:
        AllocationRequest.model_validate(rod(entry))
    fields = [e["field"] for e in format_validation_error(exc.value)]
    assert field in fields, fields


def test_nan_and_unknown_kinds_are_refused():
    from pydantic import ValidationError

    for entry in ({"kind": "wrench_box", "arm": "arm1", "force": math.nan},
                  {"kind": "wrench_box", "arm": "arm1", "torque": math.inf},
                  {"kind": "force_cap", "arm": "arm1", "force": 3}, {"arm": "arm1", "force": 3}):
        with pytest.raises(ValidationError):
            AllocationRequest.model_validate({**rod(), "limits": [entry]})


def test_a_wrong_arm_name_or_a_second_box_is_refused_naming_the_field():
    with pytest.raises(service.RequestError) as exc:
        service.allocate({**rod(), "limits": [{"kind": "wrench_box", "arm": "arm3", "force": 10}]})
    assert exc.value.field == "limits.0.arm" and "'arm3'" in exc.value.message and "arm1, arm2" in exc.value.message
    twice = [{"kind": "wrench_box", "arm": "arm1", "force": 10}, {"kind": "wrench_box", "arm": "arm1", "torque": 1}]
    with pytest.raises(service.RequestError) as exc:
        service.allocate({**rod(), "limits": twice})
    assert exc.value.field == "limits.1"


# -- contact as a limit kind: the same numbers as arms[i].contact and the core's own path ---------


_PAD = {"tangent": [0, 1, 0], "mu": 0.5, "half_size": [0.03, 0.02]}


def _pads(as_limits: bool) -> dict:
    pads = [{**_PAD, "normal": [1, 0, 0]}, {**_PAD, "normal": [-1, 0, 0]}]
    arms = [{"name": "left", "grasp": [-0.1, 0, 0], "disturbance": {"force": [0, 1, -2]}},
            {"name": "right", "grasp": [0.1, 0, 0]}]
    body = {"desired_wrench": {"force": [0, 0, 19.62], "torque": [0, 0.1, 0]}, "arms": arms}
    if as_limits:
        body["limits"] = [{"kind": "contact", "arm": a["name"], **p} for a, p in zip(arms, pads)]
    else:
        for a, p in zip(arms, pads):
            a["contact"] = p
    return body


def test_contact_as_a_limit_entry_equals_the_arms_contact_and_the_core_path():
    old, new = service.allocate(_pads(False)), service.allocate(_pads(True))
    skip = {"solve_time_us", "iterations"}
    assert new.model_dump(exclude=skip) == old.model_dump(exclude=skip)
    assert old.status == "optimal" and old.arms[0].contact is not None and old.arms[0].grip is not None
    # what the service gave before contact became a limit kind: ArmConfig.contact, contact_force_scale
    specs = [ContactSpec([n, 0, 0], [0, 1, 0], 0.5, (0.03, 0.02)) for n in (1, -1)]
    core = Allocator([ArmConfig("left", False, contact=specs[0]), ArmConfig("right", True, contact=specs[1])],
                     contact_force_scale=10.0)  # 10 ** round(log10(19.62))
    r = core.allocate([0, 0, 19.62, 0, 0.1, 0], [[-0.1, 0, 0], [0.1, 0, 0]], [[0, 1, -2, 0, 0, 0], [0] * 6])
    assert r.alpha == old.alpha and r.active_limits == old.active_limits
    np.testing.assert_array_equal(r.wrenches, [a.wrench.force + a.wrench.torque for a in old.arms])
    assert [c.margin for c in r.contacts] == [a.contact.margin for a in old.arms]


def test_a_contact_twice_on_one_arm_is_refused():
    body = _pads(False)
    body["limits"] = [{"kind": "contact", "arm": "right", **_PAD, "normal": [-1, 0, 0]}]
    with pytest.raises(service.RequestError) as exc:
        service.allocate(body)
    assert exc.value.field == "limits.0" and "arms.1.contact" in exc.value.message


# -- reach: HTTP, the CLI, sessions ---------------------------------------------------------------


@pytest.fixture(scope="module")
def client():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
    from coopload.http.app import create_app

    with TestClient(create_app(token=None)) as c:
        yield c


def test_http_and_capacity(client):
    body = client.post("/v1/allocate", json=rod({"force": 25})).json()
    assert body["status"] == "optimal" and body["alpha"] == pytest.approx(0.5, abs=1e-12)
    assert body["active_limits"] == ["arm1.wrench_box.fz"]
    for entry, field in (({"force": -1}, "limits.0.force"), ({}, "limits.0")):
        r = client.post("/v1/allocate", json=rod(entry))
        assert r.status_code == 422 and field in [e["field"] for e in r.json()["detail"]], r.json()
    for literal in ("NaN", "1e999", "-1e999"):  # JSON text a client may send for a bad number
        text = json.dumps(rod({"force": 12345.5})).replace("12345.5", literal)
        r = client.post("/v1/allocate", content=text, headers={"content-type": "application/json"})
        assert r.status_code == 422 and [e["field"] for e in r.json()["detail"]] == ["limits.0.force"], r.json()
    r = client.post("/v1/allocate", json={**rod(), "limits": [{"kind": "wrench_box", "arm": "arm9", "force": 1}]})
    assert r.status_code == 422 and r.json()["detail"][0]["field"] == "limits.0.arm", r.json()
    # the schema lists the kind, and capacity (which shares the request) takes it too
    doc = client.get("/openapi.json").json()
    assert "WrenchBox" in doc["components"]["schemas"]
    # capacity: arm1 absorbs a downward push s on arm2 with f_z = 20 + s <= 25 N, so s_full = 5 N
    body = rod({"force": 25})
    del body["arms"][1]["disturbance"]
    cap = client.post("/v1/capacity", json={**body, "disturbed": 1, "directions": [[0, 0, -1]]})
    assert cap.status_code == 200, cap.json()
    (d,) = cap.json()["directions"]
    assert d["s_full"] == pytest.approx(5.0, abs=1e-9) and d["binding"] == ["arm1.wrench_box.fz"]


def test_cli(tmp_path):
    from typer.testing import CliRunner

    from coopload.cli.main import app

    path = tmp_path / "req.json"
    path.write_text(json.dumps(rod({"torque": 2})))
    res = CliRunner().invoke(app, ["allocate", str(path)])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["alpha"] == pytest.approx(0.4, abs=1e-12) and out["active_limits"] == ["arm1.wrench_box.my"]
    path.write_text(json.dumps({**rod(), "limits": [{"kind": "wrench_box", "arm": "arm7", "force": 1}]}))
    res = CliRunner().invoke(app, ["allocate", str(path)])
    assert res.exit_code == 2 and "error: limits.0.arm:" in res.output


def test_session():
    free = Session(session_spec())
    for tick in static_ticks(60, dt=0.005):
        r = free.step(tick)
    assert r.status == "optimal" and r.alpha == 1.0 and r.arms[0].hit
    my = float(r.arms[1].wrench[4])  # arm2 carries the compensation: a moment about y
    nominal = service.allocate({**free.allocation_request(), "alpha": 0.0}).arms[1].wrench.torque[1]
    assert abs(nominal) < 1e-6 < 1.0 < abs(my)
    bound = abs(my) / 2  # the torque bound binds half way: alpha about 0.5
    name = free.names[1]
    boxed = Session({**session_spec(), "limits": [{"kind": "wrench_box", "arm": name, "torque": [None, bound, None]}]})
    for tick in static_ticks(60, dt=0.005):
        r = boxed.step(tick)
    assert r.status == "optimal" and 0.3 < r.alpha < 0.7
    assert abs(r.arms[1].wrench[4]) == pytest.approx(bound, abs=1e-9)
    same = service.allocate(boxed.allocation_request())  # the request the tick allocated, its box included
    assert same.active_limits == [f"{name}.wrench_box.my"] and same.alpha == pytest.approx(r.alpha, abs=1e-12)
    with pytest.raises(SessionError) as exc:
        Session({**session_spec(), "limits": [{"kind": "wrench_box", "arm": "nobody", "force": 1}]})
    assert exc.value.field == "limits.0.arm"
    with pytest.raises(SessionError) as exc:
        Session({**session_spec(), "limits": [{"kind": "wrench_box", "arm": name, "force": -1}]})
    assert exc.value.field.startswith("limits.0.force")


def test_session_over_the_websocket():
    import orjson

    from coopload.http.app import create_app

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # starlette's note about httpx2
        from starlette.testclient import TestClient

    ticks = static_ticks(30, dt=0.005)
    spec = {**session_spec(), "limits": [{"kind": "wrench_box", "arm": "arm2", "torque": [None, 6.0, None]}]}
    near = Session(spec)
    want = [near.step(t) for t in ticks]
    assert 0 < want[-1].alpha < 1  # the box binds by the last tick
    with TestClient(create_app(token=None)) as tc:
        with tc.websocket_connect("/v1/sessions", subprotocols=["coopload.v1"]) as ws:
            ws.send_text(orjson.dumps({"type": "open", **spec}).decode())
            assert orjson.loads(ws.receive_text())["type"] == "opened"
            for tick, w in zip(ticks, want):
                ws.send_text(orjson.dumps(tick).decode())
                r = orjson.loads(ws.receive_text())
                assert (r["seq"], r["status"], r["alpha"]) == (w.seq, w.status, w.alpha)
        with tc.websocket_connect("/v1/sessions", subprotocols=["coopload.v1"]) as ws:
            bad = {**spec, "limits": [{"kind": "wrench_box", "arm": "arm5", "force": 1}]}
            ws.send_text(orjson.dumps({"type": "open", **bad}).decode())
            err = orjson.loads(ws.receive_text())
            assert err["type"] == "error" and err["detail"][0]["field"] == "limits.0.arm", err

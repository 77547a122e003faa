"""Statuses a controller can act on (issue 18): an analytic answer past a limit is 'limit_violated'
(never 'optimal') wherever it is returned (the Allocator's two paths, /v1/allocate, /v1/compare,
sessions, the CLI, the OpenAPI enum), the QP's own statuses unchanged; and the grasp-load trap (a
tau without the grasp load) warns, naming the cause and the docs section. Unit tests, then the
real server (`coopload serve`): HTTP and the WebSocket session."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from typer.testing import CliRunner

from coopload.service import allocate as service
from coopload.core.allocator import LIMIT_VIOLATED, STATUSES, Allocator
from coopload.service.schemas.allocation import AllocationRequest
from coopload.streaming.session import Session
from benchmarks.api_latency import serve
from coopload.cli.main import app as cli
from coopload.client.remote import Client

from .test_session import PAPER, _kinematics, session_spec, static_ticks

ROOT = Path(__file__).resolve().parents[1]
LIMITS = json.loads((ROOT / "examples" / "paper_iiwa_limits.json").read_text())
MATH = (ROOT / "docs" / "math.md").read_text()  # the status table
SESSIONS = (ROOT / "docs" / "sessions.md").read_text()
PUSH = np.array([0.0, 0.0, 25.0, 0.0, 0.0, 0.0])  # on arm 1, at its grasp, world axes [N, N*m]


def limits_request(**over) -> dict:
    req = copy.deepcopy(LIMITS)
    req.update(over)
    return req


# -- limit_violated -------------------------------------------------------------------------------


def test_an_analytic_answer_past_a_limit_is_limit_violated_on_both_kernel_paths():
    req = AllocationRequest.model_validate(limits_request(method="analytic", internal_limit=None))
    r = service.resolve(req)
    configs, grasps, jacobians, biases, dist = r.configs, r.grasps, r.jacobians, r.biases, r.disturbances
    args = (service.wrench_vector(req.desired_wrench), grasps, dist, jacobians, biases, np.eye(3))
    checked = 0
    for kernel in (True, False):
        analytic = Allocator(configs, method="analytic")
        qp = Allocator(configs)
        if not kernel:
            analytic._kernel = qp._kernel = None
        a = analytic.allocate(*args)
        assert a.status == LIMIT_VIOLATED == "limit_violated" and a.alpha == 1.0
        assert [v["name"] for v in a.violations] == ["arm2.torque[4]"]  # |-11.44| N*m against the derated 7
        assert a.violations[0]["limit"] == 7.0 and a.violations[0]["excess"] == pytest.approx(4.4446, abs=1e-4)
        assert qp.allocate(*args).status == "optimal"  # the QP keeps its own statuses
        assert analytic.allocate(*args, alpha=0.0).status == "optimal"  # the nominal share is within them
        checked += 1
    assert checked == 2 and "limit_violated" in STATUSES


def test_the_qp_fallbacks_keep_their_statuses(monkeypatch):
    # past its time limit the QP answers the nominal share as 'timeout', whatever it breaks
    weak = limits_request()
    weak["arms"][1]["torque_limit"] = [5.0] * 7  # even the nominal share F_a(0) breaks these
    r = service.allocate(dict(weak, time_limit_ms=1e-3))
    assert r.status == "timeout" and r.method == "qp" and r.alpha == 0.0
    assert [v.name for v in r.violations][:2] == ["arm2.torque[1]", "arm2.torque[3]"], r.violations
    # a QP that raises: the service's fallback is an analytic allocation, and it says 'solver_failed'
    real = Allocator.allocate

    def flaky(self, *args, **kwargs):
        if self.method == "qp":
            raise IndexError("backend down")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Allocator, "allocate", flaky)
    r = service.allocate(weak)
    assert r.status == "solver_failed" and r.alpha == 0.0 and r.method == "qp"
    assert [v.name for v in r.violations][:2] == ["arm2.torque[1]", "arm2.torque[3]"], r.violations


def test_service_and_compare_say_limit_violated():
    r = service.allocate(limits_request(method="analytic"))
    assert r.status == "limit_violated" and r.alpha == 1.0
    names = [v.name for v in r.violations]
    assert names == ["arm2.torque[4]", "arm1.internal.force[2]", "arm2.internal.force[2]",
                     "arm2.internal.torque[1]"], names
    c = service.compare(limits_request())
    assert c.analytic.status == "limit_violated" and c.qp.status == "optimal"
    assert [v.name for v in c.differences.analytic_violations] == names
    within = service.allocate(limits_request(method="analytic", alpha=0.0, internal_limit=None))
    assert within.status == "optimal" and not within.violations


def test_cli_allocate_says_limit_violated(tmp_path):
    path = tmp_path / "analytic.json"
    path.write_text(json.dumps(limits_request(method="analytic")))
    out = CliRunner().invoke(cli, ["allocate", str(path)])
    assert out.exit_code == 0, out.output
    body = json.loads(out.output)
    assert body["status"] == "limit_violated" and body["violations"][0]["name"] == "arm2.torque[4]"


def test_docs_status_table_names_limit_violated():
    table = MATH.split("## What to command, per status", 1)[1].split("\n## ", 1)[0]
    row = next(line for line in table.splitlines() if line.startswith("| `limit_violated`"))
    assert "violations" in row and "do not command them" in row


# -- the grasp-load trap --------------------------------------------------------------------------


def trap_ticks(n: int, dt: float = 0.005) -> list[dict]:
    """What a new user may send: tau = g - J^T F_push on arm 1, g on arm 2: no grasp load, no wrist."""
    kins = _kinematics()
    per_arm = []
    for i, (kin, a) in enumerate(zip(kins, PAPER["arms"])):
        st = kin.state(a["q"])
        tau = st.bias - (st.jacobian.T @ PUSH if i == 0 else 0.0)
        per_arm.append({"q": a["q"], "dq": [0.0] * 7, "tau": tau.tolist()})
    return [{"seq": k, "t": k * dt, "desired_wrench": PAPER["desired_wrench"],
             "object_position": PAPER["object_position"], "arms": per_arm} for k in range(n)]


SECTION = "docs/sessions.md, 'The grasp load in tau'"


def _trap_warning(r) -> str | None:
    return next((w for w in r.warnings if SECTION in w), None)


def test_the_grasp_load_trap_warns_and_names_the_fix():
    assert "\n## The grasp load in τ\n" in SESSIONS  # the section the warning names
    s = Session(session_spec())
    results = [s.step(t) for t in trap_ticks(40)]
    assert not results[0].arms[0].hit and _trap_warning(results[0]) is None
    checked = 0
    for r in results[1:]:  # from 5 ms on: both arms hit, no compensation
        assert all(a.hit for a in r.arms) and r.alpha == 0.0 and r.status == "optimal"
        w = _trap_warning(r)
        assert w is not None and w.startswith("every arm is flagged hit (arm1, arm2), so none compensates")
        assert "tau must include J^T F" in w and "wrist_wrench" in w
        checked += 1
    assert checked == 39
    # settled: arm 2's estimated disturbance is its own commanded grasp load
    last = results[-1]
    np.testing.assert_allclose(last.arms[1].disturbance, results[-2].arms[1].wrench, rtol=0.02, atol=0.05)
    assert ("the estimated disturbance of arm2 (the wrench commanded on the previous tick) equals that arm's own "
            "grasp load (within 10%)") in _trap_warning(last)


def test_a_grasp_load_given_right_does_not_warn():
    s = Session(session_spec())
    results = [s.step(t) for t in static_ticks(60, dt=0.005)]  # tau includes J^T F_wrist; wrist measured
    assert results[-1].arms[0].hit and not results[-1].arms[1].hit
    assert all(_trap_warning(r) is None for r in results)
    # a single arm hit by a push it has not commanded: no trap either
    assert results[-1].alpha == 1.0 and not results[-1].warnings


def test_a_wrist_wrench_equal_to_the_disturbance_warns():
    # the wrist sensor's wrench given, tau without it: the disturbance is that wrench, on arm 2 too
    ticks = trap_ticks(40)
    wrist = {"force": [0.0, 0.0, 16.95], "torque": [0.0, 0.0, 0.0]}
    for t in ticks:
        for arm in t["arms"]:
            arm["wrist_wrench"] = wrist
    s = Session(session_spec())
    last = [s.step(t) for t in ticks][-1]
    assert "the estimated disturbance of arm2 (its wrist_wrench) equals" in _trap_warning(last)


# -- the real server ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    with serve(1, env={"COOPLOAD_DATA_DIR": str(tmp_path_factory.mktemp("data"))}) as port:
        yield f"http://127.0.0.1:{port}"


@pytest.mark.timeout(120)
def test_http_says_limit_violated(base):
    with httpx.Client(base_url=base, timeout=10) as c:
        r = c.post("/v1/allocate", json=limits_request(method="analytic"))
        assert r.status_code == 200 and r.json()["status"] == "limit_violated"
        assert r.json()["violations"][0] == {"name": "arm2.torque[4]", "limit": 7.0,
                                             "value": pytest.approx(-11.4446, abs=1e-4),
                                             "excess": pytest.approx(4.4446, abs=1e-4)}
        assert c.post("/v1/allocate", json=limits_request()).json()["status"] == "optimal"
        body = c.post("/v1/compare", json=limits_request()).json()
        assert body["analytic"]["status"] == "limit_violated" and body["qp"]["status"] == "optimal"
        assert len(body["differences"]["analytic_violations"]) == 4
        enum = c.get("/openapi.json").json()["components"]["schemas"]["AllocationResponse"]["properties"]["status"]
        assert enum["enum"] == ["optimal", "limit_violated", "infeasible", "solver_failed", "timeout"]


@pytest.mark.timeout(120)
def test_ws_sessions_say_limit_violated_and_warn_of_the_grasp_load_trap(base):
    analytic = dict(session_spec(), method="analytic")
    analytic["arms"][1]["torque_limit"] = LIMITS["arms"][1]["torque_limit"]  # joint 5 derated to 7 N*m
    with Client(base) as c:
        with c.session(analytic) as s:
            r = [s.step(t) for t in static_ticks(60, dt=0.005)][-1]
            assert r.arms[0].hit and r.status == "limit_violated" and r.alpha == 1.0
        with c.session(session_spec()) as s:
            results = [s.step(t) for t in trap_ticks(20)]
            assert all(_trap_warning(r) for r in results[1:]) and _trap_warning(results[0]) is None
            assert results[-1].status == "optimal" and results[-1].alpha == 0.0


def test_the_qp_fallback_is_the_analytic_nominal_share():
    # Allocator.fallback (what the service answers when a QP raises) gives the numbers the service's
    # former second, analytic Allocator at alpha = 0 gave (to rounding: the QP's F_a(0) is f0 + B 0, the
    # analytic one its own build's), with the QP's method and solver
    weak = limits_request()
    weak["arms"][1]["torque_limit"] = [5.0] * 7
    req = AllocationRequest.model_validate(weak)
    r = service.resolve(req)
    args = (service.wrench_vector(req.desired_wrench), r.grasps, r.disturbances, r.jacobians, r.biases, np.eye(3))
    qp, analytic = Allocator(r.configs, solver="daqp"), Allocator(r.configs, method="analytic")
    got, want = qp.fallback(*args, status="solver_failed"), analytic.allocate(*args, alpha=0.0)
    assert got.status == "solver_failed" and got.method == "qp" and got.solver == "daqp" and got.alpha == 0.0
    for part in ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches"):
        np.testing.assert_allclose(getattr(got, part), getattr(want, part), rtol=1e-12, atol=1e-12, err_msg=part)
    for t_got, t_want in zip(got.torques, want.torques):
        np.testing.assert_allclose(t_got, t_want, rtol=1e-12, atol=1e-12)
    assert [v["name"] for v in got.violations] == [v["name"] for v in want.violations] and got.violations
    for v_got, v_want in zip(got.violations, want.violations):  # the nominal share breaks the 5 N*m
        assert v_got["excess"] == pytest.approx(v_want["excess"], rel=1e-12) and v_got["limit"] == v_want["limit"]
    assert got.active_limits == [] and got.conflicts == [] and got.accuracy is None

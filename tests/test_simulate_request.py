"""``coopload simulate --request FILE --push ...``: a lab's own cell, not a bundled scene (a UR5 + Panda
pair holding a 2 kg box, examples/place/ur5_panda_box.json, placed by the command itself), run through the
CLI and judged by its metrics.json.

The error compared is the object's COM position error (the largest of |x|, |y|, |z| error over the
metrics window, which is the push: [t0, t1) after settling); the torque ratio is the commanded |tau|
over the allocator's limits (the request's torque_limit, else the robot's ratings)."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from coopload.cli.main import app
from coopload.sim import request as rq

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "place" / "ur5_panda_box.json"
PUSH = "arm1:0,0,10@0.5-3.5"  # 10 N up at arm 1's flange for 3 s, from 0.5 s after settling

runner = CliRunner()


def _simulate(tmp: Path, request: Path, *args: str):
    os.environ.setdefault("MUJOCO_GL", "egl")
    return runner.invoke(app, ["simulate", "--request", str(request), "--out", str(tmp), "--no-frames", *args])


def _position_error(run: dict) -> float:
    e = run["max_abs_error"]
    return max(e["x"], e["y"], e["z"])


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    """The example request simulated: (metrics, out dir, the placed request)."""
    out = tmp_path_factory.mktemp("ur5_panda")
    res = _simulate(out, EXAMPLE, "--push", PUSH, "--runs", "none,qp")
    assert res.exit_code == 0, res.output
    return json.loads((out / "metrics.json").read_text()), out


def test_compensation_and_ratings_on_a_cells_own_request(pushed):
    metrics, out = pushed
    sc = metrics["scenario"]
    assert sc["robots"] == ["ur5", "panda"]
    assert sc["placement"] == "the request's (its bases and q)"
    settle = rq.SETTLE_S
    assert sc["window_s"] == [settle + 0.5, settle + 3.5]  # the metrics window is the push
    assert sc["duration_s"] == pytest.approx(settle + 3.5 + rq.TAIL_S)
    assert sc["pushes"] == [{"arm": "arm1", "force_N": [0.0, 0.0, 10.0], "start_s": settle + 0.5,
                             "end_s": settle + 3.5, "ramp_s": 0.0, "at": "flange", "controller_told": True}]
    assert sc["rod"]["mass_kg"] == pytest.approx(2.0)
    none, qp = metrics["runs"]["none"], metrics["runs"]["qp"]
    # the push moves the uncompensated box (10 N against a 501 N/m object controller: cm), not the QP's
    assert _position_error(none) > 1e-2
    assert _position_error(qp) / _position_error(none) <= 0.01
    assert max(qp["max_torque_ratio"].values()) <= 1.0
    for run in (none, qp):
        assert set(run["max_abs_error"]) == {"x", "y", "z", "roll", "pitch", "yaw"}
        assert run["real_time_factor"] > 0
    assert (out / "results.csv").exists() and (out / "errors.png").exists()


def _max_torques(out: Path, run: str, arm: int, n: int) -> np.ndarray:
    with open(out / "results.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["run"] == run]
    return np.array([[abs(float(r[f"tau_arm{arm}_j{j}_Nm"])) for j in range(1, n + 1)] for r in rows]).max(axis=0)


def test_the_qp_keeps_a_derated_joint(pushed, tmp_path):
    """The request's own torque_limit (below what full compensation needs at arm 2's most loaded joint)
    goes to the allocator, the ratings to MuJoCo: the QP stays within it, the analytic allocation not."""
    _, out = pushed
    placed = _placed()
    none, full = _max_torques(out, "none", 2, 7), _max_torques(out, "qp", 2, 7)
    from coopload.sim.scene import team_ratings
    rating = np.array(team_ratings(["panda"])[0])
    j = int(np.argmax((full - none) / rating))
    limit = rating.copy()
    limit[j] = 0.5 * (none[j] + full[j])  # between what it carries without and with compensation
    placed["arms"][1]["torque_limit"] = limit.tolist()
    path = tmp_path / "derated.json"
    path.write_text(json.dumps(placed))
    res = _simulate(tmp_path / "out", path, "--push", PUSH, "--runs", "analytic,qp")
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["scenario"]["torque_limits_Nm"]["arm2"][j] == pytest.approx(limit[j])
    assert m["runs"]["analytic"]["max_torque_ratio"]["arm2"] > 1.0
    assert m["runs"]["qp"]["max_torque_ratio"]["arm2"] <= 1.0 + 1e-9
    assert m["runs"]["qp"]["alpha"]["min"] < 1.0


def test_the_default_push_starts_two_seconds_after_settling(tmp_path):
    placed = tmp_path / "placed.json"
    placed.write_text(json.dumps(_placed()))
    res = _simulate(tmp_path / "out", placed, "--runs", "qp", "--duration", str(rq.SETTLE_S + 2.5))
    assert res.exit_code == 0, res.output
    sc = json.loads((tmp_path / "out" / "metrics.json").read_text())["scenario"]
    assert sc["pushes"][0]["start_s"] == rq.SETTLE_S + 2.0  # and cut at the duration
    assert sc["pushes"][0]["end_s"] == rq.SETTLE_S + 2.5 and sc["duration_s"] == rq.SETTLE_S + 2.5


def test_push_syntax():
    names = ["left", "right"]
    p = rq.parse_push("right:1,-2,3.5@1-4~0.5:link=panda_link4", names)
    assert (p.arm, p.force, p.start, p.end, p.ramp, p.link) == (1, (1.0, -2.0, 3.5), 1.0, 4.0, 0.5, "panda_link4")
    assert rq.parse_push("left:0,0,10", names).start == rq.DEFAULT_WINDOW[0]
    # a ramp: linear up over 0.5 s, flat, linear down to zero at the end
    assert [p.scale(t) for t in (0.99, 1.0, 1.25, 2.0, 3.75, 4.0)] == [0.0, 0.0, 0.5, 1.0, 0.5, 0.0]
    assert np.allclose(p.profile(np.array([1.25, 2.0, 3.75])), [0.5, 1.0, 0.5])
    shifted, duration = rq.on_timeline([p], None)
    assert shifted[0].start == 1.0 + rq.SETTLE_S and duration == 4.0 + rq.SETTLE_S + rq.TAIL_S


@pytest.mark.parametrize("push, problem", [
    ("arm3:0,0,10", "unknown arm 'arm3'"),
    ("arm1:0,0", "3 components"),
    ("arm1:0,0,x", "not a number"),
    ("arm1:0,0,nan", "finite"),
    ("arm1:0,0,0", "zero"),
    ("arm1:0,0,10@3-2", "0 <= t0 < t1"),
    ("arm1:0,0,10@1-2~0.6", "ramp"),
    ("arm1:0,0,1e9", "beyond"),
    ("arm1 0 0 10", "expected ARM:fx,fy,fz"),
    ("arm1:0,0,10:link=no_such_link", "no link 'no_such_link'"),
])
def test_bad_pushes_exit_2_naming_the_problem(tmp_path, push, problem):
    placed = tmp_path / "placed.json"
    placed.write_text(json.dumps(_placed()))
    res = _simulate(tmp_path / "out", placed, "--push", push)
    assert res.exit_code == 2
    assert "error: --push: " in res.output and problem in res.output and "Traceback" not in res.output


_PLACED: dict = {}


def _placed() -> dict:
    if not _PLACED:
        from coopload.service.placement import placed
        _PLACED.update(placed(json.loads(EXAMPLE.read_text())))
    return json.loads(json.dumps(_PLACED))


def _without(d: dict, key: str) -> dict:
    d = dict(d)
    d.pop(key)
    return d


@pytest.mark.parametrize("edit, field", [
    (lambda r: _without(r, "object"), "object"),
    (lambda r: {**r, "object_orientation": [0.7071, 0.7071, 0, 0]}, "object_orientation"),
    (lambda r: {**r, "object": {"mass": 2.0}}, "object.shape"),
    (lambda r: {**r, "object": {**r["object"], "mass": -1}}, "object.mass"),
    (lambda r: {**r, "object": {**r["object"], "inertia": {"moments": [0.01, 0.02, 0.02],
                                                           "axes": [0.9239, 0, 0, 0.3827]}}}, "object.inertia"),
    (lambda r: {**r, "arms": [{**r["arms"][0], "q": r["arms"][0]["q"][:3]}, r["arms"][1]]}, "arms.0"),
    (lambda r: {**r, "arms": [{**r["arms"][0], "robot": "no_such_robot"}, r["arms"][1]]}, "arms.0.robot"),
    (lambda r: {**r, "arms": [{**r["arms"][0], "q": [0.0] * 6}, r["arms"][1]]}, "arms.0.q"),
    (lambda r: {**r, "arms": [_without(r["arms"][0], "q"), r["arms"][1]]}, "arms"),
    (lambda r: "not an object", "(request)"),
])
def test_bad_requests_exit_2_naming_the_field(tmp_path, edit, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(edit(_placed())))
    res = _simulate(tmp_path / "out", path)
    assert res.exit_code == 2, res.output
    assert f"error: {field}" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_a_file_that_is_not_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    res = _simulate(tmp_path / "out", path)
    assert res.exit_code == 2 and "error: " in res.output and "Traceback" not in res.output


def test_a_link_push_is_observed_on_the_arm_it_hits(tmp_path):
    """``:link=NAME`` on arm 2 (the Panda's link 4): not told; the Session's observer finds J_c^T f on arm 2
    (the records follow the pushed arm), arm 2 stops compensating and arm 1 (the UR5) compensates."""
    placed = tmp_path / "placed.json"
    placed.write_text(json.dumps(_placed()))
    res = _simulate(tmp_path / "out", placed, "--push", "right:0,0,10@0.2-2:link=panda_link4", "--runs", "none,qp",
                    "--duration", str(rq.SETTLE_S + 0.9))
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    push = m["scenario"]["push"]
    assert push["applied_at"] == "arm2/panda_link4 (body origin)" and push["controller_told"] is False
    assert m["scenario"]["pushes"][0]["end_s"] == rq.SETTLE_S + 0.9  # cut at the duration
    qp, none = m["runs"]["qp"], m["runs"]["none"]
    assert qp["observer"]["max_abs_true_Nm"] > 1.0  # the push loads arm 2's joints
    assert qp["observer"]["time_to_5pct_s"] < 0.2  # and the observer has it within 0.2 s
    assert _position_error(qp) < 0.2 * _position_error(none)


def test_the_scene_takes_a_cylinder_with_its_own_mass_inertia_and_com():
    """The object fields a request gives reach MuJoCo as given: a cylinder drawn at -com from the body (its
    COM), the mass and principal inertia explicit (not the shape's uniform ones)."""
    import mujoco

    from coopload.sim.scene import SceneConfig, build_spec

    cfg = SceneConfig(cylinder=(0.05, 0.6), object_mass=3.0, object_inertia=(0.09, 0.088, 0.004),
                      object_com=(0.01, 0.0, -0.02))
    m = build_spec(cfg).compile()
    rod = m.body("rod").id
    assert m.body_mass[rod] == pytest.approx(3.0)
    assert np.allclose(m.body_inertia[rod], [0.09, 0.088, 0.004]) and np.allclose(m.body_ipos[rod], 0.0)
    (geom,) = [g for g in range(m.ngeom) if m.geom_bodyid[g] == rod]
    assert m.geom_type[geom] == mujoco.mjtGeom.mjGEOM_CYLINDER
    assert np.allclose(m.geom_size[geom][:2], [0.05, 0.3]) and np.allclose(m.geom_pos[geom], [-0.01, 0.0, 0.02])
    assert cfg.rod_mass == 3.0 and np.allclose(cfg.rod_inertia, [0.09, 0.088, 0.004])
    paper = build_spec(SceneConfig()).compile()  # the canned rod: from its density, as before
    assert paper.body_mass[paper.body("rod").id] == pytest.approx(2700 * 0.8 * 0.04 * 0.04)


def test_a_registered_robot_in_the_request(tmp_path):
    """A robot registered in the store (COOPLOAD_DATA_DIR, as everywhere) is simulated from the request."""
    from coopload.robots import store as registry
    from coopload.robots.description import validate
    from coopload.robots.library import describe

    panda = describe("panda")
    desc, _ = validate("cell_user_panda", "urdf", open(panda.path).read(), "panda_link8", dict(panda.locked_joints))
    store = registry.default_store()
    store.remove(desc.name)
    store.add(desc)
    try:
        request = _placed()
        request["arms"][1]["robot"] = desc.name  # the same kinematics: the placed q holds
        path = tmp_path / "registered.json"
        path.write_text(json.dumps(request))
        res = _simulate(tmp_path / "out", path, "--push", "left:0,0,10@0.1-0.6", "--runs", "qp")
        assert res.exit_code == 0, res.output
        m = json.loads((tmp_path / "out" / "metrics.json").read_text())
        assert m["scenario"]["robots"] == ["ur5", desc.name]
        assert _position_error(m["runs"]["qp"]) < 1e-4 and max(m["runs"]["qp"]["max_torque_ratio"].values()) <= 1
    finally:
        store.remove(desc.name)

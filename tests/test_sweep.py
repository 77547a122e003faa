"""coopload sweep: spec checks, the grid's geometry against hand-built requests, local against
Ray, and resuming after a real kill of a real Ray run."""

from __future__ import annotations

import copy
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")
pq = pytest.importorskip("pyarrow.parquet")

from coopload.capacity.polytope import CapacityModel  # noqa: E402
from coopload.core.grasp import rotation_from_quaternion  # noqa: E402
from coopload.service.schemas.allocation import AllocationRequest  # noqa: E402
from coopload.service.allocate import resolve  # noqa: E402
from coopload.sweep.engine import run_sweep  # noqa: E402
from coopload.sweep.grid import CellBuilder, rpy_matrix  # noqa: E402
from coopload.sweep.spec import SpecError, load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
IIWA = str(ROOT / "examples" / "paper_iiwa_limits.json")


def _paper_grasp_request() -> dict:
    req = json.loads((ROOT / "examples" / "paper.json").read_text())
    req["internal_limit"] = {"force": 18.0, "torque": 8.0}
    return req


def _same(a: dict, b: dict) -> None:
    """Bit-identical columns (NaN equal to NaN)."""
    assert list(a) == list(b)
    for k in a:
        x, y = a[k], b[k]
        if x and isinstance(x[0], float):
            assert np.array_equal(np.array(x, dtype=float), np.array(y, dtype=float), equal_nan=True), k
        else:
            assert x == y, k


# -- the grid's geometry, against requests built by hand ----------------------------------------


def test_grasp_only_cells_match_hand_built_requests(tmp_path):
    spec = {"request": _paper_grasp_request(),
            "grid": {"object_orientation": {"rpy": {"yaw": {"start": 0.0, "stop": 1.2, "num": 3}}},
                     "grasp_spread": {"scale": [0.5, 1.0, 2.0]}, "disturbed": ["arm1", 1]},
            "directions": {"fibonacci": 24}, "disturbance_magnitude": 25.0}
    sweep = load_spec(spec)
    result = run_sweep(sweep, tmp_path / "out", engine="local", progress=False, plots=False)
    table = pq.read_table(result.table).to_pydict()
    assert table["cell"] == list(range(18))
    base = AllocationRequest.model_validate(_paper_grasp_request())
    dirs = np.asarray(sweep.directions[:, :3])
    checked = 0
    for i in range(18):
        yaw, s, d = table["yaw"][i], table["spread"][i], ["arm1", "arm2"].index(table["disturbed"][i])
        rot = rpy_matrix(0.0, 0.0, yaw)
        arms = []
        for arm in base.model_dump()["arms"]:
            r = np.array(arm["grasp"]) * [s, 1.0, 1.0]  # the request's object axes are the world's
            arms.append({**arm, "grasp": (rot @ r).tolist(), "disturbance": None})
        req = AllocationRequest.model_validate({**base.model_dump(), "arms": arms,
                                                "object_orientation": table_quat(rot)})
        caps = CapacityModel(req, d).evaluate(dirs, s_any=False)
        s_full = np.array([c.s_full for c in caps])
        k = int(np.argmin(s_full))
        assert table["status"][i] == "ok"
        assert table["s_full_min"][i] == pytest.approx(s_full[k], rel=1e-12)
        assert [table[c][i] for c in ("u_fx", "u_fy", "u_fz")] == pytest.approx(dirs[k], abs=1e-15)
        assert table["binding"][i] == ",".join(caps[k].binding)
        checked += 1
    assert checked == 18
    # a wider hold lever-arms the push into more internal torque: capacity falls with the spread
    s_by_spread = np.array(table["s_full_min"]).reshape(3, 3, 2)
    assert np.all(np.diff(s_by_spread, axis=1) < 0)


def table_quat(rot):
    from coopload.sweep.grid import quaternion_wxyz
    return quaternion_wxyz(rot)


def test_robot_cells_hold_the_grasp_frames_fixed_on_the_object():
    spec = {"request": IIWA,
            "grid": {"object_position": {"x": [-0.05, 0.0, 0.05], "z": [0.0, 0.1]},
                     "object_orientation": {"rpy": {"yaw": [0.0, 0.1]}},
                     "grasp_spread": {"scale": [0.9, 1.0]}},
            "directions": [[0, 0, 1]], "disturbance_magnitude": 25.0}
    sweep = load_spec(spec, base_dir=ROOT)
    builder = CellBuilder(sweep)
    g0 = resolve(sweep.request).grasps
    r0 = rotation_from_quaternion(sweep.request.object_orientation)
    checked = 0
    for cell in range(24):
        c = builder.coords(cell)
        built = builder.build(cell)
        assert built.request is not None, built.problem
        grasps = resolve(built.request).grasps
        rot = rpy_matrix(0.0, 0.0, c["yaw"])
        want = (rot @ ((r0.T @ g0.T).T * [c["spread"], 1.0, 1.0]).T).T
        assert np.abs(grasps - want).max() < 1e-8
        assert built.request.object_position == pytest.approx([c["pos_x"], 0.7, c["pos_z"]])
        checked += 1
    assert checked == 24
    # the request's own pose is the identity cell: q untouched
    same = builder.build(int(np.ravel_multi_index((1, 0, 0, 1, 0), builder.shape)))
    assert [a.q for a in same.request.arms] == [a.q for a in sweep.request.arms]


def test_base_grid_and_following_bases():
    arm2_base = json.loads(Path(IIWA).read_text())["arms"][1]["base"]
    moved = {**arm2_base, "position": [0.47, 0.02, -0.26]}
    spec = {"request": IIWA, "grid": {"grasp_spread": {"scale": [0.9, 1.1], "bases": "follow"},
                                      "base": {"arm2": [arm2_base, moved]}},
            "directions": [[0, 0, 1]], "disturbance_magnitude": 25.0}
    sweep = load_spec(spec)
    builder = CellBuilder(sweep)
    g0 = resolve(sweep.request).grasps
    checked = 0
    for cell in range(4):
        c = builder.coords(cell)
        built = builder.build(cell)
        assert built.request is not None, built.problem
        grasps = resolve(built.request).grasps
        assert np.abs(grasps - g0 * [c["spread"], 1.0, 1.0]).max() < 1e-8
        arm1, arm2 = built.request.arms
        shift1 = (c["spread"] - 1.0) * g0[0, 0]
        assert arm1.base.position == pytest.approx([-0.45 + shift1, 0.0, -0.26], abs=1e-12)
        assert arm1.q == sweep.request.arms[0].q  # a following base keeps the posture
        grid_base = [arm2_base, moved][c["base_arm2"]]["position"]
        shift2 = (c["spread"] - 1.0) * g0[1, 0]
        assert arm2.base.position == pytest.approx(np.add(grid_base, [shift2, 0, 0]), abs=1e-12)
        assert (arm2.q == sweep.request.arms[1].q) == (c["base_arm2"] == 0)
        assert c["base_arm2_x"] == grid_base[0]
        checked += 1
    assert checked == 4


# -- bad specs: refused before anything runs ------------------------------------------------------

GOOD = {"request": "iiwa.json", "grid": {"object_position": {"x": {"start": -0.1, "stop": 0.1, "num": 3}}},
        "directions": {"fibonacci": 8}, "disturbance_magnitude": 25.0}


def _bad(change):
    doc = copy.deepcopy(GOOD)
    change(doc)
    return doc


BAD_SPECS = [
    (lambda d: d.update(bogus=1), "bogus", "Extra inputs"),
    (lambda d: d["grid"].update(rotation=[]), "grid.rotation", "Extra inputs"),
    (lambda d: d["grid"]["object_position"].update(x=[]), "grid.object_position.x", "at least 1"),
    (lambda d: d["grid"]["object_position"]["x"].update(num=0), "grid.object_position.x.num", "greater than"),
    (lambda d: d["grid"]["object_position"].update(y={"start": 0, "stop": 1, "num": 500}, z=[0.1] * 300),
     "grid", "more than max_cells"),
    (lambda d: d["grid"].update(object_orientation={"quaternions": [[0, 0, 0, 0]]}),
     "grid.object_orientation.quaternions.0", "non-zero"),
    (lambda d: d["grid"].update(object_orientation={"quaternions": [[1, 0, 0]]}),
     "grid.object_orientation.quaternions.0", "at least 4"),
    (lambda d: d["grid"].update(object_orientation={"quaternions": [[1, 0, 0, 0]], "rpy": {"yaw": [0]}}),
     "grid.object_orientation", "exactly one"),
    (lambda d: d.update(request={**json.loads(Path(IIWA).read_text()),
                                 "arms": [json.loads(Path(IIWA).read_text())["arms"][0],
                                          {**json.loads(Path(IIWA).read_text())["arms"][1], "q": [0.0] * 6}]}),
     "request.arms.1.q", "7 joints"),
    (lambda d: d.update(request="no/such/request.json"), "request", "cannot read"),
    (lambda d: d["grid"].update(disturbed=["arm7"]), "grid.disturbed.0", "no arm named"),
    (lambda d: d["grid"].update(base={"arm9": [{"position": [0, 0, 0]}]}), "grid.base.arm9", "no arm named"),
    (lambda d: d.update(directions=[[0, 0, 0]]), "directions.0", "non-zero"),
    (lambda d: d.update(directions=[[0, 0, 1], [1, 0, 0, 0, 0, 0]]), "directions", "every one with 6"),
    (lambda d: d.update(directions=[[0, 0, 1, 0]]), "directions.0", "3 (force) or 6"),
    (lambda d: d.update(disturbance_magnitude=-1), "disturbance_magnitude", "greater than 0"),
    (lambda d: d["grid"].update(grasp_spread={"scale": [0.0, 1.0]}), "grid.grasp_spread", "> 0"),
    (lambda d: d.pop("directions"), "directions", "Field required"),
]


def test_bad_specs_are_refused_before_anything_runs(tmp_path):
    from typer.testing import CliRunner

    from coopload.cli.main import app

    runner = CliRunner()
    (tmp_path / "iiwa.json").write_text(Path(IIWA).read_text())  # a spec names files beside it
    checked = 0
    for i, (change, field, message) in enumerate(BAD_SPECS):
        path = tmp_path / f"bad{i}.json"
        path.write_text(json.dumps(_bad(change)))
        out = tmp_path / f"out{i}"
        r = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--engine", "local"])
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith(f"error: {field}: ")]
        assert r.exit_code == 2, (i, r.output)
        assert lines and message in lines[0], (i, field, r.stderr)
        assert "Traceback" not in r.output
        assert not out.exists(), i
        checked += 1
    # the CLI's own options and an unreadable document
    (tmp_path / "good.json").write_text(json.dumps(GOOD))
    (tmp_path / "broken.yaml").write_text("request: [unclosed\n")
    for args, field in ((["--workers", "0"], "--workers"), (["--engine", "dask"], "--engine"),
                        (["--chunk-size", "0"], "--chunk-size")):
        r = runner.invoke(app, ["sweep", str(tmp_path / "good.json"), "--out", str(tmp_path / "o"), *args])
        assert r.exit_code == 2 and r.stderr.startswith(f"error: {field}: "), r.output
        checked += 1
    r = runner.invoke(app, ["sweep", str(tmp_path / "broken.yaml"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "invalid YAML at line" in r.stderr, r.output
    checked += 1
    assert not (tmp_path / "o").exists()
    assert checked == len(BAD_SPECS) + 4
    with pytest.raises(SpecError):
        load_spec(_bad(lambda d: d.update(bogus=1)), base_dir=ROOT / "examples")


# -- Ray against local, and resuming after a kill -------------------------------------------------


def _kill_group(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    deadline = time.time() + 30  # the Ray processes in the group go too
    while time.time() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)


def test_ray_run_killed_and_resumed_equals_a_local_run(tmp_path):
    (tmp_path / "iiwa.json").write_text(Path(IIWA).read_text())
    spec = {"request": "iiwa.json",
            "grid": {"object_position": {"x": {"start": -0.12, "stop": 0.12, "num": 10},
                                         "z": {"start": -0.05, "stop": 0.15, "num": 10}},
                     "disturbed": ["arm1", "arm2"]},
            "directions": {"fibonacci": 48}, "disturbance_magnitude": 25.0}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "coopload.cli.main", "sweep", str(path), "--out", str(out), "--workers", "2",
           "--chunk-size", "4", "--no-progress"]
    chunks = 50
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if len(list((out / "parts").glob("chunk-*.parquet"))) >= 3:
                break
            time.sleep(0.005)
        assert proc.poll() is None, proc.communicate()
        _kill_group(proc)
    finally:
        if proc.poll() is None:
            _kill_group(proc)
    on_disk = len(list((out / "parts").glob("chunk-*.parquet")))
    assert 3 <= on_disk < chunks
    assert not (out / "sweep.parquet").exists()

    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    assert f"skipped {on_disk} finished chunks, computed {chunks - on_disk} on ray" in r.stdout, r.stdout
    assert len(list((out / "parts").glob("chunk-*.parquet"))) == chunks
    assert list(out.glob("heatmap_pos_x_pos_z.png"))

    local = run_sweep(load_spec(path), tmp_path / "local", engine="local", chunk_size=4, progress=False,
                      plots=False)
    assert (local.skipped, local.ran) == (0, chunks)
    ray_table = pq.read_table(out / "sweep.parquet").to_pydict()
    local_table = pq.read_table(local.table).to_pydict()
    assert ray_table["cell"] == list(range(200))
    _same(ray_table, local_table)
    assert sum(s == "ok" for s in ray_table["status"]) > 150

    # the finished directory holds this spec: another one is refused, the same one skips everything
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**spec, "disturbance_magnitude": 30.0}))
    from typer.testing import CliRunner

    from coopload.cli.main import app
    r = CliRunner().invoke(app, ["sweep", str(other), "--out", str(out), "--engine", "local"])
    assert r.exit_code == 2 and r.stderr.startswith("error: --out: "), r.output
    again = run_sweep(load_spec(path), out, engine="local", progress=False, plots=False)
    assert (again.skipped, again.ran) == (chunks, 0)


def test_a_direction_the_lp_cannot_settle_fails_the_cell_rather_than_hiding_the_minimum(monkeypatch):
    """s_full_min is a minimum over directions: with one direction 'solver_failed' (its s_full nan),
    the others' minimum is not the cell's, so the cell says 'failed' with the LP's message."""
    from dataclasses import replace

    import coopload.sweep.cells as cells

    real = cells.CapacityModel.evaluate

    def evaluate(self, directions, *args, **kwargs):
        caps = real(self, directions, *args, **kwargs)
        return [replace(caps[0], s_full=math.nan, status="solver_failed",
                        message="s_full LP: HiGHS model status 'Solve error'"), *caps[1:]]

    doc = copy.deepcopy(GOOD)
    doc["request"] = json.loads(Path(IIWA).read_text())
    worker = cells.ChunkWorker(doc)
    ok = worker.cell(0)
    assert ok["status"] == "ok" and math.isfinite(ok["s_full_min"])
    monkeypatch.setattr(cells.CapacityModel, "evaluate", evaluate)
    row = worker.cell(0)
    assert row["status"] == "failed" and math.isnan(row["s_full_min"]), row
    assert row["problem"] == "1 of 8 directions: s_full LP: HiGHS model status 'Solve error'"

"""Records (coopload/streaming/record.py): a session recorded in process and over the service, read
back with the mcap reader and mcap-ros2's decoder (the ROS 2 schemas, one message per tick and topic,
the answers' values), the size limit, replay (coopload replay), and `coopload simulate --record`."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from coopload.streaming import record, replay  # noqa: E402
from coopload.streaming.session import Session  # noqa: E402
from tests.test_session import session_spec, static_ticks  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
N = 40


def _ticks(n: int = N) -> list[dict]:
    """The paper's static ticks (a push on arm 1, detected after a few ticks); arm 2 without a wrist
    wrench on odd ticks (so the wrist topic holds only the ticks that gave one)."""
    ticks = static_ticks(n, dt=0.005)
    out = []
    for k, t in enumerate(ticks):
        arms = [dict(a) for a in t["arms"]]
        if k % 2:
            arms[1].pop("wrist_wrench")
        out.append(dict(t, arms=arms))
    return out


def _decoded(path) -> tuple[dict, dict]:
    """{topic: [decoded ROS 2 message, ...]} (in file order) and {topic: schema name}, by mcap-ros2."""
    msgs, schemas = {}, {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, ros in reader.iter_decoded_messages(log_time_order=False):
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            schemas[channel.topic] = schema.name
            msgs.setdefault(channel.topic, []).append((message.sequence, ros))
    return msgs, schemas


def _wrench(msg) -> np.ndarray:
    f, t = msg.wrench.force, msg.wrench.torque
    return np.array([f.x, f.y, f.z, t.x, t.y, t.z])


def check_record(path, ticks: list[dict], results) -> None:
    """The record at ``path`` holds ``ticks`` and their answers ``results`` (TickResults), exactly."""
    msgs, schemas = _decoded(path)
    names = [a.name for a in results[0].arms]
    assert set(schemas.values()) == {"sensor_msgs/msg/JointState", "geometry_msgs/msg/WrenchStamped",
                                     "geometry_msgs/msg/PoseStamped", "coopload_msgs/msg/Allocation"}
    for name in names:
        assert schemas[f"/coopload/{name}/joint_states"] == "sensor_msgs/msg/JointState"
        assert schemas[f"/coopload/{name}/wrench"] == "geometry_msgs/msg/WrenchStamped"
    n = len(ticks)
    for topic, got in msgs.items():  # one message per tick, sequence = the tick's index
        if not topic.endswith("wrist_wrench"):
            assert [s for s, _ in got] == list(range(n)), topic
    assert len(msgs[f"/coopload/{names[1]}/wrist_wrench"]) == (n + 1) // 2  # the ticks that gave one
    for k, (tick, r) in enumerate(zip(ticks, results)):
        alloc = msgs["/coopload/allocation"][k][1]
        assert (alloc.seq, alloc.t, alloc.status) == (r.seq, r.t, r.status)
        assert list(alloc.alpha) == ([] if r.alpha is None else np.atleast_1d(r.alpha).tolist())
        assert alloc.header.stamp.sec + alloc.header.stamp.nanosec * 1e-9 == pytest.approx(r.t, abs=1e-9)
        np.testing.assert_array_equal(_wrench(msgs["/coopload/object/wrench"][k][1]), r.object_wrench)
        for i, (name, arm) in enumerate(zip(names, r.arms)):
            js = msgs[f"/coopload/{name}/joint_states"][k][1]
            assert len(js.name) == len(tick["arms"][i]["q"]) and all(js.name)
            np.testing.assert_array_equal(js.position, tick["arms"][i]["q"])
            np.testing.assert_array_equal(js.velocity, tick["arms"][i]["dq"])
            np.testing.assert_array_equal(js.effort, tick["arms"][i]["tau"])
            np.testing.assert_array_equal(msgs[f"/coopload/{name}/joint_command"][k][1].effort, arm.torque)
            w = msgs[f"/coopload/{name}/wrench"][k][1]
            assert w.header.frame_id == "world"
            np.testing.assert_array_equal(_wrench(w), arm.wrench)
            np.testing.assert_array_equal(_wrench(msgs[f"/coopload/{name}/external_wrench"][k][1]), arm.disturbance)
    assert any(a.hit for r in results for a in r.arms)  # the external wrench is not all zeros


def test_a_recorded_session_reads_back_with_the_mcap_reader(tmp_path):
    s = Session(session_spec())
    rec = record.record_session(s, tmp_path / "s.mcap")
    ticks = _ticks()
    results = [s.step(t) for t in ticks]
    summary = rec.close()
    assert summary["ticks"] == N and summary["not_recorded"] == 0 and summary["stopped"] is None
    check_record(tmp_path / "s.mcap", ticks, results)
    # coopload's own reader gives the same ticks back (replay's input)
    back = record.read(str(tmp_path / "s.mcap"))
    assert back.meta["kind"] == "session" and back.meta["session_open"]["observer"]["gain"] == 50.0
    assert [k.seq for k in back.ticks] == list(range(N)) and back.summary["ticks"] == str(N)
    for k, tick, r in zip(back.ticks, ticks, results):
        assert record.session_tick(k)["arms"][1].get("wrist_wrench") == tick["arms"][1].get("wrist_wrench")
        np.testing.assert_array_equal(k.wrenches[0], r.arms[0].wrench)
        assert k.binding == [] and k.status == r.status


def test_the_size_limit_stops_the_record_and_says_so_once(tmp_path):
    s = Session(session_spec())
    per_tick = 1800  # about one tick's messages for two 7-joint arms [bytes]
    rec = record.record_session(s, tmp_path / "s.mcap", limit=10 * per_tick)
    results = []
    for t in _ticks():
        results.append(s.step(t))
        time.sleep(0.001)  # let the writer reach its limit while the session goes on
    summary = rec.close()
    assert 0 < summary["ticks"] < N and summary["ticks"] + summary["not_recorded"] == N
    assert summary["stopped"] == "size limit" and summary["message_bytes"] <= 10 * per_tick
    told = [w for r in results for w in r.warnings if "record stopped" in w]
    assert len(told) == 1 and "COOPLOAD_RECORD_MAX_MB" in told[0]
    back = record.read(str(tmp_path / "s.mcap"))  # a finished, readable file
    assert len(back.ticks) == summary["ticks"] and back.summary["stopped"] == "size limit"


def test_an_unfinished_record_gives_the_ticks_of_its_complete_chunks(tmp_path):
    import shutil
    s = Session(session_spec())
    rec = record.record_session(s, tmp_path / "s.mcap")
    results = [s.step(t) for t in static_ticks(300, dt=0.005)]
    deadline = time.monotonic() + 60
    while rec.ticks < 300 and time.monotonic() < deadline:  # the writer has taken every tick
        time.sleep(0.05)
    shutil.copy(tmp_path / "s.mcap", tmp_path / "killed.mcap")  # the file as a killed process leaves it
    rec.close()
    back = record.read(str(tmp_path / "killed.mcap"))
    assert "unfinished" in back.summary and 0 < len(back.ticks) < 300  # 256 KiB chunks: ~150 ticks each
    for k, r in zip(back.ticks, results):
        assert k.seq == r.seq and k.status == r.status
        np.testing.assert_array_equal(k.wrenches[1], r.arms[1].wrench)
    assert len(record.read(str(tmp_path / "s.mcap")).ticks) == 300


def test_the_size_limit_setting(monkeypatch):
    monkeypatch.setenv("COOPLOAD_RECORD_MAX_MB", "0.5")
    assert record.max_bytes() == 512 * 1024
    monkeypatch.setenv("COOPLOAD_RECORD_MAX_MB", "0")
    with pytest.raises(ValueError, match="^COOPLOAD_RECORD_MAX_MB="):
        record.max_bytes()


def _recorded_with_limits(path) -> tuple[list, list]:
    """A qp session whose internal-force limit binds (the QP lowers alpha or finds it infeasible; the
    analytic method does not), recorded."""
    spec = session_spec()
    spec["internal_limit"] = {"force": [5.0] * 3, "torque": [5.0] * 3}
    s = Session(spec)
    rec = record.record_session(s, path)
    ticks = _ticks()
    results = [s.step(t) for t in ticks]
    rec.close()
    return ticks, results


def test_replay_with_the_same_method_finds_no_difference_with_another_the_difference(tmp_path):
    path = str(tmp_path / "s.mcap")
    _, results = _recorded_with_limits(path)
    assert any(r.status != "optimal" for r in results)
    assert any(record.read(path).ticks[k].binding for k in range(N))  # the binding limits are recorded
    same = replay.replay(path)
    assert same.first is None and not same.differs.any() and same.method == "qp"
    assert "no difference" in same.lines()[-1]
    other = replay.replay(path, method="analytic")
    assert other.method == "analytic" and other.recorded_method == "qp"
    first = other.first
    assert first is not None and other.differs.sum() > N // 2
    assert other.status_recorded[first] != other.status_replayed[first]
    assert np.nanmax(other.wrench_diff) > 1.0  # [N]: the analytic share ignores the internal limit
    text = "\n".join(other.lines())
    assert f"the first: tick {first}" in text and "largest difference" in text
    # another solver gives the same answers to the solvers' accuracy
    piqp = replay.replay(path, solver="piqp", tol=1e-4)
    assert piqp.solver == "piqp" and piqp.first is None


def test_coopload_replay_prints_and_writes_the_figure(tmp_path):
    path = str(tmp_path / "s.mcap")
    _recorded_with_limits(path)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    run = subprocess.run(["coopload", "replay", path, "--method", "analytic", "--out", str(tmp_path / "c.png")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "ticks differ; the first: tick" in run.stdout and (tmp_path / "c.png").stat().st_size > 1000
    run = subprocess.run(["coopload", "replay", path], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0 and "no difference" in run.stdout and (tmp_path / "s-replay.png").exists()
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file at all")
    for args, message in ((["--solver", "nope"], "error: --solver:"), (["--method", "x"], "error: --method:"),
                          ([], None)):
        target = str(tmp_path / "bad.mcap") if message is None else path
        run = subprocess.run(["coopload", "replay", target, *args], capture_output=True, text=True, env=env,
                             timeout=300)
        assert run.returncode == 2 and "Traceback" not in run.stderr
        assert run.stderr.startswith(message or "error: FILE: bad.mcap: not a readable MCAP file"), run.stderr


def test_a_simulation_record_is_not_replayed_as_a_session(tmp_path):
    rec = record.Recorder(str(tmp_path / "r.mcap"), [("arm1", ["j1"])], {"kind": "simulation"})
    rec.close()
    with pytest.raises(record.RecordError, match="not of a session"):
        replay.replay(str(tmp_path / "r.mcap"))


@pytest.mark.timeout(180)
def test_a_service_session_opened_with_record_true(tmp_path):
    from benchmarks.api_latency import serve
    from coopload.client.remote import Client

    data = tmp_path / "data"
    ticks = _ticks()
    with serve(1, env={"COOPLOAD_DATA_DIR": str(data), "COOPLOAD_TOKEN": ""}) as port:
        with Client(f"http://127.0.0.1:{port}") as c:
            with c.session(dict(session_spec(), record=True)) as s:
                where = s.opened["record"]
                results = [s.step(t) for t in ticks]
            with c.session(session_spec()) as plain:  # no record unless asked
                assert "record" not in plain.opened
        path = Path(where["path"])
        assert path.parent == (data / "recordings").absolute() and path.name.startswith("session-")
        assert where["max_bytes"] == 256 * 2**20
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the writer thread finishes the file after the close
            try:
                if record.read(str(path)).summary:
                    break
            except record.RecordError:
                pass
            time.sleep(0.2)
    check_record(path, ticks, results)
    assert len(list((data / "recordings").iterdir())) == 1


def test_a_service_that_cannot_write_its_recordings_answers_an_error_frame(tmp_path, monkeypatch):
    from coopload.http.routes.sessions import SessionChannel

    (tmp_path / "file").write_text("")
    monkeypatch.setenv("COOPLOAD_DATA_DIR", str(tmp_path / "file"))  # a file, not a folder
    ch = SessionChannel()
    frames, close = ch.receive(['{"type": "open", "record": true, ' + _spec_json()[1:]])
    assert close is None and ch.session is None
    import orjson
    frame = orjson.loads(frames[0][1])
    assert frame["type"] == "error" and frame["detail"][0]["field"] == "record"
    assert str(tmp_path) not in frame["detail"][0]["message"]


def _spec_json() -> str:
    import json
    return json.dumps(session_spec())


@pytest.mark.timeout(600)
def test_simulate_record_writes_one_file_per_run(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    from typer.testing import CliRunner

    from coopload.cli.main import app
    from coopload.sim import experiment
    from coopload.sim.scenarios import get, shortened

    # 1.9 s runs (1900 ticks), the push from 0.5 to 1.8 s (metrics over [1.5, 1.8) s)
    monkeypatch.setattr(experiment, "get", lambda name, robots=None: shortened(get(name, robots), 0.5, 1.8, 1.9))
    runner = CliRunner()
    for name, kind in (("paper", "simulation"), ("link", "session")):
        out = tmp_path / name
        res = runner.invoke(app, ["simulate", name, "--out", str(out), "--runs", "none,qp", "--no-frames",
                                  "--record"])
        assert res.exit_code == 0, res.output
        assert sorted(p.name for p in out.glob("*.mcap")) == ["none.mcap", "qp.mcap"]
        assert f"{out}/qp.mcap (1900 ticks)" in res.output
        import json
        metrics = json.loads((out / "metrics.json").read_text())
        for run in ("none", "qp"):
            rec = record.read(str(out / f"{run}.mcap"))
            assert rec.meta["kind"] == kind and rec.meta["run"] == run and rec.meta["scenario"] == name
            assert len(rec.ticks) == 1900 and metrics["runs"][run]["record"]["ticks"] == 1900
            alpha = np.array([np.nan if k.alpha is None else k.alpha for k in rec.ticks], dtype=float)
            assert np.nanmean(alpha) == pytest.approx(metrics["runs"][run]["alpha"]["mean"], abs=1e-12)
            assert [len(x[0]) for x in rec.ticks[0].joints] == [7, 7]
        pushed = record.read(str(out / "qp.mcap")).ticks[1000]  # during the push: arm 1's F^ext is not zero
        assert np.abs(pushed.external[0]).max() > 1.0
    # the observed (session) runs re-run offline with the same answers
    assert replay.replay(str(tmp_path / "link" / "qp.mcap")).first is None
    # --session (the in-process Session of coopload/sim/remote.py) records its runs too
    out = tmp_path / "session"
    res = runner.invoke(app, ["simulate", "link", "--session", "--out", str(out), "--runs", "qp", "--record"])
    assert res.exit_code == 0, res.output
    assert f"records: {out}/qp.mcap" in res.output
    assert len(record.read(str(out / "qp.mcap")).ticks) == 1900


@pytest.mark.timeout(600)
def test_simulate_through_a_service_records_each_session_there(tmp_path):
    pytest.importorskip("mujoco")
    from dataclasses import replace

    from benchmarks.api_latency import serve
    from coopload.sim import remote
    from coopload.sim.scenarios import get, shortened

    sc = shortened(get("link"), 0.5, 1.8, 1.9)
    sc = replace(sc, runs=[r for r in sc.runs if r.name == "qp"])
    data = tmp_path / "data"
    with serve(1, env={"COOPLOAD_DATA_DIR": str(data), "COOPLOAD_TOKEN": ""}) as port:
        res = remote.run_sessions(sc, f"http://127.0.0.1:{port}", record=str(tmp_path))
        where = res["session"]["runs"]["qp"]["record"]
        path = Path(where["path"])
        assert path.parent == (data / "recordings").absolute()
        deadline = time.monotonic() + 60
        while not (path.exists() and _finished(path)) and time.monotonic() < deadline:
            time.sleep(0.2)
    assert not list(tmp_path.glob("*.mcap"))  # the service recorded it, not the client
    rec = record.read(str(path))
    assert len(rec.ticks) == 1900 and rec.meta["kind"] == "session"
    assert replay.replay(rec).first is None  # the service's session, re-run in process: the same answers


def _finished(path) -> bool:
    try:
        return bool(record.read(str(path)).summary)
    except record.RecordError:
        return False


def test_topic_names_from_any_arm_name():
    # arm names are the client's: a topic token keeps letters, digits and '_', is unique, starts with a letter
    assert record.topic_names(["arm 1", "arm 1", "1x", "", "a/b"]) == ["arm_1", "arm_1_1", "arm_1x", "arm3", "a_b"]

"""The simulation's link scenario through a streaming session: on a real server (WebSocket) and in
process, the same Session; their metrics match (to 1e-6; JSON carries the floats exactly)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from coopload.sim import remote
from coopload.sim.metrics import run_metrics
from coopload.sim.scenarios import get, shortened


@pytest.mark.timeout(300)
def test_link_through_the_service_matches_the_in_process_session():
    sc = shortened(get("link"), 0.5, 1.8, 1.9)  # the push lasts 1300 ticks; metrics over [1.5, 1.8) s
    qp_only = replace(sc, runs=[r for r in sc.runs if r.name == "qp"])
    with remote.local_service() as base:
        far = remote.run_sessions(qp_only, base)
    near = remote.run_sessions(replace(sc, runs=[r for r in sc.runs if r.name in ("none", "qp")]), None)

    def metrics(res):
        lim = [np.asarray(a.torque_limit, dtype=float) for a in res["sims"][0].scene.arms]
        return {r.spec.name: run_metrics(sc, r, lim) for r in res["results"]}

    mf, mn = metrics(far), metrics(near)
    diff = remote.compare_metrics(mf["qp"], mn["qp"])
    assert diff["numbers_compared"] > 100 and not diff["missing"]
    assert diff["max_relative_difference"] <= 1e-6, diff
    # the session detected the elbow push (arm 1 only) and the compensation cut the error
    for res in (far, near):
        hits = res["session"]["runs"]["qp"]["ticks_hit"]
        assert 1300 <= hits[0] <= 1400 and hits[1] == 0
    none, qp = mn["none"]["max_abs_error"], mn["qp"]["max_abs_error"]
    assert none["z"] / qp["z"] >= 10 and none["pitch"] / qp["pitch"] >= 10
    assert mn["qp"]["observer"]["relative_max_error"] < 0.01


def test_simulate_with_a_bad_service_exits_2(tmp_path):
    from typer.testing import CliRunner

    from benchmarks.api_latency import free_port
    from coopload.cli.main import app

    checked = 0
    for url in (f"http://127.0.0.1:{free_port()}", "ftp://nowhere"):
        res = CliRunner().invoke(app, ["simulate", "link", "--out", str(tmp_path), "--service", url,
                                       "--duration", "37", "--runs", "qp"])
        assert res.exit_code == 2, res.output
        assert "error: --service:" in res.output and "Traceback" not in res.output
        checked += 1
    assert checked == 2

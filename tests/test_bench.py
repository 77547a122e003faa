"""The benchmarks complete on a tiny family and write valid outputs (no timing asserted)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from coopload.core.native import fastpath
from benchmarks import family as fam
from benchmarks import reference
from benchmarks.native import native_clock
from benchmarks.solvers_bench import OVERRIDES, PATHS, judge, shifted_gmean
from coopload.cli.main import app

ROW_KEYS = {"solver", "regime", "success_rate", "median_us", "p99_us", "raw_median_us", "shifted_gmean",
            "max_primal_residual", "max_alpha_error"}
runner = CliRunner()


@pytest.fixture(scope="module")
def solvers_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    res = runner.invoke(app, ["bench", "solvers", "--quick", "--size", "1", "--repeats", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def test_solvers_outputs(solvers_out):
    data = json.loads((solvers_out / "solvers.json").read_text())
    assert {"machine", "date", "family", "rows"} <= set(data)
    assert data["family"]["size"] == len(fam.REGIMES) and data["family"]["seed"] == 0
    rows = data["rows"]
    assert {r["solver"] for r in rows} == {p[0] for p in PATHS}
    assert {r["regime"] for r in rows} == set(fam.REGIMES)
    checked = 0
    for r in rows:
        assert ROW_KEYS <= set(r)
        assert 0.0 <= r["success_rate"] <= 1.0
        assert r["median_us"] > 0 and r["p99_us"] >= r["median_us"] * 0.999
        checked += 1
    assert checked == len(PATHS) * len(fam.REGIMES)
    checked = 0
    for regime in fam.REGIMES:  # normalised: the best path of each regime is 1.0
        assert min(r["shifted_gmean"] for r in rows if r["regime"] == regime) == pytest.approx(1.0)
        checked += 1
    assert checked == len(fam.REGIMES)
    if fastpath() is not None and data["targets"]["best_backend"] not in OVERRIDES:
        # the piece-by-piece split of the best backend's hot path
        checked = 0
        for b in data["breakdown"]:
            assert b["regime"] in fam.REGIMES and b["solver"] == data["targets"]["best_backend"]
            assert all(b[k] > 0 for k in ("total_us", "assemble_us", "backend_call_us", "raw_solver_us"))
            checked += 1
        assert checked >= 1, "no breakdown"
    text = (solvers_out / "solvers.md").read_text()
    assert "| solver |" in text and "Targets" in text
    assert (solvers_out / "solvers.png").stat().st_size > 1000
    assert fam.load(solvers_out / "family.json")["problems"]


def test_direct_solvers_succeed_on_the_tiny_family(solvers_out):
    rows = json.loads((solvers_out / "solvers.json").read_text())["rows"]
    loose = {"analytic", "osqp", "osqp_eps1e-5"}
    checked = 0
    for r in rows:
        if r["solver"] not in loose:
            assert r["success_rate"] == 1.0, r
            checked += 1
    assert checked == len({label for label, _, _ in PATHS} - loose) * len(fam.REGIMES) > 0
    by = {(r["solver"], r["regime"]): r for r in rows}
    assert by[("analytic", "unbound")]["success_rate"] == 1.0
    assert by[("analytic", "torque")]["success_rate"] == 0.0


def test_compare_outputs(solvers_out, tmp_path):
    res = runner.invoke(app, ["bench", "compare", "--quick", "--family", str(solvers_out / "family.json"),
                              "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "compare.json").read_text())
    assert {"machine", "date", "family", "rows"} <= set(data)
    rows = {r["regime"]: r for r in data["rows"]}
    assert rows["torque"]["analytic_torque_violation_rate"] == 1.0
    assert rows["unbound"]["analytic_violation_rate"] == 0.0
    assert rows["torque"]["qp_alpha_median"] < 1.0
    assert (tmp_path / "compare.png").exists() and (tmp_path / "compare.md").exists()


def test_api_and_sim_wrappers(monkeypatch, tmp_path):
    import benchmarks.api_latency as api_latency
    import coopload.sim.bench

    def fake_api(requests, workers, clients, seconds, solver):
        lat = {"requests": requests, "errors": 0, "p50_ms": 0.5, "p90_ms": 0.7, "p99_ms": 1.0}
        thr = {"tool": "fake", "clients": clients, "server_workers": workers, "seconds": seconds,
               "requests": 10, "req_per_s": 100.0 * clients, "errors": 0, "p50_ms": 1.0, "p99_ms": 2.0}
        return {"request": "fake", "latency": {"server_workers": 1, **lat}, "throughput": thr}

    def fake_sim(scenario, run, duration, solver, repeats=1):
        return {"scenario": scenario, "run": run, "solver": solver, "sim_time_s": 3.0, "wall_time_s": 0.1,
                "real_time_factor": 30.0, "us_per_tick": 33.0, "kernel": True}

    monkeypatch.setattr(api_latency, "measure_api", fake_api)
    monkeypatch.setattr(coopload.sim.bench, "measure_real_time_factor", fake_sim)
    checked = 0
    for cmd, name in (("api", "api"), ("sim", "sim")):
        extra = ["--no-stall"] if cmd == "api" else []  # the stall rows start real servers (test_api_server.py)
        res = runner.invoke(app, ["bench", cmd, "--quick", "--out", str(tmp_path), *extra])
        assert res.exit_code == 0, res.output
        data = json.loads((tmp_path / f"{name}.json").read_text())
        assert {"machine", "date", "runs"} <= set(data) and len(data["runs"]) == 2
        assert (tmp_path / f"{name}.png").exists() and (tmp_path / f"{name}.md").exists()
        checked += 1
    assert checked == 2


def test_family_is_seeded_and_round_trips(tmp_path):
    a = fam.generate(per_regime=1, seed=3)
    b = fam.generate(per_regime=1, seed=3)
    assert json.dumps(a) == json.dumps(b)
    fam.save(a, tmp_path / "f.json")
    c = fam.load(tmp_path / "f.json")
    assert json.dumps(c, default=str) == json.dumps(a, default=str)
    assert fam.generate(per_regime=1, seed=4)["problems"][0]["q"] != a["problems"][0]["q"]


def test_reference_and_judge():
    problems = fam.generate(per_regime=2, seed=1)["problems"]
    judged = perturbed = 0
    for p in problems:
        res = fam.call(fam.make_allocator(p, solver="daqp"), p)
        v = judge(p, res)
        assert v["ok"], (p["id"], v)
        judged += 1
        if p["ref_status"] == "optimal":
            bad = res.wrenches.copy()
            bad[0, 0] += 1.0
            assert reference.check(p, bad, res.alpha)["primal"] > 1e-6
            perturbed += 1
    assert judged == 2 * len(fam.REGIMES)
    assert perturbed == sum(p["ref_status"] == "optimal" for p in problems) >= 1


def test_native_clock_counts_solver_time():
    # per-axis alpha: the first tick solves an LP (a scalar alpha alone is a ratio test, no solver call)
    p = fam.generate(per_regime=1, seed=2, regimes=("per_axis",))["problems"][0]
    backends = [(label, solver, warm) for label, solver, warm in PATHS if solver is not None]
    checked = 0
    for label, solver, warm in backends:
        with native_clock() as clock:
            alloc = fam.make_allocator(p, solver=solver, warm_start=warm)
            fam.call(alloc, p)
        assert clock.calls >= 1 and clock.total > 0, label
        checked += 1
    assert checked == len(backends) >= 7


def test_shifted_gmean():
    assert shifted_gmean([5.0, 5.0]) == pytest.approx(5.0)
    assert shifted_gmean([0.0, 30.0]) == pytest.approx(np.sqrt(10 * 40) - 10)


def test_readme_block_is_rewritten_between_the_markers(solvers_out, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\nbefore\n<!-- section:benchmarks -->\nSTALE-BLOCK\n<!-- /section:benchmarks -->\nafter\n")
    res = runner.invoke(app, ["bench", "readme", "--out", str(solvers_out), "--readme", str(readme)])
    assert res.exit_code == 0, res.output
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n<!-- section:benchmarks -->") and text.endswith(
        "<!-- /section:benchmarks -->\nafter\n")
    assert "STALE-BLOCK" not in text and "| daqp |" in text

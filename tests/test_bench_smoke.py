"""Every benchmark path run for real on a tiny size (tests/test_bench.py fakes ``measure_api`` and
``measure_real_time_factor`` to test the CLI's plumbing): each must run and give plausible, finite
figures. No timing is asserted: figures are checked for being numbers of the right sign and order
(p50 <= p99 <= max, counts that add up, a real-time factor that is simulated time over wall time)."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from coopload.cli.main import app

runner = CliRunner()


def _numbers(d, path=""):
    """Every number in a nested dict / list, with where it is."""
    if isinstance(d, bool):
        return
    if isinstance(d, (int, float)):
        yield path, d
    elif isinstance(d, dict):
        for k, v in d.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(d, (list, tuple)):
        for i, v in enumerate(d):
            yield from _numbers(v, f"{path}[{i}]")


def _all_finite(d, allow_nan=()):
    checked = 0
    for where, v in _numbers(d):
        if any(a in where for a in allow_nan) and isinstance(v, float) and math.isnan(v):
            continue
        assert math.isfinite(v), (where, v)
        checked += 1
    assert checked > 0
    return checked


def _percentiles(p, unit="ms"):
    p50, p99 = p[f"p50_{unit}"], p[f"p99_{unit}"]
    assert 0 < p50 <= p99, p
    if f"max_{unit}" in p:
        assert p99 <= p[f"max_{unit}"], p


@pytest.mark.timeout(300)
def test_api_benchmark_runs_for_real():
    from benchmarks.api_latency import measure_api
    from benchmarks.readme import api_rows
    from benchmarks.report import api_markdown

    res = measure_api(requests=40, workers=1, clients=2, seconds=0.5, tool="httpx")
    _all_finite(res)
    lat, thr = res["latency"], res["throughput"]
    assert lat["requests"] == 40 and lat["errors"] == 0 and thr["errors"] == 0
    _percentiles(lat)
    _percentiles(thr)
    assert 0 < lat["allocator_p50_us"] <= lat["allocator_p99_us"]
    assert lat["allocator_p50_us"] < lat["p50_ms"] * 1e3  # the allocator's time is part of the round trip
    assert thr["clients"] == 2 and thr["requests"] > 0 and thr["req_per_s"] > 0
    assert abs(thr["req_per_s"] * thr["seconds"] - thr["requests"]) <= 1.0  # all answered ok
    rows = api_rows(res)
    assert rows[0].startswith("| sequential") and f"| {lat['p50_ms']:.2f} / {lat['p99_ms']:.2f} |" in rows[0]
    assert rows[1].startswith("| concurrent (httpx.AsyncClient") and "| 2 | 1 |" in rows[1]
    assert f"{thr['p50_ms']:.2f} / {thr['p99_ms']:.2f}" in api_markdown({"runs": [res]}, _meta())


def _meta():
    from benchmarks.report import machine, now

    return {"machine": machine(), "date": now()}


@pytest.mark.timeout(300)
def test_sim_benchmark_runs_for_real(tmp_path):
    res = runner.invoke(app, ["bench", "sim", "--quick", "--repeats", "1", "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "sim.json").read_text())
    _all_finite(data["runs"])
    assert [r["run"] for r in data["runs"]] == ["analytic", "qp"]
    for r in data["runs"]:
        assert r["sim_time_s"] == 3.0 and r["wall_time_s"] > 0 and r["wall_times_s"] == [r["wall_time_s"]]
        assert r["real_time_factor"] == pytest.approx(r["sim_time_s"] / r["wall_time_s"])
        ticks = r["wall_time_s"] * 1e6 / r["us_per_tick"]
        assert 2900 <= ticks <= 3100  # 3 s at 1 kHz
    assert (tmp_path / "sim.png").stat().st_size > 1000 and "real-time factor" in (tmp_path / "sim.md").read_text()


@pytest.mark.timeout(300)
def test_stream_benchmark_runs_for_real(tmp_path):
    from benchmarks import readme, stream_bench

    res = stream_bench.measure_stream(duration=0.3)
    _all_finite(res["parts"])
    assert {"in_process", "websocket_json", "websocket_msgpack", "http_per_tick", "websocket_json_asgi"} <= set(
        res["parts"])
    for name, p in res["parts"].items():
        assert p["n"] >= 250, (name, p["n"])
        _percentiles(p, "us")
        assert p["p99_us"] <= p["p99_9_us"] <= p["max_us"] and 0 <= p["over_1ms"] <= p["n"]
        if name.startswith("websocket"):
            assert 0 < p["server_compute_p50_us"] <= p["server_compute_p99_us"]
            assert p["server_compute_p50_us"] < p["p50_us"]  # the server's compute is inside the round trip
    stream_bench.write(res, tmp_path)
    (tmp_path / "stream.json").write_text(json.dumps(res))
    text = readme.block(tmp_path)
    assert "| websocket_json | WebSocket round trip at the client, paced at 1 kHz" in text
    assert (tmp_path / "stream.png").stat().st_size > 1000


@pytest.mark.timeout(300)
def test_isolation_benchmark_runs_for_real(tmp_path):
    from benchmarks import isolation_bench

    res = isolation_bench.measure(duration=1.0, load=2, rounds=1)
    _all_finite(res["parts"])
    assert set(res["parts"]) == {"process_quiet", "process_capacity2", "thread_quiet", "thread_capacity2"}
    for name, p in res["parts"].items():
        assert p["n"] >= 900, (name, p["n"])
        _percentiles(p, "us")
        assert p["p99_us"] <= p["p99_9_us"] <= p["max_us"] and 0 <= p["over_1ms"] <= p["n"]
        if "capacity" in name:
            assert p["p99_ratio"] > 0 and sum(p["capacity_answers"].values()) >= 2
    isolation_bench.write(res, tmp_path)
    assert "| process_capacity2 |" in (tmp_path / "isolation.md").read_text()


@pytest.mark.timeout(300)
def test_robots_benchmark_runs_for_real():
    from benchmarks import robots_bench

    res = robots_bench.run(quick=True)
    _all_finite({k: v for k, v in res.items() if k != "meta"})
    assert res["in_process"]["rows"] and res["http"]
    for name, h in res["http"].items():
        _percentiles(h)
    assert "|" in robots_bench.markdown(res)


@pytest.mark.timeout(300)
def test_capacity_benchmark_runs_for_real():
    from benchmarks import capacity_bench

    rows = capacity_bench.measure(n_directions=16)
    _all_finite([{k: v for k, v in r.items() if k not in ("case", "s_full_method")} for r in rows])
    for r in rows:
        # y empty (K = 2, one compensating arm): the half-space route needs no support LP
        assert r["rows"] > 0 and r["vertices"] >= 4 and r["faces"] >= 4
        assert r["support_lps"] > 0 or r["y"] == 0, r
        assert all(r[k] > 0 for k in ("build_ms", "polytope_ms", "s_full_force_us", "s_full_lp_us", "alpha_us"))


@pytest.mark.timeout(600)
def test_sweep_benchmark_runs_for_real():
    pytest.importorskip("ray")
    from benchmarks import sweep_bench

    res = sweep_bench.run(quick=True)
    _all_finite({k: v for k, v in res.items() if k != "meta"})
    for part in ("local", "ray_1", "ray_2"):
        assert res[part]["lps_per_s"] > 0 and res[part]["us_per_lp"] > 0, part
    assert res["parallel_efficiency"] > 0 and res["cost_model"]
    assert "|" in sweep_bench.markdown(res)


@pytest.mark.timeout(300)
def test_page_benchmark_runs_for_real():
    from benchmarks import page_latency

    if page_latency.find_chromium() is None:
        pytest.skip("no system chromium (scripts/setup.sh installs Debian's 'chromium' when run as root)")
    res = page_latency.measure(moves=3)
    _all_finite({k: v for k, v in res.items() if k in ("paced", "drag")})
    for name in ("paced", "drag"):
        for what in ("update", "round_trip"):
            s = res[name][what]
            assert s["n"] >= 3 and 0 < s["median_ms"] <= s["p95_ms"] <= s["max_ms"], (name, what, s)
    assert page_latency.report(res).strip()

"""Rewrite the benchmarks block of docs/benchmarks.md from results/*.json (``coopload bench readme``).

Only the text between ``<!-- section:benchmarks -->`` and
``<!-- /section:benchmarks -->`` is replaced.
"""

from __future__ import annotations

import json
from pathlib import Path

from .family import REGIMES

START, END = "<!-- section:benchmarks -->", "<!-- /section:benchmarks -->"


def _load(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def _machine(d: dict) -> str:
    m = d["machine"]
    load = ", ".join(f"{x:.1f}" for x in m["load_average"])
    end = d.get("load_average_end")
    tail = f" → {', '.join(f'{x:.1f}' for x in end)}" if end else ""
    return f"{d['date']} on {m['cpu']} ({m['cores']} cores), load average {load}{tail}"


def _f(v, spec=".0f"):
    return "–" if v is None else format(v, spec)


def _us(v):
    """A time in µs: one decimal below 100 µs, where the compiled paths live."""
    return "–" if v is None else format(v, ".1f" if v < 100 else ".0f")


def api_rows(run: dict) -> list[str]:
    """One run of ``measure_api``: its sequential latency, then its concurrent throughput run."""
    lat, thr = run["latency"], run["throughput"]
    rows = [f"| sequential ({lat.get('client', 'one keep-alive connection')}) | 1 | {lat.get('server_workers', 1)} | "
            f"{lat['p50_ms']:.2f} / {lat['p99_ms']:.2f} | – |"]
    under = (f"{thr['p50_ms']:.2f} / {thr['p99_ms']:.2f}" if thr.get("p50_ms") is not None else "–")
    rows.append(f"| concurrent ({thr['tool']}, {thr['seconds']:.0f} s) | {thr['clients']} | {thr['server_workers']} | "
                f"{under} | {thr['req_per_s']:.0f} |")
    return rows


def stream_part(name: str) -> str:
    """What ``benchmarks/stream_bench.py`` times in a part, by its name."""
    if name == "in_process":
        return "`Session.step` in process, unpaced, no network"
    if name == "http_per_tick":
        return "POST /v1/allocate of sampled ticks' equivalent requests, sequential, unpaced"
    if name.startswith("deadline"):
        poll = ", polling" if name.endswith("_spin") else ""
        return f"the deadline client's `step` (its own timing), paced at 1 kHz, JSON frames{poll}"
    how = "msgpack" if "msgpack" in name else "JSON"
    extra = ", both sides busy-poll" if name.endswith("_spin") else ", uvicorn's ASGI WebSocket" if "asgi" in name else ""
    return f"WebSocket round trip at the client, paced at 1 kHz, {how} frames{extra}"


def _raw(v):
    """The raw solver time: 0 means the native clock saw no call (infeasible: the numpy path's LP and
    the diagnosis, which it does not wrap), so no figure."""
    return "–" if not v else _us(v)


def block(results: Path, rel: str = "results") -> str:
    out = [START, "## Running them", "",
           "```bash",
           ".venv/bin/coopload bench solvers   # every backend + the analytic path, per regime",
           ".venv/bin/coopload bench compare   # QP against analytic (alpha = 1)",
           ".venv/bin/coopload bench api       # HTTP latency and throughput, 1 and 16 clients",
           ".venv/bin/coopload bench sim       # real-time factor of the paper scenario (--baseline DIR)",
           ".venv/bin/coopload bench robots    # robot-model arms against explicit-Jacobian arms",
           ".venv/bin/coopload bench stream    # streaming sessions at 1 kHz: WebSocket, HTTP, in process",
           ".venv/bin/coopload bench step --baseline DIR  # a session step against another checkout, interleaved",
           ".venv/bin/coopload bench sweep     # capacity sweeps: LPs/s on 1 and 2 Ray workers, cost model",
           ".venv/bin/coopload bench edge      # floods of expensive requests, partial bodies (--baseline DIR)",
           ".venv/bin/coopload bench readme    # refresh this section of docs/benchmarks.md from results/*.json",
           "```",
           "",
           "Each writes `NAME.md` (tables), `NAME.json` and `NAME.png` to `results/` (`--out DIR`), "
           "`--quick` is a small run. The problem family (`benchmarks/family.py`: the iiwa14 pair "
           "holding a rod at seeded random configurations, 0–100 N disturbances plus torques on one "
           "arm or both; regimes `unbound`, `torque`, `internal`, `infeasible`, `share_k3`, "
           "`per_axis`, and `contact`: the rod held by two friction pads) is saved to `results/family.json` for other tools. Success is judged against "
           "an independent SciPy HiGHS LP on the full, unscaled problem (`benchmarks/reference.py`): "
           "alpha within 1e-6 and all residuals within 1e-6, never the solver's own flag.", ""]
    s = _load(results / "solvers.json")
    if s:
        rows = s["rows"]
        regimes = [g for g in REGIMES if any(r["regime"] == g for r in rows)]
        by = {(r["solver"], r["regime"]): r for r in rows}
        paths = list(dict.fromkeys(r["solver"] for r in rows))
        out += [f"## Solvers ({_machine(s)}; {s['family']['size']} problems, {s['repeats']} identical ticks each)",
                "",
                f"Each problem is solved {s['repeats']} times in a row on the same numbers (the first tick pays "
                "the setup): a control loop holding still, the best case for the warm-started backends "
                "(`benchmarks/solvers_bench.py`).", "",
                "Median / p99 hot-path time in µs (`Allocator.allocate`: build, solve, checks, report), "
                "then the raw solver calls' median (analytic: the cached closed-form numpy; – where no "
                "solver call was clocked), and success. Full tables: "
                f"[`{rel}/solvers.md`]({rel}/solvers.md).", "",
                "| solver | " + " | ".join(regimes) + " |", "|---|" + "---|" * len(regimes)]
        for p in paths:
            cells = []
            for g in regimes:
                r = by.get((p, g))
                cells.append("–" if r is None else
                             f"{_us(r['median_us'])} / {_us(r['p99_us'])} (raw {_raw(r['raw_median_us'])}) "
                             f"{100 * r['success_rate']:.0f}%")
            out.append(f"| {p} | " + " | ".join(cells) + " |")
        t = s.get("targets", {})
        out.append("")
        if t.get("best_backend"):
            out.append(f"- Best backend: **{t['best_backend']}**; hot path / raw solver call "
                       f"{t['hot_over_raw_worst']:.2f}× at worst (target ≤ 2×: "
                       f"{'met' if t['hot_over_raw_met'] else 'not met'}). Every backend, median over "
                       "the feasible regimes: "
                       + ", ".join(f"{k} {v:.2f}×" for k, v in sorted(t["all_hot_over_raw"].items(),
                                                                      key=lambda x: x[1])) + ".")
        if "analytic_over_closed_form_worst" in t:
            out.append(f"- Analytic path / cached closed-form numpy: {t['analytic_over_closed_form_worst']:.2f}× "
                       f"at worst (target ≤ 1.5×: {'met' if t['analytic_met'] else 'not met'}).")
        out += ["- In `infeasible` the time is the numpy path and the L1 slack LP that names the conflicting "
                "limits (src/coopload/core/diagnose.py)."]
        inf = s.get("infeasible_tick")
        if inf:  # benchmarks/infeasible_bench.py
            out.append(f"- The infeasible tick ({inf['solver']}, {inf['kernel']} path): {_us(inf['infeasible_us'])} "
                       f"µs against {_us(inf['feasible_twin_us'])} µs for a feasible twin of the same structure (torque "
                       f"limits ×10), {inf['ratio']:.1f}× (target ≤ {inf['target']:g}×: "
                       f"{'met' if inf['met'] else 'not met'}); cold (first) ticks {_us(inf['cold_us'])} µs.")
        out.append("")
        if s.get("breakdown"):
            from .breakdown import table

            out += [f"Where the time goes ({s['breakdown'][0]['solver']}, µs, each piece timed on its own; "
                    "`benchmarks/breakdown.py`):", "", *table(s["breakdown"]), ""]
        out += [f"![solver times]({rel}/solvers.png)", ""]
    c = _load(results / "compare.json")
    if c:
        out += [f"## QP against analytic ({_machine(c)}; solver {c['solver']})", "",
                "| regime | analytic breaks a limit | largest excess, median / max | QP α median / min | "
                "residual force on the object, QP median / max [N] |", "|---|---|---|---|---|"]
        for r in c["rows"]:
            vm = "–" if r["violation_median"] is None else f"{100 * r['violation_median']:.0f}%"
            vx = "–" if r["violation_max"] is None else f"{100 * r['violation_max']:.0f}%"
            out.append(f"| {r['regime']} | {100 * r['analytic_violation_rate']:.0f}% | {vm} / {vx} | "
                       f"{_f(r['qp_alpha_median'], '.2f')} / {_f(r['qp_alpha_min'], '.2f')} | "
                       f"{_f(r['qp_residual_force_median'], '.1f')} / {_f(r['qp_residual_force_max'], '.1f')} |")
        out += ["", "The analytic solution always cancels the disturbance (zero residual) and breaks a limit "
                "whenever one binds; the QP keeps every limit and leaves (1 − α) of it. Details: "
                f"[`{rel}/compare.md`]({rel}/compare.md).", "", f"![QP vs analytic]({rel}/compare.png)", ""]
    a = _load(results / "api.json")
    if a:
        out += [f"## HTTP service ({_machine(a)})", "",
                "| measurement | clients | server workers | round trip p50 / p99 [ms] | throughput [req/s] |",
                "|---|---|---|---|---|"]
        for run in a["runs"]:
            out += api_rows(run)
        out += ["", "Sequential: one client's requests one after another (one request at a time: no other "
                "client's load); concurrent: that many keep-alive clients at once for the run's seconds, the round trip "
                "under that load. `benchmarks/api_latency.py`; details: "
                f"[`{rel}/api.md`]({rel}/api.md).", "", f"![api]({rel}/api.png)", ""]
    m = _load(results / "sim.json")
    if m:
        out += [f"## Simulation ({_machine(m)})", "",
                "The whole tick of the loop (MuJoCo step, both arms' dynamics, controller, `Allocator.allocate`, "
                "weld probe, recording), scene setup not timed; best of the runs (`src/coopload/sim/bench.py`).", "",
                "| scenario / run | simulated [s] | runs | real-time factor (best) | µs per tick |",
                "|---|---|---|---|---|"]
        for run in m["runs"]:
            out.append(f"| {run.get('scenario', 'paper')} / {run['run']} | {run['sim_time_s']:.0f} | "
                       f"{len(run.get('wall_times_s') or [1])} | {run['real_time_factor']:.1f}× | "
                       f"{run['us_per_tick']:.1f} |")
        out += ["", f"![sim]({rel}/sim.png)", ""]
    st = _load(results / "stream.json")
    if st:
        out += [f"## Streaming sessions ({_machine(st)}; {st['duration_s']:g} s, {st['arms']})", "",
                "| part | what is timed | ticks | p50 / p99 / p99.9 [µs] | over 1 ms | load average (before → after) |",
                "|---|---|---|---|---|---|"]
        for name, p in st["parts"].items():
            la = p.get("load_average", [[], []])
            out.append(f"| {name} | {stream_part(name)} | {p['n']} | {p['p50_us']:.0f} / {p['p99_us']:.0f} / "
                       f"{p['p99_9_us']:.0f} | {p['over_1ms']} ({100 * p['over_1ms_fraction']:.2f} %) | "
                       f"{la[0]} → {la[1]} |")
        out += ["", f"![stream]({rel}/stream.png)", ""]
    out.append(END)
    return "\n".join(out)


def update(readme: Path, results: Path) -> None:
    text = readme.read_text()
    i, j = text.index(START), text.index(END) + len(END)
    readme.write_text(text[:i] + block(results) + text[j:])

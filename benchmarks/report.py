"""Tables (markdown), JSON and plots for the benchmarks."""

from __future__ import annotations

import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np

from .family import DRIFT, FEASIBLE_REGIMES, REGIMES


def machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numpy
    import scipy
    return {"cpu": cpu, "cores": os.cpu_count(), "system": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "numpy": numpy.__version__, "scipy": scipy.__version__,
            "load_average": list(os.getloadavg()), "hostname": platform.node()}


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def write_json(path: Path, data: dict) -> None:
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, np.generic):
            return clean(v.item())
        return v
    path.write_text(json.dumps(clean(data), indent=1) + "\n")


def _fmt(v, spec=".1f"):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return format(v, spec)


def _sci(v):
    return "–" if v is None else f"{v:.1e}"


def _machine_line(meta: dict) -> str:
    m = meta["machine"]
    load = ", ".join(f"{x:.2f}" for x in m["load_average"])
    end = meta.get("load_average_end")
    end_s = "" if end is None else f"; at the end {', '.join(f'{x:.2f}' for x in end)}"
    return (f"{meta['date']}, {m['cpu']} ({m['cores']} cores), {m['system']}, Python {m['python']}, "
            f"numpy {m['numpy']}; load average at the start {load}{end_s}")


# -- solvers -----------------------------------------------------------------

NOTES = {
    "osqp": "first-order (ADMM) with polishing; eps 1e-9 requested, ~1e-7 reached. Its failures "
            "are its own: ADMM does not converge within 20000 iterations on a few share_k3 and "
            "per_axis problems (status solver_failed after the HiGHS feasibility check, or timeout "
            "when a time limit is set); `osqp_eps1e-5` is the same backend at eps 1e-5, where alpha is still exact "
            "after the ratio test and fewer problems fail",
    "osqp_eps1e-5": "OSQP at a first-order tolerance (eps_abs = eps_rel = 1e-5), judged by the same 1e-6 "
                    "criteria",
    "proxsuite_cold": "a new QP object and factorisation every call",
    "quadprog": "QP-only: stage 1 as a proximal-point sequence of QPs",
    "casadi": "HiGHS through CasADi's conic interface",
    "analytic": "alpha = 1, no solve; raw = cached closed-form numpy (benchmarks/closed_form.py); "
                "fails wherever a limit binds (see bench compare)",
}


def solvers_markdown(rows, targets, meta, breakdown=()) -> str:
    paths = list(dict.fromkeys(r["solver"] for r in rows))
    regimes = [g for g in REGIMES if any(r["regime"] == g for r in rows)]
    by = {(r["solver"], r["regime"]): r for r in rows}
    fam = meta["family"]
    out = [
        "# Solver benchmark",
        "",
        f"Machine: {_machine_line(meta)}.",
        "",
        f"Family: {fam['size']} problems ({fam['per_regime']} per regime, seed {fam['seed']}), "
        f"{meta['repeats']} consecutive identical ticks each (the same numbers every tick: a control loop "
        "holding still, the best case for warm-started backends; the first tick pays the solver setup). "
        "Times in µs, "
        "hot = the whole `Allocator.allocate` call (build, solve, checks, report); raw = the solver "
        "library's own calls inside it, on the same matrices. Success: alpha within 1e-6 of the "
        "HiGHS reference (per axis: the sum of alpha) and every equality/limit residual within 1e-6, "
        "on every tick; in `infeasible`, status `infeasible`. Shifted geometric mean: shift 10 µs, "
        "failures (and medians over 10 ms) charged at a 10 ms time limit, best path of the regime = 1.0. "
        "Backends run with their default settings (no `time_limit_s`).",
        "",
        "## Summary: shifted geometric mean (1.0 = fastest in the regime) and success",
        "",
        "| solver | " + " | ".join(regimes) + " | feasible success |",
        "|---|" + "---|" * len(regimes) + "---|",
    ]
    for s in paths:
        cells = [_fmt(by[(s, g)]["shifted_gmean"], ".2f") if (s, g) in by else "–" for g in regimes]
        succ = [by[(s, g)]["success_rate"] for g in regimes if (s, g) in by and g in FEASIBLE_REGIMES]
        out.append(f"| {s} | " + " | ".join(cells) + f" | {100 * np.mean(succ):.0f}% |")
    out += ["", "## Accuracy: worst |α − α*| against the independent reference (per axis: the sum)", "",
            "Ticks whose answer said `accuracy` \"approximate\" in brackets.", "",
            "| solver | " + " | ".join(regimes) + " |", "|---|" + "---|" * len(regimes)]
    for s in paths:
        cells = []
        for g in regimes:
            r = by.get((s, g))
            if r is None:
                cells.append("–")
                continue
            n = r.get("approximate_ticks", 0)
            cells.append(_sci(r["max_alpha_error"]) + (f" ({n})" if n else ""))
        out.append(f"| {s} | " + " | ".join(cells) + " |")
    floors = {g: by[(paths[0], g)].get("floor_median_us") for g in regimes if (paths[0], g) in by}
    if any(v for v in floors.values()):
        out += ["", "## Hot path / floor (raw DAQP on an independent (F, α) formulation, benchmarks.floor)", "",
                "| solver | " + " | ".join(f"{g} ({_fmt(floors.get(g))} µs)" for g in regimes) + " |",
                "|---|" + "---|" * len(regimes)]
        for s in paths:
            out.append(f"| {s} | " + " | ".join(
                _fmt(by[(s, g)].get("hot_over_floor"), ".2f") if (s, g) in by else "–" for g in regimes) + " |")
            if any(by.get((s, g), {}).get("drift_over_floor") is not None for g in regimes):
                out.append(f"| {s}, drifting ticks | " + " | ".join(
                    f"{_fmt(by[(s, g)].get('drift_over_floor'), '.2f')} ({_fmt(by[(s, g)].get('drift_median_us'))} / "
                    f"{_fmt(by[(s, g)].get('drift_floor_us'))} µs)" if by.get((s, g), {}).get("drift_over_floor")
                    is not None else "–" for g in regimes) + " |")
        out += ["", "daqp's ratios: per problem the best of 5 batches of 40 calls, a hot-path batch and a floor "
                "batch interleaved (other processes slow both alike), each problem against its own floor, the "
                "median ratio over the regime's problems (times in µs: medians; benchmarks.solvers_bench."
                "paired_ratio); the other rows: the median tick over the floor's median. "
                f"Drifting ticks: the desired wrench and the disturbances move by {DRIFT:g} (relative) each "
                "tick (benchmarks.family.drifting_ticks), the floor on the same ticks with DAQP's working set "
                "carried over; ticks held still flatter the kept working sets."]
    out += ["", "## Median hot-path time (µs) per regime", "",
            "| solver | " + " | ".join(regimes) + " |", "|---|" + "---|" * len(regimes)]
    for s in paths:
        out.append(f"| {s} | " + " | ".join(
            _fmt(by[(s, g)]["median_us"]) if (s, g) in by else "–" for g in regimes) + " |")
    for g in regimes:
        out += ["", f"## {g}", "",
                "| solver | success | median | p99 | raw median | raw p99 | hot/raw | sh. gmean | "
                "max primal res. | max α error | failures |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for s in paths:
            r = by.get((s, g))
            if r is None:
                continue
            succ = f"{100 * r['success_rate']:.0f}%"
            if "success_rate_at_backend_tolerance" in r:
                succ += f" ({100 * r['success_rate_at_backend_tolerance']:.0f}% at {r['backend_tolerance']:.0e})"
            fails = ", ".join(f"{k}: {v}" for k, v in r["failures"].items()) or ""
            out.append(f"| {s} | {succ} | {_fmt(r['median_us'])} | {_fmt(r['p99_us'])} | "
                       f"{_fmt(r['raw_median_us'])} | {_fmt(r['raw_p99_us'])} | {_fmt(r['hot_over_raw'], '.2f')} | "
                       f"{_fmt(r['shifted_gmean'], '.2f')} | {_sci(r['max_primal_residual'])} | "
                       f"{_sci(r['max_alpha_error'])} | {fails} |")
    out += ["", "In `infeasible` the time is the numpy path and the L1 slack LP that names the conflicting "
            "limits (coopload/core/diagnose.py: DAQP, KKT-checked, else HiGHS), which the raw column does not "
            "count.", ""]
    out += ["## Targets (ratios measured in this run)", ""]
    t = targets
    if t.get("best_backend"):
        ok = "met" if t["hot_over_raw_met"] else "NOT met"
        per = ", ".join(f"{g} {v:.2f}" for g, v in t["hot_over_raw"].items())
        out.append(f"- Best backend (geometric mean of the normalised shifted gmean over the feasible "
                   f"regimes): **{t['best_backend']}**. Hot path / raw solver call, median: {per}; "
                   f"worst {t['hot_over_raw_worst']:.2f} against the target ≤ 2: **{ok}**.")
        others = ", ".join(f"{s} {v:.2f}" for s, v in sorted(t["all_hot_over_raw"].items(), key=lambda x: x[1]))
        out.append(f"- Hot / raw for every backend (median over the feasible regimes): {others}.")
    if "analytic_over_closed_form" in t:
        ok = "met" if t["analytic_met"] else "NOT met"
        per = ", ".join(f"{g} {v:.2f}" for g, v in t["analytic_over_closed_form"].items())
        out.append(f"- Analytic path / cached closed-form numpy, median: {per}; worst "
                   f"{t['analytic_over_closed_form_worst']:.2f} against ≤ 1.5: **{ok}**.")
    if "hot_over_floor" in t:
        ok = "met" if t["hot_over_floor_met"] else "NOT met"
        per = ", ".join(f"{g} {v:.2f}" for g, v in t["hot_over_floor"].items())
        drift = ", ".join(f"{g} {v:.2f}" for g, v in t.get("drift_over_floor", {}).items())
        out.append(f"- daqp hot path / floor, median: {per}; worst {t['hot_over_floor_worst']:.2f}"
                   + (f"; drifting ticks: {drift}, worst {t['drift_over_floor_worst']:.2f}" if drift else "")
                   + f" against ≤ 0.7: **{ok}**.")
    fs = ", ".join(f"{s} {100 * v:.0f}%" for s, v in t["feasible_success"].items())
    out += [f"- Success on the feasible regimes: {fs}.", ""]
    if breakdown:
        from .breakdown import table

        out += [f"## Where the hot path's time goes ({breakdown[0]['solver']}, µs, best of 5 batches)", "",
                "Each piece timed on its own on the regime's first problem (benchmarks/breakdown.py); "
                "the last column is not a measurement: `allocate` minus the three pieces timed alone "
                "(the Python around them, plus the difference between timing alone and together).", "",
                *table(breakdown), ""]
    out += ["## Notes", ""]
    for s in paths:
        if s in NOTES:
            out.append(f"- **{s}**: {NOTES[s]}.")
    out.append("")
    return "\n".join(out)


def solvers_plot(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    regimes = [g for g in REGIMES if any(r["regime"] == g for r in rows)]
    paths = list(dict.fromkeys(r["solver"] for r in rows))
    ncol = 3
    nrow = math.ceil(len(regimes) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 3.6 * nrow), squeeze=False, sharey=True)
    for ax, g in zip(axes.flat, regimes):
        data = [next(r["times_us"] for r in rows if r["solver"] == s and r["regime"] == g) for s in paths]
        ax.boxplot(data, whis=(1, 99), showfliers=False)
        ax.set_xticks(range(1, len(paths) + 1), paths, rotation=60, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(g)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in axes.flat[len(regimes):]:
        ax.axis("off")
    for ax in axes[:, 0]:
        ax.set_ylabel("hot path [µs] (box: quartiles, whiskers p1–p99)")
    fig.suptitle("Allocator.allocate time per solver and regime")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- compare -----------------------------------------------------------------

def compare_markdown(rows, meta) -> str:
    fam = meta["family"]
    out = [
        "# QP against analytic (α = 1)",
        "",
        f"Machine: {_machine_line(meta)}.",
        "",
        f"Family: {fam['size']} problems ({fam['per_regime']} per regime, seed {fam['seed']}); QP solver "
        f"`{meta['solver']}`. A violation is a limit exceeded by more than 1e-6 of its value; sizes are "
        "the largest excess as a fraction of that limit. Residual: |G (F + F^ext) − F_o^d|, the "
        "disturbance the object still feels (force part, N; torque part, N·m). Per-axis α: the mean "
        "of its six components.",
        "",
        "| regime | n | analytic violates torque | internal | any | violation size median / p90 / max | "
        "QP α median / p10 / min | QP α = 1 | residual force analytic / QP median / QP max [N] | "
        "residual torque QP median / max [N·m] | QP success |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['regime']} | {r['problems']} | {100 * r['analytic_torque_violation_rate']:.0f}% | "
            f"{_pct_or_dash(r['analytic_internal_violation_rate'])} | {100 * r['analytic_violation_rate']:.0f}% | "
            f"{_pct_or_dash(r['violation_median'], 1)} / {_pct_or_dash(r['violation_p90'], 1)} / "
            f"{_pct_or_dash(r['violation_max'], 1)} | "
            f"{_fmt(r['qp_alpha_median'], '.3f')} / {_fmt(r['qp_alpha_p10'], '.3f')} / {_fmt(r['qp_alpha_min'], '.3f')} | "
            f"{_pct_or_dash(r['qp_alpha_one_rate'])} | {_fmt(r['analytic_residual_force_median'], '.2g')} / "
            f"{_fmt(r['qp_residual_force_median'], '.2f')} / {_fmt(r['qp_residual_force_max'], '.2f')} | "
            f"{_fmt(r['qp_residual_torque_median'], '.2f')} / {_fmt(r['qp_residual_torque_max'], '.2f')} | "
            f"{100 * r['qp_success_rate']:.0f}% |")
    out += ["", "In `infeasible` no α ≥ 0 meets the limits: the QP reports `infeasible` (no α), the "
            "analytic path still returns α = 1. `share_k3` has a third arm that can redistribute "
            "load, so α = 1 stays feasible more often.", ""]
    return "\n".join(out)


def _pct_or_dash(v, digits=0):
    return "–" if v is None else f"{100 * v:.{digits}f}%"


def compare_plot(detail, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    regimes = [g for g in REGIMES if g in detail]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    ax = axes[0]
    tv = [100 * v for g in regimes for v in detail[g]["torque_excess"] if v > 1e-6]
    iv = [100 * v for g in regimes for v in detail[g]["internal_excess"] if v is not None and v > 1e-6]
    bins = np.linspace(0, max(tv + iv + [1.0]), 30)
    ax.hist([tv, iv], bins=bins, label=["torque", "internal"], stacked=True)
    ax.set_xlabel("analytic violation: largest excess [% of the limit]")
    ax.set_ylabel("problems")
    ax.legend()
    ax.set_title("How far the analytic solution breaks limits")
    ax = axes[1]
    data = [detail[g]["qp_alpha"] for g in regimes if g != "infeasible" and detail[g]["qp_alpha"]]
    labels = [g for g in regimes if g != "infeasible" and detail[g]["qp_alpha"]]
    ax.boxplot(data, whis=(0, 100))
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30)
    ax.set_ylabel("QP α (per axis: mean)")
    ax.set_title("QP compensation factor α")
    ax = axes[2]
    pos = np.arange(len(regimes))
    qp_res = [detail[g]["qp_residual_force"] or [0.0] for g in regimes]
    an_res = [detail[g]["analytic_residual_force"] for g in regimes]
    ax.boxplot(qp_res, positions=pos - 0.18, widths=0.3, patch_artist=True,
               boxprops={"facecolor": "tab:blue", "alpha": 0.5})
    ax.boxplot(an_res, positions=pos + 0.18, widths=0.3, patch_artist=True,
               boxprops={"facecolor": "tab:orange", "alpha": 0.5})
    ax.set_xticks(pos, regimes, rotation=30)
    ax.set_ylabel("|residual force on the object| [N]")
    ax.set_title("Residual disturbance: QP (blue) vs analytic (orange)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- api and sim ---------------------------------------------------------------

def api_markdown(res: dict, meta: dict) -> str:
    out = ["# HTTP service", "", f"Machine: {_machine_line(meta)}.", "",
           f"Request: {res.get('request', '?')}.", "",
           "| sequential latency p50 / p99 [ms] (1 client, workers) | concurrent clients | server workers | "
           "throughput [req/s] | round trip under that load p50 / p99 [ms] | errors | tool |",
           "|---|---|---|---|---|---|---|"]
    for run in res["runs"]:
        lat, thr = run["latency"], run["throughput"]
        under = "–" if thr.get("p50_ms") is None else f"{thr['p50_ms']:.2f} / {thr['p99_ms']:.2f}"
        out.append(f"| {lat['p50_ms']:.3f} / {lat['p99_ms']:.3f} (1, {lat.get('server_workers', 1)}) | "
                   f"{thr['clients']} | {thr['server_workers']} | {thr['req_per_s']:.0f} | {under} | "
                   f"{thr['errors'] + lat.get('errors', 0)} | {thr['tool']} |")
    out += ["", "Sequential latency: one keep-alive client, one request after another, measured before each "
            "throughput run (benchmarks/api_latency.py); it is not the latency under the concurrent clients, "
            "which the round-trip column gives.", ""]
    return "\n".join(out)


def api_plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = res["runs"]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    labels = [str(r["throughput"]["clients"]) for r in runs]
    axes[0].bar(labels, [r["throughput"]["req_per_s"] for r in runs])
    axes[0].set_xlabel("clients")
    axes[0].set_ylabel("req/s")
    axes[0].set_title("throughput")
    x = np.arange(len(runs))
    axes[1].bar(x - 0.2, [r["throughput"]["p50_ms"] for r in runs], 0.4, label="p50")
    axes[1].bar(x + 0.2, [r["throughput"]["p99_ms"] for r in runs], 0.4, label="p99")
    axes[1].set_xticks(x, labels)
    axes[1].set_xlabel("clients")
    axes[1].set_ylabel("latency under load [ms]")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sim_markdown(res: dict, meta: dict) -> str:
    out = ["# Simulation speed", "", f"Machine: {_machine_line(meta)}.", "",
           "| scenario | allocation in the loop | solver | simulated [s] | wall (best) [s] | real-time factor | "
           "µs per tick | allocator path | controller path | load average (1 min, before / after) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        out.append(f"| {r['scenario']} | {r['run']} | {r['solver']} | {r['sim_time_s']:.1f} | "
                   f"{r['wall_time_s']:.2f} | {r['real_time_factor']:.1f}× | {r['us_per_tick']:.1f} | "
                   f"{r.get('allocator_path', '?')} | {r.get('controller_path', '?')} | "
                   f"{r.get('load_average_1min', float('nan')):.2f} / "
                   f"{r.get('load_average_end', float('nan')):.2f} |")
    out += ["", "Target: ≥ 30× real time for the whole tick, `Allocator.allocate` every tick, on a quiet "
            "machine (coopload/sim/bench.py, `measure_real_time_factor`).", ""]
    if "side_by_side" in res:
        from .sim_speed import side_by_side_markdown

        out += ["## Side by side", "", side_by_side_markdown(res["side_by_side"]), ""]
    return "\n".join(out)


def sim_plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = res["runs"]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.bar([r["run"] for r in runs], [r["real_time_factor"] for r in runs])
    ax.axhline(30, color="k", ls="--", lw=1, label="target 30×")  # sim_speed.py / sim_markdown's target
    ax.set_ylabel("real-time factor")
    ax.set_title(f"{runs[0]['scenario']} scenario" if runs else "")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

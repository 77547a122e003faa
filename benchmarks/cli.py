"""``coopload bench ...``: solvers, compare, api, sim. Each writes NAME.md, NAME.json
and NAME.png under ``--out`` (default results/); ``--quick`` is a small run (< 1 min)."""

from __future__ import annotations

import contextlib
import os
import sys
import time
from pathlib import Path

import typer

from coopload.core.solvers import DEFAULT_SOLVER

bench_app = typer.Typer(no_args_is_help=True, add_completion=False,
                        help="Benchmarks: solvers, QP vs analytic, the HTTP service, the simulation.")

OUT = typer.Option(Path("results"), "--out", help="Directory for the .md, .json and .png outputs.")
QUICK = typer.Option(False, "--quick", help="A small run (well under a minute).")
SEED = typer.Option(0, "--seed", help="Seed of the problem family.")
FAMILY = typer.Option(None, "--family", help="Load this family file (JSON) instead of generating one.")


def _progress(total: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, disable=None, leave=False, dynamic_ncols=True)


@contextlib.contextmanager
def _quiet_c_stdout():
    """Silence what C solvers print to fd 1 (OSQP's polishing notes) while benchmarking."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _write(out: Path, name: str, markdown: str, payload: dict, note: str = ""):
    """NAME.md and NAME.json beside the NAME.png the caller has drawn."""
    from . import report

    (out / f"{name}.md").write_text(markdown)
    report.write_json(out / f"{name}.json", payload)
    typer.echo(f"wrote {out / f'{name}.md'}, {out / f'{name}.json'}, {out / f'{name}.png'}{note}")


def _family(out: Path, size: int, seed: int, path: Path | None) -> tuple[dict, Path]:
    from . import family as fam

    if path is not None:
        return fam.load(path), path
    target = out / "family.json"
    with _progress(size * len(fam.REGIMES), "family") as bar:
        family = fam.generate(per_regime=size, seed=seed, progress=bar)
    fam.save(family, target)
    return family, target


def _family_meta(family: dict, path: Path) -> dict:
    return {"size": len(family["problems"]), "per_regime": family["per_regime"], "seed": family["seed"],
            "file": str(path)}


def _meta(family: dict, path: Path, **extra) -> dict:
    from .report import machine, now
    return {"machine": machine(), "date": now(), "family": _family_meta(family, path), **extra}


def _end(meta: dict) -> None:
    meta["load_average_end"] = list(os.getloadavg())


@bench_app.command()
def solvers(out: Path = OUT, quick: bool = QUICK, size: int = typer.Option(None, "--size",
            help="Problems per regime (default 60, quick 6)."), seed: int = SEED, family: Path = FAMILY,
            repeats: int = typer.Option(None, "--repeats", help="Ticks per problem (default 20, quick 3)."),
            only: str = typer.Option(None, "--solvers", help="Comma-separated subset of paths "
                                     "(proxsuite_warm, proxsuite_cold, osqp, daqp, quadprog, clarabel, "
                                     "piqp, casadi, analytic).")):
    """Every backend (and the analytic path) per regime: success, hot-path and raw times."""
    from . import report
    from . import solvers_bench as sb

    out.mkdir(parents=True, exist_ok=True)
    size = size or (6 if quick else 60)
    repeats = repeats or (3 if quick else 20)
    fam_data, fam_path = _family(out, size, seed, family)
    paths = sb.PATHS
    if only:
        wanted = [s.strip() for s in only.split(",") if s.strip()]
        unknown = set(wanted) - {p[0] for p in sb.PATHS}
        if unknown:
            typer.echo(f"error: --solvers: unknown {', '.join(sorted(unknown))}", err=True)
            raise typer.Exit(2)
        paths = tuple(p for p in sb.PATHS if p[0] in wanted)
    meta = _meta(fam_data, fam_path, repeats=repeats)
    t0 = time.time()
    with _progress(len(fam_data["problems"]) * len(paths), "solvers") as bar, _quiet_c_stdout():
        rows = sb.run(fam_data, repeats=repeats, paths=paths, progress=bar)
    _end(meta)
    meta["wall_time_s"] = time.time() - t0
    targets = sb.targets(rows)
    split = []
    if targets.get("best_backend") in {p[0] for p in sb.PATHS}:
        from . import breakdown
        from . import family as fam

        best = next(p for p in sb.PATHS if p[0] == targets["best_backend"])
        if best[1] is not None and best[0] not in sb.OVERRIDES:
            split = breakdown.measure(fam.by_regime(fam_data), best[1], repeats=200 if quick else 2000)
    from . import infeasible_bench  # the infeasible tick against a feasible one of its structure

    solver = next((p[1] for p in sb.PATHS if p[0] == targets.get("best_backend") and p[1]), "daqp")
    infeasible = infeasible_bench.measure(fam_data, solver=solver, repeats=repeats)
    meta["wall_time_s"] = time.time() - t0
    report.solvers_plot(rows, out / "solvers.png")
    clean = [{k: v for k, v in r.items() if k != "times_us"} for r in rows]
    _write(out, "solvers", report.solvers_markdown(rows, targets, meta, split) + infeasible_bench.markdown(infeasible),
           {**meta, "rows": clean, "targets": targets, "breakdown": split, "infeasible_tick": infeasible},
           f" ({meta['wall_time_s']:.0f} s)")
    if infeasible:
        typer.echo(f"infeasible tick {infeasible['infeasible_us']:.1f} us, {infeasible['ratio']:.1f}x the feasible "
                   f"twin ({infeasible['feasible_twin_us']:.1f} us; target <= 5x)")


@bench_app.command()
def compare(out: Path = OUT, quick: bool = QUICK, size: int = typer.Option(None, "--size",
            help="Problems per regime (default 60, quick 6)."), seed: int = SEED, family: Path = FAMILY,
            solver: str = typer.Option("daqp", "--solver", help="QP backend.")):
    """QP against analytic (alpha = 1): limit violations, alpha, residual disturbance."""
    from . import compare_bench as cb
    from . import report

    out.mkdir(parents=True, exist_ok=True)
    size = size or (6 if quick else 60)
    fam_data, fam_path = _family(out, size, seed, family)
    meta = _meta(fam_data, fam_path, solver=solver)
    with _progress(len(fam_data["problems"]), "compare") as bar, _quiet_c_stdout():
        rows, detail = cb.run(fam_data, solver=solver, progress=bar)
    _end(meta)
    report.compare_plot(detail, out / "compare.png")
    _write(out, "compare", report.compare_markdown(rows, meta), {**meta, "rows": rows})


@bench_app.command()
def api(out: Path = OUT, quick: bool = QUICK,
        solver: str = typer.Option(DEFAULT_SOLVER, "--solver", help="QP backend of the request."),
        workers: int = typer.Option(2, "--workers", help="Server processes for the throughput runs."),
        seconds: float = typer.Option(None, "--seconds", help="Throughput duration (default 10, quick 2)."),
        stall: bool = typer.Option(True, "--stall/--no-stall", help="Also measure a second client's latency "
                                   "while the worst legal request runs (every solver; quick: daqp, proxsuite).")):
    """HTTP latency (p50, p99), throughput at 1 and 16 clients, and the stall test (benchmarks/api_latency.py)."""
    from . import report
    try:
        from .api_latency import measure_api
    except ImportError as exc:
        typer.echo(f"error: benchmarks/api_latency.py (measure_api) is not available: {exc}", err=True)
        raise typer.Exit(1)
    out.mkdir(parents=True, exist_ok=True)
    seconds = seconds or (2.0 if quick else 10.0)
    requests = 300 if quick else 3000
    meta = {"machine": report.machine(), "date": report.now(), "solver": solver}
    runs = []
    for clients in (1, 16):
        runs.append(measure_api(requests=requests, workers=workers, clients=clients, seconds=seconds,
                                solver=solver))
    _end(meta)
    res = {"request": runs[0].get("request"), "runs": runs}
    report.api_plot(res, out / "api.png")
    _write(out, "api", report.api_markdown(res, meta), {**meta, **res})
    if stall:
        from .api_latency import measure_stall, write_stall
        found = measure_stall(["daqp", "proxsuite"] if quick else None, seconds=1.0 if quick else 3.0)
        write_stall(found, out)
        typer.echo(f"stall: worst second-client p99 {found['worst_second_client_p99_ms']:.2f} ms (target < 50); "
                   f"load average {found['load_before']} -> {found['load_after']}")


@bench_app.command()
def sim(out: Path = OUT, quick: bool = QUICK, solver: str = typer.Option(DEFAULT_SOLVER, "--solver", help="QP backend in the loop."),
        duration: float = typer.Option(None, "--duration", help="Simulated seconds (default: the whole "
                                       "scenario; quick 3)."),
        repeats: int = typer.Option(None, "--repeats", help="Runs, best reported (default 3, quick 1)."),
        baseline: Path = typer.Option(None, "--baseline", help="Also run paper/qp in DIR (a checkout with its own "
                                      ".venv, e.g. today's main), alternating with this tree, in the same run.")):
    """Real-time factor of the paper scenario, analytic and QP in the loop (coopload/sim/bench.py); with
    --baseline, paper/qp side by side with another checkout (benchmarks/sim_speed.py)."""
    from . import report
    if baseline is not None and not (baseline / ".venv" / "bin" / "python").exists():
        typer.echo(f"error: --baseline: no {baseline / '.venv' / 'bin' / 'python'}", err=True)
        raise typer.Exit(2)
    try:
        from coopload.sim.bench import measure_real_time_factor
    except ImportError as exc:
        typer.echo(f"error: sim.bench.measure_real_time_factor is not available: {exc}", err=True)
        raise typer.Exit(1)
    out.mkdir(parents=True, exist_ok=True)
    duration = duration if duration is not None else (3.0 if quick else None)
    repeats = repeats or (1 if quick else 3)
    meta = {"machine": report.machine(), "date": report.now(), "solver": solver}
    runs = []
    with _progress(2, "sim") as bar:
        for run in ("analytic", "qp"):
            runs.append(measure_real_time_factor("paper", run, duration, solver, repeats=repeats))
            bar.update(1)
    for r in runs:
        typer.echo(f"paper/{r['run']}: {r['real_time_factor']:.1f}x real time, {r['us_per_tick']:.1f} us/tick "
                   f"(load average {r.get('load_average_1min', float('nan')):.2f} before, "
                   f"{r.get('load_average_end', float('nan')):.2f} after)")
    _end(meta)
    res = {"runs": runs}
    if baseline is not None:
        from .sim_speed import side_by_side, side_by_side_markdown

        res["side_by_side"] = side = side_by_side(baseline, "qp", duration if duration is not None else 120.0,
                                                  repeats)
        typer.echo(side_by_side_markdown(side))
    report.sim_plot(res, out / "sim.png")
    _write(out, "sim", report.sim_markdown(res, meta), {**meta, **res})


@bench_app.command()
def stream(out: Path = OUT, quick: bool = QUICK,
           duration: float = typer.Option(None, "--duration", help="Seconds of 1 kHz ticks (default 60, quick 5)."),
           spin_us: float = typer.Option(0.0, "--spin-us", min=0.0, help="Busy-poll this long after each answer "
                                         "on the server and the client [µs]; 0: both block between ticks."),
           deadline_ms: float = typer.Option(0.3, "--deadline-ms", min=0.0, help="The deadline client's parts "
                                             "with this per-tick deadline [ms]; 0: not run.")):
    """Streaming sessions at 1 kHz: WebSocket round trip (JSON, msgpack), HTTP per tick and the in-process
    Session.step, K = 2 iiwa14 with observers (benchmarks/stream_bench.py)."""
    from . import stream_bench as sb

    res = sb.measure_stream(duration if duration is not None else (5.0 if quick else 60.0), spin_us, deadline_ms)
    sb.write(res, out)
    typer.echo(sb.markdown(res))
    typer.echo(f"wrote {out / 'stream.md'}, {out / 'stream.json'}, {out / 'stream.png'}")


@bench_app.command()
def step(baseline: Path = typer.Option(..., "--baseline", help="Root of another checkout, extensions built in place "
                                        "(setup.py build_ext --inplace), to run side by side."),
         out: Path = OUT, rounds: int = typer.Option(10, "--rounds", min=1),
         network: bool = typer.Option(True, "--network/--no-network", help="Also the WebSocket round trips.")):
    """A session step, this tree against a baseline checkout, interleaved in one run: Session.step in process
    (wall and CPU time) and the WebSocket round trip, JSON and msgpack (benchmarks/step_bench.py)."""
    from . import step_bench

    step_bench.main(["--baseline", str(baseline), "--rounds", str(rounds), "--out", str(out)]
                    + ([] if network else ["--no-network"]))


@bench_app.command()
def record(out: Path = OUT, quick: bool = QUICK,
           ticks: int = typer.Option(None, "--ticks", help="Ticks per session (default 20000, quick 4000).")):
    """What recording (MCAP, coopload/streaming/record.py) costs a session's step, recorded and unrecorded
    side by side, back to back and paced at 1 kHz (benchmarks/record_bench.py)."""
    from . import record_bench as rb

    res = rb.measure(ticks if ticks is not None else (4000 if quick else 20000))
    rb.write(res, out)
    typer.echo(rb.markdown(res))
    typer.echo(f"wrote {out / 'record.md'}, {out / 'record.json'}")


@bench_app.command()
def isolation(out: Path = OUT, quick: bool = QUICK,
              duration: float = typer.Option(None, "--duration", help="Seconds of session per part (default 20, "
                                             "quick 4)."),
              load: int = typer.Option(8, "--load", min=1, help="Worst-case capacity requests kept in flight."),
              nice: list[int] = typer.Option([], "--nice", min=0, max=19, help="Also with the expensive process at "
                                             "this niceness (repeatable; --expensive-nice).")):
    """A session's round trip alone and beside LOAD capacity requests on the same worker, with the expensive
    requests in their own process (the default) and on the worker's thread (benchmarks/isolation_bench.py)."""
    from . import isolation_bench as ib

    res = ib.measure(duration if duration is not None else (4.0 if quick else 20.0), load, 1 if quick else 4,
                     tuple(nice))
    ib.write(res, out)
    typer.echo(ib.markdown(res))
    typer.echo(f"wrote {out / 'isolation.md'}, {out / 'isolation.json'}")


@bench_app.command()
def sweep(out: Path = OUT, quick: bool = QUICK):
    """Capacity sweeps: LPs/s in process, local and on Ray with 1 and 2 workers, Ray's cost per task,
    and a cost model for 1e8 LPs (benchmarks/sweep_bench.py)."""
    from . import sweep_bench as swb

    out.mkdir(parents=True, exist_ok=True)
    with _progress(swb.STEPS, "sweep") as bar:
        res = swb.run(quick=quick, progress=bar)
    swb.plot(res, out / "sweep.png")
    _write(out, "sweep", swb.markdown(res), res)
    typer.echo(f"sweep: parallel efficiency {100 * res['parallel_efficiency']:.0f}%, sweep/hot path "
               f"{res['sweep_over_hot_path']:.2f}x (CPU time {res['sweep_over_hot_path_cpu']:.2f}x); "
               f"load average {res['meta']['load_average_start']} -> "
               f"{res['meta']['load_average_end']}")


@bench_app.command()
def capacity(out: Path = OUT, quick: bool = QUICK):
    """Capacity queries per path, and the force polytope beside pycapacity's (benchmarks/capacity_bench.py)."""
    from . import capacity_bench as cb
    from .report import write_json

    out.mkdir(parents=True, exist_ok=True)
    res = cb.run(n_directions=64 if quick else 256, runs=5 if quick else 21)
    (out / "capacity.md").write_text(cb.markdown(res))
    write_json(out / "capacity.json", res)
    typer.echo(cb.markdown(res))
    typer.echo(f"wrote {out / 'capacity.md'}, {out / 'capacity.json'}")


@bench_app.command()
def robots(out: Path = OUT, quick: bool = QUICK,
           catalog_only: bool = typer.Option(False, "--catalog-only", help="Only the catalog part: GET "
                                             "/v1/robots over 1000 robots, first allocations.")):
    """Robot-model arms against explicit-Jacobian arms: in process per arm, and over HTTP; the
    catalog over 1000 registered robots (benchmarks/robots_bench.py)."""
    from . import robots_bench as rb

    out.mkdir(parents=True, exist_ok=True)
    res = rb.run(quick=quick, catalog_only=catalog_only)
    name = "robots_catalog" if catalog_only else "robots"
    (out / f"{name}.md").write_text(rb.markdown(res))
    from .report import write_json

    write_json(out / f"{name}.json", res)
    typer.echo(rb.markdown(res))
    typer.echo(f"wrote {out / f'{name}.md'}, {out / f'{name}.json'}")


@bench_app.command()
def edge(out: Path = OUT, quick: bool = QUICK,
         baseline: Path = typer.Option(None, "--baseline", help="Also measure DIR/.venv/bin/coopload (e.g. a "
                                       "checkout of the previous version), in the same run.")):
    """The service at its edges: concurrent worst-case capacity queries beside a plain client, and partial
    request bodies (benchmarks/edge_bench.py)."""
    from . import edge_bench as eb
    from .report import write_json

    if baseline is not None and not (baseline / ".venv" / "bin" / "coopload").exists():
        typer.echo(f"error: --baseline: no {baseline / '.venv' / 'bin' / 'coopload'}", err=True)
        raise typer.Exit(2)
    out.mkdir(parents=True, exist_ok=True)
    res = eb.measure((8,) if quick else (16, 40), 200 if quick else 1000, baseline)
    (out / "edge.md").write_text(eb.markdown(res))
    write_json(out / "edge.json", res)
    typer.echo(eb.markdown(res))
    typer.echo(f"wrote {out / 'edge.md'}, {out / 'edge.json'}")


@bench_app.command()
def baseline(out: Path = OUT, quick: bool = QUICK,
             against: Path = typer.Option(..., "--baseline", help="A checkout with its own .venv (e.g. today's "
                                          "main), measured in the same run."),
             rounds: int = typer.Option(3, "--rounds", min=1, max=20)):
    """This tree against another checkout, alternating: the hot path per regime, the session step
    and the simulation's real-time factor (benchmarks/redesign_bench.py)."""
    from . import redesign_bench as rb
    from .report import write_json

    if not (against / ".venv" / "bin" / "python").exists():
        typer.echo(f"error: --baseline: no {against / '.venv' / 'bin' / 'python'}", err=True)
        raise typer.Exit(2)
    out.mkdir(parents=True, exist_ok=True)
    res = rb.measure(against, rounds, quick)
    (out / "baseline.md").write_text(rb.markdown(res))
    write_json(out / "baseline.json", res)
    typer.echo(rb.markdown(res))


@bench_app.command()
def readme(out: Path = OUT, path: Path = typer.Option(Path("docs/benchmarks.md"), "--readme")):
    """Refresh the benchmarks section of docs/benchmarks.md (or --readme FILE) from the JSON files in --out."""
    from .readme import update

    update(path, out)
    typer.echo(f"updated the benchmarks section of {path} from {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")

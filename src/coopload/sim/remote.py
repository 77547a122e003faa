"""Observed runs through a session on a server (WebSocket /v1/sessions, ``coopload.client``) or in
process: ``coopload simulate NAME --service URL | --local-service | --session``.

``coopload simulate link --service URL`` (or ``--local-service``: ``coopload serve`` on a free
loopback port) runs the scenario's MuJoCo loop here (``sim.simulation.Simulation.execute``, the
same loop as every run) as a ``sim.observed.SessionSimulation`` whose session is the server's; each
tick goes to it (coopload/sim/observed.py says what a tick carries).

The in-process run (plain ``coopload simulate link``, ``--session``, or ``step=None``) does
the same with a ``coopload.streaming.session.Session`` object, so the two runs' metrics agree (JSON
carries every float exactly): ``compare_metrics``.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import contextmanager

import numpy as np

from coopload.sim.observed import RELEASE, SessionSimulation
from coopload.sim.scenario import Scenario

@contextmanager
def local_service(timeout: float = 60.0):
    """``coopload serve`` on a free loopback port for the duration; yields its base URL."""
    from coopload.http.local import serve

    with serve(timeout=timeout) as port:
        yield f"http://127.0.0.1:{port}"


def _stats(us) -> dict:
    us = np.asarray(us, dtype=float)
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())} if len(us) else {}


def run_sessions(sc: Scenario, service: str | None = None, solver: str = "daqp", token: str | None = None,
                 threshold: float | None = None, release: float = RELEASE, encoding: str = "json",
                 record: str | None = None) -> dict:
    """Every run of ``sc`` through a session (on ``service``, or in process when None).
    Returns {"results": [RunResult], "sims": [...], "session": {...}}. ``record``: a folder for
    one MCAP record per in-process run (<run>.mcap); on a service, each session is opened with
    ``"record": true`` (the service writes it) and the run's entry says where."""
    results, sims, info = [], [], {}
    client = None
    if service is not None:
        from coopload.client.remote import Client
        client = Client(service, token=token)
    try:
        for spec in sc.runs:
            where = None
            if client is None:
                sim = SessionSimulation(sc, spec, solver, threshold=threshold, release=release)
                rec = _record(sim, record, spec.name) if record else None
                try:
                    results.append(sim.execute())
                finally:
                    where = rec.close() if rec is not None else None
            else:
                sim = SessionSimulation(sc, spec, solver, step=lambda tick: None, threshold=threshold,
                                        release=release)
                with client.session(dict(sim.spec, encoding=encoding, **({"record": True} if record else {}))) as s:
                    sim.step = s.step
                    results.append(sim.execute())
                    where = s.opened.get("record")
            sims.append(sim)
            hits = np.array(sim.hits)
            info[spec.name] = {"round_trip": _stats(sim.round_trip_us), "server_compute": _stats(sim.compute_us),
                               "ticks_hit": hits.sum(axis=0).tolist()}
            if where is not None:
                info[spec.name]["record"] = where
    finally:
        if client is not None:
            client.close()
    return {"results": results, "sims": sims,
            "session": {"where": service or "in process", "encoding": encoding if service else None,
                        "threshold_Nm": sims[0].spec["observer"]["threshold"] if sims else threshold,
                        "release": release, "runs": info}}


def _record(sim, folder: str, run_name: str):
    from coopload.sim import record as sim_record

    path = os.path.join(folder, f"{run_name}.mcap")
    if os.path.exists(path):
        os.remove(path)  # a rerun into the same folder replaces the run's record
    return sim_record.attach(sim, path)


#: Metrics that measure the machine, not the physics (left out of the comparison).
_TIMING = {"wall_time_s", "real_time_factor", "render_in_loop_s"}


def _numbers(m, path=""):
    if isinstance(m, dict):
        for k, v in m.items():
            if k not in _TIMING:
                yield from _numbers(v, f"{path}.{k}" if path else k)
    elif isinstance(m, (list, tuple)):
        for i, v in enumerate(m):
            yield from _numbers(v, f"{path}.{i}")
    elif isinstance(m, (int, float)) and not isinstance(m, bool):
        yield path, float(m)


def compare_metrics(a: dict, b: dict) -> dict:
    """Largest relative difference |x - y| / max(|x|, |y|, 1e-12) over every number of two runs'
    metrics (timings excluded), where it is, and how many numbers were compared."""
    xa, xb = dict(_numbers(a)), dict(_numbers(b))
    worst, where, n = 0.0, None, 0
    for k, x in xa.items():
        if k not in xb:
            continue
        y = xb[k]
        n += 1
        if math.isnan(x) and math.isnan(y):
            continue
        rel = abs(x - y) / max(abs(x), abs(y), 1e-12)
        if rel > worst:
            worst, where = rel, k
    return {"max_relative_difference": worst, "at": where, "numbers_compared": n,
            "missing": sorted(set(xa) ^ set(xb))}


def run(name: str, out: str, *, service: str | None = None, local: bool = False, runs=None, duration=None,
          solver: str = "daqp", compare: bool = True, token: str | None = None, threshold: float | None = None,
          encoding: str = "json", robots=None, record: bool = False) -> dict:
    """``coopload simulate NAME --service URL | --local-service | --session``: metrics.json (the runs
    through the session) and, with ``compare``, the in-process Session run and the difference."""
    from coopload.sim import plots
    from coopload.sim.experiment import configure
    from coopload.sim.metrics import run_metrics

    sc = configure(name, runs, duration, robots) if robots else configure(name, runs, duration)
    os.makedirs(out, exist_ok=True)

    def metrics_of(res):
        lim = [np.asarray(a.torque_limit, dtype=float) for a in res["sims"][0].scene.arms]
        return {r.spec.name: run_metrics(sc, r, lim) for r in res["results"]}

    folder = out if record else None
    if local:
        with local_service() as base:
            remote = run_sessions(sc, base, solver, token, threshold, encoding=encoding, record=folder)
    elif service is not None:
        remote = run_sessions(sc, service, solver, token, threshold, encoding=encoding, record=folder)
    else:
        remote = None
    # the in-process comparison run is recorded only when it is the main one
    local_run = (run_sessions(sc, None, solver, None, threshold, record=folder if remote is None else None)
                 if (compare or remote is None) else None)
    main = remote or local_run
    metrics = {"scenario": sc.params(main["sims"][0].scene.cfg) | {"solver": solver,
                                                                   "runs": [r.name for r in sc.runs]},
               "session": main["session"], "runs": metrics_of(main)}
    if remote is not None and local_run is not None:
        in_process = metrics_of(local_run)
        metrics["in_process"] = {"session": local_run["session"], "runs": in_process}
        metrics["remote_vs_in_process"] = compare_metrics(metrics["runs"], in_process)
    figs = {"errors": plots.errors(sc, main["results"], os.path.join(out, "errors.png"))}
    if sc.push_at == "link4":
        figs["observer"] = plots.observer(sc, main["results"], os.path.join(out, "observer.png"))
    metrics["figures"] = {k: v for k, v in figs.items() if v is not None}
    metrics["generated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2, default=float)
    return metrics


def cli_run(name: str, out: str, runs, duration, solver: str, service: str | None, local: bool, robots=None,
            record: bool = False) -> int:
    """``coopload simulate`` with --service / --local-service / --session: prints, returns the exit status."""
    import typer

    from websockets.exceptions import WebSocketException

    from coopload.streaming.session import SessionError
    from coopload.client.remote import SessionClosed

    from coopload.sim.experiment import ScenarioError
    try:
        metrics = run(name, out, service=service, local=local, runs=runs, duration=duration, solver=solver,
                      robots=robots, record=record)
    except (ScenarioError, SessionError) as exc:
        typer.echo(f"error: {getattr(exc, 'field', '(scenario)')}: {getattr(exc, 'message', exc)}"
                   if isinstance(exc, SessionError) else f"error: {exc}", err=True)
        return 2
    except SessionClosed as exc:
        typer.echo(f"error: --service: the server closed the session ({exc.code} {exc.reason})", err=True)
        return 2
    except (OSError, RuntimeError, WebSocketException) as exc:  # unreachable, not a coopload service, bad URL
        typer.echo(f"error: --service: {service}: {exc}", err=True)
        return 2
    where = metrics["session"]["where"]
    for rname, m in metrics["runs"].items():
        e = m["max_abs_error"]
        rt = metrics["session"]["runs"][rname]["round_trip"]
        typer.echo(f"{rname:9s} max|err| z {e['z']:.3e} m  pitch {e['pitch']:.3e} rad  alpha {m['alpha']['mean']:.3f}"
                   f"  session round trip p50 {rt['p50_us']:.0f} us ({where})")
    if "remote_vs_in_process" in metrics:
        c = metrics["remote_vs_in_process"]
        typer.echo(f"remote vs in-process Session: max relative difference {c['max_relative_difference']:.3g} "
                   f"over {c['numbers_compared']} metrics")
    typer.echo(f"wrote {out}/metrics.json, " + ", ".join(f for v in metrics["figures"].values() for f in v["files"]))
    recs = [r["record"] for r in metrics["session"]["runs"].values() if "record" in r]
    if recs:
        typer.echo("records: " + ", ".join(r["path"] for r in recs))
    return 0

"""The robot registry off the control path (issue 23, items 5, 6 and 9); prints figures.

    .venv/bin/python -m benchmarks.registry_bench [--before /work/main/src] [--trials 20]

(a) The per-request cost of a registered robot: ``library.describe(name)`` (what every request and
    session with that robot runs) on a warm store, timed, with the database statements it sent
    (counted by SQLAlchemy's ``before_cursor_execute``), on SQLite and on PostgreSQL. With
    ``--before SRC``, the same measurement of the code under SRC (e.g. a checkout of main), run in
    the same way in alternating subprocesses, side by side.
(b) The first-start race: ``trials`` times, two processes open the store (what ``coopload serve``
    and each of its workers do at start) on an empty database at the same moment; how many exit
    with an error, and which. With ``--before``, main's code too.
(c) The outage: one ``coopload serve`` on PostgreSQL, a live session and allocations with a
    registered robot while the database is stopped and started again; writes, /readyz, and the
    requests that failed (``outage``; tests/test_registry_pg.py asserts on the same run).

PostgreSQL is a throwaway cluster (benchmarks/postgres.py) of the installed server.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "lab_iiwa"  # the bundled iiwa14's MJCF, registered under this name

_LOOKUP = r"""
import json, sys, time
from sqlalchemy import event
from coopload.robots import store as registry
from coopload.robots.library import bundled, describe
from coopload.robots.description import validate
url, name, n, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
store = registry.RobotStore(url)
if store.get(name) is None:
    d = bundled()["iiwa14"]
    desc, _ = validate(name, "mjcf", open(d.path).read(), d.end_effector)
    try:
        store.add(desc)
    except registry.NameTaken:
        pass
statements = [0]
event.listen(store.engine, "before_cursor_execute", lambda *a: statements.__setitem__(0, statements[0] + 1))
for _ in range(200):
    describe(name, store)
statements[0] = 0
per = []
for _ in range(rounds):
    t0 = time.perf_counter()
    for _ in range(n):
        describe(name, store)
    per.append((time.perf_counter() - t0) / n * 1e6)
print(json.dumps({"us": per, "statements_per_lookup": statements[0] / (n * rounds)}))
store.dispose()
"""

_RACER = r"""
import sys
from coopload.robots import store as registry
print("ready", flush=True)
for line in sys.stdin:
    try:
        registry.RobotStore(line.strip()).dispose()
        print("ok", flush=True)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        print(f"error {type(exc).__name__}: {first[:160]}", flush=True)
"""


def _env(src: str | None) -> dict:
    env = {**os.environ}
    if src:
        env["PYTHONPATH"] = src  # that checkout's coopload first on the path
    return env


def lookup_cost(url: str, src: str | None = None, n: int = 2000, rounds: int = 7) -> dict:
    """describe() of a registered robot on a warm store: µs per lookup by round, statements per lookup."""
    out = subprocess.run([sys.executable, "-c", _LOOKUP, url, ROBOT, str(n), str(rounds)], capture_output=True,
                         text=True, env=_env(src), cwd=str(ROOT), timeout=300)
    if out.returncode:
        raise RuntimeError(out.stderr[-2000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def first_start_race(new_url, trials: int = 20, src: str | None = None) -> dict:
    """Two processes open the store on a fresh empty database (``new_url()``) at once, ``trials`` times."""
    procs = [subprocess.Popen([sys.executable, "-c", _RACER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, env=_env(src), cwd=str(ROOT)) for _ in range(2)]
    outcomes: list[str] = []
    try:
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        for _ in range(trials):
            url = new_url()
            for p in procs:  # both lines written before either answers: the two open together
                p.stdin.write(url + "\n")
            for p in procs:
                p.stdin.flush()
            outcomes += [p.stdout.readline().strip() for p in procs]
    finally:
        for p in procs:
            p.stdin.close()
            p.wait(timeout=60)
    errors = [o for o in outcomes if o != "ok"]
    return {"trials": trials, "processes": 2 * trials, "errors": len(errors),
            "failed_trials": sum(1 for k in range(trials) if outcomes[2 * k:2 * k + 2] != ["ok", "ok"]),
            "error_kinds": sorted(set(errors))}


# -- (c) the outage -------------------------------------------------------------------------------
def _registration(name: str) -> dict:
    from coopload.robots.library import bundled

    d = bundled()["iiwa14"]
    return {"name": name, "format": "mjcf", "description": Path(d.path).read_text(), "end_effector": d.end_effector}


def _spec(robot: str) -> dict:
    from tests.test_session import session_spec

    spec = session_spec()
    for a in spec["arms"]:
        a["robot"] = robot
    return spec


def _allocation(robot: str) -> dict:
    req = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())
    for a in req["arms"]:
        a["robot"] = robot
    return req


def outage(cluster, database_url: str, down_s: float = 3.0, src: str | None = None) -> dict:
    """A live session (1 tick / 10 ms) and allocations with a registered robot on one ``coopload serve``
    (of the code under ``src``, default this one) while ``cluster`` is stopped for ``down_s`` and
    started again; what each kind of request got."""
    import httpx

    from coopload.client.remote import Client
    from coopload.http.local import server
    from tests.test_session import static_ticks

    ticks = static_ticks(100000, dt=0.01)
    fig = {"ticks": {}, "allocations": {}, "writes_down": [], "readyz_down": None, "readyz_up_after_s": None,
           "first_write_after_restart": None, "hits_down": 0}
    data = tempfile.mkdtemp(prefix="coopload-outage-")
    env = {"COOPLOAD_DATABASE_URL": database_url, "COOPLOAD_DATA_DIR": data, **({"PYTHONPATH": src} if src else {})}
    with server(1, env=env, timeout=60) as running, httpx.Client(base_url=f"http://127.0.0.1:{running.port}",
                                                                 timeout=30) as http:
        assert http.post("/v1/robots", json=_registration(ROBOT)).status_code == 201
        alloc = _allocation(ROBOT)
        k = 0

        def load(phase: str, seconds: float, session) -> None:
            nonlocal k
            end = time.monotonic() + seconds
            ticks_seen, allocs = fig["ticks"].setdefault(phase, {}), fig["allocations"].setdefault(phase, {})
            while time.monotonic() < end:
                try:
                    r = session.step(ticks[k])
                    key = r.status
                    if phase == "down" and any(a.hit for a in r.arms):
                        fig["hits_down"] += 1
                except Exception as exc:  # noqa: BLE001 - counted, reported
                    key = type(exc).__name__
                ticks_seen[key] = ticks_seen.get(key, 0) + 1
                k += 1
                if k % 5 == 0:
                    status = _status(lambda: http.post("/v1/allocate", json=alloc))
                    allocs[status] = allocs.get(status, 0) + 1
                time.sleep(0.01)

        with Client(f"http://127.0.0.1:{running.port}") as c, contextlib.closing(c.session(_spec(ROBOT))) as s:
            load("before", 1.0, s)
            cluster.stop("fast")
            t_down = time.monotonic()
            load("down", down_s / 2, s)
            fig["writes_down"] = [_answer(lambda: http.post("/v1/robots", json=_registration("lab_new"))),
                                  _answer(lambda: http.delete(f"/v1/robots/{ROBOT}"))]
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                ready = _answer(lambda: http.get("/readyz"))
                if ready[0] != 200:
                    fig["readyz_down"] = ready
                    break
                time.sleep(0.2)
            load("down", max(0.0, down_s - (time.monotonic() - t_down)), s)
            cluster.start()
            t_up = time.monotonic()
            fig["first_write_after_restart"] = _status(lambda: http.post("/v1/robots", json=_registration("lab_after")))
            load("after", 1.0, s)
            while time.monotonic() - t_up < 10 and _status(lambda: http.get("/readyz")) != 200:
                time.sleep(0.1)
            fig["readyz_up_after_s"] = round(time.monotonic() - t_up, 2)
            fig["allocation_with_robot_registered_after"] = _status(
                lambda: http.post("/v1/allocate", json=_allocation("lab_after")))
    return fig


def _status(call):
    """The call's HTTP status, or the name of the exception it raised (a reset connection, say)."""
    try:
        return call().status_code
    except Exception as exc:  # noqa: BLE001 - counted, reported
        return type(exc).__name__


def _answer(call) -> tuple:
    """(status, the error's message or the JSON body), or (exception name, its text)."""
    try:
        r = call()
    except Exception as exc:  # noqa: BLE001
        return type(exc).__name__, str(exc)[:200]
    try:
        body = r.json()
        return r.status_code, body["detail"][0]["message"] if "detail" in body else body
    except (ValueError, KeyError, IndexError, TypeError):
        return r.status_code, r.text[:200]


def _percentiles(xs: list[float]) -> str:
    return f"median {statistics.median(xs):.2f} µs (min {min(xs):.2f}, max {max(xs):.2f})"


def main(argv=None) -> None:
    from benchmarks.postgres import Cluster, bin_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", help="the src/ folder of the code to compare (e.g. /work/main/src)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--no-outage", action="store_true")
    ap.add_argument("--no-race", action="store_true")
    ap.add_argument("--alternations", type=int, default=3, help="before/after runs of (a), alternated")
    args = ap.parse_args(argv)
    print(f"load average at start: {os.getloadavg()}")
    cluster = Cluster(bin_dir())
    cluster.start()
    tmp = Path(tempfile.mkdtemp(prefix="coopload-regbench-"))
    try:
        codes = ([("before", args.before)] if args.before else []) + [("after", None)]
        print("\n(a) describe() of a registered robot, warm store: time per lookup and DB statements per lookup")
        for backend in ("sqlite", "postgresql"):
            urls = {label: (f"sqlite:///{tmp / f'{label}.db'}" if backend == "sqlite" else cluster.new_database())
                    for label, _ in codes}
            results = {label: [] for label, _ in codes}
            stmts = {}
            for _ in range(args.alternations):  # alternated: the machine's load falls on both alike
                for label, src in codes:
                    r = lookup_cost(urls[label], src)
                    results[label] += r["us"]
                    stmts[label] = r["statements_per_lookup"]
            for label, _ in codes:
                print(f"  {backend:10s} {label:6s}: {_percentiles(results[label])}; "
                      f"{stmts[label]:.3f} statements per lookup")
        print(f"\n(b) first start, two processes at once on an empty database, {args.trials} trials")
        for backend in () if args.no_race else ("sqlite", "postgresql"):
            for label, src in codes:
                n = iter(range(10 ** 6))
                new = (lambda: f"sqlite:///{tmp / f'race-{label}-{next(n)}.db'}") if backend == "sqlite" \
                    else cluster.new_database
                r = first_start_race(new, args.trials, src)
                print(f"  {backend:10s} {label:6s}: {r['failed_trials']}/{r['trials']} trials with an error, "
                      f"{r['errors']} of {r['processes']} processes; {r['error_kinds']}")
        if not args.no_outage:
            print("\n(c) the outage: a live session (a tick each 10 ms) and allocations (every 5th tick) with a "
                  "registered robot; PostgreSQL stopped for 3 s, then started")
            for label, src in codes:
                try:
                    fig = outage(cluster, cluster.new_database(), src=src)
                except Exception as exc:  # noqa: BLE001 - the old code may not get through: say how
                    fig = {"failed": f"{type(exc).__name__}: {exc}"[:300]}
                    cluster.start_if_down()
                print(f"  {label}:")
                for key, value in fig.items():
                    print(f"    {key}: {value}")
        print(f"\nload average at end: {os.getloadavg()}")
    finally:
        cluster.remove()


if __name__ == "__main__":
    main()

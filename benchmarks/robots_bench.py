"""What a robot-model arm costs against an explicit-Jacobian arm (issue 10, item 5); prints figures.

    .venv/bin/coopload bench robots [--quick] [--out results]

(a) In process, K = 2: the same allocation problem given as robot-model arms (``robot``, ``q``,
    ``dq``, ``base``: Pinocchio computes J, b and the grasp) and as explicit-Jacobian arms (the J, b
    and grasp those give), for iiwa14, panda and a registered copy of panda (the store's lookup
    included). Timed: ``service.allocate_json`` on the validated request (resolve + allocator +
    response), and with the JSON parsing and validation of the body; the extra cost per arm is
    (robot-model - explicit) / K, judged on the median round. Also ``ArmKinematics.state`` alone.
(b) Over HTTP: ``coopload serve`` (one worker), one keep-alive client, K = 2 robot-model requests
    (iiwa14, panda, the registered panda) and the explicit one, p50/p99 of the round trip.

(c) The catalog (issue 18, item 1), over HTTP: ``coopload serve`` (one worker) over a store of
    ``CATALOG_ROBOTS`` registered 7-joint arms (the bundled iiwa14 MJCF under other names): GET
    /v1/robots (the first call after the start, then p50/p99), GET /v1/robots/{name}, and the first
    allocation with a robot just registered: through this worker (POST then POST /v1/allocate),
    and registered by another process (the worker builds its model on that first allocation).
    ``--catalog-only`` runs this part alone.

Writes ``robots.md`` and ``robots.json`` to ``--out``.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from coopload import settings

K = 2
USER_ROBOT = "panda_registered"
#: Per robot: a comfortable configuration and the bases (x [m], yaw [rad]) of the two arms.
POSES = {"iiwa14": ([0.0, 0.6, 0.0, -1.2, 0.0, 0.9, 0.0], 0.8),
         "panda": ([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8], 0.6)}


def _quat_z(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def robot_request(robot: str, pose_of: str | None = None) -> dict:
    """K = 2 QP request with robot-model arms facing each other; arm 1 pushed; torque and internal
    limits (the robots' ratings and 40 N / 10 N*m)."""
    from coopload.robots.kinematics import ArmKinematics, pose_matrix

    q, x = POSES[pose_of or robot]
    bases = [{"position": [-x, 0.0, 0.0], "orientation": _quat_z(0.0)},
             {"position": [x, 0.0, 0.0], "orientation": _quat_z(np.pi)}]
    tips = [ArmKinematics(robot, pose_matrix(b["position"], b["orientation"])).state(q).position for b in bases]
    com = ((tips[0] + tips[1]) / 2).round(6).tolist()
    arms = [{"name": f"arm{i + 1}", "robot": robot, "q": q, "dq": [0.1] * len(q), "base": b}
            for i, b in enumerate(bases)]
    arms[0]["disturbance"] = {"force": [0.0, 0.0, 30.0], "torque": [0.0, 2.0, 0.0]}
    return {"method": "qp", "desired_wrench": {"force": [0.0, 0.0, 40.0], "torque": [0.0, 0.0, 0.0]},
            "internal_limit": {"force": [40.0, 40.0, 40.0], "torque": [10.0, 10.0, 10.0]},
            "object_position": com, "arms": arms}


def explicit_request(robot_req: dict) -> dict:
    """The same problem with the J, b, grasp and ratings written out (what a robot-model arm saves)."""
    from coopload.robots.kinematics import ArmKinematics, pose_matrix

    obj = np.array(robot_req["object_position"])
    arms = []
    for a in robot_req["arms"]:
        kin = ArmKinematics(a["robot"], pose_matrix(a["base"]["position"], a["base"]["orientation"]))
        st = kin.state(a["q"], a["dq"])
        e = {"name": a["name"], "grasp": (st.position - obj).tolist(), "jacobian": st.jacobian.tolist(),
             "bias": st.bias.tolist(), "torque_limit": kin.torque_limit.tolist()}
        if "disturbance" in a:
            e["disturbance"] = a["disturbance"]
        arms.append(e)
    return {k: v for k, v in robot_req.items() if k not in ("arms", "object_position")} | {"arms": arms}


def register_user_copy(store=None) -> None:
    """Register the bundled panda's URDF as a user robot (the store's path is then measured)."""
    from coopload.robots import store as registry
    from coopload.robots.library import bundled
    from coopload.service.schemas.robots import RobotRegistration

    store = store or registry.default_store()
    if store.get(USER_ROBOT) is None:
        p = bundled()["panda"]
        registry.register(RobotRegistration(name=USER_ROBOT, format="urdf", description=Path(p.path).read_text(),
                                            end_effector=p.end_effector, locked_joints=p.locked_joints), store)


def _time(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def in_process(rounds: int = 200, n: int = 30) -> dict:
    """Per variant, the mean time per call [us] in each of ``rounds`` short rounds, the variants
    interleaved in a shuffled order each round: the median and the best round (the least disturbed
    by other processes, the figure the target is judged on)."""
    import random

    from coopload.service import allocate as service
    from coopload.robots.kinematics import ArmKinematics, pose_matrix
    from coopload.service.schemas.allocation import AllocationRequest

    cases = {}
    for robot, pose in (("iiwa14", None), ("panda", None), (USER_ROBOT, "panda")):
        rreq = robot_request(robot, pose)
        ereq = explicit_request(rreq)
        cases[robot] = {"robot": rreq, "explicit": ereq}
    fns = {}
    for robot, c in cases.items():
        for kind, body in c.items():
            req = AllocationRequest.model_validate(body)
            raw = json.dumps(body).encode()
            a = json.loads(service.allocate_json(req))
            assert a["status"] == "optimal", (robot, kind, a["status"])
            fns[(robot, kind, "solve")] = (lambda r=req: service.allocate_json(r))
            fns[(robot, kind, "parse+solve")] = (
                lambda b=raw: service.allocate_json(AllocationRequest.model_validate_json(b)))
        alphas = {k: json.loads(service.allocate_json(AllocationRequest.model_validate(b)))["alpha"]
                  for k, b in c.items()}
        assert abs(alphas["robot"] - alphas["explicit"]) < 1e-9, alphas
        c["alpha"] = alphas["robot"]
        q, x = POSES["panda" if robot == USER_ROBOT else robot]
        kin = ArmKinematics(robot, pose_matrix([x, 0, 0], _quat_z(0.3)))
        qa, dqa = np.array(q), np.full(len(q), 0.1)
        fns[(robot, "kinematics", "state")] = (lambda k=kin, qq=qa, dd=dqa: k.state(qq, dd))
    samples = {k: [] for k in fns}
    order = list(fns)
    rng = random.Random(0)
    for _ in range(rounds):
        rng.shuffle(order)
        for k in order:
            samples[k].append(_time(fns[k], n))
    med = {k: statistics.median(v) for k, v in samples.items()}
    best = {k: min(v) for k, v in samples.items()}
    rows = []
    for robot in cases:
        row = {"robot": robot, "alpha": cases[robot]["alpha"], "state_us": best[(robot, "kinematics", "state")],
               "state_median_us": med[(robot, "kinematics", "state")]}
        for level in ("solve", "parse+solve"):
            r, e = best[(robot, "robot", level)], best[(robot, "explicit", level)]
            rm, em = med[(robot, "robot", level)], med[(robot, "explicit", level)]
            row[level] = {"robot_us": r, "explicit_us": e, "extra_per_arm_us": (r - e) / K,
                          "robot_median_us": rm, "explicit_median_us": em, "extra_per_arm_median_us": (rm - em) / K}
        rows.append(row)
    return {"rounds": rounds, "calls_per_round": n, "rows": rows}


def _round_trips(port: int, body: bytes, n: int) -> tuple[list[float], list[float], int]:
    """n sequential POST /v1/allocate on one keep-alive connection: round trips [ms], the
    allocator's own times [us], errors."""
    import http.client

    headers = {"Content-Type": "application/json"}
    if settings.get(settings.TOKEN):
        headers["Authorization"] = f"Bearer {settings.get(settings.TOKEN)}"
    conn = http.client.HTTPConnection("127.0.0.1", port)
    times, solve, errors = [], [], 0
    for _ in range(n):
        t0 = time.perf_counter()
        conn.request("POST", "/v1/allocate", body, headers)
        resp = conn.getresponse()
        data = resp.read()
        dt = time.perf_counter() - t0
        if resp.status != 200:
            errors += 1
            continue
        times.append(dt * 1e3)
        solve.append(json.loads(data)["solve_time_us"])
    conn.close()
    return times, solve, errors


def over_http(requests: int = 2000, warmup: int = 300, rounds: int = 10) -> dict:
    """p50/p99 round trips of K = 2 requests against ``coopload serve`` with a fresh data dir; the
    requests of the variants interleaved in ``rounds`` chunks, so that other processes' load falls
    on all of them alike."""
    from .api_latency import _pct, serve

    bodies = {"iiwa14 (robot model)": robot_request("iiwa14"), "panda (robot model)": robot_request("panda"),
              "iiwa14 (explicit J, b)": explicit_request(robot_request("iiwa14"))}
    with tempfile.TemporaryDirectory(prefix="coopload-bench-robots-") as data:
        from coopload.robots import store as registry

        store = registry.RobotStore(registry.database_url(data))
        register_user_copy(store)  # in the server's store before it starts
        user = robot_request("panda")
        for a in user["arms"]:
            a["robot"] = USER_ROBOT
        bodies[f"{USER_ROBOT} (registered)"] = user
        store.dispose()
        raw = {name: json.dumps(body).encode() for name, body in bodies.items()}
        acc = {name: ([], [], 0) for name in bodies}
        with serve(workers=1, args=("--data-dir", data)) as port:
            for body in raw.values():
                _round_trips(port, body, warmup)
            for _ in range(rounds):
                for name, body in raw.items():
                    t, s, e = _round_trips(port, body, max(1, requests // rounds))
                    acc[name] = (acc[name][0] + t, acc[name][1] + s, acc[name][2] + e)
    return {name: {"requests": len(t) + e, "errors": e, "p50_ms": _pct(t, 50), "p90_ms": _pct(t, 90),
                   "p99_ms": _pct(t, 99), "mean_ms": statistics.fmean(t), "allocator_p50_us": _pct(s, 50),
                   "allocator_p99_us": _pct(s, 99)} for name, (t, s, e) in acc.items()}


#: Registered robots in the catalog part.
CATALOG_ROBOTS = 1000


def _iiwa_registration(name: str) -> dict:
    from coopload.robots.library import bundled

    return {"name": name, "format": "mjcf", "description": Path(bundled()["iiwa14"].path).read_text(),
            "end_effector": "flange"}


def _call(conn, method: str, path: str, body: dict | None = None) -> tuple[int | str, bytes, float]:
    """One request on ``conn``: (status or the exception's name, body, round trip [ms])."""
    import http.client

    headers = {"Content-Type": "application/json"}
    if os.environ.get("COOPLOAD_TOKEN"):
        headers["Authorization"] = f"Bearer {os.environ['COOPLOAD_TOKEN']}"
    t0 = time.perf_counter()
    try:
        conn.request(method, path, None if body is None else json.dumps(body).encode(), headers)
        resp = conn.getresponse()
        status, data = resp.status, resp.read()
    except (OSError, http.client.HTTPException) as exc:  # a worker killed by the watchdog, say
        conn.close()
        status, data = type(exc).__name__, b""
    return status, data, (time.perf_counter() - t0) * 1e3


def catalog(n_robots: int = CATALOG_ROBOTS, lists: int = 50, lookups: int = 200, fresh: int = 10) -> dict:
    """GET /v1/robots and GET /v1/robots/{name} over ``n_robots`` registered robots, and the first
    allocation of robots registered just before [ms]; see (c) above."""
    import http.client

    from coopload.robots import store as registry
    from coopload.service.schemas.robots import RobotRegistration

    from .api_latency import _pct, serve

    with tempfile.TemporaryDirectory(prefix="coopload-bench-catalog-") as data:
        store = registry.RobotStore(registry.database_url(data))
        store.max_robots = n_robots + 3 * fresh  # an older store has no cap
        t0 = time.perf_counter()
        for i in range(n_robots + fresh):  # the last `fresh` ones: registered elsewhere, used once below
            registry.register(RobotRegistration.model_validate(_iiwa_registration(f"arm{i:04d}")), store)
        register_s = time.perf_counter() - t0
        store.dispose()
        env = {"COOPLOAD_MAX_ROBOTS": str(n_robots + 3 * fresh)}
        with serve(workers=1, env=env, args=("--data-dir", data)) as port:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
            status, body, first_ms = _call(conn, "GET", "/v1/robots")
            listed = len(json.loads(body)["robots"]) if status == 200 else None
            calls = [_call(conn, "GET", "/v1/robots") for _ in range(lists)]
            list_ms, list_errors = [c[2] for c in calls], sum(c[0] != 200 for c in calls)
            one_ms = [_call(conn, "GET", f"/v1/robots/arm{i % n_robots:04d}")[2] for i in range(lookups)]
            q = POSES["iiwa14"][0]
            here, elsewhere, statuses = [], [], []
            for k in range(fresh):
                name = f"fresh{k:02d}"
                s1, _, _ = _call(conn, "POST", "/v1/robots", _iiwa_registration(name))
                for target, robot in ((here, name), (elsewhere, f"arm{n_robots + k:04d}")):
                    req = robot_request("iiwa14")
                    for a in req["arms"]:
                        a["robot"] = robot
                    s2, _, ms = _call(conn, "POST", "/v1/allocate", req)
                    target.append(ms)
                    statuses.append((s1, s2))
            conn.close()
    return {"robots": n_robots, "register_in_process_s": register_s, "list_status": status, "listed": listed,
            "list_bytes": len(body), "list_first_ms": first_ms, "list_p50_ms": _pct(list_ms, 50),
            "list_p99_ms": _pct(list_ms, 99), "list_max_ms": max(list_ms), "list_errors": list_errors,
            "lookup_p50_ms": _pct(one_ms, 50), "lookup_p99_ms": _pct(one_ms, 99), "first_allocation_registered_here_ms": here,
            "first_allocation_registered_elsewhere_ms": elsewhere,
            "first_allocation_worst_ms": max(here + elsewhere),
            "all_ok": all(s == (201, 200) for s in statuses)}


def catalog_markdown(c: dict) -> list[str]:
    def ms(xs):
        return ", ".join(f"{x:.1f}" for x in xs)

    return ["", f"## The catalog over HTTP: {c['robots']} registered robots, one worker", "",
            f"GET /v1/robots: first call after the start {c['list_first_ms']:.1f} ms, then p50 "
            f"{c['list_p50_ms']:.1f} ms, p99 {c['list_p99_ms']:.1f} ms, max {c['list_max_ms']:.1f} ms "
            f"({c['listed']} robots, {c['list_bytes'] / 1e3:.0f} kB, {c['list_errors']} failed; target < 50 ms: "
            f"{'met' if c['list_p99_ms'] < 50 and not c['list_errors'] else 'NOT met'}). GET /v1/robots/{{name}}: p50 "
            f"{c['lookup_p50_ms']:.2f} ms, p99 {c['lookup_p99_ms']:.2f} ms.", "",
            "First allocation of a robot just registered [ms]: through this worker "
            f"{ms(c['first_allocation_registered_here_ms'])}; "
            f"registered by another process (model built then) {ms(c['first_allocation_registered_elsewhere_ms'])} "
            f"(worst {c['first_allocation_worst_ms']:.1f} ms; target < 50 ms: "
            f"{'met' if c['first_allocation_worst_ms'] < 50 else 'NOT met'}; all answered: {c['all_ok']})."]


def run(quick: bool = False, catalog_only: bool = False) -> dict:
    from .report import machine, now

    meta = {"machine": machine(), "date": now(), "load_average_start": list(os.getloadavg())}
    if catalog_only:
        res = {"catalog": catalog()}
        meta["load_average_end"] = list(os.getloadavg())
        return {"meta": meta, **res}
    with tempfile.TemporaryDirectory(prefix="coopload-bench-robots-") as data:
        from coopload.robots import store as registry

        registry.configure(data)
        try:
            register_user_copy()
            res = {"in_process": in_process(rounds=40 if quick else 300, n=20 if quick else 30)}
        finally:
            registry.configure()  # back to the process's store
    res["http"] = over_http(requests=300 if quick else 3000, warmup=100 if quick else 300)
    res["catalog"] = catalog(lists=20 if quick else 50, lookups=50 if quick else 200)
    meta["load_average_end"] = list(os.getloadavg())
    res["targets"] = targets(res)
    return {"meta": meta, **res}


def targets(res: dict) -> dict:
    """The item-5 targets, judged on the median round, bundled and registered robots alike."""
    rows = res["in_process"]["rows"]
    extra = max(r["solve"]["extra_per_arm_median_us"] for r in rows if r["robot"] != USER_ROBOT)
    extra_user = max(r["solve"]["extra_per_arm_median_us"] for r in rows if r["robot"] == USER_ROBOT)
    p50 = max(v["p50_ms"] for k, v in res["http"].items() if "robot model" in k or "registered" in k)
    return {"extra_per_arm_us_worst_bundled": extra, "extra_per_arm_us_registered": extra_user,
            "extra_per_arm_target_us": 10.0, "extra_per_arm_met": max(extra, extra_user) <= 10.0,
            "http_p50_ms_worst_robot_model": p50, "http_p50_target_ms": 1.0, "http_p50_met": p50 <= 1.0}


def markdown(res: dict) -> str:
    m = res["meta"]
    if "in_process" not in res:
        return "\n".join([f"# The robot catalog ({m['date']}, {m['machine']['cpu']} ({m['machine']['cores']} cores), "
                          f"load average {', '.join(f'{x:.1f}' for x in m['load_average_start'])} -> "
                          f"{', '.join(f'{x:.1f}' for x in m['load_average_end'])})",
                          *catalog_markdown(res["catalog"])]) + "\n"
    t = res["targets"]
    lines = [f"# Robot-model arms against explicit-Jacobian arms ({m['date']}, {m['machine']['cpu']} "
             f"({m['machine']['cores']} cores), load average "
             f"{', '.join(f'{x:.1f}' for x in m['load_average_start'])} -> "
             f"{', '.join(f'{x:.1f}' for x in m['load_average_end'])})", "",
             f"## In process, K = 2 (us per request: best of {res['in_process']['rounds']} interleaved rounds, "
             "median in brackets)", "",
             "| robot | alpha | `ArmKinematics.state` | solve: robot / explicit | extra per arm | "
             "parse + solve: robot / explicit | extra per arm |", "|---|---|---|---|---|---|---|"]
    for r in res["in_process"]["rows"]:
        s, p = r["solve"], r["parse+solve"]
        lines.append(f"| {r['robot']} | {r['alpha']:.3f} | {r['state_us']:.1f} ({r['state_median_us']:.1f}) | "
                     f"{s['robot_us']:.1f} / {s['explicit_us']:.1f} ({s['robot_median_us']:.1f} / "
                     f"{s['explicit_median_us']:.1f}) | {s['extra_per_arm_us']:+.1f} "
                     f"({s['extra_per_arm_median_us']:+.1f}) | {p['robot_us']:.1f} / {p['explicit_us']:.1f} "
                     f"({p['robot_median_us']:.1f} / {p['explicit_median_us']:.1f}) | {p['extra_per_arm_us']:+.1f} "
                     f"({p['extra_per_arm_median_us']:+.1f}) |")
    lines += ["", f"Extra cost of a robot-model arm (solve level, median round): bundled, worst "
              f"{t['extra_per_arm_us_worst_bundled']:+.1f} us, registered {t['extra_per_arm_us_registered']:+.1f} us "
              f"per 7-joint arm (target <= 10 us: {'met' if t['extra_per_arm_met'] else 'NOT met'}).", "",
              "## Over HTTP, K = 2, one worker, one keep-alive client (the variants interleaved in 10 chunks)", "",
              "| request | p50 [ms] | p99 [ms] | allocator p50 [us] | errors |", "|---|---|---|---|---|"]
    for name, v in res["http"].items():
        lines.append(f"| {name} | {v['p50_ms']:.3f} | {v['p99_ms']:.3f} | {v['allocator_p50_us']:.1f} | "
                     f"{v['errors']} |")
    lines += ["", f"Robot-model p50, worst: {t['http_p50_ms_worst_robot_model']:.3f} ms (target <= 1 ms: "
              f"{'met' if t['http_p50_met'] else 'NOT met'})."]
    if "catalog" in res:
        lines += catalog_markdown(res["catalog"])
    return "\n".join(lines) + "\n"

"""Streaming sessions at 1 kHz (prints figures; not a timed test): ``coopload bench stream``.

    .venv/bin/python -m benchmarks.stream_bench [--duration 60] [--spin-us 1500] [--out results]

K = 2 iiwa14 arms (examples/paper_iiwa.json's pose, a slow joint sine on both arms), both
with momentum observers; arm 1 is pushed (a static 25 N at its grasp, from the 0.2 s mark)
and the other compensates. One ``coopload serve`` worker on a free loopback port. In one run:

1. ``Session.step`` in process (the same ticks, no network);
2. the WebSocket session, JSON frames, paced at 1 kHz for ``--duration`` s: each tick sent
   at its slot (or at once when the previous answer came late; no catch-up burst), its round
   trip measured at the client; p50, p99, p99.9 and the ticks over the 1 ms deadline;
3. the same with msgpack frames (a tenth of the duration, at least 2 s);
4. HTTP per tick: POST /v1/allocate of each tick's equivalent request (its disturbance
   from the in-process session), sequential on one keep-alive connection;
5. with ``--spin-us``, parts 2 and 3 again on a server started with COOPLOAD_SESSION_SPIN_US and a
   client with ``spin_us`` (both busy-poll after each answer instead of sleeping: ``_spin``);
6. part 2 for a quarter of the duration on a server started with ``--session-transport asgi``
   (uvicorn's own WebSocket protocol and the ASGI route instead of the read-callback transport:
   ``_asgi``);
7. with ``--deadline-ms`` (default 0.3; 0: off), the deadline client (``Client.session(deadline_ms=...)``)
   for half the duration, sleeping and polling (``deadline_json``, ``deadline_json_spin``): the time each
   ``step`` took and the share of local answers (fallbacks).

``--sigstop``: only the deadline check (``deadline_sigstop``): the server stopped for 100 ms in the
middle of a ``--duration`` s stream through the deadline client; its figures as JSON.

The load average is read before and after each part. Writes stream.md, stream.json and
stream.png under ``--out``.
"""

from __future__ import annotations

import argparse
import gc
import http.client
import json
import os
import time
from pathlib import Path

import numpy as np
import orjson

from coopload import settings

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 1e-3  # [s]: the 1 kHz control tick
DEADLINE_US = 1000.0
F_PUSH = np.array([0.0, 0.0, 25.0, 0.0, 0.0, 0.0])  # arm 1's disturbance at its grasp [N, N*m]
F_WRIST = np.array([0.0, 0.0, 16.95, 0.0, 0.0, 0.0])  # each arm's share of the rod's weight [N]


def stream_setup(n_ticks: int, period: float = PERIOD, push_from: float = 0.2):
    """(SessionOpen dict, ticks): the joints on a 0.5 Hz, 0.02 rad sine, tau from inverse dynamics
    (tau = M ddq + C dq + g + J^T F_wrist - J^T F_ext), the wrist wrench measured."""
    import pinocchio as pin

    from coopload.robots.kinematics import ArmKinematics, pose_matrix

    req = json.loads((ROOT / "examples" / "paper_iiwa.json").read_text())
    arms = [{"name": a["name"], "robot": a["robot"], "base": a["base"]} for a in req["arms"]]
    spec = {"method": "qp", "solver": "daqp", "observer": {"gain": 50.0, "threshold": 0.5, "release": 0.5},
            "arms": arms}
    kins = [ArmKinematics(a["robot"], pose_matrix(a["base"]["position"], a["base"]["orientation"]))
            for a in req["arms"]]
    q0 = [np.array(a["q"]) for a in req["arms"]]
    wrist = {"force": F_WRIST[:3].tolist(), "torque": F_WRIST[3:].tolist()}
    ticks = []
    for k in range(n_ticks):
        t = k * period
        s, c = np.sin(np.pi * t), np.cos(np.pi * t)
        per_arm = []
        for i, (kin, q_0) in enumerate(zip(kins, q0)):
            q, dq = q_0 + 0.02 * s, np.full(len(q_0), 0.02 * np.pi * c)
            ddq = np.full(len(q_0), -0.02 * np.pi**2 * s)
            st = kin.state(q, dq)
            tau = pin.rnea(kin.model, kin.data, q, dq, ddq) + st.jacobian.T @ F_WRIST
            if i == 0 and t >= push_from:
                tau = tau - st.jacobian.T @ F_PUSH
            per_arm.append({"q": q.tolist(), "dq": dq.tolist(), "tau": tau.tolist(), "wrist_wrench": wrist})
        ticks.append({"type": "tick", "seq": k, "t": t, "desired_wrench": req["desired_wrench"],
                      "object_position": req["object_position"], "object_orientation": [1.0, 0.0, 0.0, 0.0],
                      "arms": per_arm})
    return spec, ticks


def _pct(xs, p) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), p)) if len(xs) else float("nan")


def _stats(us, extra: dict | None = None) -> dict:
    us = np.asarray(us, dtype=float)
    out = {"n": int(len(us)), "p50_us": _pct(us, 50), "p99_us": _pct(us, 99), "p99_9_us": _pct(us, 99.9),
           "max_us": float(us.max()) if len(us) else float("nan"),
           "over_1ms": int(np.sum(us > DEADLINE_US)),
           "over_1ms_fraction": float(np.mean(us > DEADLINE_US)) if len(us) else float("nan")}
    return out | (extra or {})


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def in_process(spec, ticks) -> tuple[dict, list]:
    """Session.step on every tick; returns (figures, the equivalent /v1/allocate bodies of some ticks)."""
    from coopload.streaming.session import Session

    s = Session(spec)
    times, cu, bodies = [], [], []
    step_every = max(1, len(ticks) // 2000)
    for k, tick in enumerate(ticks):
        t0 = time.perf_counter()
        r = s.step(tick)
        times.append((time.perf_counter() - t0) * 1e6)
        cu.append(r.compute_us)
        if k % step_every == 0:
            bodies.append(orjson.dumps(s.allocation_request()))
    return _stats(times[200:]), bodies


def _wait_until(t_target: float) -> None:
    # sleep to ~0.2 ms before the slot, then spin (time.sleep alone overshoots by ~0.1 ms)
    while True:
        left = t_target - time.perf_counter()
        if left <= 0:
            return
        if left > 3e-4:
            time.sleep(left - 2e-4)


def websocket(base: str, spec, ticks, encoding: str, token: str | None, spin_us: float = 0.0) -> dict:
    """One session paced at 1 kHz; round trips at the client."""
    from coopload.client.remote import Client

    rtt, server, skipped = [], [], 0
    with Client(base, token=token or "") as c, c.session(spec, encoding=encoding, spin_us=spin_us) as s:
        for tick in ticks[:200]:  # warm-up (not paced)
            s.step(tick)
        t_slot = time.perf_counter()
        for tick in ticks[200:]:
            t_slot += PERIOD
            _wait_until(t_slot)
            t0 = time.perf_counter()
            r = s.step(tick)
            t1 = time.perf_counter()
            rtt.append((t1 - t0) * 1e6)
            server.append(r.compute_us)
            skipped += r.skipped
            if t1 > t_slot + PERIOD:  # late: the next tick goes now, not in a burst
                t_slot = t1 - PERIOD
    return _stats(rtt, {"server_compute_p50_us": _pct(server, 50), "server_compute_p99_us": _pct(server, 99),
                        "skipped": skipped})


def deadline_websocket(base: str, spec, ticks, token: str | None, deadline_ms: float, spin: bool = False) -> dict:
    """The deadline client (``Client.session(deadline_ms=...)``) paced at 1 kHz: the time each ``step``
    took (the session's own timing), and the share of its answers that were local (fallbacks)."""
    from coopload.client.remote import Client

    with Client(base, token=token or "") as c, c.session(spec, deadline_ms=deadline_ms, spin=spin) as s:
        for tick in ticks[:200]:  # warm-up (paced, not counted)
            s.step(tick)
            _wait_until(time.perf_counter() + PERIOD)
        n0 = (s.fallbacks, s.late, s.held, s.nominal, s.steps)
        s.step_us.clear()
        t_slot = time.perf_counter()
        for tick in ticks[200:]:
            t_slot += PERIOD
            _wait_until(t_slot)
            s.step(tick)
        fb, late, held, nominal, steps = (a - b for a, b in zip((s.fallbacks, s.late, s.held, s.nominal, s.steps), n0))
        step_us = list(s.step_us)
    return _stats(step_us, {"deadline_ms": deadline_ms, "spin": spin, "fallbacks": fb,
                            "fallback_fraction": fb / max(1, steps), "held": held, "nominal": nominal, "late": late,
                            "over_deadline_100us": int(np.sum(np.asarray(step_us) > deadline_ms * 1e3 + 100))})


def deadline_parts(parts: dict, spec, ticks, duration: float, token: str | None, deadline_ms: float) -> None:
    """The deadline client's parts (``deadline_json``, ``deadline_json_spin``), beside the default
    ``websocket_json`` on a server of their own (no busy-polling on the server)."""
    from .api_latency import serve

    with serve(1, env={"COOPLOAD_SESSION_SPIN_US": "0"}) as port:
        for spin, name in ((False, "deadline_json"), (True, "deadline_json_spin")):
            m = max(2000, int(round(0.5 * duration / PERIOD)))
            load0 = _load()
            parts[name] = deadline_websocket(f"http://127.0.0.1:{port}", spec, ticks[: m + 200], token,
                                             deadline_ms, spin)
            parts[name]["load_average"] = [load0, _load()]


def deadline_sigstop(duration: float = 10.0, stop_at: float = 5.0, stop_ms: float = 100.0,
                     deadline_ms: float = 0.3, spin: bool = True) -> dict:
    """The issue's deadline check in full: a 1 kHz stream of ``duration`` s through the deadline client;
    the server (its process group) stopped with SIGSTOP for ``stop_ms`` at ``stop_at`` s. Reports the
    time each step took (the session's own timing), the fallbacks, when service answers came again
    after SIGCONT, and the largest relative error of arm 1's estimated external wrench against an
    uninterrupted in-process run from 100 ms after SIGCONT."""
    import signal

    from coopload.client.remote import Client
    from coopload.http.local import server
    from coopload.streaming.session import Session

    n = int(round(duration / PERIOD))
    spec, ticks = stream_setup(n)
    ref = Session(spec)
    ref_d = [ref.step(t).arms[0].disturbance for t in ticks]
    gc.collect()
    gc.freeze()
    k_stop, marks, rows = int(round(stop_at / PERIOD)), {}, []
    load0 = _load()
    with server(1) as run, Client(f"http://127.0.0.1:{run.port}", token="") as c, \
            c.session(spec, deadline_ms=deadline_ms, spin=spin) as s:
        t_slot = time.perf_counter()
        for k, tick in enumerate(ticks):
            t_slot += PERIOD
            _wait_until(t_slot)
            r = s.step(tick)
            rows.append((time.perf_counter(), r.source, s.service_seq, r.arms[0].disturbance))
            if k == k_stop:
                os.killpg(run.proc.pid, signal.SIGSTOP)
                marks["stop"] = time.perf_counter()
            elif "stop" in marks and "cont" not in marks and time.perf_counter() - marks["stop"] >= stop_ms * 1e-3:
                os.killpg(run.proc.pid, signal.SIGCONT)
                marks["cont"], marks["k"] = time.perf_counter(), k
        figures = _stats(list(s.step_us), {"fallbacks": s.fallbacks, "held": s.held, "nominal": s.nominal,
                                           "late": s.late, "reconnects": s.reconnects})
    k_cont = marks["k"]
    back = next((k for k in range(k_cont + 1, n) if (rows[k][2] or -1) > k_cont), None)
    settled = [k for k in range(k_cont, n) if rows[k][0] - marks["cont"] >= 0.1 and rows[k][1] == "service"]
    errors = [float(np.linalg.norm(rows[k][3] - ref_d[k]) / np.linalg.norm(ref_d[k])) for k in settled]
    return figures | {
        "deadline_ms": deadline_ms, "spin": spin, "stop_ms": stop_ms,
        "over_deadline_100us": int(np.sum(np.asarray(s.step_us) > deadline_ms * 1e3 + 100)),
        "fallbacks_during_stop": sum(r[1] == "fallback" for r in rows[k_stop + 1:k_cont + 1]),
        "ticks_during_stop": k_cont - k_stop,
        "service_again_ms": None if back is None else (rows[back][0] - marks["cont"]) * 1e3,
        "service_answers_after_100ms": len(settled),
        "max_relative_error_after_100ms": max(errors) if errors else None,
        "load_average": [load0, _load()]}


def http_per_tick(port: int, bodies: list[bytes], token: str | None) -> dict:
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.connect()
    import socket
    conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    times = []
    for i, body in enumerate(bodies):
        t0 = time.perf_counter()
        conn.request("POST", "/v1/allocate", body, headers)
        resp = conn.getresponse()
        resp.read()
        if resp.status != 200:
            raise RuntimeError(f"POST /v1/allocate: {resp.status}")
        if i >= 50:
            times.append((time.perf_counter() - t0) * 1e6)
    conn.close()
    return _stats(times)


def measure_stream(duration: float = 60.0, spin_us: float = 0.0, deadline_ms: float = 0.3) -> dict:
    from .api_latency import serve
    from .report import machine, now

    n = int(round(duration / PERIOD)) + 200
    spec, ticks = stream_setup(n)
    # the 60,000 prepared ticks are the harness's, not the client's: kept out of the collector so that
    # its full collections (tens of ms over them) do not land in the round trips
    gc.collect()
    gc.freeze()
    res = {"machine": machine(), "date": now(), "duration_s": duration, "period_s": PERIOD,
           "arms": "K = 2 iiwa14, observers (K_I 50 1/s, threshold 0.5 N m), qp/daqp", "spin_us": spin_us,
           "parts": {}}
    parts = res["parts"]
    load0 = _load()
    parts["in_process"], bodies = in_process(spec, ticks)
    parts["in_process"]["load_average"] = [load0, _load()]
    token = settings.get(settings.TOKEN) or None
    # blocking first (the default); with spin_us, the same again with the server and the client busy-polling
    for spin, suffix in [(0.0, "")] + ([(spin_us, "_spin")] if spin_us > 0 else []):
        with serve(1, env={"COOPLOAD_SESSION_SPIN_US": f"{spin:g}"}) as port:
            base = f"http://127.0.0.1:{port}"
            for enc, share in (("json", 1.0), ("msgpack", 0.1)):
                m = max(2000, int(round(share * duration / PERIOD)))
                load0 = _load()
                name = f"websocket_{enc}{suffix}"
                parts[name] = websocket(base, spec, ticks[: m + 200], enc, token, spin)
                parts[name]["load_average"] = [load0, _load()]
            if not suffix:
                load0 = _load()
                parts["http_per_tick"] = http_per_tick(port, bodies, token)
                parts["http_per_tick"]["load_average"] = [load0, _load()]
    if deadline_ms > 0:
        deadline_parts(parts, spec, ticks, duration, token, deadline_ms)
    # the same JSON session through uvicorn's own WebSocket protocol and the ASGI route
    with serve(1, env={"COOPLOAD_SESSION_SPIN_US": "0"}, args=("--session-transport", "asgi")) as port:
        m = max(2000, int(round(0.25 * duration / PERIOD)))
        load0 = _load()
        parts["websocket_json_asgi"] = websocket(f"http://127.0.0.1:{port}", spec, ticks[: m + 200], "json", token)
        parts["websocket_json_asgi"]["load_average"] = [load0, _load()]
    return res


def markdown(res: dict) -> str:
    lines = [f"# Streaming sessions at 1 kHz ({res['date']})", "",
             f"{res['arms']}; {res['duration_s']:g} s paced at {1 / res['period_s']:g} Hz (JSON); machine: "
             f"{res['machine'].get('cpu', '')}, {res['machine'].get('cores', '')} cores. Parts ending in _spin: "
             f"the server and the client busy-poll {res.get('spin_us', 0):g} µs after each answer "
             "(COOPLOAD_SESSION_SPIN_US, Client.session(spin_us=...)); the others block between ticks. "
             "_asgi: served by `coopload serve --session-transport asgi` (uvicorn's WebSocket protocol and the "
             "ASGI route) instead of the read callback.", "",
             "| part | ticks | p50 [µs] | p99 [µs] | p99.9 [µs] | max [µs] | over 1 ms | server compute p50 [µs] | "
             "load average (before → after) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, p in res["parts"].items():
        la = p.get("load_average", [[], []])
        server = p.get("server_compute_p50_us")
        lines.append(f"| {name} | {p['n']} | {p['p50_us']:.0f} | {p['p99_us']:.0f} | {p['p99_9_us']:.0f} | "
                     f"{p['max_us']:.0f} | {p['over_1ms']} ({100 * p['over_1ms_fraction']:.2f} %) | "
                     f"{'' if server is None else f'{server:.0f}'} | {la[0]} → {la[1]} |")
    for name, p in res["parts"].items():
        if "fallback_fraction" in p:
            lines.append(f"- {name}: deadline {p['deadline_ms']:g} ms, the time `step` took (its own timing); "
                         f"{p['fallbacks']} fallbacks ({100 * p['fallback_fraction']:.1f} %: {p['held']} held, "
                         f"{p['nominal']} nominal), {p['late']} late answers, {p['over_deadline_100us']} steps over "
                         "the deadline + 100 µs.")
    lines += ["", "Targets on a quiet machine (WebSocket round trip): p50 ≤ 250 µs, p99 ≤ 600 µs, ≤ 0.1 % of "
              "ticks over 1 ms. in_process: Session.step alone; http_per_tick: POST /v1/allocate of each tick's "
              "equivalent request on one keep-alive connection.", ""]
    return "\n".join(lines)


def plot(res: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    names = list(res["parts"])
    for key, label in (("p50_us", "p50"), ("p99_us", "p99"), ("p99_9_us", "p99.9")):
        ax.plot(names, [res["parts"][n][key] for n in names], marker="o", label=label)
    ax.axhline(DEADLINE_US, color="r", ls="--", lw=1, label="1 ms deadline")
    ax.set_yscale("log")
    ax.set_ylabel("latency [µs]")
    la = res["parts"].get("websocket_json", {}).get("load_average", [[None], [None]])
    ax.set_title(f"streaming sessions at 1 kHz, {res['date']}, load average {la[0][0]} → {la[1][0]}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def write(res: dict, out: Path) -> None:
    from .report import write_json

    out.mkdir(parents=True, exist_ok=True)
    (out / "stream.md").write_text(markdown(res))
    write_json(out / "stream.json", res)
    plot(res, out / "stream.png")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="Seconds of 1 kHz JSON ticks (default 60).")
    ap.add_argument("--spin-us", type=float, default=0.0,
                    help="Also run the WebSocket parts with the server and the client busy-polling this long after "
                    "each answer [us] (COOPLOAD_SESSION_SPIN_US, Client.session(spin_us=...)); 0 (default): not.")
    ap.add_argument("--deadline-ms", type=float, default=0.3,
                    help="The deadline client's parts with this deadline [ms]; 0: not run.")
    ap.add_argument("--sigstop", action="store_true",
                    help="Only the deadline check: --duration s at 1 kHz through the deadline client, the server "
                    "stopped (SIGSTOP) for 100 ms in the middle; prints its figures as JSON.")
    ap.add_argument("--out", type=Path, default=ROOT / "results")
    a = ap.parse_args(argv)
    if a.sigstop:
        print(json.dumps(deadline_sigstop(a.duration, a.duration / 2, 100.0, a.deadline_ms or 0.3), indent=1))
        return
    res = measure_stream(a.duration, a.spin_us, a.deadline_ms)
    write(res, a.out)
    print(markdown(res))


if __name__ == "__main__":
    main()

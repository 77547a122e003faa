"""GET /metrics: the service's Prometheus metrics (``prometheus-client``).

``coopload serve`` runs prometheus-client's multiprocess mode: it makes a private directory for the run
(``PROMETHEUS_MULTIPROC_DIR``, removed at exit) before any worker starts, every worker (and the
supervisor, for the restarts) writes its samples there, and one scrape of any worker answers for the
whole service. Without the variable (an app made in-process, e.g. under a test client) the process's
own registry is served. The supervisor removes a dead worker's live gauges (``mark_process_dead``).

What is counted, and where:
- ``coopload_http_request_duration_seconds{route, status}``: every HTTP request, by route template
  (``(unmatched)`` for paths no route has: bounded labels), from its start to its last body byte
  (``coopload/http/observe.py``);
- ``coopload_allocations_total{endpoint, method, solver, status}`` and ``coopload_solve_seconds{method,
  solver}`` (the allocator's own clock, ``solve_time_us``): POST /v1/allocate and /v1/compare;
- ``coopload_sessions_open``, ``coopload_sessions_closed_total{code}``, ``coopload_session_ticks_total{status}``
  (a status other than ``optimal`` is a fallback: ``timeout``, ``solver_failed``, ``infeasible``...),
  ``coopload_session_late_ticks_total`` (a tick whose compute time was over its period, the time between
  its ``t`` and the previous tick's) and ``coopload_session_skipped_ticks_total`` (ticks a newer one
  replaced unanswered: the client sent faster than it was served);
- ``coopload_registry_robots`` and ``coopload_registry_up``: read at the scrape from the robot registry;
- ``coopload_model_cache_lookups_total{result}``: the robot model cache's hits and misses (a model built,
  ``coopload/robots/library.py``);
- ``coopload_worker_restarts_total``: workers the supervisor replaced (died or stopped answering).
"""

from __future__ import annotations

import math
import os
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from prometheus_client import CONTENT_TYPE_LATEST, REGISTRY, CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client import generate_latest, multiprocess
from prometheus_client.core import GaugeMetricFamily

from coopload.robots import base

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"  # prometheus-client's own variable
CONTENT_TYPE = CONTENT_TYPE_LATEST
UNMATCHED = "(unmatched)"

_SECONDS = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_SOLVE = (1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 0.1, 1.0)

REQUESTS = Histogram("coopload_http_request_duration_seconds", "HTTP requests: time from the request to its "
                     "last body byte [s], by route template and status", ["route", "status"], buckets=_SECONDS)
ALLOCATIONS = Counter("coopload_allocations_total", "Allocations answered, by endpoint, method, solver and "
                      "status", ["endpoint", "method", "solver", "status"])
SOLVE = Histogram("coopload_solve_seconds", "The allocator's solve time (its own clock) [s], by method and "
                  "solver", ["method", "solver"], buckets=_SOLVE)
SESSIONS_OPEN = Gauge("coopload_sessions_open", "Streaming sessions open (admitted, not yet closed)",
                      multiprocess_mode="livesum")
SESSIONS_CLOSED = Counter("coopload_sessions_closed_total", "Streaming sessions closed, by close code", ["code"])
TICKS = Counter("coopload_session_ticks_total", "Session ticks stepped, by allocation status (other than "
                "optimal: a fallback)", ["status"])
LATE_TICKS = Counter("coopload_session_late_ticks_total", "Session ticks whose compute time was over their "
                     "period (the time since the previous tick's t)")
SKIPPED_TICKS = Counter("coopload_session_skipped_ticks_total", "Session ticks replaced unanswered by a newer "
                        "one (the client sent faster than it was served)")
MODEL_CACHE = Counter("coopload_model_cache_lookups_total", "Robot model cache lookups (Pinocchio models), by "
                      "result: hit, or miss (the model was built)", ["result"])
RESTARTS = Counter("coopload_worker_restarts_total", "Worker processes the supervisor replaced (died or "
                   "stopped answering its ping)")

_children: dict = {}  # (metric, labels) -> its child (a label lookup costs about what the count does)


def child(metric, *labels):
    """``metric.labels(*labels)``, kept."""
    key = (metric, labels)
    out = _children.get(key)
    if out is None:
        out = _children[key] = metric.labels(*labels)
    return out


def _model_lookup(hit: bool) -> None:
    child(MODEL_CACHE, "hit" if hit else "miss").inc()


base.cache_lookup_hook = _model_lookup  # the robots layer reports, this counts


def tick(status: str, late: bool, skipped: int) -> None:
    """One session tick stepped."""
    child(TICKS, status).inc()
    if late:
        LATE_TICKS.inc()
    if skipped:
        SKIPPED_TICKS.inc(skipped)


def allocated(endpoint: str, result) -> None:
    """One allocation (a core ``Allocation``) answered by ``endpoint``."""
    solver = result.solver or "none"
    child(ALLOCATIONS, endpoint, result.method, solver, result.status).inc()
    child(SOLVE, result.method, solver).observe(result.solve_time_us * 1e-6)


class _Registry:
    """The robot registry's size and reachability, as read for this scrape (``None``: unreachable)."""

    def __init__(self, robots: int | None):
        self.robots = robots

    def collect(self):
        up = GaugeMetricFamily("coopload_registry_up", "1 when the robot registry answered this scrape")
        up.add_metric([], 0.0 if self.robots is None else 1.0)
        yield up
        if self.robots is not None:
            yield GaugeMetricFamily("coopload_registry_robots", "Robots registered", value=float(self.robots))


class _Local:
    def collect(self):
        yield from REGISTRY.collect()


def scrape(robots: int | None) -> bytes:
    """The exposition text: every process of the service (multiprocess mode) or this one's."""
    registry = CollectorRegistry()
    path = os.environ.get(MULTIPROC_ENV)
    if path and os.path.isdir(path):
        multiprocess.MultiProcessCollector(registry, path)
    else:
        registry.register(_Local())
    registry.register(_Registry(robots))
    return generate_latest(registry)


def process_dead(pid: int) -> None:
    """A worker is gone: its live gauges (sessions open) leave the sums."""
    path = os.environ.get(MULTIPROC_ENV)
    if path and os.path.isdir(path):
        multiprocess.mark_process_dead(pid, path)


class _Apart:
    """GET /metrics on a port of its own, in the supervisor (``COOPLOAD_METRICS_PORT``): the same scrape
    of every worker's samples, the registry counted here (at most once a second)."""

    def __init__(self, count):
        self.count, self._lock, self._at, self._robots = count, threading.Lock(), -math.inf, None

    def robots(self) -> int | None:
        with self._lock:
            if time.monotonic() - self._at >= 1.0:
                try:
                    self._robots = self.count()
                except Exception:  # noqa: BLE001 - an unreachable registry is registry_up 0
                    self._robots = None
                self._at = time.monotonic()
            return self._robots


def serve_apart(host: str, port: int, count) -> ThreadingHTTPServer:
    """Start answering GET /metrics on ``host:port`` in a thread; ``count()``: the robots registered.
    OSError when the port cannot be bound."""
    apart = _Apart(count)

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (http.server's name)
            if self.path.partition("?")[0] != "/metrics":
                body, status, kind = b'{"detail": [{"field": "(request)", "message": "only GET /metrics here"}]}', \
                    404, "application/json"
            else:
                body, status, kind = scrape(apart.robots()), 200, CONTENT_TYPE
            self.send_response(status)
            self.send_header("Content-Type", kind)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):  # scrapes are not logged
            pass

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="coopload-metrics", daemon=True).start()
    return server

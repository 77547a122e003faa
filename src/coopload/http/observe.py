"""``Observe``: the outermost ASGI middleware of the app; per HTTP request, its id, its latency in
the metrics (``coopload/http/metrics.py``) and, with the request log on, one log line.

The request id is the client's ``X-Request-ID`` when it is at most ``MAX_REQUEST_ID`` characters of
``[A-Za-z0-9._:-]`` (a proxy's or a client's, so one id follows a request across services), else one
made here; it is echoed in the answer's ``X-Request-ID`` and set for the records logged while the
request is served (``coopload.http.logs.request_id``).
"""

from __future__ import annotations

import itertools
import logging
import os
import re
import time

from coopload.http import logs, metrics

MAX_REQUEST_ID = 128
_SAFE_ID = re.compile(rb"[A-Za-z0-9._:-]{1,%d}" % MAX_REQUEST_ID).fullmatch
_HEADER = b"x-request-id"
_log = logging.getLogger(logs.REQUEST_LOGGER)
_now = time.perf_counter


class _Ids:
    """Ids made here: a per-process random prefix and a counter (unique without a random draw each)."""

    def __init__(self):
        self.prefix, self.count = os.urandom(6).hex(), itertools.count(1)

    def next(self) -> str:
        return f"{self.prefix}-{next(self.count):x}"


_ids = _Ids()
os.register_at_fork(after_in_child=_ids.__init__)  # a forked process: its own prefix


def request_id_of(headers) -> str:
    """The request's id: its safe ``X-Request-ID``, else a new one."""
    for name, value in headers:
        if name == _HEADER:
            if _SAFE_ID(value):
                return value.decode()
            break
    return _ids.next()


def route_of(scope, known: frozenset) -> str:
    """The route template that served ``scope`` (bounded labels: never a raw unknown path)."""
    route = scope.get("route")
    if route is not None:
        return getattr(route, "path", metrics.UNMATCHED)
    path = scope["path"]
    return path if path in known else metrics.UNMATCHED


class Observe:
    """Request id, latency histogram and request log around every HTTP request. ``known``: paths
    without parameters that may be answered before routing (the hot path, a refusal)."""

    def __init__(self, app, known=()):
        self.app, self.known = app, frozenset(known)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = _now()
        rid = request_id_of(scope["headers"])
        token = logs.request_id.set(rid)
        status, done = 500, False  # unless an answer starts
        header = (_HEADER, rid.encode())

        async def observed(message):
            nonlocal status, done
            kind = message["type"]
            if kind == "http.response.start":
                status = message["status"]
                message["headers"] = [*message.get("headers", ()), header]
            elif kind == "http.response.body" and not message.get("more_body", False):
                done = True
                self._done(scope, status, _now() - start)
            await send(message)

        try:
            await self.app(scope, receive, observed)
        except Exception:
            if not done:  # answered 500 by the server's outermost handler, outside this middleware
                self._done(scope, 500, _now() - start)
            raise
        finally:
            logs.request_id.reset(token)

    def _done(self, scope, status: int, seconds: float) -> None:
        route = route_of(scope, self.known)
        metrics.child(metrics.REQUESTS, route, status).observe(seconds)
        if _log.isEnabledFor(logging.INFO):
            client = scope.get("client")  # behind a trusted proxy (--forwarded-allow-ip): X-Forwarded-For's
            _log.info("request", extra={"method": scope["method"], "route": route, "path": scope["path"],
                                        "status": status, "latency_ms": round(seconds * 1e3, 3),
                                        "client": client[0] if client else None})

"""The worker side of ``coopload serve``: bounded reads and a watchdog on the requests themselves.

- ``BoundedHttpToolsProtocol`` (uvicorn's httptools protocol, passed as ``http=``):
  the request head (request line and headers) is capped at ``MAX_HEAD`` bytes in all,
  counted while it arrives, so an oversized head is refused with 431 after at most
  one socket read past the cap instead of being buffered and parsed; a head must be
  complete within ``--header-timeout`` seconds of the connection being ready for it
  (slowloris: 408 and close), and a body within ``--body-timeout`` seconds of its head
  (close). Idle keep-alive connections close after uvicorn's ``timeout_keep_alive``.
  The deadlines are plain floats checked by one periodic sweep per worker, so a
  request pays no timer handle for them. Per worker, at most ``--max-connections`` HTTP
  connections (503) and ``--max-client-connections`` from one address (429) are kept,
  and bodies over ``SMALL_BODY`` reserve their length from ``--max-body-in-flight``
  bytes at their head (503, the body unread, when it would go over); a refusal is
  answered with Retry-After, then the connection's bytes are dropped for ``LINGER``
  seconds (so its client reads the answer, not a reset) and it closes.
- ``Watchdog`` (ASGI middleware, outermost): times each request's server-side work,
  excluding the time it waits on its client (``receive``/``send``) or in the queue of
  expensive requests (``coopload/http/admission.py``), so neither a slow client nor a crowd of
  expensive requests can get a worker killed. A thread kills its own process (SIGKILL) when one
  request has been working for longer than ``--worker-timeout``; uvicorn's supervisor
  then starts a new worker. This covers work that lets other threads run (Python or
  GIL-releasing C code: the supervisor's ping is then answered by another thread and
  never fires); work that holds the GIL starves that thread and the ping alike, and
  the supervisor kills the worker.
- ``SessionWebSocketProtocol`` (uvicorn's sans-I/O WebSocket protocol, passed as ``ws=``):
  WebSocket /v1/sessions served in the socket's read callback (``SessionChannel``: the
  frames of one read are one batch, answered before the next read); other WebSocket paths go
  to the app as usual.
- ``Supervisor``: uvicorn's process supervisor, which does not judge a worker by the ping
  deadline while it is still starting (up to ``STARTUP_TIMEOUT``).
- ``create_app()``: the factory ``coopload serve`` runs (``coopload.http.app.create_app`` inside
  the watchdog). With ``COOPLOAD_TEST_SLOW_MS`` set, and only then, it also mounts
  ``GET /_test/slow``, which computes in Python for that long: the end-to-end tests'
  stuck request.
"""

from __future__ import annotations

import faulthandler
import gc
import logging
import math
import os
import signal
import sys
import threading
import time
from urllib.parse import unquote

import httptools
from uvicorn.config import STARTUP_FAILURE
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from uvicorn.supervisors.multiprocess import Multiprocess, Process
from websockets.frames import Opcode
from websockets.http11 import Request

from coopload import settings

from coopload.http import metrics, readiness
from coopload.http.admission import MAX_BODY_IN_FLIGHT, MAX_CLIENT_CONNECTIONS, MAX_CONNECTIONS, WATCH_KEY
from coopload.http.routes import sessions
from coopload.http.security import (
    BODY_TIMEOUT,
    HEADER_TIMEOUT,
    MAX_BODY,
    MAX_HEAD,
    WORKER_TIMEOUT_ENV,
    accepted_subprotocol,
    edge_settings,
    error_body,
    handshake_refusal,
    token_digest,
    tokens_from_env,
)

TEST_SLOW_ENV = settings.TEST_SLOW_MS
TEST_SLOW_PATH = "/_test/slow"

log = logging.getLogger("uvicorn.error")
_now = time.monotonic


class _HeadTooLarge(Exception):
    pass


class _Refused(Exception):
    """A request refused from its head (its body would go over the worker's in-flight budget)."""


#: bodies up to this size are never refused for the budget (uvicorn buffers this much per connection
#: anyway): small requests are served while large bodies fill it; the connection caps bound them
SMALL_BODY = 64 << 10
LINGER = 1.0  # [s] a refused connection's further bytes are read and dropped this long, then it closes
_REASONS = {408: b"Request Timeout", 429: b"Too Many Requests", 431: b"Request Header Fields Too Large",
            503: b"Service Unavailable"}


class _Limits:
    """One worker's connection and body counts (on uvicorn's per-worker ServerState)."""

    def __init__(self):
        self.connections = 0  # admitted HTTP connections
        self.per_client: dict = {}  # client address -> admitted connections
        self.body_bytes = 0  # reserved body bytes of requests not yet answered


def _sweep(loop, connections, period: float) -> None:
    now = _now()
    for proto in tuple(connections):
        if getattr(proto, "read_deadline", math.inf) < now:
            proto.read_timed_out()
    loop.call_later(period, _sweep, loop, connections, period)


class BoundedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a cap on the request head and read deadlines.
    Settings come from the uvicorn Config (``coopload_max_head``, ``coopload_header_timeout``,
    ``coopload_body_timeout``), which travels to the spawned workers."""

    def __init__(self, config, server_state, app_state, _loop=None):
        super().__init__(config, server_state, app_state, _loop)
        self.max_head = int(getattr(config, "coopload_max_head", MAX_HEAD))
        self.header_timeout = float(getattr(config, "coopload_header_timeout", HEADER_TIMEOUT))
        self.body_timeout = float(getattr(config, "coopload_body_timeout", BODY_TIMEOUT))
        self.read_deadline = math.inf
        self._head_done = False  # the current request's head has been parsed
        self._head_bytes = 0  # bytes of the current head in earlier reads
        self._chunk = 0  # size of the read being parsed
        self._message_ended = False  # a message ended inside the read being parsed
        self.max_connections = int(getattr(config, "coopload_max_connections", MAX_CONNECTIONS))
        self.max_per_client = int(getattr(config, "coopload_max_client_connections", MAX_CLIENT_CONNECTIONS))
        self.max_body_bytes = int(getattr(config, "coopload_max_body_in_flight", MAX_BODY_IN_FLIGHT))
        self._peer = None  # the client address this connection is counted under; None: not counted
        self._reserved: list[int] = []  # per request not yet answered: body bytes reserved
        self._received = 0  # body bytes of the current request so far
        self._refused = False  # answered with a refusal: further bytes are dropped
        if not getattr(server_state, "coopload_sweep", False):  # one sweep per worker
            server_state.coopload_sweep = True
            server_state.coopload_limits = _Limits()
            period = max(0.05, min(1.0, self.header_timeout / 4, self.body_timeout / 4))
            self.loop.call_later(period, _sweep, self.loop, server_state.connections, period)
        self.limits: _Limits = server_state.coopload_limits

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self.read_deadline = _now() + self.header_timeout
        limits, peer = self.limits, self.client[0] if self.client else ""
        if self.max_connections and limits.connections >= self.max_connections:
            return self._refuse(503, f"this worker has {limits.connections} connections open, its most "
                                     f"(--max-connections {self.max_connections}); retry later")
        held = limits.per_client.get(peer, 0)
        if self.max_per_client and held >= self.max_per_client:
            return self._refuse(429, f"this client address has {held} connections open to this worker, its "
                                     f"most (--max-client-connections {self.max_per_client}); retry later")
        limits.connections += 1
        limits.per_client[peer] = held + 1
        self._peer = peer

    def _uncount(self) -> None:
        limits, peer = self.limits, self._peer
        if peer is not None:
            self._peer = None
            limits.connections -= 1
            left = limits.per_client.pop(peer) - 1
            if left:
                limits.per_client[peer] = left
        limits.body_bytes -= sum(self._reserved)
        self._reserved.clear()

    def connection_lost(self, exc) -> None:
        self._uncount()
        super().connection_lost(exc)

    def shutdown(self) -> None:
        # uvicorn's drain: no new connections, idle ones closed, a request being served finishes
        readiness.start_draining()
        super().shutdown()

    def handle_websocket_upgrade(self) -> None:
        self._uncount()  # WebSocket connections have their own cap (COOPLOAD_MAX_SESSIONS)
        super().handle_websocket_upgrade()

    def data_received(self, data: bytes) -> None:
        # uvicorn's data_received, plus the count of head bytes
        if self._refused:  # read and dropped until the client closes or LINGER ends
            return
        self._unset_keepalive_if_required()
        self._chunk = len(data)
        self._message_ended = False
        try:
            self.parser.feed_data(data)
        except httptools.HttpParserCallbackError as exc:
            if isinstance(exc.__context__, _HeadTooLarge):
                return self._refuse_head()
            if isinstance(exc.__context__, _Refused):
                return self._refuse(503, str(exc.__context__))
            return self._bad_request()
        except httptools.HttpParserError:
            return self._bad_request()
        except httptools.HttpParserUpgrade:
            if self._should_upgrade():
                self.handle_websocket_upgrade()
            else:
                self._unsupported_upgrade_warning()
            return
        if not self._head_done:
            if self._message_ended:  # the read held the end of one message and the start of the next
                return
            self._head_bytes += self._chunk
            if self._head_bytes > self.max_head:
                self._refuse_head()

    def _bad_request(self) -> None:
        msg = "Invalid HTTP request received."
        self.logger.warning(msg)
        self.send_400_response(msg)

    def on_headers_complete(self) -> None:
        if self._head_bytes + self._chunk > self.max_head and self._head_size() > self.max_head:
            raise _HeadTooLarge
        self._head_done = True
        self.read_deadline = _now() + self.body_timeout
        if not (self.parser.should_upgrade() and self._should_upgrade()):
            self._reserve(self._declared_length())
            self._received = 0
        super().on_headers_complete()

    def _declared_length(self) -> int:
        for name, value in self.headers:
            if name.lower() == b"content-length":
                try:
                    return min(int(value), MAX_BODY + 1)  # more is refused (413) unread by the app
                except ValueError:
                    return 0
        return 0

    def _reserve(self, n: int) -> None:
        """Reserve ``n`` body bytes of the worker's in-flight budget for this request, or raise _Refused."""
        limits = self.limits
        if n > SMALL_BODY and self.max_body_bytes and limits.body_bytes + n > self.max_body_bytes:
            raise _Refused(f"this worker is receiving {limits.body_bytes} bytes of request bodies; this one's "
                           f"{n} more would go over its most (--max-body-in-flight {self.max_body_bytes}); "
                           "retry later")
        limits.body_bytes += n
        self._reserved.append(n)

    def on_body(self, body: bytes) -> None:
        self._received += len(body)
        if self._reserved and self._received > self._reserved[-1]:  # chunked, or longer than it said
            extra, limits = self._received - self._reserved[-1], self.limits
            if self._received > SMALL_BODY and self.max_body_bytes and limits.body_bytes + extra > self.max_body_bytes:
                log.warning("A request body over this worker's --max-body-in-flight %d bytes: connection closed",
                            self.max_body_bytes)
                return self.transport.close()
            limits.body_bytes += extra
            self._reserved[-1] = self._received
        super().on_body(body)

    def _head_size(self) -> int:
        # request line and header lines as sent, give or take optional whitespace
        size = len(self.url) + 20  # method, spaces, "HTTP/1.1", line ends
        for name, value in self.headers:
            size += len(name) + len(value) + 4
        return size

    def on_message_complete(self) -> None:
        self._head_done, self._head_bytes, self._message_ended = False, 0, True
        if self.cycle is not None and self.cycle.response_complete:  # answered early (413): next head
            self.read_deadline = _now() + self.header_timeout
        else:
            self.read_deadline = math.inf  # the app has the request now; the watchdog times it
        super().on_message_complete()

    def on_response_complete(self) -> None:
        if self._reserved:  # the oldest request not yet answered is this one: its body is released
            self.limits.body_bytes -= self._reserved.pop(0)
        super().on_response_complete()
        if not self.transport.is_closing():
            self.read_deadline = _now() + self.header_timeout

    def read_timed_out(self) -> None:
        """Called by the sweep when a head or body is late."""
        self.read_deadline = math.inf
        if self.transport.is_closing():
            return
        if self._refused:
            return self.transport.close()
        if not self._head_done and self._head_bytes and self._idle_cycle():
            self._write_error(408, f"the request head was not complete within {self.header_timeout:g} s")
        self.transport.close()

    def _idle_cycle(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _refuse_head(self) -> None:
        self.logger.warning("Request head over %d bytes refused.", self.max_head)
        if self._idle_cycle():  # not in the middle of another response on this connection
            self._write_error(431, f"the request head (request line and headers) is over the "
                                   f"{self.max_head}-byte limit")
        self.read_deadline = math.inf
        self.transport.close()

    def _refuse(self, status: int, message: str) -> None:
        """Answer ``status`` with Retry-After, unread, then drop what the client still sends (so it
        reads the answer rather than a reset) until it closes or LINGER ends."""
        self.logger.warning("Refused: %s", message)
        if self._idle_cycle():
            self._write_error(status, message, field="(server)", retry_after=1)
        self._refused = True
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.read_deadline = _now() + LINGER

    def _write_error(self, status: int, message: str, field: str = "(headers)", retry_after: int | None = None):
        body = error_body(field, message)
        extra = b"retry-after: %d\r\n" % retry_after if retry_after is not None else b""
        self.transport.write(b"".join([
            b"HTTP/1.1 %d %s\r\n" % (status, _REASONS[status]), b"content-type: application/json\r\n",
            b"content-length: %d\r\n" % len(body), extra, b"connection: close\r\n\r\n", body]))


class DrainingWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's sans-I/O WebSocket protocol, with a drain that says to reconnect: on shutdown an
    open WebSocket is closed 1001 with a reason, not 1012 (the ``asgi`` session transport)."""

    def shutdown(self) -> None:
        readiness.start_draining()
        if self.close_sent or not self.handshake_complete or self.initial_response is not None:
            return super().shutdown()
        self.stop_keepalive()
        self.queue.put_nowait({"type": "websocket.disconnect", "code": sessions.CLOSE_GOING_AWAY,
                               "reason": sessions.DRAIN_REASON})
        self.conn.send_close(sessions.CLOSE_GOING_AWAY, sessions.DRAIN_REASON)
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        self.close_timer = self.loop.call_later(self.close_timeout, self.transport.close)


class SessionWebSocketProtocol(DrainingWebSocketProtocol):
    """uvicorn's sans-I/O WebSocket protocol with /v1/sessions served in the read callback: each
    read's complete messages go to the connection's ``SessionChannel`` as one batch and its answers
    are written at once (no ASGI task, queue, read pause or task switch per frame). The token is
    checked as ``Guard`` checks it (``COOPLOAD_TOKEN`` or ``COOPLOAD_TOKEN_FILE``, as ``create_app`` reads them), and so are Host
    and Origin (``security.handshake_refusal``); a refused or over-cap session is accepted and closed
    with its code. While the client does not read its answers, reading pauses (no unbounded write
    buffer). Other WebSocket paths: uvicorn's ASGI hand-off."""

    channel: sessions.SessionChannel | None = None
    _idle_timer = None
    _spin_until = 0.0
    _spinning = False

    def handle_events(self) -> None:
        for event in self.conn.events_received():
            if isinstance(event, Request):
                self.handle_connect(event)
            elif self.channel is None:
                self._to_app(event)
            else:
                self._to_channel(event)
        if self.channel is not None and self._batch:
            messages, self._batch = self._batch, []
            if not self.close_sent and not self.transport.is_closing():
                self._serve(messages)

    def _to_app(self, event) -> None:
        op = event.opcode
        if op is Opcode.TEXT:
            self.handle_text(event)
        elif op is Opcode.BINARY:
            self.handle_bytes(event)
        elif op is Opcode.CONT:
            self.handle_cont(event)
        elif op is Opcode.PING:
            self.handle_ping()
        elif op is Opcode.PONG:
            self.handle_pong(event)
        elif op is Opcode.CLOSE:
            self.handle_close(event)

    def _to_channel(self, event) -> None:
        op = event.opcode
        if op is Opcode.TEXT or op is Opcode.BINARY:
            self.curr_msg_data_type = "text" if op is Opcode.TEXT else "bytes"
            self.frames = [event.data]
        elif op is Opcode.CONT:
            self.frames.append(event.data)
        elif op is Opcode.CLOSE:
            self._batch = []  # the client has stopped reading
            self.handle_close(event)
            return
        else:
            return self._to_app(event)  # pings and pongs as uvicorn answers them
        if event.fin:
            data = self.frames[0] if len(self.frames) == 1 else b"".join(self.frames)
            self.frames = []
            if self.curr_msg_data_type == "text":
                try:
                    data = data.decode()
                except UnicodeDecodeError:
                    self.conn.fail(1007, "a text frame that is not UTF-8")
                    return self.handle_parser_exception()
            self._batch.append(data)

    def handle_connect(self, event: Request) -> None:
        if unquote(event.path.partition("?")[0]) != sessions.PATH:
            return super().handle_connect(event)
        self.request = event
        self.response = self.conn.accept(event)
        self.handshake_initiated = self.handshake_complete = True
        if self.response.status_code != 101:  # not a WebSocket handshake: websockets' answer, then close
            self.close_sent = True
            self.conn.send_response(self.response)
            self.transport.write(b"".join(self.conn.data_to_send()))
            self.transport.close()
            return
        offered = [p.strip() for header in event.headers.get_all("Sec-WebSocket-Protocol") for p in header.split(",")]
        subprotocol = accepted_subprotocol(offered)
        if subprotocol:
            self.response.headers["Sec-WebSocket-Protocol"] = subprotocol
        self.conn.send_response(self.response)
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.start_keepalive()
        self.channel, self._batch = sessions.SessionChannel(), []
        # Host, Origin and token as Guard checks them, then the session caps (worker, client address)
        headers = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in event.headers.raw_items()]
        refused = handshake_refusal(headers, self.server, offered, token_digest(tokens_from_env()), edge_settings())
        if refused is None:
            refused = self.channel.admit(self.client[0] if self.client else None)
        if refused is not None:
            return self._close(*refused)
        self._idle_timeout, self._spin = sessions.idle_timeout(), sessions.spin_seconds()
        self._idle_timer = self.loop.call_later(self._idle_timeout, self._check_idle)

    def _serve(self, messages: list) -> None:
        try:
            frames, close = self.channel.receive(messages)
        except Exception:  # never a traceback to the client
            log.exception("session failed")
            frames, close = [], (sessions.CLOSE_INTERNAL, "internal error; the server log has the details")
        conn = self.conn
        for binary, payload in frames:
            conn.send_binary(payload) if binary else conn.send_text(payload)
        if close is not None:
            return self._close(*close)
        self.transport.write(b"".join(conn.data_to_send()))
        if self._spin:
            self._spin_until = time.perf_counter() + self._spin
            if not self._spinning:
                self._spinning = True
                self.loop.call_soon(self._keep_spinning)

    def _keep_spinning(self) -> None:
        # a ready callback makes the event loop poll without blocking: the loop stays on the CPU
        if time.perf_counter() < self._spin_until and not self.close_sent and not self.transport.is_closing():
            os.sched_yield()  # any other task runnable here (the kernel's network work) goes first
            self.loop.call_soon(self._keep_spinning)
        else:
            self._spinning = False

    def _check_idle(self) -> None:
        self._idle_timer = None
        if self.close_sent or self.transport.is_closing():
            return
        refused = self.channel.idle(time.monotonic(), self._idle_timeout)
        if refused is not None:
            return self._close(*refused)
        self._idle_timer = self.loop.call_later(max(0.01, self.channel.last + self._idle_timeout - time.monotonic()),
                                                self._check_idle)

    def _close(self, code: int, reason: str) -> None:
        if self.close_sent or self.transport.is_closing():
            return
        self.conn.send_close(code, reason)
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        self._end_session(code, reason)
        self.close_timer = self.loop.call_later(self.close_timeout, self.transport.close)

    def shutdown(self) -> None:
        """uvicorn's drain (SIGTERM, or a worker retired by SIGHUP): a session is told to reconnect, 1001
        with a reason (uvicorn's own answer, 1012, would say nothing of where to go); its client's close
        frame, or ``close_timeout``, then ends the connection, within the graceful timeout."""
        if self.channel is None or self.close_sent or self.transport.is_closing():
            return super().shutdown()
        readiness.start_draining()
        self.stop_keepalive()
        self._close(sessions.CLOSE_GOING_AWAY, sessions.DRAIN_REASON)

    def _end_session(self, code: int | None = None, reason: str = "") -> None:
        if self.channel is not None:
            if code is None:  # the client's close (or none: the connection was lost)
                rcvd = self.conn.close_rcvd
                code, reason = (rcvd.code, rcvd.reason) if rcvd is not None else (sessions.CLOSE_LOST, "")
            self.channel.release(code, reason)
        if self._idle_timer is not None:
            self._idle_timer.cancel()
            self._idle_timer = None

    def pause_writing(self) -> None:
        super().pause_writing()
        if self.channel is not None and not self.transport.is_closing():
            self.transport.pause_reading()

    def resume_writing(self) -> None:
        super().resume_writing()
        if self.channel is not None and not self.transport.is_closing():
            self.transport.resume_reading()

    def connection_lost(self, exc: Exception | None) -> None:
        self._end_session()
        super().connection_lost(exc)


class Watchdog:
    """Kills this worker process when one request has been working longer than ``timeout``
    seconds (time spent waiting on the client excluded); the supervisor replaces it."""

    def __init__(self, app, timeout: float, period: float | None = None):
        self.app = app
        self.timeout = float(timeout)
        self.period = period or max(0.05, min(0.5, self.timeout / 4))
        self.busy: dict[int, list] = {}  # id -> [start of the current working stretch or None, method, path]
        self._thread: threading.Thread | None = None

    def _start(self) -> None:
        self._thread = threading.Thread(target=self._watch, name="coopload-watchdog", daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        while True:
            time.sleep(self.period)
            try:
                now = _now()
                for entry in list(self.busy.values()):
                    start = entry[0]
                    if start is not None and now - start > self.timeout:
                        self._kill(entry, now - start)
            except Exception:  # keep watching
                log.exception("watchdog")

    def _kill(self, entry: list, elapsed: float) -> None:
        log.error("watchdog: %s %s has been working for %.1f s, over --worker-timeout %g s: killing worker "
                  "process %d so that the supervisor starts a new one; its threads' stacks follow",
                  entry[1], entry[2], elapsed, self.timeout, os.getpid())
        try:
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        except (OSError, ValueError, AttributeError):  # no usable stderr
            pass
        for handler in logging.getLogger().handlers + log.handlers:
            handler.flush()
        os.kill(os.getpid(), signal.SIGKILL)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if self._thread is None:
            self._start()
        entry = [_now(), scope["method"], scope["path"]]
        key = id(entry)
        busy = self.busy
        busy[key] = entry
        scope[WATCH_KEY] = entry  # admission (coopload/http/admission.py) stops the clock while the request is queued

        async def timed_receive():
            entry[0] = None
            try:
                return await receive()
            finally:
                entry[0] = _now()

        async def timed_send(message):
            entry[0] = None
            try:
                return await send(message)
            finally:
                entry[0] = _now()

        try:
            return await self.app(scope, timed_receive, timed_send)
        finally:
            del busy[key]


#: [s] a worker that has not finished starting (imports, the app, the robot library) is given this long
#: before the ping deadline (--worker-timeout) applies to it: a loaded machine can take longer to start it
STARTUP_TIMEOUT = 120.0


class Supervisor(Multiprocess):
    """uvicorn's process supervisor, with a start-up grace: a worker still starting is pinged without a
    deadline (one ping at a time, so no stale answers pile up) until it answers that it serves, or until
    ``STARTUP_TIMEOUT``; after that, as uvicorn does, a worker that does not answer within
    ``--worker-timeout`` is killed and replaced."""

    def __init__(self, config, sockets, startup_timeout: float = STARTUP_TIMEOUT):
        super().__init__(config, sockets)
        self.startup_timeout = float(startup_timeout)
        self._starting: dict = {}  # Process -> [when first seen, a ping is outstanding]
        self._seen: set = set()

    def _still_starting(self, process, now: float) -> bool:
        if process not in self._seen:
            self._seen.add(process)
            self._starting[process] = [now, False]
        state = self._starting.get(process)
        if state is None:
            return False
        try:
            if not state[1]:
                process.parent_conn.send(b"ping")
                state[1] = True
            if process.parent_conn.poll(0):
                state[1] = False
                if process.parent_conn.recv():  # serving
                    del self._starting[process]
                    return False
        except (OSError, EOFError):
            del self._starting[process]
            return False
        if process.process.is_alive() and now - state[0] < self.startup_timeout:
            return True
        del self._starting[process]
        return False

    def keep_subprocess_alive(self) -> None:
        if self.should_exit.is_set():
            return
        now = _now()
        for idx, process in enumerate(self.processes):
            if self._still_starting(process, now) or process.is_alive(timeout=self.config.timeout_worker_healthcheck):
                continue
            self._seen.discard(process)
            process.kill()  # hung or dead: uvicorn's own handling from here
            process.join()
            metrics.process_dead(process.pid)
            if process.exitcode == STARTUP_FAILURE:
                log.error("Child process [%s] failed to start, stopping the parent process.", process.pid)
                self.should_exit.set()
                return
            if self.should_exit.is_set():
                return
            log.info("Child process [%s] died", process.pid)
            metrics.RESTARTS.inc()
            process = Process(self.config, self.sockets)
            process.start()
            self.processes[idx] = process
        self._note_workers()

    def restart_all(self) -> None:
        old = [p.pid for p in self.processes]
        super().restart_all()
        for p in self.processes:
            if p.pid not in old:  # serving already (uvicorn waited for it): not judged as starting
                self._seen.add(p)
        for pid in set(old) - {p.pid for p in self.processes}:
            metrics.process_dead(pid)
        self._note_workers()

    _noted = None

    def _note_workers(self) -> None:
        """``workers.json`` for /readyz (coopload/http/readiness.py), when the count serving changes."""
        path = os.environ.get(metrics.MULTIPROC_ENV)
        serving = sum(1 for p in self.processes if p not in self._starting and p.process.is_alive())
        note = (len(self.processes), serving)
        if path and note != self._noted:
            try:
                readiness.write_workers(path, *note)
                self._noted = note
            except OSError:
                log.exception("cannot write the workers' note for /readyz")


class SlowRoute:
    """``GET /_test/slow``: computes in Python (the GIL is released between bytecodes, so
    other threads run) for ``seconds``, then answers. Mounted only under ``COOPLOAD_TEST_SLOW_MS``."""

    def __init__(self, app, seconds: float):
        self.app, self.seconds = app, float(seconds)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] != TEST_SLOW_PATH:
            return await self.app(scope, receive, send)
        end, spins = _now() + self.seconds, 0
        while _now() < end:
            spins += 1
        body = b'{"status": "done", "spins": %d}' % spins
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]})
        await send({"type": "http.response.body", "body": body})


def create_app():
    """The app ``coopload serve`` runs in each worker (a uvicorn factory)."""
    from coopload.http.app import create_app as make_app

    app = make_app()
    slow_ms = settings.get(TEST_SLOW_ENV)
    if slow_ms:
        log.warning("%s is set: serving the test route GET %s (%s ms of computing)", TEST_SLOW_ENV,
                    TEST_SLOW_PATH, slow_ms)
        app = SlowRoute(app, float(slow_ms) / 1e3)
    timeout = settings.get(WORKER_TIMEOUT_ENV)
    app = Watchdog(app, timeout) if timeout > 0 else app
    # The worker's start-up objects (the app, the solvers, the robot library) never become garbage:
    # kept out of the collector, its full collections stay short for the sessions' 1 ms ticks.
    gc.collect()
    gc.freeze()
    return app

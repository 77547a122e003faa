"""WebSocket /v1/sessions: streaming control sessions (``coopload.streaming.session.Session``).

Protocol (every frame one JSON object in a text frame, or one msgpack map in a binary frame):

1. Connect. With ``COOPLOAD_TOKEN`` set the token goes in ``Authorization: Bearer <token>`` or,
   from a browser, as a subprotocol: ``new WebSocket(url, ["coopload.v1", "bearer." + token])``;
   a missing or wrong one is accepted and closed at once with 4401 (a browser sees the code).
2. ``{"type": "open", ...SessionOpen}`` -> ``{"type": "opened", "session", "encoding", ...}``.
   ``encoding`` ('json' or 'msgpack') sets the frames after it. A bad open gets an error frame
   and may be sent again.
3. ``{"type": "tick", ...SessionTick}`` -> ``{"type": "result", ...}`` (``TickResult.to_dict``),
   or ``{"type": "error", "seq", "detail": [{"field", "message"}]}`` for a bad tick; the
   session stays usable.
4. ``{"type": "close"}`` (or closing the socket) ends it (close code 1000).
5. Resume (``coopload.http.session_resume``): ``{"type": "checkpoint"}`` during a session gets a
   signed resume token (after the tick's answer); ``{"type": "resume", "open", "token", "replay"}``
   as the first frame of a new connection, on any replica with the same key, opens the session with
   that state and steps the replayed ticks.

Load: the frames that arrived together are taken as one batch; only the newest tick of a batch
is stepped, and its answer says in ``skipped`` how many earlier ones it replaced (unanswered).
A client sending faster than it is served so never builds a queue: latency stays one step. The
observers integrate over the whole time since the last tick served (dt from the ticks' ``t``:
the newest sample's torque held over the gap), so their integral stays consistent and r still
tends to tau_ext.

Two transports run this one protocol (``SessionChannel``): ``coopload serve`` steps the session in
the socket's read callback itself (``coopload.http.server.SessionWebSocketProtocol``: no ASGI task, queue,
read pause or task switch per frame, which at 1 kHz are a large part of a round trip); the ASGI
route below serves the same protocol under any other ASGI server. Nothing is logged per frame,
and permessage-deflate is off (coopload/cli/serve.py). A worker that sleeps between ticks wakes up slower
(caches and, on a VM, the virtual CPU go cold): ``COOPLOAD_SESSION_SPIN_US`` > 0 makes the event
loop busy-poll that long after each answer (yielding the core to any other runnable task on each
turn, so the kernel's network work is not held up), for a session on a core of its own: it keeps
one core busy while the session streams. ``coopload serve``'s transport only.

Close codes: 1000 normal; 1009 frame over ``MAX_FRAME`` bytes; 1011 internal error;
4400 a Host that is not the service's, 4403 a page on another origin (coopload/http/security.py); 4401
missing or wrong token (or several Authorization headers); 4408 idle for ``COOPLOAD_SESSION_IDLE_S``
seconds (default 30) with no frame; 4429 this worker already serves ``COOPLOAD_MAX_SESSIONS``
sessions (default 16), or this client address ``COOPLOAD_MAX_SESSIONS_PER_CLIENT`` of them (default
8, so one peer cannot take every slot); the reason says which.

Frames are strict: a binary frame is exactly one msgpack map (no bytes after it), and fields take
only their JSON types (an int where a float is expected; never a bool or a string for a number).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time

import msgpack
import orjson
import ormsgpack
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from coopload.service import allocate as service
from coopload import settings
from coopload.streaming import ticks
from coopload.streaming.session import Session, SessionError
from coopload.http import session_resume as resume_frames

from coopload.http import metrics
from coopload.http.logs import SESSION_LOGGER
from coopload.http.security import (
    CLOSE_BAD_HOST,
    CLOSE_FORBIDDEN_ORIGIN,
    CLOSE_UNAUTHORIZED,
    MAX_FRAME,
    MAX_SESSIONS_PER_CLIENT_ENV,
    accepted_subprotocol,
    edge_settings,
)

log = logging.getLogger("coopload.api")
session_log = logging.getLogger(SESSION_LOGGER)
router = APIRouter()

PATH = "/v1/sessions"
IDLE_ENV, MAX_SESSIONS_ENV = settings.SESSION_IDLE_S, settings.MAX_SESSIONS  # coopload/settings.py
SPIN_ENV = settings.SESSION_SPIN_US  # busy-poll after each answer [us]; 0 (default): off
IDLE_TIMEOUT = settings.SETTINGS[IDLE_ENV].default  # [s]
MAX_SESSIONS = settings.SETTINGS[MAX_SESSIONS_ENV].default  # per worker process
CLOSE_NORMAL, CLOSE_TOO_BIG, CLOSE_INTERNAL = 1000, 1009, 1011
CLOSE_GOING_AWAY, CLOSE_LOST = 1001, 1006  # the server drains (SIGTERM, SIGHUP); no close frame
DRAIN_REASON = "the server is shutting down: reconnect"
CLOSE_IDLE, CLOSE_TOO_MANY = 4408, 4429  # CLOSE_UNAUTHORIZED (4401): coopload/http/security.py
#: Every close code a session can end with, and why.
CLOSE_CODES = {CLOSE_NORMAL: "closed by the client", CLOSE_GOING_AWAY: "the server is shutting down or restarting "
               "its workers (SIGTERM, SIGHUP): reconnect", CLOSE_TOO_BIG: f"a frame over {MAX_FRAME} bytes",
               CLOSE_INTERNAL: "internal error", CLOSE_UNAUTHORIZED: "missing or wrong token (coopload/http/security.py)",
               CLOSE_BAD_HOST: "a Host that is not the service's (coopload/http/security.py)",
               CLOSE_FORBIDDEN_ORIGIN: "a page on an origin that is not allowed (coopload/http/security.py)",
               CLOSE_IDLE: "idle for the idle timeout",
               CLOSE_TOO_MANY: "the worker's session cap, or the client address's, is reached"}

_active = 0  # sessions open on this worker
_per_client: dict[str, int] = {}  # client address -> sessions it holds on this worker
_ids = itertools.count(1)
_JSON_NUMPY, _MSGPACK_NUMPY = orjson.OPT_SERIALIZE_NUMPY, ormsgpack.OPT_SERIALIZE_NUMPY  # result frames


def idle_timeout() -> float:
    """[s] a session may go without a frame (``COOPLOAD_SESSION_IDLE_S``)."""
    return settings.get(IDLE_ENV)


def spin_seconds() -> float:
    """[s] to busy-poll after each answer (``COOPLOAD_SESSION_SPIN_US``); 0: none."""
    return settings.get(SPIN_ENV) * 1e-6


def _error(detail: list[dict], seq=None) -> dict:
    return {"type": "error", "seq": seq, "detail": detail}


def _errors(exc: service.RequestError) -> list[dict]:
    return getattr(exc, "errors", None) or [{"field": exc.field, "message": exc.message}]


_NOT_OBJECT = [{"field": "(frame)", "message": "a tick is an object"}]
_OPEN_FIRST = [{"field": "type", "message": "the first frame opens the session: "
                "{\"type\": \"open\", \"arms\": [...], ...}"}]


class SessionChannel:
    """One connection's session protocol without its transport: messages in, frames out.

    ``admit()`` first (the worker's session cap), then ``receive(messages)`` with the data
    messages that arrived together, in order (``str``: a text frame, ``bytes``: a binary one).
    It returns ``(frames, close)``: the frames to send, each ``(binary, payload bytes)``, and
    ``None`` or the ``(code, reason)`` to close with after them. ``release()`` when the
    connection is gone. Not thread-safe: one transport callback at a time."""

    def __init__(self):
        self.session: Session | None = None
        self.binary = False  # the answers' encoding: msgpack (binary) or JSON (text)
        self.last = time.monotonic()  # when the last message came [s, monotonic]
        self._admitted = False
        self._client: str | None = None
        self.id: int | None = None  # the session's number on this worker, once opened
        self.late = self.skipped = 0  # ticks over their period; ticks replaced unanswered
        self._opened_at = time.monotonic()

    def admit(self, client: str | None = None) -> tuple[int, str] | None:
        """Take one of this worker's session slots for ``client`` (its address; None: not
        counted per client); (4429, reason) when none is left, or that address holds its cap."""
        global _active
        cap = settings.get(MAX_SESSIONS_ENV)
        per_client = edge_settings().max_sessions_per_client
        if client is not None and _per_client.get(client, 0) >= per_client:
            return (CLOSE_TOO_MANY,
                    f"this client holds {per_client} sessions on this worker ({MAX_SESSIONS_PER_CLIENT_ENV})")
        if _active >= cap:
            return CLOSE_TOO_MANY, f"this worker serves {cap} sessions already; retry later"
        _active += 1
        if client is not None:
            _per_client[client] = _per_client.get(client, 0) + 1
        self._admitted, self._client = True, client
        metrics.SESSIONS_OPEN.inc()
        return None

    def release(self, code: int = CLOSE_LOST, reason: str = "") -> None:
        """The connection is gone (``code``: its close code): the slot back, the close counted and logged."""
        global _active
        if self._admitted:
            self._admitted = False
            _active -= 1
            metrics.SESSIONS_OPEN.dec()
            metrics.SESSIONS_CLOSED.labels(str(code)).inc()
            ticks = self.session.ticks if self.session is not None else 0
            if self.session is not None and self.session.recorder is not None:
                self.session.recorder.close(wait=False)  # the writer thread finishes the file
            session_log.info("session closed", extra={
                "session": self.id, "close_code": code, "close_reason": reason, "ticks": ticks,
                "late_ticks": self.late, "skipped_ticks": self.skipped, "client": self._client,
                "duration_s": round(time.monotonic() - self._opened_at, 3)})
            client = self._client
            if client is not None:
                left = _per_client.pop(client) - 1
                if left:
                    _per_client[client] = left

    def idle(self, now: float, timeout: float) -> tuple[int, str] | None:
        """(4408, reason) when no message came for ``timeout`` seconds before ``now``."""
        if now - self.last >= timeout:
            return CLOSE_IDLE, f"no frame for {timeout:g} s"
        return None

    def encode(self, frame: dict) -> tuple[bool, bytes]:
        if self.binary:
            return True, ormsgpack.packb(frame, option=_MSGPACK_NUMPY)
        return False, orjson.dumps(frame, option=_JSON_NUMPY)

    def receive(self, messages: list) -> tuple[list, tuple[int, str] | None]:
        self.last = time.monotonic()
        out = []
        for i, message in enumerate(messages):
            close = _close_for(message)
            if close is not None:
                return out, close
            if self.session is None:  # opens are taken in order
                out.append(self.encode(self._open(message)))
                continue
            ticks, checkpoints = _split_checkpoints(messages[i:])  # resume tokens: after the tick's answer
            later = ticks[1:]  # the newest tick is served; a close among them ends the session
            close = next((c for c in map(_close_for, later) if c is not None), None)
            if close is not None:
                return out, close
            if ticks:
                out.append(self.encode(self._tick(ticks[-1], len(later))))
            if checkpoints:
                out.append(self.encode(resume_frames.checkpoint(self.session)))
            break
        return out, None

    def _open(self, message) -> dict:
        payload = _decode(message)
        resumed = None
        try:
            if isinstance(payload, _BadMsgpack):
                raise SessionError(payload.errors)
            if payload is _RAW:
                session = Session(message)  # pydantic names the field (a JSON NaN included)
            elif isinstance(payload, dict) and payload.get("type") == "resume":
                session, resumed = resume_frames.reopen(payload)
            elif not isinstance(payload, dict) or payload.get("type", "open") != "open":
                raise SessionError(_OPEN_FIRST)
            else:
                session = Session(payload)
        except (SessionError, service.RequestError) as exc:
            return _error(_errors(exc))
        sid = next(_ids)
        recorded = self._record(session, sid) if session.spec.record else {}
        if "error" in recorded:
            return recorded["error"]
        self.session, self.id = session, sid
        self.binary = session.spec.encoding == "msgpack"
        session_log.info("session opened", extra={"session": self.id, "client": self._client,
                                                  "arms": len(session.names), "method": session.request.method,
                                                  "encoding": session.spec.encoding})
        opened = {"type": "opened", "session": self.id, "encoding": session.spec.encoding,
                  "idle_timeout_s": idle_timeout(), "max_frame_bytes": MAX_FRAME, **session.describe(), **recorded}
        if resumed is not None:
            opened["resumed"] = resumed
        return opened

    @staticmethod
    def _record(session: Session, sid: int) -> dict:
        """{"record": {path, max_bytes}} of a new record of ``session`` (coopload/streaming/record.py), or
        {"error": frame} when the service cannot write one."""
        from coopload.streaming import record

        try:
            rec = record.service_record(session, sid)
        except ImportError as exc:  # an install without the record extra
            return {"error": _error([{"field": "record", "message": f"this service cannot record ({exc.name} is "
                                      "not installed: pip install 'coopload[record]')"}])}
        except OSError as exc:
            log.warning("session record refused: %s", exc)
            return {"error": _error([{"field": "record", "message": "the service cannot write its recordings "
                                      f"folder ({exc.strerror or type(exc).__name__}); open without record"}])}
        return {"record": {"path": rec.path, "max_bytes": rec.limit}}

    def _tick(self, message, skipped: int) -> dict:
        seq = None
        try:
            try:  # the typed decoder, straight from the frame's bytes
                tick = ticks.from_json(message) if isinstance(message, str) else ticks.from_msgpack(message)
            except ticks.Refused:  # the error path: the document, for its seq and the fields' names
                tick = _decode(message)
                seq = tick.get("seq") if isinstance(tick, dict) else None
                if isinstance(tick, _BadMsgpack):
                    raise SessionError(tick.errors) from None
                if tick is _RAW:
                    tick = message  # the model names the field (a JSON NaN included)
                elif not isinstance(tick, dict):
                    raise SessionError(_NOT_OBJECT) from None
            seq = tick.seq if type(tick) is ticks.TickFrame else seq
            session = self.session
            last_t = session.last_t
            result = session.step(tick, skipped)
            late = last_t is not None and result.compute_us * 1e-6 > result.t - last_t
            self.late += late
            self.skipped += skipped
            metrics.tick(result.status, late, skipped)
            return result.to_frame()
        except (SessionError, service.RequestError) as exc:
            return _error(_errors(exc), seq if type(seq) is int else None)


_RAW = object()  # a text frame that is not JSON: the model's parser names the problem


class _BadMsgpack:
    """A binary frame that is not exactly one msgpack document: the error frame's detail."""

    def __init__(self, message: str = "a binary frame is one msgpack map; this one is not valid msgpack"):
        self.errors = [{"field": "(frame)", "message": message}]


def _decode(message):
    """A message's document, _RAW or a _BadMsgpack. Binary frames are read by msgpack's unpackb,
    which, unlike ormsgpack's, refuses bytes after the document."""
    try:
        if isinstance(message, str):
            return orjson.loads(message)
        return msgpack.unpackb(message)
    except msgpack.ExtraData as exc:
        return _BadMsgpack(f"a binary frame is one msgpack map; this one has {len(exc.extra)} bytes after it")
    except (orjson.JSONDecodeError, TypeError, ValueError):  # msgpack's errors are ValueErrors
        return _RAW if isinstance(message, str) else _BadMsgpack()


def _split_checkpoints(messages: list) -> tuple[list, list]:
    """(the other messages, the {"type": "checkpoint"} ones): a tick never holds the word."""
    if not any((b"checkpoint" if isinstance(m, (bytes, bytearray)) else "checkpoint") in m for m in messages):
        return messages, []
    marks = [resume_frames.is_checkpoint(_decode(m)) for m in messages]
    return [m for m, c in zip(messages, marks) if not c], [m for m, c in zip(messages, marks) if c]


def _close_for(message) -> tuple[int, str] | None:
    """(1009, reason) for a message over MAX_FRAME, (1000, "") for {"type": "close"}, else None."""
    if len(message) > MAX_FRAME:  # the protocol's own cap catches these first under coopload serve
        return CLOSE_TOO_BIG, f"frame of {len(message)} bytes is over the {MAX_FRAME}-byte limit"
    # a tick never holds the word, so only such messages are decoded here
    if (b"close" if isinstance(message, (bytes, bytearray)) else "close") not in message:
        return None
    doc = _decode(message)
    return (CLOSE_NORMAL, "") if isinstance(doc, dict) and doc.get("type") == "close" else None


@router.websocket(PATH)
async def sessions(ws: WebSocket):
    """The ASGI transport of ``SessionChannel``, for other ASGI servers (``coopload serve`` runs
    api.server's). A reader task gathers the messages that come while a step runs, so a batch is
    whatever arrived since the last one, as in the read callback. No busy-polling here."""
    await ws.accept(subprotocol=accepted_subprotocol(ws.scope.get("subprotocols")))
    channel = SessionChannel()  # Host, Origin and token: checked by Guard before this
    refused = channel.admit(ws.client.host if ws.client else None)
    if refused is not None:
        await ws.close(*refused)
        return
    batch: list = []
    ready = asyncio.Event()
    gone, lost = False, CLOSE_LOST

    async def read():
        nonlocal gone, lost
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    lost = msg.get("code", CLOSE_LOST)
                    break
                data = msg.get("bytes")
                batch.append(data if data is not None else msg.get("text") or "")
                ready.set()
        except Exception:  # the socket went away under us
            pass
        gone = True
        ready.set()

    reader = asyncio.ensure_future(read())
    timeout = idle_timeout()
    code, reason = CLOSE_NORMAL, ""
    try:
        while True:
            try:
                await asyncio.wait_for(ready.wait(), max(0.01, timeout - (time.monotonic() - channel.last)))
            except asyncio.TimeoutError:
                refused = channel.idle(time.monotonic(), timeout)
                if refused is not None:
                    code, reason = refused
                    break
                continue
            ready.clear()
            messages, batch[:] = batch[:], []
            frames, close = channel.receive(messages)
            for binary, payload in frames:
                await ws.send_bytes(payload) if binary else await ws.send_text(payload.decode())
            if close is not None:
                code, reason = close
                break
            if gone:
                return
    except WebSocketDisconnect:  # gone while we answered
        return
    except Exception:  # never a traceback to the client
        log.exception("session failed")
        code, reason = CLOSE_INTERNAL, "internal error; the server log has the details"
    finally:
        channel.release(lost if gone else code, "" if gone else reason)
        reader.cancel()
    try:
        await ws.close(code, reason)
    except Exception:  # already gone
        pass

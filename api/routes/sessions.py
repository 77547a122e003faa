"""WebSocket /v1/sessions: streaming control sessions (``allocator.session.Session``).

Protocol (every frame one JSON object in a text frame, or one msgpack map in a binary frame):

1. Connect. With ``COOPLOAD_TOKEN`` set the token goes in ``Authorization: Bearer <token>`` or,
   from a browser, as a subprotocol: ``new WebSocket(url, ["coopload.v1", "bearer." + token])``
   (``api/security.py`` checks it before this route runs; a wrong one is closed with 4401).
2. ``{"type": "open", ...SessionOpen}`` -> ``{"type": "opened", "session", "encoding", ...}``.
   ``encoding`` ('json' or 'msgpack') sets the frames after it. A bad open gets an error frame
   and may be sent again.
3. ``{"type": "tick", ...SessionTick}`` -> ``{"type": "result", ...}`` (``TickResult.to_dict``),
   or ``{"type": "error", "seq", "detail": [{"field", "message"}]}`` for a bad tick; the
   session stays usable.
4. ``{"type": "close"}`` (or closing the socket) ends it (close code 1000).

Load: a reader task takes frames off the socket as they come and keeps only the newest
tick not yet served; the next step serves that one and says in ``skipped`` how many it
replaced (unanswered). A client sending faster than it is served so never builds a
queue: latency stays one step. The observers integrate over the whole time since the
last tick served (dt from the ticks' ``t``: the newest sample's torque held over the gap),
so their integral stays consistent and r still tends to tau_ext.

Latency: the step runs inline in the event loop (no thread pool: it is far shorter than a tick),
nothing is logged per frame, and permessage-deflate is off (api/cli.py). A worker that sleeps
between ticks wakes up slower (caches and, on a VM, the virtual CPU go cold):
``COOPLOAD_SESSION_SPIN_US`` > 0 makes the loop busy-poll that long after each answer, for a
session on a dedicated core (it keeps one core busy while the session streams).

Close codes: 1000 normal; 1009 frame over ``MAX_FRAME`` bytes; 1011 internal error;
4401 missing or wrong token; 4408 idle for ``COOPLOAD_SESSION_IDLE_S`` seconds (default
30) with no frame; 4429 this worker already serves ``COOPLOAD_MAX_SESSIONS`` sessions
(default 16).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import os
import time

import orjson
import ormsgpack
from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from allocator import service
from allocator.session import Session, SessionError

from ..security import CLOSE_UNAUTHORIZED, MAX_FRAME, SUBPROTOCOL

log = logging.getLogger("coopload.api")
router = APIRouter()

PATH = "/v1/sessions"
IDLE_ENV, MAX_SESSIONS_ENV = "COOPLOAD_SESSION_IDLE_S", "COOPLOAD_MAX_SESSIONS"
SPIN_ENV = "COOPLOAD_SESSION_SPIN_US"  # busy-poll after each answer [us]; 0 (default): off
IDLE_TIMEOUT = 30.0  # [s]
MAX_SESSIONS = 16  # per worker process
CLOSE_NORMAL, CLOSE_TOO_BIG, CLOSE_INTERNAL = 1000, 1009, 1011
CLOSE_IDLE, CLOSE_TOO_MANY = 4408, 4429  # CLOSE_UNAUTHORIZED (4401): api/security.py
#: Every close code a session can end with, and why.
CLOSE_CODES = {CLOSE_NORMAL: "closed by the client", CLOSE_TOO_BIG: f"a frame over {MAX_FRAME} bytes",
               CLOSE_INTERNAL: "internal error", CLOSE_UNAUTHORIZED: "missing or wrong token (api/security.py)",
               CLOSE_IDLE: "idle for the idle timeout", CLOSE_TOO_MANY: "the worker's session cap is reached"}

_active = 0  # sessions open on this worker
_ids = itertools.count(1)


def _setting(name: str, default: float) -> float:
    try:
        value = float(os.environ.get(name) or default)
    except ValueError:
        return default
    return value if value > 0 else default


class _Frames:
    """The reader side: frames off the socket, the newest unserved tick kept."""

    def __init__(self, ws: WebSocket):
        self.receive = ws.receive
        self.pending = None  # (kind, payload): kind 'frame', 'raw' (undecodable), 'big', 'closed'
        self.replaced = 0
        self.closed = False
        self.last = time.monotonic()
        self.ready = asyncio.Event()

    async def run(self):
        receive = self.receive
        try:
            while True:
                msg = await receive()
                self.last = time.monotonic()
                if msg["type"] == "websocket.disconnect":
                    self.closed = True
                    self._put(("closed", None), urgent=True)
                    return
                data = msg.get("bytes")
                binary = data is not None
                if not binary:
                    data = msg.get("text") or ""
                if len(data) > MAX_FRAME:
                    self._put(("big", len(data)))
                    return
                try:
                    obj = ormsgpack.unpackb(data) if binary else orjson.loads(data)
                except (orjson.JSONDecodeError, ormsgpack.MsgpackDecodeError, TypeError, ValueError):
                    # JSON text goes to pydantic's parser, which names the field of a NaN or Infinity
                    self._put(("raw", _NOT_MSGPACK if binary else data))
                    continue
                if isinstance(obj, dict) and obj.get("type") == "close":
                    self._put(("closed", None), urgent=True)
                    return
                self._put(("frame", obj))
        except Exception:  # the socket went away under us
            self._put(("closed", None), urgent=True)

    def _put(self, item, urgent: bool = False):
        if self.pending is not None and self.pending[0] in ("frame", "raw") and not urgent and item[0] in ("frame", "raw"):
            self.replaced += 1
        self.pending = item
        self.ready.set()

    def take(self):
        item, skipped = self.pending, self.replaced
        self.pending, self.replaced = None, 0
        self.ready.clear()
        return item, skipped


_JSON_NUMPY, _MSGPACK_NUMPY = orjson.OPT_SERIALIZE_NUMPY, ormsgpack.OPT_SERIALIZE_NUMPY  # result frames
_NOT_MSGPACK = object()  # a binary frame that msgpack could not read


def _not_msgpack() -> SessionError:
    return SessionError([{"field": "(frame)", "message": "a binary frame is one msgpack map; this one is not "
                          "valid msgpack"}])


def _error(detail: list[dict], seq=None) -> dict:
    return {"type": "error", "seq": seq, "detail": detail}


@router.websocket(PATH)
async def sessions(ws: WebSocket):
    global _active
    offered = ws.scope.get("subprotocols") or []
    await ws.accept(subprotocol=SUBPROTOCOL if SUBPROTOCOL in offered else None)
    cap = int(_setting(MAX_SESSIONS_ENV, MAX_SESSIONS))
    if _active >= cap:
        await ws.close(CLOSE_TOO_MANY, f"this worker serves {cap} sessions already; retry later")
        return
    _active += 1
    idle = _setting(IDLE_ENV, IDLE_TIMEOUT)
    spin = _setting(SPIN_ENV, 0.0) * 1e-6
    frames = _Frames(ws)
    reader = asyncio.ensure_future(frames.run())
    loop = asyncio.get_running_loop()
    watch = None

    def idle_check():
        nonlocal watch
        if time.monotonic() - frames.last >= idle:
            frames._put(("idle", None), urgent=True)
        else:
            watch = loop.call_later(max(0.01, idle - (time.monotonic() - frames.last)), idle_check)

    watch = loop.call_later(idle, idle_check)
    session: Session | None = None
    binary = False
    send = ws.send

    async def reply(frame: dict):
        if binary:
            await send({"type": "websocket.send", "bytes": ormsgpack.packb(frame, option=_MSGPACK_NUMPY)})
        else:
            await send({"type": "websocket.send", "text": orjson.dumps(frame, option=_JSON_NUMPY).decode()})

    code, reason = CLOSE_NORMAL, ""
    try:
        while True:
            if spin and not frames.ready.is_set():  # stay on the CPU for the next tick (see the docstring)
                end = time.perf_counter() + spin
                while not frames.ready.is_set() and time.perf_counter() < end:
                    await asyncio.sleep(0)
            await frames.ready.wait()
            (kind, payload), skipped = frames.take()
            if kind == "closed":
                break
            if kind == "idle":
                code, reason = CLOSE_IDLE, f"no frame for {idle:g} s"
                break
            if kind == "big":
                code, reason = CLOSE_TOO_BIG, f"frame of {payload} bytes is over the {MAX_FRAME}-byte limit"
                break
            if session is None:
                try:
                    if payload is _NOT_MSGPACK:
                        raise _not_msgpack()
                    if kind == "raw":
                        session = Session(payload)  # pydantic names the field (JSON NaN included)
                    elif not isinstance(payload, dict) or payload.get("type", "open") != "open":
                        raise SessionError([{"field": "type", "message": "the first frame opens the session: "
                                             "{\"type\": \"open\", \"arms\": [...], ...}"}])
                    else:
                        session = Session(payload)
                except (SessionError, service.RequestError) as exc:
                    await reply(_error(getattr(exc, "errors", None) or [{"field": exc.field, "message": exc.message}]))
                    continue
                binary = session.spec.encoding == "msgpack"
                await reply({"type": "opened", "session": next(_ids), "encoding": session.spec.encoding,
                             "idle_timeout_s": idle, "max_frame_bytes": MAX_FRAME, **session.describe()})
                continue
            seq = payload.get("seq") if kind == "frame" and isinstance(payload, dict) else None
            try:
                if payload is _NOT_MSGPACK:
                    raise _not_msgpack()
                if kind == "frame" and not isinstance(payload, dict):
                    raise SessionError([{"field": "(frame)", "message": "a tick is an object"}])
                result = session.step(payload, skipped)  # inline: a step is far shorter than a tick
            except (SessionError, service.RequestError) as exc:
                await reply(_error(getattr(exc, "errors", None) or [{"field": exc.field, "message": exc.message}],
                                   seq if isinstance(seq, int) else None))
                continue
            await reply(result.to_frame())
    except WebSocketDisconnect:  # gone while we answered
        frames.closed = True
    except Exception:  # never a traceback to the client
        log.exception("session failed")
        code, reason = CLOSE_INTERNAL, "internal error; the server log has the details"
    finally:
        _active -= 1
        if watch is not None:
            watch.cancel()
        reader.cancel()
    if not frames.closed:
        try:
            await ws.close(code, reason)
        except Exception:  # already gone
            pass

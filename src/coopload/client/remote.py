"""Clients of the coopload service: HTTP requests (allocate, compare) and streaming sessions
(WebSocket /v1/sessions), sync (``Client``) and asyncio (``AsyncClient``).

    from coopload.client.remote import Client

    with Client("http://127.0.0.1:8000") as c:          # token: COOPLOAD_TOKEN by default
        print(c.allocate(request)["alpha"])
        with c.session({"arms": [...], "observer": {"threshold": 2.0}}) as s:
            result = s.step({"seq": 0, "t": 0.0, "object_position": [...], "arms": [...]})

``Session.step`` sends one tick and waits for its answer (a ``TickResult``); a bad tick
raises ``SessionError`` (``.errors``: [{"field", "message"}]) and the session stays usable.
``send`` and ``recv`` split the two for pipelined loops. Frames are JSON, or msgpack with
``encoding="msgpack"``. Units and frames: see ``coopload.streaming.session``.
"""

from __future__ import annotations

import os
import socket
import ssl
import time
from urllib.parse import urlsplit, urlunsplit

import httpx
import orjson
import ormsgpack

from coopload import settings
from coopload.streaming.frames import SessionError, TickResult

__all__ = ["Client", "AsyncClient", "Session", "AsyncSession", "SessionError", "SessionClosed", "TickResult"]

SESSIONS_PATH = "/v1/sessions"
SUBPROTOCOL = "coopload.v1"  # coopload/http/security.py
MAX_FRAME = 256 << 10  # the server's frame limit (coopload/http/security.py)


class SessionClosed(ConnectionError):
    """The server closed the session: ``code`` and ``reason`` (4400 Host, 4401 token, 4403 origin,
    4408 idle, 4429 too many)."""

    def __init__(self, code: int | None, reason: str = ""):
        super().__init__(f"session closed by the server: {code} {reason}".strip())
        self.code, self.reason = code, reason


def _token(token):
    return (settings.get(settings.TOKEN) or None) if token is None else (token or None)


def _ws_url(base_url: str) -> str:
    u = urlsplit(base_url)
    scheme = {"http": "ws", "https": "wss"}.get(u.scheme, u.scheme)
    return urlunsplit((scheme, u.netloc, u.path.rstrip("/") + SESSIONS_PATH, "", ""))


def _body(request) -> dict:
    return request.model_dump(mode="json", exclude_none=True) if hasattr(request, "model_dump") else request


def _http_result(r: httpx.Response) -> dict:
    if r.status_code != 200:
        try:
            detail = r.json()["detail"]
        except Exception:
            detail = [{"field": "(response)", "message": r.text[:200]}]
        raise SessionError(detail) if r.status_code == 422 else httpx.HTTPStatusError(
            f"{r.status_code}: {detail}", request=r.request, response=r)
    return r.json()


class _Codec:
    def __init__(self, encoding: str):
        self.binary = encoding == "msgpack"

    def encode(self, frame: dict):
        return ormsgpack.packb(frame, option=ormsgpack.OPT_SERIALIZE_NUMPY) if self.binary else \
            orjson.dumps(frame, option=orjson.OPT_SERIALIZE_NUMPY).decode()

    def decode(self, data) -> dict:
        return ormsgpack.unpackb(data) if isinstance(data, (bytes, bytearray)) else orjson.loads(data)


def _open_frame(spec, encoding: str | None) -> tuple[dict, str]:
    frame = dict(_body(spec))
    frame["type"] = "open"
    if encoding is not None:
        frame["encoding"] = encoding
    return frame, frame.get("encoding", "json")


def _answer(frame: dict) -> TickResult:
    kind = frame.get("type")
    if kind == "result":
        return TickResult.from_dict(frame)
    if kind == "error":
        raise SessionError(frame["detail"])
    raise SessionError([{"field": "(frame)", "message": f"unexpected frame type {kind!r}"}])


def _closed(exc) -> SessionClosed:
    rcvd = getattr(exc, "rcvd", None)
    return SessionClosed(getattr(rcvd, "code", None), getattr(rcvd, "reason", ""))


class Session:
    """A sync streaming session (made by ``Client.session``); ``opened`` is the server's 'opened' frame."""

    def __init__(self, ws, codec: _Codec, opened: dict):
        self.ws, self.codec, self.opened = ws, codec, opened

    def send(self, tick: dict) -> None:
        from websockets.exceptions import ConnectionClosed
        try:
            self.ws.send(self.codec.encode(tick))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    def recv(self, timeout: float | None = None) -> TickResult:
        """The next answer: a TickResult, or SessionError for an error frame."""
        from websockets.exceptions import ConnectionClosed
        try:
            return _answer(self.codec.decode(self.ws.recv(timeout)))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    def step(self, tick: dict, timeout: float | None = None) -> TickResult:
        self.send(tick)
        return self.recv(timeout)

    def close(self) -> None:
        from websockets.exceptions import ConnectionClosed
        try:
            self.ws.send(self.codec.encode({"type": "close"}))
        except ConnectionClosed:
            pass
        self.ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class AsyncSession:
    """An asyncio streaming session (made by ``AsyncClient.session``)."""

    def __init__(self, ws, codec: _Codec, opened: dict):
        self.ws, self.codec, self.opened = ws, codec, opened

    async def send(self, tick: dict) -> None:
        from websockets.exceptions import ConnectionClosed
        try:
            await self.ws.send(self.codec.encode(tick))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    async def recv(self) -> TickResult:
        from websockets.exceptions import ConnectionClosed
        try:
            return _answer(self.codec.decode(await self.ws.recv()))
        except ConnectionClosed as exc:
            raise _closed(exc) from None

    async def step(self, tick: dict) -> TickResult:
        await self.send(tick)
        return await self.recv()

    async def close(self) -> None:
        from websockets.exceptions import ConnectionClosed
        try:
            await self.ws.send(self.codec.encode({"type": "close"}))
        except ConnectionClosed:
            pass
        await self.ws.close()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.close()


class _Direct:
    """A client WebSocket read and written in the caller's thread: websockets' sans-I/O protocol on a
    blocking socket (no reader thread, so an answer costs no thread hand-off; at 1 kHz that hand-off
    is a large part of a round trip). The subset of ``websockets.sync`` connections that sessions
    use: ``send``, ``recv(timeout)``, ``close``, ``close_code``, ``subprotocol``, ``socket``; a closed
    connection raises ``websockets.exceptions.ConnectionClosed``. Pings are answered while reading."""

    def __init__(self, url: str, timeout: float, subprotocols: list[str], headers: dict | None, max_size: int):
        from websockets.client import ClientProtocol
        from websockets.http11 import Response
        from websockets.typing import Subprotocol
        from websockets.uri import parse_uri

        uri = parse_uri(url)
        self.socket = socket.create_connection((uri.host, uri.port), timeout=timeout)
        self.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if uri.secure:
            self.socket = ssl.create_default_context().wrap_socket(self.socket, server_hostname=uri.host)
        self.protocol = p = ClientProtocol(uri, subprotocols=[Subprotocol(x) for x in subprotocols],
                                           max_size=max_size)
        self._messages: list = []
        self._parts: list = []
        self.spin = 0.0  # [s] busy-poll before each blocking read (Client.session's spin_us)
        request = p.connect()
        for k, v in (headers or {}).items():
            request.headers[k] = v
        p.send_request(request)
        self._flush()
        deadline = time.monotonic() + timeout
        while True:
            events = self._read(deadline - time.monotonic())
            response = [e for e in events if isinstance(e, Response)]
            if p.handshake_exc is not None:
                self.socket.close()
                raise p.handshake_exc
            if response:
                self._take([e for e in events if not isinstance(e, Response)])
                break
        self.subprotocol = p.subprotocol

    def _flush(self) -> None:
        for data in self.protocol.data_to_send():
            if data:
                self.socket.sendall(data)
            else:  # the protocol is done with the connection
                try:
                    self.socket.shutdown(socket.SHUT_WR)
                except OSError:
                    pass

    def _poll(self):
        # busy-poll the socket for up to ``spin`` seconds: bytes, b"" (closed) or None (nothing yet)
        end = time.perf_counter() + self.spin
        self.socket.setblocking(False)
        while True:
            try:
                return self.socket.recv(1 << 18)
            except (BlockingIOError, InterruptedError, ssl.SSLWantReadError):
                if time.perf_counter() >= end:
                    return None
                os.sched_yield()  # any other task runnable here goes first

    def _read(self, timeout: float | None) -> list:
        if timeout is not None and timeout <= 0:
            raise TimeoutError("timed out")
        try:
            data = self._poll() if self.spin else None
            if data is None:
                self.socket.settimeout(timeout)
                data = self.socket.recv(1 << 18)
        except socket.timeout:
            raise TimeoutError("timed out") from None
        except OSError:
            data = b""
        if data:
            self.protocol.receive_data(data)
        else:
            self.protocol.receive_eof()
        events = self.protocol.events_received()
        try:
            self._flush()  # pongs, the close reply
        except OSError:
            pass
        return events

    def _take(self, frames) -> None:
        from websockets.frames import Opcode

        for f in frames:
            if f.opcode in (Opcode.TEXT, Opcode.BINARY, Opcode.CONT):
                self._parts.append(f)
                if f.fin:
                    data = b"".join(x.data for x in self._parts)
                    text = self._parts[0].opcode is Opcode.TEXT
                    self._parts = []
                    self._messages.append(data.decode() if text else data)

    def _closed(self):
        from websockets.exceptions import ConnectionClosed
        from websockets.protocol import State

        p = self.protocol
        if p.state is State.CLOSED:
            return p.close_exc
        both = p.close_rcvd is not None and p.close_sent is not None
        return ConnectionClosed(p.close_rcvd, p.close_sent, p.close_rcvd_then_sent if both else None)

    @property
    def close_code(self) -> int | None:
        from websockets.protocol import State

        rcvd = self.protocol.close_rcvd
        return rcvd.code if rcvd is not None else (1006 if self.protocol.state is State.CLOSED else None)

    def send(self, message) -> None:
        from websockets.protocol import State

        if self.protocol.state is not State.OPEN:
            raise self._closed()
        if isinstance(message, str):
            self.protocol.send_text(message.encode())
        else:
            self.protocol.send_binary(bytes(message))
        try:
            self._flush()
        except OSError:  # the server went away
            raise self._closed() from None

    def recv(self, timeout: float | None = None):
        from websockets.protocol import State

        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._messages:
            if self.protocol.state is State.CLOSED:
                raise self._closed()
            if self.protocol.state is State.CLOSING and self.protocol.close_rcvd is not None:
                try:  # the server's close: wait briefly for its end of the TCP connection
                    self._read(1.0)
                except TimeoutError:
                    pass
                raise self._closed()
            self._take(self._read(None if deadline is None else deadline - time.monotonic()))
        return self._messages.pop(0)

    def close(self) -> None:
        from websockets.protocol import State

        try:
            if self.protocol.state is State.OPEN:
                self.protocol.send_close(1000)
                self._flush()
                deadline = time.monotonic() + 1.0
                while self.protocol.state is not State.CLOSED and time.monotonic() < deadline:
                    self._read(deadline - time.monotonic())
        except (OSError, TimeoutError):
            pass
        finally:
            self.socket.close()


def _ws_options(token: str | None) -> dict:
    # no permessage-deflate (latency), no proxy lookup; the token as a header
    return {"subprotocols": [SUBPROTOCOL], "compression": None, "proxy": None, "max_size": MAX_FRAME,
            "additional_headers": {"Authorization": f"Bearer {token}"} if token else None}


def _opened(codec: _Codec, data) -> dict:
    frame = codec.decode(data)
    if frame.get("type") == "error":
        raise SessionError(frame["detail"])
    return frame


class Client:
    """Sync client: ``allocate``, ``compare`` (HTTP, one keep-alive connection) and ``session``.
    token: the bearer token (default ``COOPLOAD_TOKEN``; "" for none)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0):
        self.base_url, self.token, self.timeout = base_url.rstrip("/"), _token(token), timeout
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout, trust_env=False)

    def allocate(self, request) -> dict:
        """POST /v1/allocate: the AllocationResponse as a dict (SessionError with the fields for a 422)."""
        return _http_result(self.http.post("/v1/allocate", json=_body(request)))

    def compare(self, request) -> dict:
        """POST /v1/compare: the CompareResponse as a dict."""
        return _http_result(self.http.post("/v1/compare", json=_body(request)))

    def session(self, spec, encoding: str | None = None, spin_us: float = 0.0, deadline_ms: float | None = None,
                **deadline_options):
        """Open a streaming session (``spec``: a SessionOpen or its dict). ``spin_us`` > 0: each
        ``recv`` busy-polls the socket that long before it blocks (a loop on a dedicated core: the
        thread wakes faster than from a blocking read).

        ``deadline_ms``: a ``DeadlineSession`` for a control loop (coopload/client/deadline.py):
        ``step`` returns within that deadline, with a local answer when the service's is late, and
        reconnects and resumes by itself; ``deadline_options``: ``hold_ms``, ``ramp_ms``,
        ``checkpoint_ms``, ``stall_ms``."""
        from websockets.exceptions import ConnectionClosed

        frame, enc = _open_frame(spec, encoding)
        if deadline_ms is not None:
            from coopload.client.deadline import DeadlineSession
            opts = _ws_options(self.token)
            url = _ws_url(self.base_url)

            def connect() -> _Direct:
                return _Direct(url, min(self.timeout, 5.0), opts["subprotocols"], opts["additional_headers"],
                               opts["max_size"])
            return DeadlineSession(connect, _Codec(enc), self.timeout, frame, deadline_ms, **deadline_options)
        opts = _ws_options(self.token)
        ws = _Direct(_ws_url(self.base_url), self.timeout, opts["subprotocols"], opts["additional_headers"],
                     opts["max_size"])
        ws.spin = max(0.0, float(spin_us)) * 1e-6
        codec = _Codec(enc)
        try:
            ws.send(orjson.dumps(frame).decode())
            return Session(ws, codec, _opened(codec, ws.recv(self.timeout)))
        except ConnectionClosed as exc:
            ws.close()
            raise _closed(exc) from None
        except BaseException:
            ws.close()
            raise

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class AsyncClient:
    """asyncio client: ``await allocate``, ``await compare``, ``await session``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0):
        self.base_url, self.token, self.timeout = base_url.rstrip("/"), _token(token), timeout
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        self.http = httpx.AsyncClient(base_url=self.base_url, headers=headers, timeout=timeout, trust_env=False)

    async def allocate(self, request) -> dict:
        return _http_result(await self.http.post("/v1/allocate", json=_body(request)))

    async def compare(self, request) -> dict:
        return _http_result(await self.http.post("/v1/compare", json=_body(request)))

    async def session(self, spec, encoding: str | None = None) -> AsyncSession:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed

        frame, enc = _open_frame(spec, encoding)
        ws = await connect(_ws_url(self.base_url), open_timeout=self.timeout, **_ws_options(self.token))
        codec = _Codec(enc)
        try:
            await ws.send(orjson.dumps(frame).decode())
            return AsyncSession(ws, codec, _opened(codec, await ws.recv()))
        except ConnectionClosed as exc:
            await ws.close()
            raise _closed(exc) from None
        except BaseException:
            await ws.close()
            raise

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        await self.aclose()

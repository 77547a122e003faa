"""Security defaults of the HTTP service, as one pure ASGI middleware.

- ``COOPLOAD_TOKEN``: when set (non-empty), every request under ``/v1`` needs
  ``Authorization: Bearer <token>``; a missing or wrong token gets 401. The
  comparison is constant-time (SHA-256 digests compared with
  ``hmac.compare_digest``, so not even the token's length leaks).
- WebSockets under ``/v1`` (``/v1/sessions``) need the same token, as ``Authorization: Bearer``
  on the handshake or, from browsers, as the subprotocol ``bearer.<token>`` beside
  ``coopload.v1``; a missing or wrong one is accepted and closed at once with 4401.
- Bodies over ``max_body`` bytes get 413, whether announced by
  ``Content-Length`` or streamed in chunks (counted while reading).
- Request heads (request line and headers) over ``MAX_HEAD`` bytes get 431 from the
  HTTP protocol itself (``api/server.py``), before any parsing of the request.
- No CORS headers are ever added (no CORS middleware): browsers on other
  origins cannot call the service.

Error bodies have the service's one shape: {"detail": [{"field", "message"}]}.
"""

from __future__ import annotations

import hashlib
import hmac

import orjson

from allocator import settings

TOKEN_ENV = settings.TOKEN
MAX_BODY = 1 << 20  # 1 MiB
MAX_HEAD = 16 << 10  # 16 KiB: request line and headers together (browsers send about 1 to 2 KiB)
# Read deadlines of `coopload serve` (api/server.py enforces them), in seconds
HEADER_TIMEOUT = 10.0  # for a whole request head
BODY_TIMEOUT = 30.0  # for a body after its head: 1 MiB at about 0.3 Mbit/s
KEEP_ALIVE_TIMEOUT = 5.0  # idle between requests (uvicorn's default)
WORKER_TIMEOUT_ENV = settings.WORKER_TIMEOUT  # set by `coopload serve` for its workers' watchdog
PROTECTED_PREFIX = "/v1"
MAX_FRAME = 256 << 10  # 256 KiB: largest WebSocket frame (a tick of 8 arms x 12 joints is ~10 KiB)
#: WebSocket subprotocols: the server answers SUBPROTOCOL when offered; a browser, which cannot set
#: headers, sends its token as a second one, TOKEN_SUBPROTOCOL_PREFIX + token (HTTP token characters).
SUBPROTOCOL = "coopload.v1"
TOKEN_SUBPROTOCOL_PREFIX = "bearer."
CLOSE_UNAUTHORIZED = 4401
UNAUTHORIZED_REASON = f"missing or wrong token (Authorization: Bearer, or subprotocol {TOKEN_SUBPROTOCOL_PREFIX}<token>)"


def accepted_subprotocol(offered) -> str | None:
    """The subprotocol a WebSocket handshake is answered with: SUBPROTOCOL when offered."""
    return SUBPROTOCOL if SUBPROTOCOL in (offered or ()) else None


def token_from_env() -> str | None:
    """The bearer token from ``COOPLOAD_TOKEN`` (None when unset or empty)."""
    return settings.get(TOKEN_ENV) or None


def _digest(value: bytes) -> bytes:
    return hashlib.sha256(value).digest()


def token_matches(header: bytes | None, expected_digest: bytes) -> bool:
    """Constant-time check of an ``Authorization`` header value against the token's digest."""
    if not header:
        hmac.compare_digest(_digest(b""), expected_digest)  # same work either way
        return False
    scheme, _, presented = header.partition(b" ")
    ok_scheme = scheme.lower() == b"bearer"
    ok_token = hmac.compare_digest(_digest(presented.strip()), expected_digest)
    return ok_scheme and ok_token


def error_body(field: str, message: str) -> bytes:
    return orjson.dumps({"detail": [{"field": field, "message": message}]})


async def _send_error(send, status: int, field: str, message: str, extra_headers=()):
    body = error_body(field, message)
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               *extra_headers]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _protected(path: str) -> bool:
    return path == PROTECTED_PREFIX or path.startswith(PROTECTED_PREFIX + "/")


def websocket_token_ok(scope, expected_digest: bytes) -> bool:
    """A WebSocket handshake's token (an ASGI scope's headers and subprotocols): see ``token_offered``."""
    return token_offered(dict(scope["headers"]).get(b"authorization"), scope.get("subprotocols") or (),
                         expected_digest)


def token_offered(authorization: bytes | None, subprotocols, expected_digest: bytes) -> bool:
    """``Authorization: Bearer <token>``, or the subprotocol ``bearer.<token>`` (browsers),
    compared in constant time."""
    if authorization:
        return token_matches(authorization, expected_digest)
    for p in subprotocols:
        if p.startswith(TOKEN_SUBPROTOCOL_PREFIX):
            return token_matches(b"bearer " + p[len(TOKEN_SUBPROTOCOL_PREFIX):].encode(), expected_digest)
    return token_matches(None, expected_digest)


def token_digest(token: str | None) -> bytes | None:
    """What ``token_matches`` compares against; None for no token."""
    return _digest(token.encode()) if token else None


async def _refuse_websocket(scope, receive, send):
    # accept, then close with 4401: a browser sees the code (a refused handshake shows only 1006)
    if (await receive())["type"] != "websocket.connect":
        return
    await send({"type": "websocket.accept", "subprotocol": accepted_subprotocol(scope.get("subprotocols"))})
    await send({"type": "websocket.close", "code": CLOSE_UNAUTHORIZED,
                "reason": UNAUTHORIZED_REASON})


class Guard:
    """Bearer-token check for /v1 and the body-size cap, before any routing or parsing."""

    def __init__(self, app, token: str | None = None, max_body: int = MAX_BODY):
        self.app = app
        self.max_body = int(max_body)
        self._digest = token_digest(token)

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket" and self._digest is not None and _protected(scope["path"]):
            if not websocket_token_ok(scope, self._digest):
                return await _refuse_websocket(scope, receive, send)
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope["path"]
        headers = dict(scope["headers"])  # names are lower-case bytes in ASGI
        if self._digest is not None and (path == PROTECTED_PREFIX or path.startswith(PROTECTED_PREFIX + "/")):
            if not token_matches(headers.get(b"authorization"), self._digest):
                return await _send_error(
                    send, 401, "authorization",
                    "missing or wrong bearer token: send 'Authorization: Bearer <token>' with the token "
                    f"the server was started with ({TOKEN_ENV})",
                    [(b"www-authenticate", b'Bearer realm="coopload"')])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                return await _send_error(send, 400, "content-length", "Content-Length is not an integer")
            if n > self.max_body:
                return await _send_error(send, 413, "(request)",
                                         f"body of {n} bytes is over the {self.max_body}-byte limit")
        if scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        # Read the whole body here (bounded), so chunked uploads are capped too.
        chunks, total = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # client went away
                return
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_body:
                return await _send_error(send, 413, "(request)",
                                         f"body is over the {self.max_body}-byte limit")
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

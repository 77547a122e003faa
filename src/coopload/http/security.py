"""Security defaults of the HTTP service, as one pure ASGI middleware.

- ``COOPLOAD_TOKEN`` (comma-separated) or ``COOPLOAD_TOKEN_FILE`` (one a line): when either holds a
  token, every request under ``/v1`` needs ``Authorization: Bearer <token>`` with one of them (several
  during a rotation); a missing or wrong token gets 401. The comparison is constant-time (SHA-256
  digests compared with ``hmac.compare_digest``, against every token, so not even the token's length
  leaks).
- WebSockets under ``/v1`` (``/v1/sessions``) need the same token, as ``Authorization: Bearer``
  on the handshake or, from browsers, as the subprotocol ``bearer.<token>`` beside
  ``coopload.v1``; a missing or wrong one is accepted and closed at once with 4401.
- Bodies over ``max_body`` bytes get 413, whether announced by
  ``Content-Length`` or streamed in chunks (counted while reading).
- Request heads (request line and headers) over ``MAX_HEAD`` bytes get 431 from the
  HTTP protocol itself (``coopload/http/server.py``), before any parsing of the request.
- No CORS headers are ever added (no CORS middleware): browsers on other
  origins cannot read its answers. So that a page on another origin cannot *send* one either,
  every POST/PUT/PATCH body must be ``Content-Type: application/json`` (415 otherwise: text/plain,
  forms and a missing type are what a page may send without a CORS preflight).
- Several ``Authorization`` headers (with a token set) get 401 on HTTP and 4401 on WebSockets.
- ``Host`` (DNS rebinding): a connection that arrived on a loopback address (a service bound to
  loopback: all of them) must name a loopback host (localhost, 127.x.x.x, [::1], any port) or one
  of ``COOPLOAD_ALLOWED_HOSTS``; 400 otherwise (WebSocket: 4400).
- ``Origin`` on WebSocket handshakes (pages on other origins): none (a non-browser client), the
  service's own (``http(s)://`` + its Host) or one of ``COOPLOAD_ALLOWED_ORIGINS``; 4403 otherwise.
- Every HTTP answer carries ``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY`` and a
  Content-Security-Policy: ``default-src 'none'`` for data, and for an HTML page without its own
  (/docs, /redoc) its assets from this origin and the hashes of its inline scripts.

WebSocket refusals are answered as 4401 is: accepted, then closed with the code and a reason (a
browser sees the code; a refused handshake shows only 1006). ``edge_settings()`` is the one reading
of the edge settings (origins, hosts, the per-client session cap).

Error bodies have the service's one shape: {"detail": [{"field", "message"}]}.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import os
import re
from dataclasses import dataclass
from functools import lru_cache
from urllib.parse import urlsplit

import orjson

from coopload import settings

TOKEN_ENV, TOKEN_FILE_ENV = settings.TOKEN, settings.TOKEN_FILE
MAX_BODY = 1 << 20  # 1 MiB
MAX_HEAD = 16 << 10  # 16 KiB: request line and headers together (browsers send about 1 to 2 KiB)
# Read deadlines of `coopload serve` (coopload/http/server.py enforces them), in seconds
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
ALLOWED_ORIGINS_ENV = settings.ALLOWED_ORIGINS  # comma-separated scheme://host[:port]; "*": any
ALLOWED_HOSTS_ENV = settings.ALLOWED_HOSTS  # comma-separated host names; "*": any
MAX_SESSIONS_PER_CLIENT_ENV = settings.MAX_SESSIONS_PER_CLIENT
MAX_SESSIONS_PER_CLIENT = 8  # per client address and worker: below the worker's cap (16), so one peer leaves room
CLOSE_BAD_HOST, CLOSE_FORBIDDEN_ORIGIN = 4400, 4403
MAX_CLOSE_REASON = 123  # bytes of a close frame's reason (RFC 6455); the reasons here are ASCII
BODY_TYPES = (b"application/json",)  # request bodies' media type (no endpoint documents another)
SEVERAL_AUTHORIZATION = "several Authorization headers: send one, 'Authorization: Bearer <token>'"
#: On every HTTP answer; an answer without a Content-Security-Policy of its own gets DATA_CSP or,
#: for an HTML page, ``html_csp`` of its body.
SECURITY_HEADERS = ((b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"))
DATA_CSP = b"default-src 'none'; frame-ancestors 'none'"


@dataclass(frozen=True)
class EdgeSettings:
    """What may reach the service from where: ``edge_settings()`` reads them."""

    allowed_origins: frozenset = frozenset()  # "scheme://host[:port]" in lower case, "null" or "*" (any)
    allowed_hosts: frozenset = frozenset()  # host names or IP literals ("[::1]"), lower case; "*": any
    max_sessions_per_client: int = MAX_SESSIONS_PER_CLIENT  # sessions one client address may hold per worker


def edge_settings() -> EdgeSettings:
    """The one reading of the edge settings, from ``COOPLOAD_ALLOWED_ORIGINS``, ``COOPLOAD_ALLOWED_HOSTS``
    (comma-separated lists) and ``COOPLOAD_MAX_SESSIONS_PER_CLIENT``; ValueError naming the variable and
    the problem for a bad value. Cached per value, so the transports may call it per handshake."""
    env = os.environ
    return _edge_settings(env.get(ALLOWED_ORIGINS_ENV, ""), env.get(ALLOWED_HOSTS_ENV, ""),
                          env.get(MAX_SESSIONS_PER_CLIENT_ENV, ""))


def set_edge_settings(origins=(), hosts=(), max_sessions_per_client: int | None = None) -> EdgeSettings:
    """``coopload serve``'s flags into the environment its workers inherit (a flag replaces its
    variable), checked: ``edge_settings()``."""
    for name, value in ((ALLOWED_ORIGINS_ENV, ",".join(origins)), (ALLOWED_HOSTS_ENV, ",".join(hosts)),
                        (MAX_SESSIONS_PER_CLIENT_ENV, "" if max_sessions_per_client is None
                         else str(max_sessions_per_client))):
        if value:
            os.environ[name] = value
    return edge_settings()


@lru_cache(maxsize=16)
def _edge_settings(origins: str, hosts: str, per_client: str) -> EdgeSettings:
    return EdgeSettings(_checked(ALLOWED_ORIGINS_ENV, "--allowed-origin", allowed_origin, origins),
                        _checked(ALLOWED_HOSTS_ENV, "--allowed-host", allowed_host, hosts), _per_client(per_client))


def _checked(name: str, flag: str, check, value: str) -> frozenset:
    try:
        return frozenset(map(check, _items(value)))
    except ValueError as exc:
        raise ValueError(f"{name} ({flag}): {exc}") from None


def _items(value: str) -> list[str]:
    return [item.strip() for item in value.split(",") if item.strip()]


def allowed_origin(origin: str) -> str:
    """``origin`` normalised (lower case, no default port), or ValueError saying why it is not one."""
    if origin in ("*", "null"):
        return origin
    parts = urlsplit(origin.lower())
    try:
        port = parts.port
    except ValueError:
        port = -1
    if parts.scheme not in ("http", "https") or not parts.hostname or parts.username or port == -1 \
            or parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"{origin!r} is not an origin: give scheme://host[:port], e.g. http://localhost:3000, "
                         "or '*'")
    default = {"http": 80, "https": 443}[parts.scheme]
    host = f"[{parts.hostname}]" if ":" in parts.hostname else parts.hostname
    return f"{parts.scheme}://{host}" + ("" if port in (None, default) else f":{port}")


_HOST_NAME = re.compile(r"\*|\[[0-9a-f:.]+\]|[a-z0-9]([a-z0-9.-]*[a-z0-9])?")


def allowed_host(host: str) -> str:
    """``host`` in lower case, or ValueError saying why it is not a host name."""
    name = host.lower()
    if not _HOST_NAME.fullmatch(name):
        raise ValueError(f"{host!r} is not a host name: give names without scheme or port, e.g. robot-pc.lan, "
                         "or '*'")
    return name


def _per_client(value: str) -> int:
    if not value:
        return MAX_SESSIONS_PER_CLIENT
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{MAX_SESSIONS_PER_CLIENT_ENV} (--max-sessions-per-client): {value!r} is not a whole "
                         "number of sessions of at least 1")
    return n


def _short(value: bytes | str, n: int = 40) -> str:
    text = value.decode("latin-1") if isinstance(value, bytes) else value
    return ascii(text if len(text) <= n else text[:n] + "...")


@lru_cache(maxsize=64)
def _loopback_address(address) -> bool:
    try:
        return ipaddress.ip_address(address).is_loopback
    except (TypeError, ValueError):
        return False


def _name_of(host: str) -> str:
    """A Host header's name, without its port ("[::1]:8000" -> "[::1]")."""
    if host.startswith("["):
        return host.partition("]")[0] + "]"
    return host.partition(":")[0]


@lru_cache(maxsize=256)
def _loopback_name(name: str) -> bool:
    return name == "localhost" or _loopback_address(name.strip("[]"))


def host_refusal(hosts: list | None, server, allowed: frozenset) -> str | None:
    """Why a request's Host is refused, or None. A connection that arrived on a loopback address
    (``server``: the ASGI scope's local address) must name a loopback host or an allowed one (DNS
    rebinding: a page whose name now points at 127.0.0.1 sends its own name); so must every
    connection when ``allowed`` names hosts."""
    if not hosts:
        return None
    if len(hosts) > 1:
        return "several Host headers"
    return _host_refusal(hosts[0], server[0] if server else None, allowed)


@lru_cache(maxsize=256)
def _host_refusal(host: bytes, local_address, allowed: frozenset) -> str | None:
    if "*" in allowed or not (allowed or _loopback_address(local_address)):
        return None
    name = _name_of(host.decode("latin-1").strip().lower())
    if _loopback_name(name) or name in allowed:
        return None
    return f"Host {_short(host, 30)} is not this service's (--allowed-host, {ALLOWED_HOSTS_ENV})"


def origin_refusal(origins: list | None, hosts: list | None, allowed: frozenset) -> str | None:
    """Why a WebSocket handshake's Origin is refused, or None: none (not a browser), the service's
    own (http or https with its Host) and ``allowed`` are taken."""
    if not origins or "*" in allowed:
        return None
    if len(origins) > 1:
        return "several Origin headers"
    origin = origins[0].decode("latin-1").strip().lower()
    if origin in allowed:
        return None
    scheme, _, netloc = origin.partition("://")
    host = hosts[0].decode("latin-1").strip().lower() if hosts and len(hosts) == 1 else None
    default_port = {"http": ":80", "https": ":443"}.get(scheme)
    if default_port and host and netloc in (host, host.removesuffix(default_port)):
        return None  # the service's own page
    return f"origin {_short(origins[0], 30)} not allowed (--allowed-origin, {ALLOWED_ORIGINS_ENV})"


def content_type_refusal(values: list | None) -> str | None:
    """Why a request body's Content-Type is refused, or None: application/json (a charset, if any, utf-8)."""
    if not values:
        return "no Content-Type: send the body as JSON with 'Content-Type: application/json'"
    if len(values) > 1:
        return "several Content-Type headers: send one, 'Content-Type: application/json'"
    return _content_type_refusal(values[0])


@lru_cache(maxsize=64)
def _content_type_refusal(value: bytes) -> str | None:
    media, _, params = value.partition(b";")
    if media.strip().lower() not in BODY_TYPES:
        return f"{_short(media.strip())} is not accepted: send the body as JSON with 'Content-Type: application/json'"
    for param in params.split(b";"):
        key, _, value = param.partition(b"=")
        if key.strip().lower() == b"charset" and value.strip().strip(b'"').lower() not in (b"utf-8", b"utf8"):
            return f"charset {_short(value.strip())}: a JSON body is UTF-8"
    return None


#: The request headers the guard reads, each with every value it came with (several are refused).
_CHECKED = frozenset((b"authorization", b"content-type", b"content-length", b"host", b"origin"))


def checked_headers(headers) -> dict:
    """{name: [values]} of the checked headers among ASGI ``headers`` (lower-case bytes names)."""
    out: dict = {}
    for name, value in headers:
        if name in _CHECKED:
            out.setdefault(name, []).append(value)
    return out


def handshake_refusal(headers, server, subprotocols, digest: bytes | None, edge: EdgeSettings):
    """(close code, reason) for a WebSocket handshake that is refused, or None: its Host (4400),
    its Origin (4403), its token when ``digest`` is set (4401; several Authorization headers too).
    ``headers`` as ASGI gives them; both session transports call this."""
    h = checked_headers(headers)
    reason = host_refusal(h.get(b"host"), server, edge.allowed_hosts)
    if reason:
        return CLOSE_BAD_HOST, reason[:MAX_CLOSE_REASON]
    reason = origin_refusal(h.get(b"origin"), h.get(b"host"), edge.allowed_origins)
    if reason:
        return CLOSE_FORBIDDEN_ORIGIN, reason[:MAX_CLOSE_REASON]
    if digest is not None:
        auth = h.get(b"authorization") or [None]
        if len(auth) > 1:
            return CLOSE_UNAUTHORIZED, SEVERAL_AUTHORIZATION
        if not token_offered(auth[0], subprotocols, digest):
            return CLOSE_UNAUTHORIZED, UNAUTHORIZED_REASON
    return None


_INLINE_SCRIPT = re.compile(rb"<script>(.*?)</script>", re.S)


def html_csp(body: bytes) -> bytes:
    """The Content-Security-Policy of an HTML page of the service (/docs, /redoc): scripts, styles,
    images and fonts from this origin, its own inline scripts by their SHA-256 (nothing else
    inline runs), inline styles (Swagger UI and ReDoc set them), ReDoc's blob: worker, no framing."""
    hashes = "".join(f" 'sha256-{base64.b64encode(hashlib.sha256(s).digest()).decode()}'"
                     for s in _INLINE_SCRIPT.findall(body))
    return (f"default-src 'none'; script-src 'self'{hashes}; style-src 'self' 'unsafe-inline'; "
            "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'none'").encode()


_DATA_HEADERS = (*SECURITY_HEADERS, (b"content-security-policy", DATA_CSP))
_SECURITY_NAMES = frozenset(name for name, _ in _DATA_HEADERS)


def _plain_data(headers) -> bool:
    """No security header of its own and not HTML (ASGI apps write lower-case names)."""
    for name, value in headers:
        if name in _SECURITY_NAMES or name == b"content-type" and value.startswith(b"text/html"):
            return False
    return True


def secured(send):
    """``send`` with SECURITY_HEADERS on the answer, and DATA_CSP or ``html_csp`` where it has no CSP."""
    held, chunks = None, []

    async def secured_send(message):
        nonlocal held
        kind = message["type"]
        if kind == "http.response.start":
            headers = message.get("headers") or ()
            if _plain_data(headers):  # the usual answer: all three added, no lookups
                return await send({**message, "headers": [*headers, *_DATA_HEADERS]})
            headers = list(headers)
            names = {name.lower() for name, _ in headers}
            headers += [h for h in SECURITY_HEADERS if h[0] not in names]
            message = {**message, "headers": headers}
            if b"content-security-policy" not in names:
                if any(n.lower() == b"content-type" and v.startswith(b"text/html") for n, v in headers):
                    held = message  # its CSP needs its body
                    return
                headers.append((b"content-security-policy", DATA_CSP))
        elif kind == "http.response.body" and held is not None:
            chunks.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            body = b"".join(chunks)
            held["headers"].append((b"content-security-policy", html_csp(body)))
            start, held = held, None
            await send(start)
            message = {"type": "http.response.body", "body": body}
        return await send(message)

    return secured_send


def accepted_subprotocol(offered) -> str | None:
    """The subprotocol a WebSocket handshake is answered with: SUBPROTOCOL when offered."""
    return SUBPROTOCOL if SUBPROTOCOL in (offered or ()) else None


def read_tokens(text: str) -> tuple[str, ...]:
    """The tokens of a token file (or of ``COOPLOAD_TOKEN``, its commas as line ends): one a line, blank
    lines and '#' comments skipped. ValueError for a token that could not be sent (the message never
    shows it: it is a secret)."""
    tokens = []
    for n, line in enumerate(text.splitlines(), 1):
        token = line.strip()
        if not token or token.startswith("#"):
            continue
        if not all(33 <= ord(c) <= 126 and c != "," for c in token):
            raise ValueError(f"token {len(tokens) + 1} (line {n}) has a space, a comma or a character that is not "
                             "visible ASCII: a bearer token cannot carry it")
        tokens.append(token)
    return tuple(tokens)


def tokens_from_env() -> tuple[str, ...]:
    """The bearer tokens of ``COOPLOAD_TOKEN`` (comma-separated) or ``COOPLOAD_TOKEN_FILE``; empty: none.
    Read once per process and values (``coopload serve`` checks them at start)."""
    return _tokens(settings.get(TOKEN_ENV) or "", settings.get(TOKEN_FILE_ENV) or "")


def read_token_file(path: str) -> tuple[str, ...]:
    """The tokens of a token file (its first 64 KiB: thousands of tokens)."""
    with open(path, "rb") as f:
        raw = f.read(1 << 16)
    try:
        return read_tokens(raw.decode())
    except UnicodeDecodeError:
        raise ValueError("not UTF-8 text") from None  # the error's bytes would be the secret's


@lru_cache(maxsize=4)
def _tokens(token: str, path: str) -> tuple[str, ...]:
    if path:
        return read_token_file(path)
    return read_tokens(token.replace(",", "\n"))


def _digest(value: bytes) -> bytes:
    return hashlib.sha256(value).digest()


def _any_digest(presented: bytes, expected) -> bool:
    # every digest compared, none skipped: the time does not say which token (or how many) matched
    ok = False
    for digest in (expected,) if isinstance(expected, bytes) else expected:
        ok |= hmac.compare_digest(presented, digest)
    return ok


def token_matches(header: bytes | None, expected_digest) -> bool:
    """Constant-time check of an ``Authorization`` header value against the digest of the token (or
    a tuple of digests: any token of a rotation)."""
    if not header:
        _any_digest(_digest(b""), expected_digest)  # same work either way
        return False
    scheme, _, presented = header.partition(b" ")
    ok_scheme = scheme.lower() == b"bearer"
    ok_token = _any_digest(_digest(presented.strip()), expected_digest)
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


def token_offered(authorization: bytes | None, subprotocols, expected_digest: bytes) -> bool:
    """``Authorization: Bearer <token>``, or the subprotocol ``bearer.<token>`` (browsers),
    compared in constant time."""
    if authorization:
        return token_matches(authorization, expected_digest)
    for p in subprotocols:
        if p.startswith(TOKEN_SUBPROTOCOL_PREFIX):
            return token_matches(b"bearer " + p[len(TOKEN_SUBPROTOCOL_PREFIX):].encode(), expected_digest)
    return token_matches(None, expected_digest)


def token_digest(token) -> tuple[bytes, ...] | None:
    """What ``token_matches`` compares against, for a token or a sequence of them; None for none."""
    tokens = (token,) if isinstance(token, str) else tuple(token or ())
    tokens = tuple(t for t in tokens if t)
    return tuple(_digest(t.encode()) for t in tokens) if tokens else None


async def _refuse_websocket(scope, receive, send, code: int, reason: str):
    # accept, then close with the code: a browser sees it (a refused handshake shows only 1006)
    if (await receive())["type"] != "websocket.connect":
        return
    await send({"type": "websocket.accept", "subprotocol": accepted_subprotocol(scope.get("subprotocols"))})
    await send({"type": "websocket.close", "code": code, "reason": reason})


class Guard:
    """Host, Origin (WebSockets), bearer token, Content-Type and body-size checks before any
    routing or parsing, and the security headers on every answer (see the module docstring)."""

    def __init__(self, app, token=None, max_body: int = MAX_BODY, edge: EdgeSettings | None = None):
        """``token``: a token, a sequence of them (a rotation: any is accepted) or None."""
        self.app = app
        self.max_body = int(max_body)
        self._digest = token_digest(token)
        self.edge = edge or EdgeSettings()

    async def __call__(self, scope, receive, send):
        if scope["type"] == "websocket":
            digest = self._digest if _protected(scope["path"]) else None
            refused = handshake_refusal(scope["headers"], scope.get("server"), scope.get("subprotocols") or (),
                                        digest, self.edge)
            if refused is not None:
                return await _refuse_websocket(scope, receive, send, *refused)
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        send = secured(send)
        headers = checked_headers(scope["headers"])
        refused = self._refusal(scope, headers)
        if refused is not None:
            return await _send_error(send, *refused)
        if scope["method"] not in ("POST", "PUT", "PATCH"):
            return await self.app(scope, receive, send)
        body = await self._body(receive)
        if body is None:  # the client went away
            return
        if isinstance(body, tuple):
            return await _send_error(send, *body)
        replayed = False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    def _refusal(self, scope, headers: dict):
        """(status, field, message[, headers]) of a request refused on its head, or None."""
        reason = host_refusal(headers.get(b"host"), scope.get("server"), self.edge.allowed_hosts)
        if reason:
            return 400, "host", reason
        if self._digest is not None and _protected(scope["path"]):
            auth = headers.get(b"authorization") or [None]
            if len(auth) > 1 or not token_matches(auth[0], self._digest):
                message = SEVERAL_AUTHORIZATION if len(auth) > 1 else (
                    "missing or wrong bearer token: send 'Authorization: Bearer <token>' with the token "
                    f"the server was started with ({TOKEN_ENV} or {TOKEN_FILE_ENV})")
                return 401, "authorization", message, [(b"www-authenticate", b'Bearer realm="coopload"')]
        length = (headers.get(b"content-length") or [None])[-1]
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                return 400, "content-length", "Content-Length is not an integer"
            if n > self.max_body:
                return 413, "(request)", f"body of {n} bytes is over the {self.max_body}-byte limit"
        if scope["method"] in ("POST", "PUT", "PATCH"):
            reason = content_type_refusal(headers.get(b"content-type"))
            if reason:
                return 415, "content-type", reason
        return None

    async def _body(self, receive):
        """The whole body, read here (bounded, so chunked uploads are capped too); None if the
        client went away, (413, field, message) over the cap."""
        chunks, total = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return None
            chunk = message.get("body", b"")
            total += len(chunk)
            if total > self.max_body:
                return 413, "(request)", f"body is over the {self.max_body}-byte limit"
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

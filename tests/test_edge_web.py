"""Safe at the edges (issue 18), on a real `coopload serve` (coopload/http/local.py), both session transports:
bodies only as application/json (415), the Host check against DNS rebinding (400 / 4400), the
WebSocket Origin check (4403), the per-client session cap (4429), several Authorization headers
(401 / 4401), the security headers on every answer (and /docs still rendering under its CSP in
Chromium), strict session frames (msgpack without trailing bytes, no bools or strings for numbers)."""

from __future__ import annotations

import base64
import http.client
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import ormsgpack
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from coopload.http.app import create_app
from coopload.http.local import serve
from coopload.http.security import EdgeSettings, edge_settings
from coopload.client.remote import Client
from tests.test_session import session_spec, static_ticks

# the tests hold sockets open across calls (websockets 17 asks for a context manager)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")
ROOT = Path(__file__).resolve().parents[1]
PAPER = json.loads((ROOT / "examples" / "paper.json").read_text())
TOKEN = "edge-token-789"
OTHER_PEER = "127.0.0.2"  # a second client address on loopback (Linux routes all of 127/8 there)
TRANSPORTS = ("callback", "asgi")
# small caps, so the tests fill them quickly: 4 per worker, 2 per client address
ENV = {"COOPLOAD_MAX_SESSIONS": "4", "COOPLOAD_MAX_SESSIONS_PER_CLIENT": "2",
       "COOPLOAD_ALLOWED_ORIGINS": "http://localhost:3000", "COOPLOAD_ALLOWED_HOSTS": "robot-pc.lan"}


def _serve(tmp_path_factory, transport: str, **env):
    data = tmp_path_factory.mktemp(f"edge-{transport}")
    return serve(1, env={"COOPLOAD_DATA_DIR": str(data), "COOPLOAD_TOKEN": "", **env},
                 args=("--session-transport", transport))


@pytest.fixture(scope="module", params=TRANSPORTS)
def port(request, tmp_path_factory):
    """No token (the default), the test caps and allowed lists; each session transport."""
    with _serve(tmp_path_factory, request.param, **ENV) as p:
        yield p


@pytest.fixture(scope="module", params=TRANSPORTS)
def token_port(request, tmp_path_factory):
    with _serve(tmp_path_factory, request.param, COOPLOAD_TOKEN=TOKEN) as p:
        yield p


# -- raw HTTP and WebSocket, so every header is exactly what the test says ----------------------

def _request(port: int, method: str, path: str, body: bytes | None = None, headers=(), source: str | None = None):
    """(status, headers {lower name: value}, body) of one request with exactly these headers
    (Host 127.0.0.1:port unless given)."""
    hdrs = list(headers)
    if not any(k.lower() == "host" for k, _ in hdrs):
        hdrs.insert(0, ("Host", f"127.0.0.1:{port}"))
    if body is not None:
        hdrs.append(("Content-Length", str(len(body))))
    head = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hdrs) + "Connection: close\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=30,
                                  source_address=(source, 0) if source else None) as s:
        s.sendall(head.encode() + (body or b""))
        resp = http.client.HTTPResponse(s)
        resp.begin()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()


def _field(body: bytes) -> tuple[str, str]:
    detail = json.loads(body)["detail"][0]
    return detail["field"], detail["message"]


def _handshake(port: int, headers=(), source: str | None = None, first: bytes | None = None) -> tuple[int, object]:
    """A WebSocket handshake with exactly these headers: (HTTP status, the first frame:
    ('close', code, reason) or ('text', payload), or 'open' when none comes within 2 s)."""
    key = base64.b64encode(os.urandom(16)).decode()
    hdrs = [("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Key", key),
            ("Sec-WebSocket-Version", "13"), *headers]
    if not any(k.lower() == "host" for k, _ in hdrs):
        hdrs.insert(0, ("Host", f"127.0.0.1:{port}"))
    with socket.create_connection(("127.0.0.1", port), timeout=2,
                                  source_address=(source, 0) if source else None) as s:
        s.sendall(("GET /v1/sessions HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hdrs) + "\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(4096)
            assert chunk, "closed during the handshake"
            data += chunk
        head, _, rest = data.partition(b"\r\n\r\n")
        status = int(head.split()[1])
        if status != 101:
            return status, None
        if first is not None:  # one masked text frame
            mask = os.urandom(4)
            assert len(first) < 126
            s.sendall(bytes([0x81, 0x80 | len(first)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(first)))
        try:
            while len(rest) < 2 or len(rest) < 2 + (rest[1] & 0x7F):
                chunk = s.recv(4096)
                if not chunk:
                    return status, "dropped"
                rest += chunk
        except socket.timeout:
            return status, "open"
        op, n = rest[0] & 0x0F, rest[1] & 0x7F
        payload = rest[2:2 + n]
        if op == 8:
            return status, ("close", int.from_bytes(payload[:2], "big"), payload[2:].decode())
        return status, ("text", payload.decode())


def _ws(port: int, origin: str | None = None, source: str | None = None, token: str | None = None):
    sock = socket.create_connection(("127.0.0.1", port), timeout=30, source_address=(source, 0) if source else None)
    return connect(f"ws://127.0.0.1:{port}/v1/sessions", sock=sock, origin=origin, compression=None,
                   additional_headers={"Authorization": f"Bearer {token}"} if token else None, open_timeout=30)


def _open(port: int, encoding: str = "json", **kw):
    """An opened session's socket, or the ConnectionClosed that refused it."""
    ws = _ws(port, **kw)
    try:
        ws.send(json.dumps({**session_spec(), "encoding": encoding}))
        frame = ws.recv(timeout=30)
    except ConnectionClosed as exc:
        ws.close()
        return exc
    opened = ormsgpack.unpackb(frame) if encoding == "msgpack" else json.loads(frame)
    assert opened["type"] == "opened", opened
    return ws


def _refusal(result) -> tuple[int, str]:
    assert isinstance(result, ConnectionClosed), "the session was opened"
    return result.rcvd.code, result.rcvd.reason


def _close_all(sockets) -> None:
    for ws in sockets:
        if not isinstance(ws, ConnectionClosed):
            ws.close()
    time.sleep(0.3)  # the server releases a closed session's slot on its next loop turn


# -- bodies: application/json only ---------------------------------------------------------------

def _body_routes() -> list[str]:
    """Every path of the app's OpenAPI document with an operation that takes a body (POST, PUT, PATCH)."""
    paths = create_app(token=None).openapi()["paths"]
    return sorted(p for p, ops in paths.items() if ops.keys() & {"post", "put", "patch"})


REFUSED_TYPES = [None, "text/plain", "text/plain;charset=UTF-8", "application/x-www-form-urlencoded",
                 "multipart/form-data; boundary=x", "application/json; charset=latin-1", "application/xml"]


@pytest.mark.timeout(180)
def test_every_body_route_takes_json_only(port):
    routes = _body_routes()
    assert {"/v1/allocate", "/v1/compare", "/v1/capacity", "/v1/robots"} <= set(routes), routes
    body = json.dumps(PAPER).encode()
    checked = 0
    for path in routes:
        for ctype in REFUSED_TYPES:  # what a page may send without a CORS preflight, and more
            status, _, answer = _request(port, "POST", path, body, [("Content-Type", ctype)] if ctype else [])
            assert status == 415, (path, ctype, answer)
            field, message = _field(answer)
            assert field == "content-type" and "application/json" in message or "charset" in message, message
            checked += 1
        status, _, answer = _request(port, "POST", path, body, [("Content-Type", "text/plain"),
                                                               ("Content-Type", "application/json")])
        assert status == 415 and "several Content-Type" in _field(answer)[1]
        for ctype in ("application/json", "Application/JSON; charset=utf-8"):
            status, _, answer = _request(port, "POST", path, body, [("Content-Type", ctype)])
            assert status not in (415, 500), (path, ctype, answer)
            checked += 1
    assert checked == len(routes) * (len(REFUSED_TYPES) + 2)
    # the allocation is served as before (hot path): the paper's request is optimal
    status, _, answer = _request(port, "POST", "/v1/allocate", body, [("Content-Type", "application/json")])
    assert status == 200 and json.loads(answer)["status"] == "optimal"


@pytest.mark.timeout(120)
def test_the_client_sends_json(port):
    with Client(f"http://127.0.0.1:{port}") as c:
        assert c.allocate(PAPER)["status"] == "optimal"
        assert c.compare(PAPER)["qp"]["status"] == "optimal"


def test_the_compare_page_and_the_benchmarks_send_json():
    app_js = (ROOT / "src" / "coopload" / "http" / "static" / "app.js").read_text()
    assert 'headers["Content-Type"] = "application/json"' in app_js  # every POST of the page (api())
    # its other requests are bodiless GETs (fetch with a URL alone); tests/test_page.py runs the page
    assert app_js.count("fetch(") == 3 and re.findall(r'fetch\("([^"]+)"\)', app_js) == ["/healthz", "/openapi.json"]
    for name in ("api_latency.py", "stream_bench.py", "robots_bench.py"):
        assert '"Content-Type": "application/json"' in (ROOT / "benchmarks" / name).read_text(), name


# -- Host: DNS rebinding ----------------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_only_loopback_and_allowed_host_names_are_answered(port):
    for host in ("attacker.example", f"attacker.example:{port}", "127.0.0.1.attacker.example", "localhost.evil"):
        status, headers, answer = _request(port, "GET", "/v1/robots", headers=[("Host", host)])
        assert status == 400 and _field(answer)[0] == "host", (host, answer)
        assert headers["x-content-type-options"] == "nosniff"
        status, frame = _handshake(port, [("Host", host)])
        assert status == 101 and frame[:2] == ("close", 4400) and "allowed-host" in frame[2], (host, frame)
    status, _, answer = _request(port, "GET", "/healthz", headers=[("Host", "a.example"), ("Host", "localhost")])
    assert status == 400 and "several Host" in _field(answer)[1]
    for host in ("localhost", f"localhost:{port}", f"LocalHost:{port}", "127.0.0.1", f"127.0.0.1:{port}",
                 "127.1.2.3", "[::1]", f"[::1]:{port}", "robot-pc.lan", f"robot-pc.lan:{port}"):
        status, _, answer = _request(port, "GET", "/v1/robots", headers=[("Host", host)])
        assert status == 200, (host, answer)
        status, frame = _handshake(port, [("Host", host)])
        assert (status, frame) == (101, "open"), (host, frame)


# -- Origin on WebSocket handshakes -----------------------------------------------------------------

@pytest.mark.timeout(120)
def test_pages_on_other_origins_cannot_open_sessions(port):
    for origin in ("http://evil.example", f"http://evil.example:{port}", "null", "http://127.0.0.1",
                   f"https://127.0.0.1:{port + 1}", "http://localhost:3001"):
        status, frame = _handshake(port, [("Origin", origin)], first=b'{"arms": [{"robot": "nope"}]}')
        assert status == 101 and frame[:2] == ("close", 4403) and "allowed-origin" in frame[2], (origin, frame)
    # the robot list an open error names is never sent to them, and they hold no slot: with every
    # attempt refused, a controller (no Origin: not a browser) still opens
    held = [_open(port, origin="http://evil.example") for _ in range(5)]
    assert all(_refusal(r)[0] == 4403 for r in held)
    controller = _open(port)
    _close_all([controller])
    for origin in (f"http://127.0.0.1:{port}", f"http://localhost:{port}", "http://localhost:3000"):
        host = f"localhost:{port}" if "localhost" in origin else f"127.0.0.1:{port}"
        status, frame = _handshake(port, [("Host", host), ("Origin", origin)])
        assert (status, frame) == (101, "open"), (origin, frame)  # its own pages, and the allowed one
    status, frame = _handshake(port, [("Origin", f"http://127.0.0.1:{port}"), ("Origin", "http://evil.example")])
    assert status == 400 or frame[:2] == ("close", 4403), (status, frame)  # websockets' own check, or ours


@pytest.mark.timeout(120)
def test_origin_is_checked_with_a_token_too(token_port):
    auth = ("Authorization", f"Bearer {TOKEN}")
    status, frame = _handshake(token_port, [auth, ("Origin", "http://evil.example")])
    assert frame[:2] == ("close", 4403)
    status, frame = _handshake(token_port, [auth, ("Origin", f"http://127.0.0.1:{token_port}")])
    assert frame == "open"


# -- sessions per client address ---------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_one_peer_cannot_take_every_session_slot(port):
    peer = [_open(port, source=OTHER_PEER) for _ in range(3)]  # per-client cap 2, worker cap 4
    try:
        assert not isinstance(peer[0], ConnectionClosed) and not isinstance(peer[1], ConnectionClosed)
        code, reason = _refusal(peer[2])
        assert code == 4429 and "COOPLOAD_MAX_SESSIONS_PER_CLIENT" in reason and "this client" in reason
        mine = [_open(port), _open(port)]  # another address: the two slots left
        assert not any(isinstance(m, ConnectionClosed) for m in mine)
        code, reason = _refusal(_open(port, source="127.0.0.3"))  # the worker's own cap, its own reason
        assert code == 4429 and "this worker serves 4 sessions" in reason
        _close_all(mine)
    finally:
        _close_all(peer)
    again = _open(port, source=OTHER_PEER)  # its slots are back once its sessions ended
    _close_all([again])
    assert not isinstance(again, ConnectionClosed)


# -- several Authorization headers -------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_several_authorization_headers_are_refused(token_port):
    good, bad = ("Authorization", f"Bearer {TOKEN}"), ("Authorization", "Bearer nope")
    for headers in ([bad, good], [good, bad], [good, good]):
        status, h, answer = _request(token_port, "GET", "/v1/solvers", headers=headers)
        assert status == 401 and "several Authorization headers" in _field(answer)[1], answer
        assert h["www-authenticate"].startswith("Bearer")
        status, frame = _handshake(token_port, headers)
        assert frame[:2] == ("close", 4401) and "several Authorization headers" in frame[2], frame
    assert _request(token_port, "GET", "/v1/solvers", headers=[good])[0] == 200
    assert _handshake(token_port, [good])[1] == "open"


# -- security headers on every answer ------------------------------------------------------------------

@pytest.mark.timeout(120)
def test_every_answer_carries_the_security_headers(port):
    body = json.dumps(PAPER).encode()
    answers = {path: _request(port, "GET", path) for path in ("/docs", "/redoc", "/docs/oauth2-redirect", "/",
                                                              "/openapi.json", "/healthz", "/v1/solvers", "/nope")}
    answers["POST /v1/allocate"] = _request(port, "POST", "/v1/allocate", body, [("Content-Type", "application/json")])
    answers["415"] = _request(port, "POST", "/v1/compare", body, [("Content-Type", "text/plain")])
    answers["400"] = _request(port, "GET", "/v1/solvers", headers=[("Host", "attacker.example")])
    for name, (status, h, _) in answers.items():
        assert h.get("x-content-type-options") == "nosniff", name
        assert h.get("x-frame-options") == "DENY", name
        csp = h.get("content-security-policy", "")
        assert "frame-ancestors 'none'" in csp, name
        if not h["content-type"].startswith("text/html"):
            assert csp == "default-src 'none'; frame-ancestors 'none'", name
    assert [answers[p][0] for p in ("/docs", "/healthz", "/nope", "415", "400")] == [200, 200, 404, 415, 400]
    docs_csp = answers["/docs"][1]["content-security-policy"]
    assert "script-src 'self' 'sha256-" in docs_csp and "unsafe-eval" not in docs_csp
    assert "'unsafe-inline'" not in docs_csp.split("script-src")[1].split(";")[0]  # only its own inline script


@pytest.mark.timeout(180)
def test_the_offline_docs_render_under_their_csp(chrome, tmp_path_factory):
    """/docs (Swagger UI) and /redoc in Chromium: rendered, no script refused; the one thing the CSP
    blocks is what would leave this origin (ReDoc's logo from its CDN). Swagger UI's 'Try it out'
    posts JSON (not 415)."""
    with _serve(tmp_path_factory, "callback") as p:
        base = f"http://127.0.0.1:{p}"
        for path, selector in (("/docs", "#operations-allocation-allocate"), ("/redoc", "[data-section-id]")):
            page = chrome.new_page()
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
            page.goto(base + path)
            page.wait_for_selector(selector, timeout=60_000)
            if path == "/docs":
                page.click("#operations-allocation-allocate .opblock-summary")
                page.click("#operations-allocation-allocate .try-out__btn")
                page.click("#operations-allocation-allocate .execute")
                status = page.locator("#operations-allocation-allocate .live-responses-table .response-col_status")
                status.first.wait_for(timeout=60_000)
                assert status.first.inner_text().strip() not in ("415", "400", "401"), status.first.inner_text()
            page.wait_for_timeout(500)
            page.close()
            outside = [e for e in errors if "Content Security Policy" in e and "'https://" in e
                       and not e.split("'https://")[1].startswith(base[len("http://"):])]
            assert [e for e in errors if e not in outside] == [], (path, errors)


# -- strict session frames -----------------------------------------------------------------------------

@pytest.mark.timeout(120)
@pytest.mark.parametrize("encoding", ["json", "msgpack"])
def test_frames_are_strict_and_the_session_goes_on(port, encoding):
    pack = ormsgpack.packb if encoding == "msgpack" else lambda d: json.dumps(d)
    unpack = ormsgpack.unpackb if encoding == "msgpack" else json.loads
    ticks = static_ticks(8, dt=0.005)
    bad = []
    for path, value in ((("arms", 0, "q", 0), "0.1"), (("arms", 1, "tau", 3), True), (("seq",), True),
                        (("t",), "0.01"), (("object_position", 2), False), (("desired_wrench", "force", 2), "10")):
        tick = json.loads(json.dumps(ticks[len(bad) + 1]))
        node = tick
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        bad.append((".".join(map(str, path)), tick))
    ws = _open(port, encoding=encoding)
    try:
        ws.send(pack(ticks[0]))
        assert unpack(ws.recv(timeout=30))["type"] == "result"
        for field, tick in bad:
            ws.send(pack(tick))
            frame = unpack(ws.recv(timeout=30))
            assert frame["type"] == "error" and frame["detail"][0]["field"] == field, (field, frame)
            assert frame["seq"] == (None if field == "seq" else tick["seq"])
        if encoding == "msgpack":
            for extra in (b"\x00", b"\xc0\xc0\xc0", ormsgpack.packb(ticks[7])):
                ws.send(ormsgpack.packb(ticks[7]) + extra)
                frame = unpack(ws.recv(timeout=30))
                assert frame["type"] == "error" and frame["detail"] == [
                    {"field": "(frame)", "message": f"a binary frame is one msgpack map; this one has {len(extra)} "
                                                    "bytes after it"}], frame
        ws.send(pack(ticks[7]))  # and the session goes on
        frame = unpack(ws.recv(timeout=30))
        assert frame["type"] == "result" and frame["seq"] == 7
    finally:
        _close_all([ws])


# -- the settings: one reading, checked at start ----------------------------------------------------------

def test_edge_settings_are_read_and_checked_in_one_place(monkeypatch):
    monkeypatch.setenv("COOPLOAD_ALLOWED_ORIGINS", " http://LocalHost:3000/ , https://x.example:443,*")
    monkeypatch.setenv("COOPLOAD_ALLOWED_HOSTS", "Robot-PC.lan,[::1]")
    monkeypatch.setenv("COOPLOAD_MAX_SESSIONS_PER_CLIENT", "3")
    assert edge_settings() == EdgeSettings(frozenset({"http://localhost:3000", "https://x.example", "*"}),
                                           frozenset({"robot-pc.lan", "[::1]"}), 3)
    for name, value in (("COOPLOAD_ALLOWED_ORIGINS", "localhost:3000"), ("COOPLOAD_ALLOWED_ORIGINS", "ftp://x"),
                        ("COOPLOAD_ALLOWED_ORIGINS", "http://x/path"), ("COOPLOAD_ALLOWED_HOSTS", "http://x"),
                        ("COOPLOAD_ALLOWED_HOSTS", "x:8000"), ("COOPLOAD_MAX_SESSIONS_PER_CLIENT", "0"),
                        ("COOPLOAD_MAX_SESSIONS_PER_CLIENT", "two")):
        monkeypatch.setenv(name, value)
        with pytest.raises(ValueError, match=name):
            edge_settings()
        monkeypatch.delenv(name)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("args,env,needle", [
    (["--allowed-origin", "evil"], {}, "COOPLOAD_ALLOWED_ORIGINS (--allowed-origin): 'evil' is not an origin"),
    (["--allowed-host", "a/b"], {}, "COOPLOAD_ALLOWED_HOSTS (--allowed-host): 'a/b' is not a host name"),
    ([], {"COOPLOAD_MAX_SESSIONS_PER_CLIENT": "-1"}, "COOPLOAD_MAX_SESSIONS_PER_CLIENT"),
])
def test_serve_refuses_bad_edge_settings_at_start(args, env, needle, tmp_path):
    exe = Path(sys.executable).with_name("coopload")
    out = subprocess.run([str(exe), "serve", "--port", "1", *args], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "COOPLOAD_DATA_DIR": str(tmp_path), **env})
    assert out.returncode == 2 and needle in out.stderr, out.stderr
